"""Our classes follow transformers 5's conventions (our own checks, not the library's test files): output flags
from the keyword or the config, ``return_dict=False``, image outputs, the ``cache`` rename, weight init of
missing weights, honest tying, a config without arguments, and the processor's kwargs machinery."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from conftest import make_prompt_batch, make_tiny_model
from transformers.modeling_outputs import BaseModelOutputWithPooling, MultimodalCausalLMOutputWithPast

from spatialvla.configuration_spatialvla import SpatialVLAConfig
from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration


@pytest.fixture(scope="module")
def model():
    return make_tiny_model(seed=1)


@pytest.fixture(scope="module")
def batch(model):
    return make_prompt_batch(model.config, [3, 6], seed=2)


def _run(model, batch, **kwargs):
    with torch.no_grad():
        return model(**batch, **kwargs)


# ------------------------------------------------------------------------------------------------ outputs


def test_output_is_the_multimodal_causal_lm_output(model, batch):
    out = _run(model, batch)
    assert isinstance(out, MultimodalCausalLMOutputWithPast)
    assert out.attentions is None and out.hidden_states is None
    assert isinstance(out.image_outputs, BaseModelOutputWithPooling)
    assert torch.equal(out.image_features, out.image_outputs.pooler_output)
    assert torch.equal(out.depth, batch["depth"])


@pytest.mark.parametrize("via", ["keyword", "config"])
def test_attentions_and_hidden_states(model, batch, via):
    text, vision = model.config.text_config, model.config.vision_config
    if via == "keyword":
        out = _run(model, batch, output_attentions=True, output_hidden_states=True)
    else:
        model.config.output_attentions = model.config.output_hidden_states = True
        try:
            out = _run(model, batch)
        finally:
            model.config.output_attentions = model.config.output_hidden_states = False
    b, length = batch["input_ids"].shape
    assert len(out.attentions) == text.num_hidden_layers
    assert out.attentions[0].shape == (b, text.num_attention_heads, length, length)
    assert len(out.hidden_states) == text.num_hidden_layers + 1  # embeddings + every layer
    assert out.hidden_states[0].shape == (b, length, text.hidden_size)
    image = out.image_outputs
    assert len(image.attentions) == vision.num_hidden_layers
    assert image.attentions[0].shape == (b, vision.num_attention_heads, 256, 256)
    assert len(image.hidden_states) == vision.num_hidden_layers + 1
    # the attention weights are real: rows of a causal softmax sum to 1 over the visible keys
    real = batch["attention_mask"].bool()
    sums = out.attentions[-1].sum(-1)  # (B, heads, L)
    rows = real[:, None, :].expand_as(sums)
    torch.testing.assert_close(sums[rows], torch.ones(int(rows.sum())))


def test_keyword_overrides_the_config(model, batch):
    model.config.output_attentions = True
    try:
        out = _run(model, batch, output_attentions=False)
    finally:
        model.config.output_attentions = False
    assert out.attentions is None and out.image_outputs.attentions is None


@pytest.mark.parametrize("via", ["keyword", "config"])
def test_return_dict_false_gives_the_tuple(model, batch, via):
    ref = _run(model, batch, labels=batch["input_ids"])
    if via == "keyword":
        out = _run(model, batch, labels=batch["input_ids"], return_dict=False)
    else:
        model.config.return_dict = False
        try:
            out = _run(model, batch, labels=batch["input_ids"])
        finally:
            model.config.return_dict = True
    assert isinstance(out, tuple)
    torch.testing.assert_close(out[0], ref.loss)
    torch.testing.assert_close(out[1], ref.logits)
    assert len(out) == len(ref.to_tuple())


def test_past_key_values_is_deprecated_for_cache(model, batch):
    first = _run(model, batch, use_cache=True)
    step = {
        "input_ids": torch.tensor([[7], [8]]),
        "attention_mask": torch.cat([batch["attention_mask"], torch.ones(2, 1, dtype=torch.long)], 1),
    }
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        new = _run(model, step, cache=_copy_cache(first.cache)).logits
    assert not [w for w in caught if "past_key_values" in str(w.message)]
    with pytest.warns(FutureWarning, match="past_key_values.*deprecated.*cache"):
        old = _run(model, step, past_key_values=_copy_cache(first.cache)).logits
    torch.testing.assert_close(old, new, rtol=0, atol=0)


def _copy_cache(cache):
    import copy

    return copy.deepcopy(cache)


def test_get_image_features_follows_the_vlm_convention(model, batch):
    with torch.no_grad():
        image = model.get_image_features(batch["pixel_values"], batch["intrinsic"], depth=batch["depth"])
        forward = _run(model, batch).image_outputs
        flat = model.get_image_features(
            batch["pixel_values"],
            batch["intrinsic"],
            batch["depth"],
            output_hidden_states=True,
            return_dict=False,
        )
    assert isinstance(image, BaseModelOutputWithPooling)
    torch.testing.assert_close(image.pooler_output, forward.pooler_output, rtol=0, atol=0)
    assert image.pooler_output.shape == (2, 256, model.config.projection_dim)
    assert image.last_hidden_state.shape == (2, 256, model.config.vision_config.hidden_size)
    assert image.hidden_states is None and torch.equal(image.depth, batch["depth"])
    assert isinstance(flat, tuple) and torch.equal(flat[1], image.pooler_output)
    with pytest.raises(TypeError, match="unexpected keyword"):
        model.get_image_features(batch["pixel_values"], batch["intrinsic"], depht=batch["depth"])


def test_fast_path_is_unchanged_by_the_output_flags(model, batch):
    ref = model.predict_action(**batch).action_token_ids
    model.config.output_attentions = model.config.output_hidden_states = True
    try:
        assert torch.equal(model.predict_action(**batch).action_token_ids, ref)
    finally:
        model.config.output_attentions = model.config.output_hidden_states = False


# ------------------------------------------------------------------------------------------------ weights


def _std_mismatches(a: torch.nn.Module, b: torch.nn.Module) -> list[str]:
    """Parameters whose std (or mean, for constant inits) differ beyond sampling error (5 sigma)."""
    bad = []
    pb = dict(b.named_parameters())
    for name, pa in a.named_parameters():
        x, y = pa.detach().double().flatten(), pb[name].detach().double().flatten()
        sx, sy = float(x.std()) if x.numel() > 1 else 0.0, float(y.std()) if y.numel() > 1 else 0.0
        tol = 0.02 * max(sx, sy) + 5 * max(sx, sy) / math.sqrt(max(x.numel(), 1)) + 1e-6
        mean_tol = 5 * max(sx, sy) / math.sqrt(max(x.numel(), 1)) + 1e-6
        if abs(sx - sy) > tol or abs(float(x.mean()) - float(y.mean())) > mean_tol:
            bad.append(
                f"{name}: std {sx:.4f} vs {sy:.4f}, mean {float(x.mean()):.4f} vs {float(y.mean()):.4f}"
            )
    return bad


def test_missing_weights_get_the_construction_init(tmp_path):
    """A checkpoint without weights loads with the same init, module by module, as a new model."""
    from safetensors.torch import save_file

    config = SpatialVLAConfig.tiny(use_vision_zoe=True, vision_hidden_size=64, text_hidden_size=64)
    torch.manual_seed(0)
    new = SpatialVLAForConditionalGeneration(config)
    new.save_pretrained(tmp_path)
    kept = {"spatial_embed_tokens.weight": new.spatial_embed_tokens.weight.detach().clone()}
    save_file(kept, tmp_path / "model.safetensors", metadata={"format": "pt"})
    loaded, info = SpatialVLAForConditionalGeneration.from_pretrained(tmp_path, output_loading_info=True)
    assert len(info["missing_keys"]) > 300
    assert _std_mismatches(new, loaded) == []
    fc1 = loaded.vision_tower.encoder.layers[0].mlp.fc1.weight
    xavier = math.sqrt(2.0 / sum(fc1.shape))  # SigLIP's own init (not the generic one)
    assert abs(float(fc1.detach().std()) - xavier) < 0.1 * xavier


def test_new_embedding_rows_get_the_library_init():
    model = make_tiny_model(seed=3)
    old = model.get_input_embeddings().weight.shape[0]
    model.resize_token_embeddings(old + 64, mean_resizing=False)
    rows = model.get_input_embeddings().weight[old:]
    std = model.config.text_config.initializer_range
    assert abs(float(rows.std()) - std) < 0.2 * std


def test_the_head_is_honestly_untied(model):
    assert model.config.tie_word_embeddings is False and model.config.text_config.tie_word_embeddings is False
    assert model.get_output_embeddings().weight.data_ptr() != model.get_input_embeddings().weight.data_ptr()
    assert not model.all_tied_weights_keys
    for kwargs in ({"tie_word_embeddings": True}, {"text_config": {"tie_word_embeddings": True}}):
        with pytest.raises(ValueError, match="tie_word_embeddings=True is not supported.*untied"):
            SpatialVLAConfig.tiny(use_vision_zoe=False, **kwargs)


# ------------------------------------------------------------------------------------------------ config


def test_config_builds_without_arguments(tmp_path):
    config = SpatialVLAConfig()
    released = SpatialVLAConfig.released_4b()
    for sub in ("text_config", "vision_config", "vision_zoe_config"):
        assert getattr(config, sub).to_dict() == getattr(released, sub).to_dict(), sub
    assert config.text_config.vocab_size == config.vocab_size == 265347
    assert config.vision_config.hidden_size == 1152 and config.vision_config.patch_size == 14
    assert config.action_token_layout is None  # as a released config.json: taken from the processor
    config.save_pretrained(tmp_path)
    again = SpatialVLAConfig.from_pretrained(tmp_path)
    assert again.to_dict() == config.to_dict()
    assert SpatialVLAConfig.from_dict(config.to_dict()).to_dict() == config.to_dict()
    assert SpatialVLAConfig(use_vision_zoe=False).vision_zoe_config is None


def test_zoedepth_presets_come_from_one_helper():
    from transformers import ZoeDepthConfig

    from spatialvla.configuration_spatialvla import zoedepth_config_dict

    tiny, released = zoedepth_config_dict("tiny"), zoedepth_config_dict("released")
    assert set(tiny) == set(released)
    assert SpatialVLAConfig.tiny().vision_zoe_config.to_dict() == ZoeDepthConfig(**tiny).to_dict()
    assert SpatialVLAConfig().vision_zoe_config.to_dict() == ZoeDepthConfig(**released).to_dict()
    assert released["backbone_config"]["hidden_size"] == 1024 and released["neck_hidden_sizes"][-1] == 1024
    with pytest.raises(ValueError, match="presets"):
        zoedepth_config_dict("huge")


# ------------------------------------------------------------------------------------------------ processor


@pytest.fixture(scope="module")
def processor():
    from spatialvla.examples import random_model_demo as demo
    from spatialvla.tiny_tokenizer import build_tiny_processor
    from spatialvla.train.grids import gaussian_grids

    grids = gaussian_grids(demo.DEMO_GAUSSIANS, num_bins=demo.DEMO_NUM_BINS)
    return build_tiny_processor(grids, demo.DEMO_STATISTICS, words=demo.DEMO_WORDS)


IMAGES = [np.full((48, 64, 3), 90, np.uint8), np.full((30, 40, 3), 200, np.uint8)]
TEXT = ["put the red cube on the plate", "put"]


def _same(a, b) -> None:
    assert sorted(a) == sorted(b)
    for key in a:
        np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)


def test_plain_call_returns_exactly_the_model_input_names(processor):
    out = processor(images=IMAGES, text=TEXT)
    assert sorted(out) == sorted(processor.model_input_names)
    assert isinstance(out["input_ids"], torch.Tensor)  # default return_tensors="pt"


def test_standard_text_kwargs_flat_or_grouped(processor):
    flat = processor(images=IMAGES, text=TEXT, padding="max_length", max_length=300, return_tensors="np")
    grouped = processor(
        images=IMAGES,
        text=TEXT,
        text_kwargs={"padding": "max_length", "max_length": 300, "return_tensors": "np"},
    )
    common = processor(
        images=IMAGES, text=TEXT, padding="max_length", max_length=300, common_kwargs={"return_tensors": "np"}
    )
    assert isinstance(flat["input_ids"], np.ndarray) and flat["input_ids"].shape == (2, 300)
    _same(flat, grouped)
    _same(flat, common)
    longest = processor(images=IMAGES, text=TEXT, return_tensors="np")
    width = longest["input_ids"].shape[1]
    np.testing.assert_array_equal(flat["input_ids"][:, -width:], longest["input_ids"])  # left padded
    assert (flat["attention_mask"][:, : 300 - width] == 0).all()
    multiple = processor(images=IMAGES, text=TEXT, pad_to_multiple_of=64)
    assert multiple["input_ids"].shape[1] % 64 == 0
    right = processor(images=IMAGES, text=TEXT, text_kwargs={"padding_side": "right"})
    assert right["attention_mask"][1, 0] == 1 and right["attention_mask"][1, -1] == 0
    no_mask = processor(images=IMAGES, text=TEXT, return_attention_mask=False, return_token_type_ids=True)
    assert "attention_mask" not in no_mask and (no_mask["token_type_ids"] == 0).all()


def test_options_that_would_break_the_prompt_raise(processor):
    cases = [
        ({"truncation": True}, ValueError, "truncation"),
        ({"max_length": 20}, ValueError, "max_length=20"),
        ({"padding": False}, ValueError, "different lengths"),
        ({"add_special_tokens": True}, ValueError, "<bos>"),
        ({"text_kwargs": {"stride": 2}}, ValueError, r"\['stride'\] are not supported"),
        ({"images_kwargs": {"do_normalize": True}}, ValueError, "do_normalize"),
        ({"images_kwargs": {"size": {"height": 100, "width": 100}}}, ValueError, "size"),
        ({"videos_kwargs": {"fps": 2}}, ValueError, "images and text only"),
        ({"paddding": True}, TypeError, r"unexpected keyword argument\(s\) \['paddding'\].*'padding'"),
    ]
    for kwargs, error, match in cases:
        with pytest.raises(error, match=match):
            processor(images=IMAGES, text=TEXT, **kwargs)


def test_images_kwargs_reach_the_image_processor(processor):
    bicubic = processor(
        images=[np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)], text=["put"]
    )
    nearest = processor(
        images=[np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)], text=["put"],
        images_kwargs={"resample": 0},
    )  # fmt: skip
    assert not torch.equal(bicubic["pixel_values"], nearest["pixel_values"])
    torch.testing.assert_close(bicubic["input_ids"], nearest["input_ids"])


def test_tokenizer_defaults_and_from_pretrained_overrides(processor, tmp_path):
    from spatialvla.processing_spatialvla import SpatialVLAProcessor

    processor.save_pretrained(tmp_path / "p")
    loaded = SpatialVLAProcessor.from_pretrained(tmp_path / "p")
    _same(loaded(images=IMAGES, text=TEXT), processor(images=IMAGES, text=TEXT))  # save / load round trip
    right = SpatialVLAProcessor.from_pretrained(tmp_path / "p", padding_side="right")
    assert right.tokenizer.padding_side == "right"
    out = right(images=IMAGES, text=TEXT)  # the tokenizer's setting replaces the processor's default
    assert out["attention_mask"][1, 0] == 1 and out["attention_mask"][1, -1] == 0
    left = right(images=IMAGES, text=TEXT, padding_side="left")  # the call's keyword wins
    _same(left, processor(images=IMAGES, text=TEXT))


def test_decode_actions_returns_a_typed_output(processor):
    from spatialvla.processing_spatialvla import SpatialVLADecodedActions

    (t_lo, _), (r_lo, _), (g_lo, _) = processor.action_token_layout.slot_ranges
    ids = np.array([[t_lo, r_lo, g_lo + 1] * 4])  # first translation / rotation cell, gripper open; 4 steps
    out = processor.decode_actions(ids, unnorm_key="demo_robot")
    assert isinstance(out, SpatialVLADecodedActions)
    assert out.actions.shape == (1, 4, 7) and out["actions"] is out.actions
    assert out.actions_norm.shape == (1, 4, 7) and out.action_token_ids.shape == (1, 4, 3)
    actions, actions_norm, token_ids = out.to_tuple()
    assert actions is out.actions and token_ids is out.action_token_ids
    torch_out = processor.decode_actions(torch.from_numpy(ids), unnorm_key="demo_robot")
    assert torch_out.actions.dtype == torch.float32
    np.testing.assert_allclose(torch_out.actions.numpy(), out.actions.astype(np.float32))
