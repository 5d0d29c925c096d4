"""Bad inputs at every public boundary: a table of cases (exception type + key words of the message, or
the warning), the documented conversions, no pickle on load paths, and hypothesis fuzzing of the processor,
the intrinsics helpers and the action tokenizers (docs/INPUTS.md is the contract these tests pin down).

Each table case builds its own bad value from a valid one, so it fails if the check it targets is removed.
"""

from __future__ import annotations

import json
import pickle
import re
import shutil
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from PIL import Image

from spatialvla.action_tokenizer import LinearActionTokenizer, SpatialActionTokenizer
from spatialvla.checkpoint_spatialvla import adopt_processor_layout, check_processor
from spatialvla.configuration_spatialvla import SpatialVLAConfig
from spatialvla.ego3d import (
    backproject_patches,
    crop_intrinsics,
    random_resized_crop_intrinsics,
    scale_intrinsics,
    validate_intrinsics,
)
from spatialvla.lerobot_io import LeRobotDataset, LeRobotWriter, synthetic_episode
from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration
from spatialvla.policy import SpatialVLAPolicy, ensemble_actions
from spatialvla.processing_spatialvla import SpatialVLAProcessor
from spatialvla.tiny_tokenizer import TINY_BINS as BINS
from spatialvla.tiny_tokenizer import TINY_STATISTICS as STATS
from spatialvla.tiny_tokenizer import build_tiny_processor
from spatialvla.train import builders, checkpoints, stats
from spatialvla.train.data import MixtureDataset, SpatialVLAFrameDataset, load_mixture_weights
from spatialvla.train.grids import gaussian_grids
from spatialvla.train.trainer import NonFiniteLossError, SpatialVLATrainer, check_epoch_reaches_workers

K640 = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def fuzz(max_examples: int) -> settings:
    """Hypothesis settings of the fuzz tests: fixed example counts, no deadline, no example database."""
    return settings(
        max_examples=max_examples, deadline=None, database=None, suppress_health_check=list(HealthCheck)
    )


# ---------------------------------------------------------------------------------------------- fixtures
def _stats(q01=-1.0, q99=1.0, **action):
    return {"action": {"q01": [q01] * 7, "q99": [q99] * 7, "mask": [True] * 6 + [False], **action}}


def _image(h=48, w=64, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _write_dataset(root: Path, lengths=(3, 4), edit: Callable | None = None, features_edit=None) -> Path:
    """A small LeRobot dataset like ``write_synthetic_dataset`` (32x32 video, uint16 depth, per-frame K);
    ``edit(episode_index, frames)`` changes the frames of an episode before they are written."""
    rng = np.random.default_rng(0)
    features = {
        "observation.images.image": {
            "dtype": "video",
            "shape": [32, 32, 3],
            "names": ["height", "width", "ch"],
        },
        "action": {
            "dtype": "float32",
            "shape": [7],
            "names": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"],
        },
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
        "observation.intrinsic": {"dtype": "float32", "shape": [3, 3], "names": None},
        "observation.depth": {"dtype": "uint16", "shape": [32, 32], "names": ["height", "width"]},
    }
    if features_edit is not None:
        features_edit(features)
    writer = LeRobotWriter(root, 10, features, robot_type="synthetic")
    for e, length in enumerate(lengths):
        frames = synthetic_episode(length, 32, 32, rng)
        if features["observation.depth"]["dtype"] != "uint16":
            frames["observation.depth"] = frames["observation.depth"].astype(np.float32) / 1000
        if edit is not None:
            edit(e, frames)
        writer.add_episode(frames, "pick up the red block")
    return writer.finalize()


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    """Everything the table needs, built once: processor, model, datasets, a saved checkpoint."""
    c = SimpleNamespace()
    c.tmp = tmp_path_factory.mktemp("bad_inputs")
    c.grids = SpatialActionTokenizer.uniform(BINS)
    cams = {"default": {"intrinsic": K640.tolist(), "height": 480, "width": 640}}
    c.proc = build_tiny_processor(c.grids, STATS, intrinsic_config=cams)
    config = SpatialVLAConfig.tiny(use_vision_zoe=False)
    torch.manual_seed(0)
    c.model = SpatialVLAForConditionalGeneration(config).eval()
    c.inp = dict(c.proc(images=[_image()], text=["put the cube"], unnorm_key="robot",
                        depth=[np.full((48, 64), 1.5, np.float32)]))  # fmt: skip
    c.ckpt = c.tmp / "ckpt"
    c.model.save_pretrained(c.ckpt)
    c.proc.save_pretrained(c.ckpt)
    c.data = _write_dataset(c.tmp / "data")
    c.lerobot = LeRobotDataset(c.data)
    return c


def _with(inputs: dict, **changes) -> dict:
    out = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in inputs.items()}
    out.update(changes)
    return out


def _variant(c, name: str, edit: Callable[[Path], Any]) -> Path:
    """A copy of the saved checkpoint with ``edit(folder)`` applied."""
    folder = c.tmp / "variants" / name
    if folder.exists():
        shutil.rmtree(folder)
    shutil.copytree(c.ckpt, folder)
    edit(folder)
    return folder


def _truncate(path: Path) -> None:
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)


def _edit_json(path: Path, fn: Callable[[dict], None]) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def _pil(mode: str, size=(16, 12)) -> Image.Image:
    return Image.new(mode, size)


def _rgba(alpha: int) -> Image.Image:
    arr = np.zeros((8, 8, 4), np.uint8)
    arr[..., 3] = 255
    arr[0, 0, 3] = alpha
    return Image.fromarray(arr, mode="RGBA")


def _frames(c, **kw):
    kw.setdefault("depth_key", "observation.depth")
    kw.setdefault("intrinsic_feature", "observation.intrinsic")
    kw.setdefault("horizon", 4)
    return SpatialVLAFrameDataset(c.lerobot, dataset_key="syn", **kw)


def _nan_action_dataset(c) -> Path:
    def edit(e, frames):
        if e == 1:
            frames["action"][2, 2] = np.nan  # episode 1, frame 2, dimension 2 (z)

    root = c.tmp / "nan_action"
    return root if root.exists() else _write_dataset(root, edit=edit)


def _policy(c, **kw):
    return SpatialVLAPolicy(c.model, c.proc, unnorm_key="robot", **kw)


def _proc_with(c, **kw):
    p = c.proc
    args = dict(image_processor=p.image_processor, tokenizer=p.tokenizer, statistics=p.statistics,
                bin_policy=p.bin_policy, intrinsic_config=p.intrinsic_config, action_config=p.action_config)  # fmt: skip
    args.update(kw)
    return SpatialVLAProcessor(**args)


def _call(c, **kw):
    kw.setdefault("images", [_image()])
    kw.setdefault("text", ["put the cube"])
    return c.proc(**kw)


def _train_args(tmp: Path, **kw):
    return SimpleNamespace(resume_from_checkpoint=kw.get("resume", "last"), output_dir=str(tmp))


def _fake_checkpoint(folder: Path, good: bool = True) -> None:
    from safetensors.torch import save_file

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "trainer_state.json").write_text(json.dumps({"global_step": int(folder.name.split("-")[1])}))
    save_file({"w": torch.ones(64)}, str(folder / "model.safetensors"))
    if not good:
        _truncate(folder / "model.safetensors")


def _resume_dir(c, name: str, good: tuple[bool, ...]) -> Path:
    out = c.tmp / "resume" / name
    for i, g in enumerate(good):
        _fake_checkpoint(out / f"checkpoint-{2 * (i + 1)}", g)
    return out


def _data_args(c, **kw):
    base = dict(dataset=[f"syn={c.data}"], mixture=None, mixture_name=None, image_key=None,
                depth_key="observation.depth", intrinsic_feature="observation.intrinsic", intrinsics_json=None,
                statistics=None, default_camera=False, action_key="action", augment=False, preload_frames=False,
                samples_per_epoch=None)  # fmt: skip
    base.update(kw)
    return SimpleNamespace(**base)


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _stats_cli(c, dataset, *args):
    return stats.main([str(dataset), "--out", str(c.tmp / "stats_out" / Path(dataset).name), *args])


# ---------------------------------------------------------------------------------------------- the table
@dataclass
class Case:
    entry: str
    name: str
    call: Callable[[Any], Any]
    raises: type | None
    match: str
    warns: type | None = None


C = Case
E = Exception
_bad_k = {
    "zero": np.zeros((3, 3)),
    "neg_fx": np.array([[-600.0, 0, 320], [0, 600, 240], [0, 0, 1]]),
    "neg_fy": np.array([[600.0, 0, 320], [0, -600, 240], [0, 0, 1]]),
    "bottom": np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 2]]),
    "singular": np.array([[600.0, 600, 320], [600, 600, 240], [0, 0, 1]]),
    "nan": np.where(np.eye(3) > 0, np.nan, K640),
}
K224 = lambda k: torch.tensor(k, dtype=torch.float32)[None]  # noqa: E731

CASES: list[Case] = [
    # -- processor: images
    C("processor", "images_none", lambda c: _call(c, images=None), ValueError, "`images` is required"),
    C("processor", "images_empty", lambda c: _call(c, images=[], text=[]), ValueError, "`images` is empty"),
    C("processor", "image_path_str", lambda c: _call(c, images="scene.png"), TypeError, r"images\[0\].*file path"),
    C("processor", "image_none_item", lambda c: _call(c, images=[None]), TypeError, r"images\[0\] must be"),
    C("processor", "image_sample_without_image", lambda c: _call(c, images=[[]]), ValueError,
      r"images\[0\] holds 0 images: SpatialVLA takes exactly one image per sample"),
    C("processor", "image_sample_two_images", lambda c: _call(c, images=[[_image(), _image()]]), ValueError,
      r"images\[0\] holds 2 images"),
    C("processor", "image_float01", lambda c: _call(c, images=[np.zeros((8, 8, 3), np.float32)]), ValueError,
      r"uint8 \(0..255\).*\* 255"),
    C("processor", "image_float255", lambda c: _call(c, images=[np.full((8, 8, 3), 200.0)]), ValueError,
      r"values in \[200, 200\]"),
    C("processor", "image_float_nan", lambda c: _call(c, images=[np.full((8, 8, 3), np.nan, np.float32)]),
      ValueError, "NaN/inf"),
    C("processor", "image_uint16", lambda c: _call(c, images=[np.zeros((8, 8, 3), np.uint16)]), ValueError,
      "dtype uint16"),
    C("processor", "image_channels_first", lambda c: _call(c, images=[np.zeros((3, 8, 8), np.uint8)]),
      ValueError, "channels first"),
    C("processor", "image_two_channels", lambda c: _call(c, images=[np.zeros((8, 8, 2), np.uint8)]),
      ValueError, r"\(H, W, 3\), \(H, W, 4\) or \(H, W\), got \(8, 8, 2\)"),
    C("processor", "image_empty_array", lambda c: _call(c, images=[np.zeros((0, 0, 3), np.uint8)]),
      ValueError, r"images\[0\] is empty"),
    C("processor", "image_pil_0x0", lambda c: _call(c, images=[Image.new("RGB", (0, 0))]), ValueError,
      "empty 0x0 image"),
    C("processor", "image_pil_16bit", lambda c: _call(c, images=[_pil("I;16")]), ValueError,
      "mode 'I;16': 16-bit"),
    C("processor", "image_pil_float", lambda c: _call(c, images=[_pil("F")]), ValueError, "mode 'F'.*float"),
    C("processor", "image_pil_int32", lambda c: _call(c, images=[_pil("I")]), ValueError, "mode 'I'.*accepted"),
    C("processor", "image_rgba_transparent", lambda c: _call(c, images=[_rgba(0)]), None,
      "transparent pixels.*alpha.*dropped", UserWarning),
    C("processor", "image_array4_transparent",
      lambda c: _call(c, images=[np.dstack([_image(8, 8), np.full((8, 8), 7, np.uint8)])]), None,
      r"images\[0\] has transparent pixels \(alpha down to 7\)", UserWarning),
    C("processor", "images_5d", lambda c: _call(c, images=np.zeros((1, 1, 8, 8, 3), np.uint8)), ValueError,
      r"\(B, H, W, C\)"),
    # -- processor: text, keys, options
    C("processor", "text_none", lambda c: _call(c, text=None), ValueError, "`text` is required"),
    C("processor", "text_not_str", lambda c: _call(c, text=[123]), TypeError, r"text\[0\] must be a str"),
    C("processor", "text_image_token", lambda c: _call(c, text=["put <image> here"]), ValueError,
      "reserved token '<image>'"),
    C("processor", "text_action_token", lambda c: _call(c, text=["go <ACTION00003>"], lowercase=False), ValueError,
      "reserved token '<ACTION00003>'"),
    C("processor", "text_bos_token", lambda c: _call(c, text=["<bos>put"], lowercase=False), ValueError,
      "reserved token '<bos>'"),
    C("processor", "count_mismatch", lambda c: _call(c, images=[_image()] * 2, text=["a"]), ValueError,
      "2 images and 1 instructions"),
    C("processor", "unnorm_key_int", lambda c: _call(c, unnorm_key=5), TypeError, "unnorm_key must be"),
    C("processor", "unnorm_key_item_int", lambda c: _call(c, unnorm_key=[5]), TypeError, r"unnorm_key\[0\]"),
    C("processor", "unnorm_key_count", lambda c: _call(c, unnorm_key=["robot", "robot"]), ValueError,
      "2 unnorm keys for a batch of 1"),
    C("processor", "unknown_camera_key", lambda c: _call(c, unnorm_key="other"), None,
      "no intrinsics for 'other'; using the 'default' camera", UserWarning),
    C("processor", "padding_side", lambda c: _call(c, padding_side="middle"), ValueError, "padding_side"),
    C("processor", "return_tensors", lambda c: _call(c, return_tensors="tf"), ValueError,
      r"return_tensors must be one of \['pt', 'np', None\]"),
    C("processor", "lowercase_str", lambda c: _call(c, lowercase="yes"), TypeError, "lowercase must be"),
    C("processor", "unknown_kwarg", lambda c: _call(c, depht=[np.ones((4, 4))]), TypeError,
      r"unexpected keyword argument\(s\) \['depht'\].*'depth'"),
    # -- processor: suffix actions / mask
    C("processor", "suffix_nan", lambda c: _call(c, suffix_actions=np.where(np.arange(28).reshape(1, 4, 7) == 9,
      np.nan, 0.0)), ValueError, r"suffix_actions holds 1 NaN/inf.*sample 0, step 1, dimension 2 \(z\)"),
    C("processor", "suffix_unnormalised", lambda c: _call(c, suffix_actions=np.full((1, 4, 7), 3.0)), ValueError,
      r"normalised to \[-1, 1\].*28 value\(s\) outside.*3.0 at sample 0, step 0, dimension 0 \(x\)"),
    C("processor", "suffix_six_dims", lambda c: _call(c, suffix_actions=np.zeros((1, 4, 6))), ValueError,
      r"\(\.\.\., T, 7\) normalised actions, got shape \(1, 4, 6\)"),
    C("processor", "suffix_batch", lambda c: _call(c, suffix_actions=np.zeros((2, 4, 7))), ValueError,
      r"suffix_actions must be \(B=1, T, 7\)"),
    C("processor", "suffix_strings", lambda c: _call(c, suffix_actions=np.full((1, 4, 7), "a")), TypeError,
      "numeric"),
    C("processor", "action_mask_fraction", lambda c: _call(c, suffix_actions=np.zeros((1, 4, 7)),
      action_mask=np.full((1, 4), 0.5)), ValueError, "action_mask must be booleans"),
    C("processor", "action_mask_shape", lambda c: _call(c, suffix_actions=np.zeros((1, 4, 7)),
      action_mask=np.ones((1, 3), bool)), ValueError, r"action_mask must be \(B, T\) = \(1, 4\)"),
    # -- processor: intrinsics
    C("processor", "intrinsic_zero", lambda c: _call(c, intrinsic=_bad_k["zero"]), ValueError,
      r"intrinsic: fx = K\[0, 0\] must be > 0"),
    C("processor", "intrinsic_negative_fx", lambda c: _call(c, intrinsic=_bad_k["neg_fx"]), ValueError,
      r"fx = K\[0, 0\] must be > 0.*-600"),
    C("processor", "intrinsic_mirrored_fy", lambda c: _call(c, intrinsic=_bad_k["neg_fy"]), ValueError,
      r"fy = K\[1, 1\] must be > 0"),
    C("processor", "intrinsic_bottom_row", lambda c: _call(c, intrinsic=_bad_k["bottom"]), ValueError,
      r"bottom row must be \[0, 0, 1\]; got \[\[0.0, 0.0, 2.0\]\]"),
    C("processor", "intrinsic_singular", lambda c: _call(c, intrinsic=_bad_k["singular"]), ValueError,
      r"K\[1, 0\] must be 0"),
    C("processor", "intrinsic_nan", lambda c: _call(c, intrinsic=_bad_k["nan"]), ValueError, "non-finite"),
    C("processor", "intrinsic_4x4", lambda c: _call(c, intrinsic=np.eye(4)), ValueError, r"\(3, 3\) or \(1, 3, 3\)"),
    C("processor", "intrinsic_strings", lambda c: _call(c, intrinsic=[["a"] * 3] * 3), TypeError, "numeric"),
    C("processor", "intrinsic_principal_point", lambda c: _call(c, images=[_image(48, 64)], intrinsic=K640),
      None, r"principal point.*\[\[320.0, 240.0\]\] lies outside the image \(height x width \['48 x 64'\]\)",
      UserWarning),
    # -- processor: depth
    C("processor", "depth_uint16_as_metres", lambda c: _call(c, depth=[np.full((48, 64), 1500, np.uint16)]),
      ValueError, r"depth\[0\] is uint16.*depth_unit='mm'"),
    C("processor", "depth_other_aspect", lambda c: _call(c, depth=[np.ones((48, 48), np.float32)]), ValueError,
      r"depth\[0\] is 48x48 \(HxW\) but images\[0\] is 48x64"),
    C("processor", "depth_other_size", lambda c: _call(c, depth=[np.ones((24, 32), np.float32)]), None,
      "same aspect ratio", UserWarning),
    C("processor", "depth_nan", lambda c: _call(c, depth=[np.where(np.eye(48, 64) > 0, np.nan, 1.0)]),
      ValueError, r"depth\[0\] has 48 NaN or negative pixel\(s\), the first at row 0, col 0: nan"),
    C("processor", "depth_negative", lambda c: _call(c, depth=[np.full((48, 64), -1.0)]), ValueError,
      "NaN or negative pixel"),
    C("processor", "depth_inf", lambda c: _call(c, depth=[np.full((48, 64), np.inf)]), ValueError,
      "inf is not a depth"),
    C("processor", "depth_float_millimetres", lambda c: _call(c, depth=[np.full((48, 64), 1500.0)]), ValueError,
      r"reaches 1500.0 m.*millimetres\? pass depth_unit='mm'"),
    C("processor", "depth_metres_cast_to_uint16_mm", lambda c: _call(c, depth=[np.full((48, 64), 1, np.uint16)],
      depth_unit="mm"), ValueError, r"depth\[0\]: median valid depth 0.001 m.*metres stored as integer millimetres"),
    C("processor", "depth_float_millimetres_below_1000", lambda c: _call(c, depth=[np.full((48, 64), 650.0)]),
      ValueError, r"depth\[0\]: median valid depth 650 m.*millimetres given as metres.*allow_implausible_depth"),
    C("processor", "depth_metres_with_unit_mm", lambda c: _call(c, depth=[np.full((48, 64), 0.65)], depth_unit="mm"),
      ValueError, r"median valid depth 0.00065 m.*metres given as millimetres"),
    C("processor", "depth_allow_implausible_not_bool", lambda c: _call(c, depth=[np.ones((48, 64))],
      allow_implausible_depth=1), TypeError, "allow_implausible_depth must be True or False"),
    C("processor", "depth_count", lambda c: _call(c, depth=[np.ones((48, 64))] * 2), ValueError,
      "got 2 depth maps for 1 images"),
    C("processor", "depth_unit_cm", lambda c: _call(c, depth=[np.ones((48, 64))], depth_unit="cm"), ValueError,
      r"depth_unit must be one of \['m', 'mm'\]"),
    C("processor", "depth_bool", lambda c: _call(c, depth=[np.ones((48, 64), bool)]), TypeError,
      r"depth\[0\] must be numeric"),
    C("processor", "depth_rgb", lambda c: _call(c, depth=[np.ones((48, 64, 3))]), ValueError,
      r"\(H, W\) or \(1, H, W\) map, got shape \(48, 64, 3\)"),
    # -- processor: construction, statistics, decoding
    C("processor", "stats_nan", lambda c: _proc_with(c).add_statistics("k", _stats(q99=np.nan)), ValueError,
      r"statistics\['k'\]\['action'\]\['q99'\] holds 7 NaN/inf.*dimension 0 \(x\)"),
    C("processor", "stats_inverted", lambda c: _proc_with(c).add_statistics("k", _stats(q01=1.0, q99=-1.0)),
      ValueError, "q01 > q99"),
    C("processor", "stats_length", lambda c: _proc_with(c).add_statistics(
      "k", {"action": {"q01": [0.0] * 6, "q99": [1.0] * 6}}), ValueError, "must have 7 values"),
    C("processor", "stats_missing_q01", lambda c: _proc_with(c).add_statistics("k", {"action": {"q99": [1] * 7}}),
      ValueError, "must hold 'q01' and 'q99'"),
    C("processor", "stats_mask", lambda c: _proc_with(c).add_statistics("k", _stats(mask=[2] * 7)), ValueError,
      "mask'] must be 7 booleans"),
    C("processor", "init_nan_statistics", lambda c: _proc_with(c, statistics={"r": _stats(mean=[np.inf] * 7)}),
      ValueError, r"statistics\['r'\]\['action'\]\['mean'\] holds 7 NaN/inf"),
    C("processor", "init_bad_camera", lambda c: _proc_with(c, intrinsic_config={"cam": {
      "intrinsic": np.zeros((3, 3)).tolist(), "height": 4, "width": 4}}), ValueError,
      r"intrinsic_config\['cam'\]\['intrinsic'\]: fx"),
    C("processor", "init_camera_fields", lambda c: _proc_with(c, intrinsic_config={"cam": {"intrinsic": K640.tolist(),
      "height": 480}}), ValueError, r"intrinsic for 'cam' must be \{'intrinsic': 3x3, 'height': H, 'width': W\}"),
    C("processor", "init_chunk_zero", lambda c: _proc_with(c, action_chunk_size=0), ValueError,
      "action_chunk_size must be an integer >= 1, got 0"),
    C("processor", "init_do_normalize", lambda c: _proc_with(c, image_processor=type(c.proc.image_processor)(
      size={"height": 224, "width": 224}, do_normalize=True)), ValueError, "do_normalize=True"),
    C("processor", "init_rescale_factor", lambda c: _proc_with(c, image_processor=type(c.proc.image_processor)(
      size={"height": 224, "width": 224}, do_normalize=False, rescale_factor=2.0)), None,
      r"the image processor has: rescale_factor=2\.0 .*outside \[0, 1\]", UserWarning),
    C("processor", "call_rescale_factor", lambda c: _call(c, rescale_factor=-1.0), None,
      r"images_kwargs: rescale_factor=-1\.0 .*outside \[0, 1\].*refuses", UserWarning),
    C("processor", "call_do_rescale_off", lambda c: _call(c, images_kwargs={"do_rescale": False}), None,
      r"do_rescale=False \(pixel_values stay in \[0, 255\]\)", UserWarning),
    C("processor", "call_do_normalize", lambda c: _call(c, do_normalize=True), ValueError,
      r"do_normalize=True \(the model normalises"),
    C("processor", "call_image_option_unknown", lambda c: _call(c, images_kwargs={"resampel": 0}), TypeError,
      r"images_kwargs \['resampel'\] are not options of the image processor; valid: .*'resample'"),
    C("processor", "decode_float_ids", lambda c: c.proc.decode_actions(np.full((1, 12), 1239.7)), TypeError,
      "token_ids must be integer"),
    C("processor", "decode_unknown_key", lambda c: c.proc.decode_actions(
      c.proc.encode_actions(np.zeros((1, 4, 7))), unnorm_key="nope"), ValueError,
      r"unknown unnorm_key 'nope'; valid keys: \['robot'\]"),
    C("processor", "encode_option", lambda c: c.proc.encode_actions(np.zeros((4, 7)), on_out_of_range="wrap"),
      ValueError, "on_out_of_range must be"),
    # -- model
    C("model", "predict_without_image", lambda c: c.model.predict_action(**_with(c.inp, pixel_values=None)),
      ValueError, "pixel_values .* are required"),
    C("model", "pixels_0_255", lambda c: c.model.predict_action(**_with(c.inp, pixel_values=c.inp["pixel_values"]
      * 255)), ValueError, r"must lie in \[0, 1\].*0\.\.255 pixels"),
    C("model", "pixels_normalised", lambda c: c.model.predict_action(**_with(c.inp,
      pixel_values=c.inp["pixel_values"] * 2 - 1)), ValueError, "already normalised to"),
    C("model", "pixels_nan", lambda c: c.model.predict_action(**_with(c.inp, pixel_values=c.inp["pixel_values"]
      .masked_fill(torch.zeros(1, 3, 224, 224, dtype=torch.bool).index_fill(3, torch.tensor([5]), True),
                   float("nan")))), ValueError, r"pixel_values hold 672 NaN/inf.*\(0, 0, 0, 5\)"),
    C("model", "pixels_size", lambda c: c.model.predict_action(**_with(c.inp, pixel_values=torch.rand(1, 3, 112,
      112))), ValueError, r"shape \(B, 3, 224, 224\).*\(1, 3, 112, 112\)"),
    C("model", "pixels_uint8", lambda c: c.model.predict_action(**_with(c.inp,
      pixel_values=torch.zeros(1, 3, 224, 224, dtype=torch.uint8))), TypeError, "floating point in"),
    C("model", "intrinsic_none", lambda c: c.model.predict_action(**_with(c.inp, intrinsic=None)), ValueError,
      "intrinsic .* is required"),
    C("model", "intrinsic_singular", lambda c: c.model.predict_action(**_with(c.inp,
      intrinsic=K224(_bad_k["singular"]))), ValueError, r"K\[1, 0\] must be 0"),
    C("model", "intrinsic_zero", lambda c: c.model.predict_action(**_with(c.inp, intrinsic=K224(_bad_k["zero"]))),
      ValueError, r"fx = K\[0, 0\] must be > 0"),
    C("model", "intrinsic_bottom_row", lambda c: c.model.predict_action(**_with(c.inp,
      intrinsic=K224(_bad_k["bottom"]))), ValueError, "bottom row"),
    C("model", "intrinsic_batch", lambda c: c.model.predict_action(**_with(c.inp,
      intrinsic=c.inp["intrinsic"].expand(2, 3, 3))), ValueError, r"intrinsic must have shape \(1, 3, 3\)"),
    C("model", "intrinsic_unscaled", lambda c: c.model.predict_action(**_with(c.inp,
      intrinsic=torch.tensor(K640, dtype=torch.float32)[None])), None, "principal point.*224 x 224", UserWarning),
    C("model", "depth_nan", lambda c: c.model.predict_action(**_with(c.inp, depth=c.inp["depth"].clone()
      .index_fill_(3, torch.tensor([7]), float("nan")))), ValueError, r"depth holds 224 NaN/inf.*\(0, 0, 0, 7\)"),
    C("model", "depth_millimetres", lambda c: c.model.predict_action(**_with(c.inp, depth=c.inp["depth"] * 1000)),
      ValueError, "reaches 1500 m.*millimetres"),
    C("model", "depth_negative", lambda c: c.model.predict_action(**_with(c.inp, depth=-c.inp["depth"])),
      ValueError, "depth must be >= 0 metres"),
    C("model", "depth_shape", lambda c: c.model.predict_action(**_with(c.inp, depth=c.inp["depth"][:, :, :100])),
      ValueError, r"depth must have shape \(1, 1, 224, 224\)"),
    C("model", "input_ids_vocab", lambda c: c.model.predict_action(**_with(c.inp,
      input_ids=c.inp["input_ids"].clone().index_fill_(1, torch.tensor([257]), 99999))), ValueError,
      r"input_ids must lie in \[0, 1369\).*max 99999"),
    C("model", "max_new_tokens_constrained", lambda c: c.model.predict_action(**c.inp, max_new_tokens=5),
      ValueError, "max_new_tokens is only used with unconstrained=True"),
    C("model", "num_steps_zero", lambda c: c.model.predict_action(**c.inp, num_steps=0), ValueError,
      "num_steps must be an integer >= 1"),
    C("model", "unknown_kwarg", lambda c: c.model.predict_action(**c.inp, unorm_key="robot"), TypeError,
      r"unexpected keyword argument\(s\) \['unorm_key'\]"),
    C("model", "attention_mask_shape", lambda c: c.model.predict_action(**_with(c.inp,
      attention_mask=c.inp["attention_mask"][:, 1:])), ValueError, "attention_mask must be a tensor of input_ids'"),
    C("model", "forward_image_tokens_without_pixels", lambda c: c.model(input_ids=c.inp["input_ids"]), ValueError,
      "256 <image> tokens but pixel_values is None"),
    C("model", "forward_depth_without_pixels", lambda c: c.model(input_ids=c.inp["input_ids"],
      depth=c.inp["depth"]), ValueError, "without pixel_values"),
    C("model", "explicit_sdpa", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(c.ckpt,
      attn_implementation="sdpa"), None, "'sdpa' was requested for the language model.*uses 'eager'", UserWarning),
    C("model", "processor_chunk_mismatch", lambda c: c.model.predict_action(**c.inp,
      processor=_proc_with(c, action_chunk_size=2)), ValueError,
      r"disagree.*action chunk size: processor 2 vs model 4 \(config action_chunk_size\)"),
    C("model", "processor_image_size", lambda c: adopt_processor_layout(c.model.config, build_tiny_processor(c.grids, STATS,
      image_size=112)), ValueError, r"image size: processor 112 vs model 224.*<image> tokens per image: processor 64"),
    # -- policy
    C("policy", "decay_nan", lambda c: _policy(c, ensemble_decay=float("nan")), ValueError,
      "ensemble_decay must be a finite number >= 0"),
    C("policy", "decay_inf", lambda c: _policy(c, ensemble_decay=float("inf")), ValueError, "finite number"),
    C("policy", "decay_negative", lambda c: _policy(c, ensemble_decay=-0.8), ValueError, ">= 0"),
    C("policy", "decay_str", lambda c: _policy(c, ensemble_decay="0.8"), TypeError, "must be a number"),
    C("policy", "chunk_mismatch", lambda c: SpatialVLAPolicy(c.model, _proc_with(c, action_chunk_size=2),
      unnorm_key="robot", ensemble_decay=0.8), ValueError,
      "action chunk sizes disagree: model config.action_chunk_size=4, processor action_chunk_size=2"),
    C("policy", "unknown_key", lambda c: SpatialVLAPolicy(c.model, c.proc, unnorm_key="nope"), ValueError,
      "unknown unnorm_key 'nope'"),
    C("policy", "ensemble_nan_prediction", lambda c: ensemble_actions([np.full(7, np.nan)], 0.8), ValueError,
      "non-finite predictions"),
    C("policy", "intrinsic_shape", lambda c: _policy(c).select_action(_image(), "put", intrinsic=np.eye(4)),
      ValueError, r"one \(3, 3\) matrix"),
    C("policy", "depth_mm_without_unit", lambda c: _policy(c).select_action(_image(), "put",
      depth=np.full((48, 64), 900, np.uint16)), ValueError, "depth_unit='mm'"),
    C("policy", "depth_millimetres_as_metres", lambda c: _policy(c).select_action(_image(), "put",
      depth=np.full((48, 64), 900.0, np.float32)), ValueError, "millimetres given as metres"),
    # -- loading
    C("loading", "model_missing_folder", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      c.tmp / "nope" / "deeper"), FileNotFoundError, "does not exist.*nearest existing parent"),
    C("loading", "model_missing_relative", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      str(c.tmp / "runs_missing")), FileNotFoundError, "runs_missing' does not exist"),
    C("loading", "model_no_config", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      _variant(c, "no_config", lambda f: (f / "config.json").unlink())), FileNotFoundError,
      "has no config.json.*model.safetensors"),
    C("loading", "model_truncated_weights", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      _variant(c, "trunc", lambda f: _truncate(f / "model.safetensors"))), ValueError,
      r"truncated safetensors file .*trunc/model.safetensors"),
    C("loading", "model_garbage_weights", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      _variant(c, "garbage", lambda f: (f / "model.safetensors").write_bytes(b"\x00" * 100))), ValueError,
      r"corrupt safetensors file .*garbage/model.safetensors: unreadable header"),
    C("loading", "model_pickle_only", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      _variant(c, "pickle", lambda f: (f / "model.safetensors").rename(f / "pytorch_model.bin"))),
      FileNotFoundError, r"pickle weight files \['pytorch_model.bin'\] are never loaded"),
    C("loading", "model_use_safetensors_false", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      c.ckpt, use_safetensors=False), ValueError, "only safetensors are loaded"),
    C("loading", "model_missing_shard", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      _variant(c, "shard", lambda f: (_write(f / "model.safetensors.index.json", json.dumps(
        {"weight_map": {"a": "model-00002.safetensors"}})), (f / "model.safetensors").unlink()))),
      FileNotFoundError, r"names shard\(s\) \['model-00002.safetensors'\]"),
    C("loading", "model_is_a_file", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      c.ckpt / "config.json"), NotADirectoryError, "is a file"),
    C("loading", "folder_chunk_mismatch", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      _variant(c, "chunk", lambda f: _edit_json(f / "processor_config.json",
                                                lambda d: d.update(action_chunk_size=2)))), ValueError,
      r"action_chunk_size: processor_config.json 2 vs config.json 4"),
    C("loading", "folder_grid_93_tokens", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      _variant(c, "grid93", _grid93)), ValueError, r"has 93 action tokens, config.json has spatial_token_num=130"),
    C("loading", "folder_image_size", lambda c: SpatialVLAForConditionalGeneration.from_pretrained(
      _variant(c, "imgsize", lambda f: _edit_json(f / "processor_config.json",
               lambda d: d["image_processor"].update(image_seq_length=64)))), ValueError,
      r"image_seq_length: processor_config.json 64 vs config.json 256"),
    C("loading", "processor_no_tokenizer", lambda c: SpatialVLAProcessor.from_pretrained(
      _variant(c, "notok", lambda f: (f / "tokenizer.json").unlink()), trust_remote_code=True), FileNotFoundError,
      "has no tokenizer.json"),
    C("loading", "processor_no_config", lambda c: SpatialVLAProcessor.from_pretrained(
      _variant(c, "noproc", lambda f: (f / "processor_config.json").unlink())), FileNotFoundError,
      "has no processor_config.json"),
    C("loading", "processor_corrupt_config", lambda c: SpatialVLAProcessor.from_pretrained(
      _variant(c, "badjson", lambda f: (f / "processor_config.json").write_text("{"))), ValueError,
      "corrupt .*processor_config.json"),
    C("loading", "processor_nan_statistics", lambda c: SpatialVLAProcessor.from_pretrained(
      _variant(c, "nanstats", lambda f: _edit_json(f / "processor_config.json",
               lambda d: d["statistics"]["robot"]["action"]["q01"].__setitem__(3, float("nan"))))),
      ValueError, r"statistics\['robot'\]\['action'\]\['q01'\] holds 1 NaN/inf.*dimension 3 \(roll\)"),
    C("loading", "processor_missing_folder", lambda c: SpatialVLAProcessor.from_pretrained(c.tmp / "none" / "x"),
      FileNotFoundError, "does not exist"),
    C("loading", "config_missing_folder", lambda c: SpatialVLAConfig.from_pretrained(c.tmp / "none" / "x"),
      FileNotFoundError, "does not exist"),
    C("loading", "config_no_file", lambda c: SpatialVLAConfig.from_pretrained(c.tmp / "data"), FileNotFoundError,
      "has no config.json"),
    # -- data
    C("data", "reader_missing_root", lambda c: LeRobotDataset(c.tmp / "no_dataset"), FileNotFoundError,
      "does not exist"),
    C("data", "reader_no_info", lambda c: LeRobotDataset(c.ckpt), FileNotFoundError, "no meta/info.json"),
    C("data", "reader_misspelled_column", lambda c: c.lerobot.column("observation.depht"), KeyError,
      r"'observation.depht' is not a feature.*'observation.depth'"),
    C("data", "reader_frame_range", lambda c: c.lerobot.get_frame(7), IndexError, r"frame index 7 out of range"),
    C("data", "frames_depth_key", lambda c: _frames(c, depth_key="observation.depht"), KeyError,
      r"depth_key 'observation.depht' is not a feature.*'observation.depth'"),
    C("data", "frames_image_key_not_visual", lambda c: _frames(c, image_key="action"), ValueError,
      r"image_key 'action' .* has dtype 'float32', expected one of \['video', 'image'\]"),
    C("data", "frames_depth_not_2d", lambda c: _frames(c, depth_key="observation.state"), ValueError,
      r"expected a 2-D \(H, W\) map.*features: \[.*'observation.depth'\]"),
    C("data", "frames_intrinsic_shape", lambda c: _frames(c, intrinsic_feature="observation.state"), ValueError,
      r"expected \[3, 3\]"),
    C("data", "frames_action_dims", lambda c: _frames(c, action_key="observation.state"), ValueError,
      "7-D actions"),
    C("data", "frames_index_range", lambda c: _frames(c)[7], IndexError, "out of range for 7 frames"),
    C("data", "frames_index_float", lambda c: _frames(c)[1.5], TypeError, "integer frame index"),
    C("data", "frames_horizon", lambda c: _frames(c, horizon=0), ValueError, "horizon must be an integer >= 1"),
    C("data", "frames_statistics_key", lambda c: _frames(c, statistics={"other": _stats()}), KeyError,
      r"no entry for dataset_key 'syn'; keys: \['other'\]"),
    C("data", "frames_statistics_nan", lambda c: _frames(c, statistics=_stats(q01=np.nan)), ValueError,
      r"statistics\['syn'\]\['action'\]\['q01'\] holds 7 NaN"),
    C("data", "frames_nan_action", lambda c: SpatialVLAFrameDataset(_nan_action_dataset(c), horizon=4),
      ValueError, r"'action' .* 1 frame\(s\); the first: data/chunk-000/file-000.parquet, episode 1, frame 2 "
      r"\(global index 5\), dimension 2 \(z\) = nan"),
    C("data", "frames_nan_intrinsics", lambda c: _frames_nan_k(c), ValueError,
      r"'observation.intrinsic' at data/chunk-000/file-000.parquet, episode 0, frame 1.*non-finite"),
    C("data", "frames_float_depth_in_millimetres", lambda c: _frames_float_mm(c), ValueError,
      r"depth feature 'observation.depth' of the dataset .*median valid depth 1.*millimetres given as metres.*"
      r"--allow_implausible_depth True"),
    C("data", "frames_nan_float_depth", lambda c: _frames_nan_depth(c)[4], ValueError,
      r"depth feature 'observation.depth' holds NaN or negative values at .*episode 1, frame 1"),
    C("data", "mixture_several", lambda c: load_mixture_weights({"a": [["x", 1]], "b": [["y", 1]], "note": "n"}),
      ValueError, r"2 mixtures \['a', 'b'\]: choose one with --mixture_name"),
    C("data", "mixture_unknown_name", lambda c: load_mixture_weights({"a": [["x", 1]]}, "b"), KeyError,
      r"no mixture named 'b'; the file holds \['a'\]"),
    C("data", "mixture_negative_weight", lambda c: load_mixture_weights({"x": -1.0}), ValueError,
      "weight of 'x' must be a finite number >= 0"),
    C("data", "mixture_nan_weight", lambda c: load_mixture_weights([["x", float("nan")]]), ValueError,
      "finite number"),
    C("data", "mixture_zero", lambda c: load_mixture_weights({"x": 0.0}), ValueError, "no weight is > 0"),
    C("data", "mixture_duplicate", lambda c: load_mixture_weights([["x", 1], ["x", 2]]), ValueError,
      "appears twice"),
    C("data", "mixture_dataset_missing", lambda c: MixtureDataset({"a": _frames(c)}, {"a": 1, "b": 1}), KeyError,
      r"not given: \['b'\]; given datasets: \['a'\]"),
    C("data", "mixture_unused_dataset", lambda c: MixtureDataset({"a": _frames(c), "b": _frames(c)}, {"a": 1}),
      None, r"datasets \['b'\] have no \(or a zero\) mixture weight", UserWarning),
    C("data", "mixture_negative_position", lambda c: MixtureDataset({"a": _frames(c)}, {"a": 1})[-1], IndexError,
      "positions are integers >= 0"),
    # -- statistics (spatialvla-stats and helpers)
    C("stats", "cli_nan_action", lambda c: _stats_cli(c, _nan_action_dataset(c)), SystemExit, "2"),
    C("stats", "cli_missing_dataset", lambda c: _stats_cli(c, c.tmp / "nowhere"), SystemExit, "2"),
    C("stats", "cli_misspelled_action_key", lambda c: _stats_cli(c, c.data, "--action-key", "actoin"),
      SystemExit, "2"),
    C("stats", "compute_nan", lambda c: stats.compute_statistics(_nan_action_dataset(c)), ValueError,
      r"episode 1, frame 2 \(global index 5\), dimension 2 \(z\) = nan"),
    C("stats", "normalize_nan", lambda c: stats.normalize_actions(np.full((3, 7), np.nan), STATS["robot"]["action"]),
      ValueError, r"actions holds 21 NaN/inf.*frame 0, dimension 0"),
    C("stats", "normalize_nan_stats", lambda c: stats.normalize_actions(np.zeros((3, 7)), _stats(q99=np.nan)["action"]),
      ValueError, r"\['q99'\] holds 7 NaN"),
    # -- training
    C("training", "resume_explicit_corrupt", lambda c: checkpoints.resolve_resume(_train_args(
      _resume_dir(c, "explicit", (True, False)), resume=str(c.tmp / "resume" / "explicit" / "checkpoint-4"))),
      ValueError, r"--resume_from_checkpoint .*checkpoint-4: truncated safetensors file"),
    C("training", "resume_all_corrupt", lambda c: checkpoints.resolve_resume(_train_args(
      _resume_dir(c, "all_bad", (False, False)))), ValueError, "every checkpoint in .* is corrupt"),
    C("training", "resume_skips_corrupt_last", lambda c: checkpoints.resolve_resume(_train_args(
      _resume_dir(c, "skip", (True, False)))), None, r"skipping the corrupt checkpoint .*checkpoint-4 "
      r"\(truncated safetensors", UserWarning),
    C("training", "mixture_without_weight", lambda c: builders.build_train_dataset(
      {"a": _frames(c), "b": _frames(c)}, _data_args(c, mixture=str(_write(c.tmp / "mix1.json",
      json.dumps({"m": [["a", 1.0]]})))), 0), ValueError, r"no weight to the --dataset key\(s\) \['b'\]"),
    C("training", "mixture_extra_key", lambda c: builders.build_train_dataset(
      {"a": _frames(c), "b": _frames(c)}, _data_args(c, mixture=str(_write(c.tmp / "mix2.json",
      json.dumps({"a": 1.0, "b": 1.0, "zzz": 2.0})))), 0), None, r"name no --dataset and are left out: \['zzz'\]",
      UserWarning),
    C("training", "persistent_workers_with_augmentation", lambda c: check_epoch_reaches_workers(
      _frames(c, train=True), SimpleNamespace(dataloader_persistent_workers=True, dataloader_num_workers=2)),
      ValueError, r"persistent workers keep epoch 0's copy .* Drop --dataloader_persistent_workers"),
    C("training", "mixture_bad_json", lambda c: builders.build_train_dataset({"a": _frames(c), "b": _frames(c)},
      _data_args(c, mixture=str(_write(c.tmp / "mix3.json", "{oops"))), 0), ValueError, "is not valid JSON"),
    C("training", "duplicate_dataset_keys", lambda c: builders.build_frame_datasets(_data_args(c,
      dataset=[str(c.data), f"data={c.data}"]), horizon=4, seed=0), ValueError, r"keys \['data'\] are given more"),
    C("training", "intrinsics_json_missing", lambda c: builders.build_frame_datasets(_data_args(c,
      intrinsics_json=str(c.tmp / "nope.json")), horizon=4, seed=0), FileNotFoundError,
      "--intrinsics_json: .*nope.json does not exist"),
    C("training", "register_nan_statistics", lambda c: builders.register_datasets(_proc_with(c),
      {"syn": SimpleNamespace(statistics=_stats(q99=np.nan), fixed_K=None, intrinsic_feature=None,
       ds=c.lerobot, image_key="observation.images.image")}), ValueError, r"statistics\['syn'\].*NaN"),
    # -- action tokenizers
    C("tokenizer", "encode_nan", lambda c: c.grids.encode(np.full((2, 7), np.nan)), ValueError, "NaN"),
    C("tokenizer", "encode_dims", lambda c: c.grids.encode(np.zeros((2, 6))), ValueError, r"\(\.\.\., 7\)"),
    C("tokenizer", "decode_out_of_slot", lambda c: c.grids.decode(np.array([[64, 0, 0]])), ValueError,
      r"outside their slot's range at positions \[\(0, 0\)"),
    C("tokenizer", "decode_float", lambda c: c.grids.decode(np.zeros((1, 3))), TypeError, "integers"),
    C("tokenizer", "decode_option", lambda c: c.grids.decode(np.zeros((1, 3), int), on_invalid="wrap"), ValueError,
      "on_invalid"),
    C("tokenizer", "linear_encode_inf", lambda c: LinearActionTokenizer(16).encode(np.full((1, 7), np.inf)),
      ValueError, "NaN|inf|finite"),
    # -- geometry helpers
    C("ego3d", "scale_negative_size", lambda c: scale_intrinsics(K640, (480, 640), (-1, 224)), ValueError,
      "finite and positive"),
    C("ego3d", "scale_nan_size", lambda c: scale_intrinsics(K640, (np.nan, 640), (224, 224)), ValueError,
      "finite and positive"),
    C("ego3d", "crop_nan", lambda c: crop_intrinsics(K640, np.nan, 0), ValueError, "crop offsets must be finite"),
    C("ego3d", "validate_shape", lambda c: validate_intrinsics(np.eye(2)), ValueError, r"\(3, 3\) or \(B, 3, 3\)"),
    C("ego3d", "backproject_singular", lambda c: backproject_patches(torch.ones(1, 1, 14, 14),
      torch.zeros(3, 3)), ValueError, "singular"),
]  # fmt: skip


def _grid93(folder: Path) -> None:
    """The released situation of the issue: config.json without a layout, a processor grid of 93 tokens."""
    bins93 = {"translation": {"theta_bins": 2, "phi_bins": 4, "r_bins": 2},
              "rotation": {"roll_bins": 3, "pitch_bins": 5, "yaw_bins": 5}, "gripper": 2}  # fmt: skip
    grids = SpatialActionTokenizer.uniform(bins93)  # 16 + 75 + 2 = 93 tokens
    assert grids.vocab_size == 93
    _edit_json(folder / "processor_config.json",
               lambda d: d.update(bin_policy=grids.bin_policy, action_config=dict(grids.action_config)))  # fmt: skip
    _edit_json(
        folder / "config.json",
        lambda d: (d.pop("action_token_layout", None), d.pop("action_slot_sizes", None)),
    )


def _frames_nan_k(c):
    def edit(e, frames):
        if e == 0:
            frames["observation.intrinsic"][1, 0, 0] = np.nan

    root = c.tmp / "nan_k"
    root = root if root.exists() else _write_dataset(root, edit=edit)
    return SpatialVLAFrameDataset(root, horizon=4, intrinsic_feature="observation.intrinsic")


def _frames_float_mm(c):
    """A float depth column holding millimetres (~1500), which a float column declares as metres."""

    def features(f):
        f["observation.depth"]["dtype"] = "float32"

    def edit(e, frames):
        frames["observation.depth"] = frames["observation.depth"] * 1000

    root = c.tmp / "float_mm_depth"
    root = root if root.exists() else _write_dataset(root, edit=edit, features_edit=features)
    return SpatialVLAFrameDataset(root, horizon=4, depth_key="observation.depth")


def _frames_nan_depth(c):
    def features(f):
        f["observation.depth"]["dtype"] = "float32"

    def edit(e, frames):
        if e == 1:
            frames["observation.depth"][1, 5, 5] = np.nan

    root = c.tmp / "nan_depth"
    root = root if root.exists() else _write_dataset(root, edit=edit, features_edit=features)
    return SpatialVLAFrameDataset(root, horizon=4, depth_key="observation.depth")


def _case_id(case: Case) -> str:
    return f"{case.entry}:{case.name}"


def test_table_is_large_and_unique():
    names = [_case_id(c) for c in CASES]
    assert len(names) == len(set(names)) and len(CASES) >= 80
    per_entry: dict[str, int] = {}
    for case in CASES:
        per_entry[case.entry] = per_entry.get(case.entry, 0) + 1
    assert min(per_entry.values()) >= 5, per_entry


@pytest.mark.parametrize("case", CASES, ids=_case_id)
def test_bad_input(case: Case, ctx, capsys):
    if case.warns is not None:
        with pytest.warns(case.warns, match=case.match):
            case.call(ctx)
        return
    with pytest.raises(BaseException) as info:  # SystemExit of the CLIs is not an Exception
        case.call(ctx)
    assert info.type is case.raises, f"{_case_id(case)}: {info.type.__name__}: {info.value}"
    if case.raises is SystemExit:  # argparse-style CLI error: status 2 and a one-line message
        assert str(info.value.code) == case.match
        err = capsys.readouterr().err
        assert "error:" in err and len(err.strip().splitlines()[-1]) > 20
        return
    text = info.value.args[0] if case.raises is KeyError and info.value.args else str(info.value)
    assert re.search(case.match, str(text), flags=re.S), (
        f"{_case_id(case)}: message {text!r} does not match {case.match!r}"
    )


# ---------------------------------------------------------------------------------------------- CLI messages
def test_stats_cli_names_the_nan_and_writes_nothing(ctx, capsys):
    root = _nan_action_dataset(ctx)
    out = ctx.tmp / "stats_nan_out"
    with pytest.raises(SystemExit) as info:
        stats.main([str(root), "--out", str(out)])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "episode 1, frame 2 (global index 5), dimension 2 (z) = nan" in err
    assert "data/chunk-000/file-000.parquet" in err and not out.exists()


def test_stats_cli_lists_the_features_of_a_misspelled_key(ctx, capsys):
    with pytest.raises(SystemExit):
        stats.main([str(ctx.data), "--out", str(ctx.tmp / "o"), "--action-key", "actoin"])
    err = capsys.readouterr().err
    assert "'actoin' is not a feature" in err and "'action'" in err and "Traceback" not in err


# ---------------------------------------------------------------------------------------------- conversions
def test_documented_image_conversions(ctx):
    """Grey, palette, opaque RGBA and (H, W, 4) arrays convert to RGB without a warning and give the pixels
    of the equivalent RGB image."""
    rgb = _image(16, 16)
    grey = rgb[..., 0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ref = _call(ctx, images=[np.repeat(grey[..., None], 3, -1)])["pixel_values"]
        for image in (grey, grey[..., None], Image.fromarray(grey, mode="L")):
            assert torch.equal(_call(ctx, images=[image])["pixel_values"], ref)
        opaque = np.dstack([rgb, np.full((16, 16), 255, np.uint8)])
        ref_rgb = _call(ctx, images=[rgb])["pixel_values"]
        assert torch.equal(_call(ctx, images=[opaque])["pixel_values"], ref_rgb)
        assert torch.equal(_call(ctx, images=[Image.fromarray(opaque, mode="RGBA")])["pixel_values"], ref_rgb)
        pal = Image.fromarray(rgb).convert("P")
        assert torch.equal(_call(ctx, images=[pal])["pixel_values"], _call(ctx, images=[pal.convert("RGB")])[
            "pixel_values"])  # fmt: skip


def test_depth_millimetres_conversion_is_explicit(ctx):
    mm = np.full((48, 64), 1500, np.uint16)
    mm[0, 0] = 0  # no reading stays invalid
    out = _call(ctx, depth=[mm], depth_unit="mm")["depth"]
    ref = _call(ctx, depth=[mm.astype(np.float32) / 1000])["depth"]
    assert torch.allclose(out, ref) and abs(float(out.max()) - 1.5) < 1e-6
    float_mm = _call(ctx, depth=[mm.astype(np.float32)], depth_unit="mm")["depth"]
    assert torch.allclose(float_mm, ref)


def test_frame_dataset_negative_index_is_the_last_frame_of_its_episode(ctx):
    ds = _frames(ctx)
    last, again = ds[-1], ds[len(ds) - 1]
    assert last["index"] == len(ds) - 1 == again["index"]
    np.testing.assert_array_equal(last["actions"], again["actions"])
    # the chunk stays inside the last episode: padded steps repeat its final action, never wrap around
    start, stop = ds.ds.episode_bounds(ds.ds.num_episodes - 1)
    assert last["action_mask"].tolist() == [True, False, False, False]
    np.testing.assert_array_equal(last["actions"], np.repeat(ds.actions[stop - 1 : stop], 4, 0))


def test_missing_local_folder_fails_fast_without_hub(ctx, monkeypatch):
    """A relative path whose parent exists is local: no Hub request, an immediate error naming it."""
    (ctx.tmp / "variants").mkdir(exist_ok=True)
    monkeypatch.chdir(ctx.tmp)
    t0 = time.perf_counter()
    for load in (SpatialVLAForConditionalGeneration.from_pretrained, SpatialVLAProcessor.from_pretrained,
                 SpatialVLAConfig.from_pretrained):  # fmt: skip
        with pytest.raises(FileNotFoundError, match="'variants/missing' does not exist"):
            load("variants/missing")
    assert time.perf_counter() - t0 < 5.0


def test_model_and_processor_of_one_checkpoint_load_without_warnings(ctx):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = SpatialVLAForConditionalGeneration.from_pretrained(ctx.ckpt).eval()
        proc = SpatialVLAProcessor.from_pretrained(ctx.ckpt)
        out = model.predict_action(**ctx.inp, processor=proc, unnorm_key="robot")
    assert torch.isfinite(out.actions).all() and out.actions.shape == (1, 4, 7)


# ---------------------------------------------------------------------------------------------- training stop
class _NanAfter(torch.nn.Module):
    """A toy model whose loss turns NaN on its ``nan_call``-th forward."""

    def __init__(self, nan_call: int):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(2))
        self.calls, self.nan_call = 0, nan_call

    def forward(self, x, **_):
        self.calls += 1
        loss = ((self.w * x) ** 2).mean()
        return {"loss": loss * float("nan") if self.calls == self.nan_call else loss}


def test_nan_loss_stops_training_with_the_step_and_keeps_the_last_checkpoint(tmp_path):
    from transformers import TrainingArguments

    args = TrainingArguments(
        output_dir=str(tmp_path), max_steps=8, save_steps=2, per_device_train_batch_size=1, use_cpu=True,
        report_to="none", logging_steps=1, disable_tqdm=True, learning_rate=0.01, save_only_model=True,
    )  # fmt: skip
    model = _NanAfter(nan_call=5)
    data = [{"x": torch.ones(2)} for _ in range(16)]
    trainer = SpatialVLATrainer(model=model, args=args, train_dataset=data)
    with pytest.raises(
        NonFiniteLossError, match=r"training loss is nan at step 5 .*last good checkpoint: .*checkpoint-4"
    ):
        trainer.train()
    assert torch.isfinite(model.w).all()  # the NaN step was never applied
    assert sorted(p.name for p in tmp_path.glob("checkpoint-*")) == ["checkpoint-2", "checkpoint-4"]
    assert checkpoints.checkpoint_problem(tmp_path / "checkpoint-4") is None


def test_resume_skips_a_corrupt_last_checkpoint_for_the_previous_one(ctx):
    out = _resume_dir(ctx, "skip_value", (True, True, False))
    with pytest.warns(UserWarning, match="skipping the corrupt checkpoint"):
        assert checkpoints.resolve_resume(_train_args(out)) == str(out / "checkpoint-4")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        good = _resume_dir(ctx, "all_good", (True, True))
        assert checkpoints.resolve_resume(_train_args(good)).endswith("checkpoint-4")
        lora = good / "checkpoint-6"  # a LoRA run's checkpoint holds the adapter, not model.safetensors
        _fake_checkpoint(lora)
        (lora / "model.safetensors").rename(lora / "adapter_model.safetensors")
        assert checkpoints.resolve_resume(_train_args(good)) == str(lora)


# ---------------------------------------------------------------------------------------------- no pickle
def test_no_pickle_on_any_load_path(ctx, tmp_path, monkeypatch):
    """Loading model + processor + config, reading a dataset, statistics and a Trainer resume never unpickle:
    ``pickle.load(s)`` / ``Unpickler`` are disabled and every ``torch.load`` must pass ``weights_only=True``."""
    from transformers import TrainingArguments

    def refuse(*args, **kwargs):
        raise AssertionError("pickle used on a load path")

    calls = []
    real_torch_load = torch.load

    def checked_torch_load(*args, **kwargs):
        calls.append(kwargs.get("weights_only"))
        assert kwargs.get("weights_only") is True, "torch.load without weights_only=True"
        return real_torch_load(*args, **kwargs)

    # the Trainer writes rng_state.pth with torch.save; save before disabling pickle, then resume
    args = TrainingArguments(output_dir=str(tmp_path), max_steps=2, save_steps=2, per_device_train_batch_size=1,
                             use_cpu=True, report_to="none", disable_tqdm=True)  # fmt: skip
    data = [{"x": torch.ones(2)} for _ in range(8)]
    SpatialVLATrainer(model=_NanAfter(nan_call=0), args=args, train_dataset=data).train()

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)
    monkeypatch.setattr(torch, "load", checked_torch_load)
    SpatialVLAConfig.from_pretrained(ctx.ckpt)
    model = SpatialVLAForConditionalGeneration.from_pretrained(ctx.ckpt)
    proc = SpatialVLAProcessor.from_pretrained(ctx.ckpt)
    check_processor(model.config, proc)
    ds = LeRobotDataset(ctx.data)
    stats.compute_statistics(ds)
    SpatialVLAFrameDataset(ds, horizon=4, depth_key="observation.depth")[0]
    args.max_steps = 3
    SpatialVLATrainer(model=_NanAfter(nan_call=0), args=args, train_dataset=data).train(
        resume_from_checkpoint=checkpoints.resolve_resume(SimpleNamespace(resume_from_checkpoint="last",
                                                                     output_dir=str(tmp_path)))
    )  # fmt: skip
    assert calls and all(calls)  # the resume did go through torch.load (rng state), always weights_only


def test_grids_cli_refuses_pickled_npy(tmp_path):
    from spatialvla.cli import grids_main

    path = tmp_path / "actions.npy"
    np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="allow_pickle=False"):
        grids_main([str(path), "--out", str(tmp_path / "out"), "--no-plot"])


# ---------------------------------------------------------------------------------------------- fuzzing
FUZZ_COUNTS: dict[str, int] = {}  # generated cases per fuzz test
FUZZ_OK: dict[str, int] = {}  # of which the input was accepted (the success-path properties were checked)
_floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
_sane = st.floats(-1e4, 1e4, allow_nan=False, width=32)


@pytest.fixture(scope="module")
def small_proc():
    """A processor at 28 x 28 (4 image tokens): the fuzz exercises validation, not resampling."""
    grids = SpatialActionTokenizer.uniform(BINS)
    return build_tiny_processor(grids, STATS, image_size=28, patch_size=14)


@st.composite
def _any_image(draw):
    kind = draw(
        st.sampled_from(["uint8", "uint8_4", "grey", "float", "uint16", "chw", "pil", "pil_bad", "junk"])
    )
    h, w = draw(st.integers(0, 6)), draw(st.integers(0, 6))
    if kind == "uint8":
        return draw(hnp.arrays(np.uint8, (h, w, 3)))
    if kind == "uint8_4":
        return draw(hnp.arrays(np.uint8, (h, w, 4)))
    if kind == "grey":
        return draw(hnp.arrays(np.uint8, (h, w)))
    if kind == "float":
        return draw(hnp.arrays(np.float32, (h, w, 3), elements=_floats))
    if kind == "uint16":
        return draw(hnp.arrays(np.uint16, (h, w, 3)))
    if kind == "chw":
        return draw(hnp.arrays(np.uint8, (3, h, w)))
    if kind == "pil":
        return Image.new(draw(st.sampled_from(["RGB", "RGBA", "L", "LA", "P", "1", "CMYK"])), (w, h))
    if kind == "pil_bad":
        return Image.new(draw(st.sampled_from(["I", "F", "I;16"])), (w, h))
    return draw(st.one_of(st.none(), st.text(max_size=4), st.integers(), st.lists(st.integers(), max_size=3)))


def _image_hw(image) -> tuple[int, int]:
    if isinstance(image, Image.Image):
        return image.size[1], image.size[0]
    arr = np.asarray(image)
    return (arr.shape[0], arr.shape[1]) if arr.ndim >= 2 else (0, 0)


def _mostly(draw, good, bad, p_good: float = 0.75):
    """Draw from ``good`` with probability ~``p_good``, else from ``bad`` (so both branches get exercised)."""
    return draw(good) if draw(st.integers(0, 99)) < 100 * p_good else draw(bad)


@st.composite
def _valid_k(draw):
    f = st.floats(1, 2000)
    c = st.floats(-10, 100)
    return np.array([[draw(f), draw(st.floats(-5, 5)), draw(c)], [0, draw(f), draw(c)], [0, 0, 1]])


@st.composite
def _processor_kwargs(draw):
    n = draw(st.integers(1, 2))
    images = [_mostly(draw, hnp.arrays(np.uint8, st.tuples(st.integers(1, 6), st.integers(1, 6), st.just(3))),
                      _any_image(), 0.5) for _ in range(n)]  # fmt: skip
    kw: dict[str, Any] = {"images": images}
    kw["text"] = _mostly(
        draw,
        st.lists(st.text(max_size=12), min_size=n, max_size=n),
        st.one_of(st.lists(st.one_of(st.text(max_size=5), st.integers()), min_size=0, max_size=3),
                  st.just(["<image> " * 2] * n), st.none()),
    )  # fmt: skip
    kind = draw(st.sampled_from(["none", "none", "valid", "valid", "random"]))
    if kind == "valid":
        kw["intrinsic"] = draw(_valid_k())
    elif kind == "random":
        kw["intrinsic"] = draw(hnp.arrays(np.float64, draw(st.sampled_from([(3, 3), (n, 3, 3), (2, 2)])),
                                          elements=st.one_of(_floats, st.sampled_from([0.0, 1.0, 5.0]))))  # fmt: skip
    if draw(st.booleans()):
        hws = [_image_hw(im) for im in images]
        if draw(st.integers(0, 3)):  # valid metres at each image's size
            kw["depth"] = [
                draw(hnp.arrays(np.float32, hw, elements=st.floats(0, 10, width=32))) for hw in hws
            ]
        else:
            shape = draw(st.sampled_from([hws[0], (hws[0][0] + 1, hws[0][1]), (2, 2)]))
            dtype = draw(st.sampled_from([np.float32, np.uint16, np.float64]))
            elements = _floats if dtype != np.uint16 else st.integers(0, 65535)
            kw["depth"] = [draw(hnp.arrays(dtype, shape, elements=elements)) for _ in range(n)]
            kw["depth_unit"] = draw(st.sampled_from(["m", "mm", "cm"]))
    if draw(st.booleans()):
        kw["suffix_actions"] = _mostly(
            draw,
            hnp.arrays(np.float64, (n, 4, 7), elements=st.floats(-1, 1)),
            hnp.arrays(np.float64, (n, 4, draw(st.sampled_from([7, 6]))), elements=_floats),
        )
    return kw


@fuzz(3000)
@given(kw=_processor_kwargs())
def test_fuzz_processor_inputs(small_proc, kw):
    """Only ValueError / TypeError (never IndexError, an unrelated error, or a crash); on success every
    output is finite, in range and consistently shaped."""
    FUZZ_COUNTS["processor"] = FUZZ_COUNTS.get("processor", 0) + 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            out = small_proc(**kw)
        except (ValueError, TypeError):
            return
    FUZZ_OK["processor"] = FUZZ_OK.get("processor", 0) + 1
    b = len(kw["images"])
    pv = out["pixel_values"]
    assert pv.shape == (b, 3, 28, 28) and torch.isfinite(pv).all() and pv.min() >= 0 and pv.max() <= 1
    assert out["input_ids"].shape[0] == b and torch.isfinite(out["intrinsic"]).all()
    assert (out["intrinsic"][:, 0, 0] > 0).all() and (out["intrinsic"][:, 1, 1] > 0).all()
    assert int((out["input_ids"] == 1238).sum()) == 4 * b  # exactly the image tokens, whatever the text
    if "depth" in kw:
        assert torch.isfinite(out["depth"]).all() and (out["depth"] >= 0).all()
    if "suffix_actions" in kw:
        assert (out["labels"] != -100).sum() == b * 13


@fuzz(3000)
@given(
    k=hnp.arrays(np.float64, st.sampled_from([(3, 3), (2, 3, 3)]), elements=st.one_of(_sane, _floats)),
    upper=st.booleans(),
    sizes=st.tuples(*[st.floats(1, 5000) for _ in range(4)]),
    box=st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(1, 500), st.floats(1, 500)),
)
def test_fuzz_intrinsics_helpers(k, upper, sizes, box):
    """validate_intrinsics raises only ValueError; an accepted K stays valid and finite through scaling,
    cropping and back-projection (finite in, finite out)."""
    FUZZ_COUNTS["intrinsics"] = FUZZ_COUNTS.get("intrinsics", 0) + 1
    if upper:  # half the draws are plausible pinhole matrices, so the valid branch is exercised
        k = k.copy()
        k[..., 1, 0] = k[..., 2, 0] = k[..., 2, 1] = 0.0
        k[..., 2, 2] = 1.0
        k[..., 0, 0], k[..., 1, 1] = np.abs(k[..., 0, 0]) + 1, np.abs(k[..., 1, 1]) + 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            validate_intrinsics(k, height=480, width=640)
        except ValueError:
            assert not (np.isfinite(k).all() and (k[..., 0, 0] > 0).all() and (k[..., 1, 1] > 0).all()
                        and (k[..., 1, 0] == 0).all() and (k[..., 2, :] == [0, 0, 1]).all())  # fmt: skip
            return
    FUZZ_OK["intrinsics"] = FUZZ_OK.get("intrinsics", 0) + 1
    h0, w0, h1, w1 = sizes
    exact = (k[..., 1, 0] == 0).all() and (k[..., 2, :] == [0, 0, 1]).all()  # not only within tolerance
    for out in (scale_intrinsics(k, (h0, w0), (h1, w1)), crop_intrinsics(k, box[0], box[1]),
                random_resized_crop_intrinsics(k, box, (h1, w1))):  # fmt: skip
        assert np.isfinite(out).all()
        if exact:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                validate_intrinsics(out)  # still a valid pinhole K
    if exact and k.ndim == 2 and np.abs(k).max() < 1e6 and min(k[0, 0], k[1, 1]) > 1e-3:
        pts = backproject_patches(torch.full((1, 1, 14, 14), 1.5), torch.as_tensor(k, dtype=torch.float32))
        assert torch.isfinite(pts).all()


_GAUSS = gaussian_grids(
    {n: {"mu": 0.1, "sigma": 0.4} for n in ("x", "y", "z", "roll", "pitch", "yaw")}
    | {"theta": {"mu": 1.5, "sigma": 0.7}, "phi": {"mu": 0.0, "sigma": 1.5}, "r": {"mu": 0.5, "sigma": 0.3}},
    num_bins=BINS,
)
_TOKENIZERS = {
    "gaussian": _GAUSS,
    "uniform": SpatialActionTokenizer.uniform(BINS),
    "linear": LinearActionTokenizer(32),
}


@fuzz(2500)
@given(
    name=st.sampled_from(sorted(_TOKENIZERS)),
    actions=hnp.arrays(
        np.float64,
        st.tuples(st.integers(0, 5), st.just(7)),
        elements=st.one_of(st.floats(-1, 1), st.floats(-5, 5), _floats),
    ),  # fmt: skip
    as_torch=st.booleans(),
)
def test_fuzz_tokenizer_encode_decode(name, actions, as_torch):
    """encode raises ValueError exactly for non-finite input; otherwise ids are in their slots and decoding
    gives finite actions in [-1, 1] that encode back to the same ids."""
    FUZZ_COUNTS["tokenizer_encode"] = FUZZ_COUNTS.get("tokenizer_encode", 0) + 1
    tok = _TOKENIZERS[name]
    x = torch.from_numpy(actions) if as_torch else actions
    if not np.isfinite(actions).all():
        with pytest.raises(ValueError):
            tok.encode(x)
        return
    ids = np.asarray(tok.encode(x))
    ranges = tok.slot_ranges
    for j, (lo, hi) in enumerate(ranges):
        assert ((ids[..., j] >= lo) & (ids[..., j] < hi)).all()
    dec = np.asarray(tok.decode(ids))
    assert np.isfinite(dec).all() and np.abs(dec).max(initial=0) <= 1 + 1e-9
    again = np.asarray(tok.encode(dec))
    # bin centres encode back to their bins: the grids' rotation and gripper slots, the linear tokenizer's
    # six continuous dimensions (a polar translation centre outside the cube is clipped onto its surface and
    # may change cell; the linear gripper decodes to 0 / 1)
    keep = slice(1, None) if name != "linear" else slice(0, 6)
    np.testing.assert_array_equal(again[..., keep], ids[..., keep])


@fuzz(2000)
@given(
    name=st.sampled_from(sorted(_TOKENIZERS)),
    ids=hnp.arrays(
        np.int64, st.tuples(st.integers(1, 4), st.sampled_from([3, 7, 2])), elements=st.integers(-5, 300)
    ),  # fmt: skip
    clip=st.booleans(),
)
def test_fuzz_tokenizer_decode_ids(name, ids, clip):
    """Arbitrary ids: decode raises ValueError (wrong width, an id outside its slot) or returns finite
    actions; with on_invalid='clip' any id of the right width decodes."""
    FUZZ_COUNTS["tokenizer_decode"] = FUZZ_COUNTS.get("tokenizer_decode", 0) + 1
    tok = _TOKENIZERS[name]
    try:
        dec = np.asarray(tok.decode(ids, on_invalid="clip" if clip else "raise"))
    except ValueError:
        in_slots = ids.shape[1] == len(tok.slot_ranges) and all(
            ((ids[:, j] >= lo) & (ids[:, j] < hi)).all() for j, (lo, hi) in enumerate(tok.slot_ranges)
        )
        assert not in_slots and not (clip and ids.shape[1] == len(tok.slot_ranges))
        return
    assert np.isfinite(dec).all() and dec.shape == (ids.shape[0], 7)


@fuzz(1000)
@given(ids=hnp.arrays(np.int64, st.tuples(st.integers(1, 3), st.integers(0, 14)), elements=st.integers(1230, 1375)),
       clip=st.booleans())  # fmt: skip
def test_fuzz_processor_decode_actions(small_proc, ids, clip):
    """Processor decoding of arbitrary absolute ids: ValueError naming the problem, or finite actions."""
    FUZZ_COUNTS["processor_decode"] = FUZZ_COUNTS.get("processor_decode", 0) + 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            out = small_proc.decode_actions(ids, unnorm_key="robot", on_invalid="clip" if clip else "raise")
        except ValueError as err:
            assert not clip and str(err)
            return
    assert np.isfinite(out["actions"]).all() and out["actions"].shape[-1] == 7


def test_fuzz_ran_at_least_10000_cases():
    """Runs after the fuzz tests (file order): they generated >= 10,000 cases in this pytest run."""
    if len(FUZZ_COUNTS) < 5:
        pytest.skip("the fuzz tests did not all run in this pytest run (e.g. -k selection)")
    assert sum(FUZZ_COUNTS.values()) >= 10_000, FUZZ_COUNTS
    # the generators reach the accepting branch often enough for its properties to mean something
    for name in ("processor", "intrinsics"):
        assert FUZZ_OK.get(name, 0) >= 0.1 * FUZZ_COUNTS[name], (name, FUZZ_OK, FUZZ_COUNTS)
