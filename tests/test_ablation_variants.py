"""The ablation variants of ``spatialvla.train.pretrain``: ``--no_ego3d`` (the model without the Ego3D
position encoding) trains, saves, records the flag and loads through the Auto classes; its outputs do not
depend on depth or intrinsics, while the default model's do (the control)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from transformers import AutoModel, AutoProcessor, HfArgumentParser, TrainingArguments

from spatialvla import SpatialVLAConfig, SpatialVLAForConditionalGeneration
from spatialvla.lerobot_io import write_synthetic_dataset
from spatialvla.train import pretrain
from spatialvla.train.arguments import DataArguments, ModelArguments
from spatialvla.train.trainer import train_and_save

S = 224  # the tiny config's image side


def _inputs(seed: int, batch: int = 2, depth_m: float = 1.5, focal: float = 200.0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[focal, 0, S / 2], [0, focal, S / 2], [0, 0, 1]], dtype=torch.float32)
    cfg = SpatialVLAConfig.tiny(use_vision_zoe=False)
    n_image = (S // cfg.vision_config.patch_size) ** 2
    image_ids = torch.full((batch, n_image), cfg.image_token_index)
    return {
        "input_ids": torch.cat([image_ids, torch.randint(3, 200, (batch, 12), generator=g)], dim=1),
        "pixel_values": torch.rand(batch, 3, S, S, generator=g),
        "intrinsic": K.expand(batch, 3, 3).clone(),
        "depth": torch.full((batch, 1, S, S), depth_m),
    }


def _tiny(use_ego3d: bool) -> SpatialVLAForConditionalGeneration:
    torch.manual_seed(0)
    return SpatialVLAForConditionalGeneration(
        SpatialVLAConfig.tiny(use_vision_zoe=False, use_ego3d=use_ego3d)
    ).eval()


def test_config_default_and_the_depth_model_conflict():
    assert SpatialVLAConfig.tiny(use_vision_zoe=False).use_ego3d is True
    with pytest.raises(ValueError, match="use_ego3d=False needs use_vision_zoe=False"):
        SpatialVLAConfig.tiny(use_vision_zoe=True, use_ego3d=False)


def test_without_ego3d_depth_and_intrinsics_change_nothing_while_the_default_model_sees_them():
    plain, ego = _tiny(False), _tiny(True)
    assert not any(k.startswith("model.position_embedding_3d") for k in plain.state_dict())
    assert any(k.startswith("model.position_embedding_3d") for k in ego.state_dict())
    near, far = _inputs(3, depth_m=0.5, focal=150.0), _inputs(3, depth_m=3.0, focal=400.0)
    with torch.no_grad():
        a, b = plain(**near).logits, plain(**far).logits
        no_geometry = {k: v for k, v in near.items() if k not in ("depth", "intrinsic")}
        c = plain(**no_geometry).logits
        ego_near, ego_far = ego(**near).logits, ego(**far).logits
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(a, c, rtol=0, atol=0)
    assert (ego_near - ego_far).abs().max() > 1e-4  # the control: Ego3D reads depth and K
    with pytest.raises(ValueError, match="intrinsic .* is required"):
        ego(**no_geometry)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ablation")
    return write_synthetic_dataset(tmp / "ds", lengths=(9, 11), height=32, width=32), tmp


def _build(root, out, *extra: str):
    argv = [
        "--preset", "tiny", "--dataset", f"robot={root}", "--depth_key", "observation.depth",
        "--intrinsic_feature", "observation.intrinsic", "--output_dir", str(out), "--use_cpu",
        "--max_steps", "2", "--per_device_train_batch_size", "4", "--report_to", "none",
        "--save_strategy", "no", "--disable_tqdm", "true", *extra,
    ]  # fmt: skip
    parser = HfArgumentParser((ModelArguments, DataArguments, TrainingArguments))
    model_args, data_args, training_args = parser.parse_args_into_dataclasses(args=argv)
    trainer, processor = pretrain.build(model_args, data_args, training_args)
    return trainer, processor, training_args


def test_pretrain_no_ego3d_trains_saves_and_loads_with_the_auto_classes(dataset):
    root, tmp = dataset
    out = tmp / "no_ego3d"
    trainer, processor, args = _build(root, out, "--no_ego3d")
    assert trainer.model.position_embedding_3d is None
    train_and_save(trainer, processor, args)
    assert json.loads((out / "config.json").read_text())["use_ego3d"] is False
    loaded = AutoModel.from_pretrained(out, trust_remote_code=True).eval()
    proc = AutoProcessor.from_pretrained(out, trust_remote_code=True)
    assert loaded.config.use_ego3d is False and type(loaded).__module__.startswith("transformers_modules")
    image = (np.random.default_rng(1).random((32, 32, 3)) * 255).astype(np.uint8)
    K = np.array([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]], np.float32)
    near = proc(images=[image], text=["do it"], depth=[np.full((32, 32), 0.4)], intrinsic=K[None])
    far = proc(images=[image], text=["do it"], depth=[np.full((32, 32), 2.5)], intrinsic=K[None])
    a = loaded.predict_action(**near, processor=proc, unnorm_key="robot")
    b = loaded.predict_action(**far, processor=proc, unnorm_key="robot")
    assert a.actions.shape == (1, 4, 7) and torch.isfinite(a.actions).all()
    assert torch.equal(a.action_token_ids, b.action_token_ids)


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--no_ego3d", "--tiny_depth_model"], "--no_ego3d uses no depth"),
    ],
)
def test_no_ego3d_conflicts_are_named(dataset, extra, needle):
    root, tmp = dataset
    with pytest.raises(ValueError, match=needle):
        _build(root, tmp / "bad", *extra)


def test_no_ego3d_refuses_an_existing_checkpoint(dataset):
    root, tmp = dataset
    out = tmp / "base"
    trainer, processor, args = _build(root, out)
    train_and_save(trainer, processor, args)
    with pytest.raises(ValueError, match="a --model checkpoint keeps its structure"):
        _build(root, tmp / "bad2", "--model", str(out), "--no_ego3d")


def test_model_card_says_when_there_is_no_ego3d():
    from spatialvla.action_tokenizer import LinearActionTokenizer
    from spatialvla.hub import render_model_card

    common = dict(title="t", repo_id="r", layout=LinearActionTokenizer(256).token_layout(10), chunk=4,
                  attention_mode="causal", use_vision_zoe=False, unnorm_keys=["k"])  # fmt: skip
    plain = render_model_card(**common, use_ego3d=False)
    assert "without the Ego3D position encoding" in plain and "depth | not used" in plain
    assert "Ego3D position encoding from depth" in render_model_card(**common)


def test_grid_kind_is_recorded_round_trips_and_is_validated():
    from spatialvla.action_tokenizer import SpatialActionTokenizer, build_action_tokenizer
    from spatialvla.train.grids import fit_gaussians, gaussian_grids, quantile_grids
    from spatialvla.train.presets import TINY_NUM_BINS

    actions = np.random.default_rng(0).uniform(-1, 1, (500, 7))
    kinds = {
        "uniform": SpatialActionTokenizer.uniform(TINY_NUM_BINS),
        "quantile": quantile_grids(actions, TINY_NUM_BINS),
        "gaussian": gaussian_grids(fit_gaussians(actions), TINY_NUM_BINS),
    }
    for kind, tok in kinds.items():
        assert tok.distribution == kind and tok.action_config["distribution"] == kind
        assert SpatialActionTokenizer.from_dict(tok.to_dict()).distribution == kind
        assert build_action_tokenizer(tok.bin_policy, tok.action_config).distribution == kind
    released = {k: v for k, v in kinds["uniform"].action_config.items() if k != "distribution"}
    assert build_action_tokenizer(kinds["uniform"].bin_policy, released).distribution == "gaussian"
    with pytest.raises(
        ValueError, match=r"distribution must be one of \['gaussian', 'uniform', 'quantile'\]"
    ):
        SpatialActionTokenizer(kinds["uniform"].edges, distribution="octree")
