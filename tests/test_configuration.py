"""SpatialVLAConfig: released config.json loads unchanged and resolves to the 4.47 values."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
from conftest import FIXTURE_CHECKPOINT, FIXTURE_DIR, requires_fixture

from spatialvla.configuration_spatialvla import ATTENTION_MODES, SpatialVLAConfig

# Keys of expected.json["resolved_config"] that are model parameters (the rest are 4.x generation /
# bookkeeping fields that transformers 5 no longer keeps on configs).
TEXT_KEYS = [
    "vocab_size",
    "max_position_embeddings",
    "hidden_size",
    "intermediate_size",
    "num_hidden_layers",
    "num_attention_heads",
    "head_dim",
    "num_key_value_heads",
    "initializer_range",
    "rms_norm_eps",
    "use_cache",
    "attention_bias",
    "attention_dropout",
    "hidden_activation",
    "query_pre_attn_scalar",
    "sliding_window",
    "final_logit_softcapping",
    "attn_logit_softcapping",
    "tie_word_embeddings",
    "bos_token_id",
    "eos_token_id",
    "pad_token_id",
    "num_image_tokens",
]
VISION_KEYS = [
    "hidden_size",
    "intermediate_size",
    "num_hidden_layers",
    "num_attention_heads",
    "num_channels",
    "patch_size",
    "image_size",
    "attention_dropout",
    "layer_norm_eps",
    "hidden_act",
    "vision_use_head",
    "projection_dim",
]
ZOE_KEYS = [
    "backbone_hidden_size",
    "hidden_act",
    "batch_norm_eps",
    "readout_type",
    "reassemble_factors",
    "neck_hidden_sizes",
    "fusion_hidden_size",
    "head_in_index",
    "use_batch_norm_in_fusion_residual",
    "use_bias_in_fusion_residual",
    "num_relative_features",
    "add_projection",
    "bottleneck_features",
    "num_attractors",
    "bin_embedding_dim",
    "attractor_alpha",
    "attractor_gamma",
    "attractor_kind",
    "min_temp",
    "max_temp",
    "bin_centers_type",
    "bin_configurations",
    "num_patch_transformer_layers",
    "patch_transformer_hidden_size",
    "patch_transformer_intermediate_size",
    "patch_transformer_num_attention_heads",
]
BEIT_KEYS = [
    "hidden_size",
    "num_hidden_layers",
    "num_attention_heads",
    "intermediate_size",
    "hidden_act",
    "layer_norm_eps",
    "image_size",
    "patch_size",
    "num_channels",
    "use_relative_position_bias",
    "use_shared_relative_position_bias",
    "use_absolute_position_embeddings",
    "layer_scale_init_value",
    "out_indices",
    "reshape_hidden_states",
    "use_mean_pooling",
]
TOP_KEYS = [
    "image_token_index",
    "projection_dim",
    "hidden_size",
    "action_token_begin_idx",
    "spatial_token_num",
    "use_spatial_token",
    "ego3d_patch_reso",
    "n_freqs",
    "use_vision_zoe",
    "bos_token_id",
    "pad_token_id",
    "eos_token_id",
    "tie_word_embeddings",
]


def _norm(v):
    return list(v) if isinstance(v, tuple) else v


@pytest.fixture(scope="module")
def resolved():
    return json.loads((FIXTURE_DIR / "expected.json").read_text())["resolved_config"]


@pytest.fixture(scope="module")
def config():
    return SpatialVLAConfig.from_pretrained(FIXTURE_CHECKPOINT)


@requires_fixture
def test_fixture_config_resolves_to_447_values(config, resolved):
    top = resolved["top_level"]
    assert config.vocab_size == top["_vocab_size"] == 1369
    for key in TOP_KEYS:
        assert getattr(config, key) == top[key], key
    text = resolved["text_config"]
    for key in TEXT_KEYS:
        assert _norm(getattr(config.text_config, key)) == text[key], key
    assert config.text_config.rope_parameters["rope_theta"] == text["rope_theta"]
    assert config.text_config.rope_parameters["rope_type"] == "default"
    # 4.47 Gemma2: alternate sliding (even layers) / global layers
    assert config.text_config.layer_types == ["sliding_attention", "full_attention"]
    vision = resolved["vision_config"]
    for key in VISION_KEYS:
        assert _norm(getattr(config.vision_config, key)) == vision[key], key
    zoe = resolved["vision_zoe_config"]
    for key in ZOE_KEYS:
        assert _norm(getattr(config.vision_zoe_config, key)) == zoe[key], key
    beit = zoe["backbone_config"]
    for key in BEIT_KEYS:
        assert _norm(getattr(config.vision_zoe_config.backbone_config, key)) == beit[key], key
    assert config.attention_mode == "causal"
    assert config.action_chunk_size == 4


@requires_fixture
def test_fixture_slot_sizes_fallback(config):
    # the fixture file has no action_slot_sizes: even split of spatial_token_num - 2, gripper 2
    assert config.action_slot_sizes is None
    with pytest.warns(UserWarning, match="no action_slot_sizes"):  # a guess is never silent
        assert config.get_action_slot_sizes() == (64, 64, 2)
    with pytest.warns(UserWarning, match="no action_slot_sizes"):
        assert config.get_slot_ranges() == ((1239, 1303), (1303, 1367), (1367, 1369))


@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_valid_attention_modes(mode):
    assert SpatialVLAConfig.tiny(use_vision_zoe=False, attention_mode=mode).attention_mode == mode


def test_invalid_attention_mode_lists_choices():
    with pytest.raises(ValueError, match=r"causal.*prefix"):
        SpatialVLAConfig.tiny(use_vision_zoe=False, attention_mode="bidirectional")


def test_checks_run_through_transformers_strict_validators(tmp_path):
    from huggingface_hub.errors import StrictDataclassClassValidationError

    ours = {v.__name__ for v in SpatialVLAConfig.__class_validators__}
    assert {"validate_attention_mode", "validate_untied_head", "validate_depth_modules",
            "validate_action_tokens", "validate_token_ids"} <= ours  # fmt: skip
    config = SpatialVLAConfig.tiny(use_vision_zoe=False)
    config.validate()
    config.attention_mode = "bidirectional"  # a later bad value is caught before it is saved
    with pytest.raises(
        StrictDataclassClassValidationError, match=r"(?s)validate_attention_mode.*causal.*prefix"
    ):
        config.save_pretrained(tmp_path)
    assert not (tmp_path / "config.json").exists()
    config = SpatialVLAConfig.tiny(use_vision_zoe=False)
    config.action_token_layout = {"slot_names": ["a"], "slot_ranges": [[0, 10]]}
    with pytest.raises(
        StrictDataclassClassValidationError, match=r"must lie in the action tokens \[1239, 1369\)"
    ):
        config.validate()


@pytest.mark.parametrize(
    "folder", [FIXTURE_CHECKPOINT, Path(__file__).resolve().parents[1] / "examples" / "metaworld_policy"]
)
def test_released_config_files_pass_the_strict_validators(folder):
    if not (folder / "config.json").is_file():
        pytest.skip(f"{folder} not found")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the released file has no action-token layout (warned elsewhere)
        config = SpatialVLAConfig.from_pretrained(folder)
    config.validate()
    assert config.attention_mode == "causal" and not config.tie_word_embeddings


def test_invalid_slot_sizes():
    with pytest.raises(ValueError, match="action_slot_sizes"):
        SpatialVLAConfig.tiny(use_vision_zoe=False, action_slot_sizes=(64, 64, 2), spatial_token_num=100)


@requires_fixture
def test_json_round_trip(config, tmp_path):
    config.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["_vocab_size"] == 1369  # legacy key kept for 4.x-era readers
    assert saved["model_type"] == "spatialvla"
    again = SpatialVLAConfig.from_pretrained(tmp_path)
    assert again.to_dict() == config.to_dict()
    assert again.text_config.query_pre_attn_scalar == 24


@pytest.mark.parametrize("use_zoe", [True, False])
def test_tiny_round_trip(use_zoe):
    cfg = SpatialVLAConfig.tiny(use_vision_zoe=use_zoe, attention_mode="prefix")
    again = SpatialVLAConfig.from_dict(cfg.to_dict())
    assert again.to_dict() == cfg.to_dict()
    assert again.attention_mode == "prefix"
    assert (again.vision_zoe_config is None) == (not use_zoe)
    if use_zoe:
        assert again.vision_zoe_config.num_patch_transformer_layers == 4
        assert again.vision_zoe_config.patch_transformer_hidden_size == 128
        assert len(again.vision_zoe_config.bin_configurations) == 2


def test_released_4b_preset():
    cfg = SpatialVLAConfig.released_4b()
    t, v = cfg.text_config, cfg.vision_config
    assert (t.hidden_size, t.num_hidden_layers, t.num_attention_heads, t.num_key_value_heads) == (
        2304,
        26,
        8,
        4,
    )
    assert (t.head_dim, t.intermediate_size, t.query_pre_attn_scalar, t.sliding_window) == (
        256,
        9216,
        256,
        4096,
    )
    assert (t.attn_logit_softcapping, t.final_logit_softcapping, t.hidden_activation) == (
        50.0,
        30.0,
        "gelu_pytorch_tanh",
    )
    assert t.vocab_size == cfg.vocab_size == 265347 and not t.tie_word_embeddings
    assert (v.hidden_size, v.num_hidden_layers, v.num_attention_heads, v.intermediate_size) == (
        1152,
        27,
        16,
        4304,
    )
    assert not v.vision_use_head and v.patch_size == 14 and v.image_size == 224
    assert cfg.spatial_token_num == 8194 and cfg.get_action_slot_sizes() == (4096, 4096, 2)
    assert cfg.get_slot_ranges() == ((257153, 261249), (261249, 265345), (265345, 265347))
    assert cfg.image_token_index == 257152 and cfg.projection_dim == 2304
    # the released file omits action_slot_sizes: the fallback gives the same split
    legacy = SpatialVLAConfig.released_4b(action_slot_sizes=None)
    assert legacy.get_action_slot_sizes() == (4096, 4096, 2)
