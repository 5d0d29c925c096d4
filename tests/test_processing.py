"""SpatialVLAProcessor: fixture parity (official_a), decoding, intrinsics, depth, save/load."""

from __future__ import annotations

import filecmp
import json
import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from spatialvla.action_tokenizer import SpatialActionTokenizer
from spatialvla.inputs_spatialvla import place_rows, resize_depth, resize_depths
from spatialvla.processing_spatialvla import SpatialVLAProcessor
from spatialvla.tiny_tokenizer import build_tiny_processor

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "official_a"
BRIDGE, FRACTAL = "bridge_orig/1.0.0", "fractal20220817_data/0.1.0"


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def fx(fixture_dir):
    """(processor loaded from the released-layout checkpoint, spec, expected.json, expected.npz)."""
    proc = SpatialVLAProcessor.from_pretrained(FIXTURE / "checkpoint")
    spec = json.loads((FIXTURE / "inputs" / "spec.json").read_text())
    expected = json.loads((FIXTURE / "expected.json").read_text())
    npz = dict(np.load(FIXTURE / "expected.npz"))
    return proc, spec, expected, npz


def _call_inputs(fx, k):
    """(images, instructions, suffix actions (B,T,7), infer unnorm key, train unnorm keys) of call k."""
    _, spec, expected, _ = fx
    call = expected["calls"][k]
    examples = [spec["examples"][i] for i in call["examples"]]
    images = [Image.open(FIXTURE / "inputs" / e["image"]) for e in examples]
    actions = np.array([e["suffix_actions"] for e in examples], dtype=np.float32)
    return (
        images,
        call["instructions"],
        actions,
        call["unnorm_key"],
        [e["train_unnorm_key"] for e in examples],
    )


def _stats(q01, q99):
    return {"action": {"q01": q01, "q99": q99, "mask": [True] * 6 + [False]}}


@pytest.fixture(scope="module")
def tiny():
    """A tiny processor (uniform grids, 2 statistics keys) built without the fixture."""
    bins = {"translation": {"theta_bins": 2, "phi_bins": 4, "r_bins": 2}, "rotation": {"roll_bins": 2,
            "pitch_bins": 2, "yaw_bins": 2}, "gripper": 2}  # fmt: skip
    at = SpatialActionTokenizer.uniform(bins)
    stats = {"a/1": _stats([-1.0] * 7, [1.0] * 7), "b/1": _stats([0.0] * 7, [2.0] * 7)}
    cams = {"a/1": {"intrinsic": [[100, 0, 50], [0, 100, 40], [0, 0, 1]], "height": 80, "width": 100}}
    return build_tiny_processor(at, stats, intrinsic_config=cams)


# ---------------------------------------------------------------------------------------------- loading
def test_loads_released_layout(fx):
    proc, _, expected, _ = fx
    ip = proc.image_processor
    assert ip.do_normalize is False and ip.do_rescale and ip.size == {"height": 224, "width": 224}
    assert ip.resample == 3  # bicubic
    assert proc.num_image_tokens == 256
    assert len(proc.tokenizer) == 1369
    assert proc.action_token_begin_idx == expected["token_layout"]["action_token_begin_idx"] == 1239
    assert proc.action_tokenizer.vocab_size == 130
    assert proc.action_chunk_size == 4 and proc.num_obs_steps == 1 and proc.obs_delta == 1
    assert proc.unnorm_keys == [BRIDGE, FRACTAL]
    for case in expected["tokenizer_cases"]:
        assert proc.tokenizer(case["text"], add_special_tokens=False)["input_ids"] == case["ids"]


# ---------------------------------------------------------------------------------------------- parity
@pytest.mark.parametrize("k", [0, 1, 2])
def test_fixture_inference_outputs(fx, k):
    proc, _, expected, npz = fx
    images, texts, _, key, _ = _call_inputs(fx, k)
    assert expected["calls"][k]["padding_side"] == "left"
    out = proc(images=images, text=texts, unnorm_key=key)
    pre = f"call{k}/proc_infer/"
    np.testing.assert_array_equal(out["input_ids"].numpy(), npz[pre + "input_ids"])
    np.testing.assert_array_equal(out["attention_mask"].numpy(), npz[pre + "attention_mask"])
    assert out["pixel_values"].dtype == torch.float32
    assert np.abs(out["pixel_values"].numpy() - npz[pre + "pixel_values"]).max() <= 1e-6
    np.testing.assert_array_equal(out["intrinsic"].numpy()[0], npz[pre + "intrinsic"])
    assert "labels" not in out and "token_type_ids" not in out


@pytest.mark.parametrize("k", [0, 1, 2])
def test_fixture_training_outputs(fx, k):
    proc, _, _, npz = fx
    images, texts, actions, _, train_keys = _call_inputs(fx, k)
    out = proc(images=images, text=texts, unnorm_key=train_keys, suffix_actions=actions, return_tensors="np")
    pre = f"call{k}/proc_train/0/"
    for name in ("input_ids", "attention_mask", "token_type_ids", "labels"):
        np.testing.assert_array_equal(out[name], npz[pre + name], err_msg=name)
    np.testing.assert_array_equal(out["intrinsic"][0], npz[pre + "intrinsic"])
    np.testing.assert_array_equal(proc.encode_actions(actions)[0], npz[pre + "suffix_token_ids"])


def test_fixture_dataset_intrinsics(fx):
    proc, _, expected, npz = fx
    for key in (None, BRIDGE, "default", FRACTAL):
        name = f"proc_intrinsic[{key}]"
        np.testing.assert_array_equal(proc.intrinsic_for(key), npz[name])
        np.testing.assert_allclose(
            proc.intrinsic_for(key), expected["dataset_intrinsics_scaled_224"][key or "default"]
        )
    with pytest.warns(UserWarning, match="default"):  # the released fallback, now announced
        np.testing.assert_array_equal(
            proc.intrinsic_for("no_such_dataset/0.0.0"), npz["proc_intrinsic[no_such_dataset/0.0.0]"]
        )


def test_batch_left_padding_equals_single_calls(fx):
    proc, _, _, _ = fx
    calls = [_call_inputs(fx, k) for k in range(3)]
    images = [c[0][0] for c in calls]
    texts = [c[1][0] for c in calls]
    keys = [c[3] for c in calls]
    actions = np.concatenate([c[2] for c in calls])
    for suffix in (None, actions):
        batch = proc(images=images, text=texts, unnorm_key=keys, suffix_actions=suffix)
        width = batch["input_ids"].shape[1]
        for i in range(3):
            single = proc(images=[images[i]], text=[texts[i]], unnorm_key=keys[i],
                          suffix_actions=None if suffix is None else actions[i : i + 1])  # fmt: skip
            n = single["input_ids"].shape[1]
            for name in set(single) - {"pixel_values", "intrinsic"}:
                row = batch[name][i]
                assert torch.equal(row[width - n :], single[name][0]), name
                pad = {"input_ids": 0, "labels": -100}.get(name, 0)
                assert (row[: width - n] == pad).all(), name
            assert torch.equal(batch["pixel_values"][i], single["pixel_values"][0])
            assert torch.equal(batch["intrinsic"][i], single["intrinsic"][0])


# ---------------------------------------------------------------------------------------------- decoding
@pytest.mark.parametrize("key", [BRIDGE, FRACTAL])
def test_decode_in_slot_matches_authors(fx, key):
    proc, _, _, npz = fx
    ids = npz["act/decode_actions_input"]
    out = proc.decode_actions(ids, unnorm_key=key)
    np.testing.assert_allclose(
        out["actions"][0], npz[f"act/decode_actions[{key}]/actions"], atol=1e-6, rtol=0
    )
    np.testing.assert_array_equal(out["action_token_ids"][0], npz[f"act/decode_actions[{key}]/action_ids"])
    assert out["actions"].shape == out["actions_norm"].shape == (1, 4, 7)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_decode_out_of_slot_raises_and_clip_reproduces(fx, k):
    proc, _, expected, npz = fx
    ids = npz[f"call{k}/gen/new_tokens"]
    key = expected["calls"][k]["unnorm_key"]
    with pytest.raises(ValueError, match=r"batch 0, step \d, (translation|rotation|gripper): id \d+ not in"):
        proc.decode_actions(ids, unnorm_key=key)
    out = proc.decode_actions(ids, unnorm_key=key, on_invalid="clip")
    assert np.abs(out["actions"][0] - npz[f"call{k}/gen/decoded/0/actions"]).max() <= 1e-6
    np.testing.assert_array_equal(out["action_token_ids"][0], npz[f"call{k}/gen/decoded/0/action_ids"])


def test_decode_short_length(fx):
    proc, _, _, npz = fx
    ids = npz["act/decode_actions_short_input"]  # 5 ids
    with pytest.raises(ValueError, match="multiple of 3"):
        proc.decode_actions(ids, unnorm_key=BRIDGE)
    with pytest.warns(UserWarning, match="padding"):
        out = proc.decode_actions(ids, unnorm_key=BRIDGE, on_invalid="clip")
    np.testing.assert_allclose(out["actions"][0], npz["act/decode_actions_short/actions"], atol=1e-6, rtol=0)
    np.testing.assert_array_equal(out["action_token_ids"][0], npz["act/decode_actions_short/action_ids"])


def test_decode_batched_equals_per_sample(fx):
    proc, _, _, npz = fx
    rng = np.random.default_rng(0)
    actions = npz["act/actions_f32"][: 5 * 4].reshape(5, 4, 7)
    ids = proc.encode_actions(actions)  # (5, 12)
    keys = [BRIDGE, FRACTAL, BRIDGE, FRACTAL, FRACTAL]
    for key in (BRIDGE, keys):
        batch = proc.decode_actions(ids, unnorm_key=key)
        for i in range(5):
            single = proc.decode_actions(ids[i], unnorm_key=key if isinstance(key, str) else key[i])
            for name in ("actions", "actions_norm", "action_token_ids"):
                np.testing.assert_array_equal(batch[name][i], single[name][0])
    tokens = torch.from_numpy(ids[rng.permutation(5)])
    out = proc.decode_actions(tokens, unnorm_key=FRACTAL)
    assert isinstance(out["actions"], torch.Tensor) and out["actions"].shape == (5, 4, 7)


def test_decode_key_errors(fx, tiny):
    proc, _, _, npz = fx
    ids = npz["act/decode_actions_input"]
    with pytest.raises(ValueError, match="several statistics.*bridge_orig/1.0.0.*fractal"):
        proc.decode_actions(ids)
    with pytest.raises(ValueError, match="unknown unnorm_key 'nope'.*bridge_orig/1.0.0"):
        proc.decode_actions(ids, unnorm_key="nope")
    with pytest.raises(ValueError, match="on_invalid"):
        proc.decode_actions(ids, unnorm_key=BRIDGE, on_invalid="ignore")
    one = SpatialVLAProcessor(
        image_processor=proc.image_processor, tokenizer=proc.tokenizer, statistics={BRIDGE: proc.statistics[BRIDGE]},
        bin_policy=proc.bin_policy, intrinsic_config=proc.intrinsic_config, action_config=proc.action_config,
    )  # fmt: skip
    np.testing.assert_array_equal(
        one.decode_actions(ids)["actions"], proc.decode_actions(ids, unnorm_key=BRIDGE)["actions"]
    )


def test_unnormalisation_formula(tiny):
    lo, hi = tiny.action_tokenizer.slot_ranges[0]
    ids = np.array(
        [[lo, tiny.action_tokenizer.slot_ranges[1][0], tiny.action_tokenizer.slot_ranges[2][1] - 1]]
    )
    ids = ids + tiny.action_token_begin_idx
    a = tiny.decode_actions(ids, unnorm_key="b/1")
    # q01 = 0, q99 = 2: a = a_n + 1 on the masked dims, gripper unchanged (open = 1)
    np.testing.assert_allclose(a["actions"][..., :6], a["actions_norm"][..., :6] + 1.0)
    assert a["actions"][0, 0, 6] == a["actions_norm"][0, 0, 6] == 1.0


# ---------------------------------------------------------------------------------------------- normalisation
NORM_STATS = {"action": {"q01": [-1.0, 0.0, 0.0, -2.0, 0.0, 0.0, 0.0], "q99": [1.0, 2.0, 4.0, 2.0, 1.0, 1.0, 1.0],
                         "mask": [True] * 6 + [False]}}  # fmt: skip
RAW = [[0.5, 1.0, 3.0, -1.0, 0.25, 2.0, 0.7], [-3.0, 2.0, 0.0, 2.0, 0.5, 0.5, 0.2]]
# by hand: 2 (a - q01) / (q99 - q01) - 1, clipped; the gripper (unmasked) binarised at 0.5
NORM = [[0.5, 0.0, 0.5, -0.5, -0.5, 1.0, 1.0], [-1.0, 1.0, -1.0, 1.0, 0.0, 0.0, 0.0]]
# the inverse of NORM: 0.5 (a_n + 1) (q99 - q01) + q01 (the clipped values come back at the range ends)
BACK = [[0.5, 1.0, 3.0, -1.0, 0.25, 1.0, 1.0], [-1.0, 2.0, 0.0, 2.0, 0.5, 0.5, 0.0]]


@pytest.fixture(scope="module")
def norm_proc():
    return build_tiny_processor(
        SpatialActionTokenizer.uniform(), {"r": NORM_STATS, "id": _stats([-1.0] * 7, [1.0] * 7)}
    )


def test_normalize_and_unnormalize_side_by_side(norm_proc):
    norm = norm_proc.normalize_actions(np.array(RAW), "r")
    assert norm.dtype == np.float32
    np.testing.assert_array_equal(norm, np.array(NORM, np.float32))
    back = norm_proc.unnormalize_actions(np.array(NORM), "r")
    assert back.dtype == np.float64
    np.testing.assert_allclose(back, BACK, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(norm_proc.unnormalize(np.array(NORM), "r"), back)  # the older name


def test_normalisation_takes_torch_and_gives_torch(norm_proc):
    norm = norm_proc.normalize_actions(torch.tensor(RAW), "r")
    assert isinstance(norm, torch.Tensor) and norm.dtype == torch.float32
    assert torch.equal(norm, torch.tensor(NORM, dtype=torch.float32))
    back = norm_proc.unnormalize_actions(torch.tensor(NORM, dtype=torch.float64), "r")
    assert isinstance(back, torch.Tensor) and back.dtype == torch.float64
    torch.testing.assert_close(back, torch.tensor(BACK, dtype=torch.float64), rtol=0, atol=1e-12)


def test_normalisation_names_non_finite_actions(norm_proc):
    bad = np.array(RAW)
    bad[1, 4] = np.nan
    for actions in (bad, torch.tensor(bad)):
        with pytest.raises(
            ValueError, match=r"actions holds 1 NaN/inf value\(s\); the first is at frame 1, dimension 4"
        ):
            norm_proc.normalize_actions(actions, "r")


def test_normalisation_per_sample_keys(norm_proc):
    raw = np.array([RAW[0], RAW[0], RAW[1]])
    norm = norm_proc.normalize_actions(raw, ["r", "id", "r"])
    np.testing.assert_array_equal(norm[[0, 2]], np.array(NORM, np.float32))
    # q01 = -1, q99 = 1: the identity on the masked dims, clipped to [-1, 1]
    np.testing.assert_array_equal(norm[1], np.array([0.5, 1.0, 1.0, -1.0, 0.25, 1.0, 1.0], np.float32))
    back = norm_proc.unnormalize_actions(torch.tensor(np.array([NORM[0], NORM[0]])), ["id", "r"])
    torch.testing.assert_close(back[0], torch.tensor(NORM[0], dtype=torch.float64))
    torch.testing.assert_close(back[1], torch.tensor(BACK[0], dtype=torch.float64), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="unknown unnorm_key 'nope'; valid keys"):
        norm_proc.normalize_actions(raw, ["r", "nope", "r"])
    with pytest.raises(ValueError, match="several statistics are available"):
        norm_proc.unnormalize_actions(np.array(NORM))


def test_training_normalisation_is_the_processor_s(norm_proc):
    from spatialvla.train.stats import normalize_actions

    raw = np.random.default_rng(0).normal(0, 1.5, (50, 4, 7))
    np.testing.assert_array_equal(
        normalize_actions(raw, NORM_STATS["action"]), norm_proc.normalize_actions(raw, "r")
    )


def test_decode_actions_unnormalises_with_unnormalize_actions(norm_proc):
    rng = np.random.default_rng(1)
    norm = rng.uniform(-1, 1, (3, norm_proc.action_chunk_size, 7))
    ids = norm_proc.encode_actions(norm)
    out = norm_proc.decode_actions(ids, unnorm_key=["r", "id", "r"])
    np.testing.assert_array_equal(
        out["actions"], norm_proc.unnormalize_actions(out["actions_norm"], ["r", "id", "r"])
    )
    np.testing.assert_allclose(out["actions"][1, :, :6], out["actions_norm"][1, :, :6], rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------------------------- training
def test_action_mask_labels(tiny):
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, (2, 4, 7))
    actions[..., 6] = rng.integers(0, 2, (2, 4))
    mask = np.array([[True, True, False, False], [True, True, True, True]])
    imgs = [np.zeros((30, 40, 3), np.uint8), np.zeros((50, 20, 3), np.uint8)]
    full = tiny(images=imgs, text=["put it", "open the drawer"], unnorm_key="a/1", suffix_actions=actions)
    part = tiny(
        images=imgs,
        text=["put it", "open the drawer"],
        unnorm_key="a/1",
        suffix_actions=actions,
        action_mask=mask,
    )
    assert torch.equal(full["input_ids"], part["input_ids"]) and torch.equal(
        full["token_type_ids"], part["token_type_ids"]
    )
    lab = part["labels"][0, -13:]
    assert (lab[6:12] == -100).all() and torch.equal(lab[:6], full["labels"][0, -13:-7])
    assert lab[12] == tiny.tokenizer.eos_token_id
    assert torch.equal(part["labels"][1], full["labels"][1])
    assert int(full["token_type_ids"].sum()) == 2 * 13
    with pytest.raises(ValueError, match="action_mask"):
        tiny(images=imgs, text=["a", "b"], unnorm_key="a/1", suffix_actions=actions, action_mask=mask[:, :2])


def test_encode_decode_round_trip_through_processor(tiny):
    rng = np.random.default_rng(2)
    actions = rng.uniform(-1, 1, (3, 4, 7))
    actions[..., 6] = rng.integers(0, 2, (3, 4))
    out = tiny(
        images=[np.zeros((8, 8, 3), np.uint8)] * 3, text=["x"] * 3, unnorm_key="a/1", suffix_actions=actions
    )
    suffix = out["input_ids"][:, -13:-1]
    dec = tiny.decode_actions(suffix, unnorm_key="a/1")
    offsets = tiny.action_tokenizer.encode(actions)
    np.testing.assert_allclose(dec["actions_norm"].numpy(), tiny.action_tokenizer.decode(offsets), atol=1e-6)


def test_lowercase_and_prompt(tiny):
    a = tiny(images=[np.zeros((8, 8, 3), np.uint8)], text=["Put The  Cube"])
    b = tiny(images=[np.zeros((8, 8, 3), np.uint8)], text=["put the  cube"])
    assert torch.equal(a["input_ids"], b["input_ids"])
    ids = b["input_ids"][0].tolist()
    assert ids[:256] == [tiny.tokenizer.convert_tokens_to_ids("<image>")] * 256
    assert ids[256] == tiny.tokenizer.bos_token_id and ids[-1] == tiny.tokenizer.convert_tokens_to_ids("\n")
    keep = tiny(images=[np.zeros((8, 8, 3), np.uint8)], text=["Put"], lowercase=False)["input_ids"][0]
    assert keep[257] == tiny.tokenizer.unk_token_id
    with pytest.raises(TypeError, match="unexpected"):
        tiny(images=[np.zeros((8, 8, 3), np.uint8)], text=["x"], bogus=1)
    with pytest.raises(ValueError, match="2 images and 1"):
        tiny(images=[np.zeros((8, 8, 3), np.uint8)] * 2, text=["x"])


# ---------------------------------------------------------------------------------------------- geometry
def test_explicit_intrinsics_scaled_per_image(tiny):
    k = np.array([[500.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    imgs = [np.zeros((480, 640, 3), np.uint8), np.zeros((240, 320, 3), np.uint8)]
    out = tiny(images=imgs, text=["a", "b"], intrinsic=k)["intrinsic"].numpy()
    np.testing.assert_allclose(out[0], [[175, 0, 112], [0, 186.666667, 112], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(out[1], [[350, 0, 224], [0, 373.333333, 224], [0, 0, 1]], rtol=1e-6)
    both = tiny(images=imgs, text=["a", "b"], intrinsic=[k, k / 2 + np.diag([0, 0, 0.5])])["intrinsic"]
    assert both.dtype == torch.float32 and both.shape == (2, 3, 3)
    with pytest.raises(ValueError, match=r"\(3, 3\) or \(2, 3, 3\)"):
        tiny(images=imgs, text=["a", "b"], intrinsic=np.eye(4))


def test_dataset_intrinsics_resolution(tiny):
    cam = tiny(images=[np.zeros((10, 10, 3), np.uint8)], text=["a"], unnorm_key="a/1")["intrinsic"][0]
    np.testing.assert_allclose(cam.numpy(), [[224, 0, 112], [0, 280, 112], [0, 0, 1]], rtol=1e-6)
    # "b/1" has no camera and there is no "default": the error lists the cameras
    with pytest.raises(ValueError, match=r"no intrinsics for unnorm_key='b/1'.*a/1"):
        tiny(images=[np.zeros((10, 10, 3), np.uint8)], text=["a"], unnorm_key="b/1")
    # one camera only: None picks it
    cam = tiny(images=[np.zeros((10, 10, 3), np.uint8)], text=["a"])["intrinsic"][0]
    np.testing.assert_allclose(cam.numpy()[0, 0], 224, rtol=1e-6)


def test_depth_resize_rule():
    # constant depth stays constant, whatever the resize direction
    for shape in ((480, 640), (100, 50), (224, 224)):
        np.testing.assert_allclose(resize_depth(np.full(shape, 2.5)).numpy(), 2.5, rtol=1e-6)
    # holes do not pull depths towards 0; fully invalid regions stay invalid (0)
    d = np.full((448, 448), 3.0)
    d[:, :224] = 0.0
    d[::2, 224:] = np.nan
    out = resize_depth(d)[0].numpy()
    assert out.shape == (224, 224)
    assert (out[:, :112] == 0).all() and np.allclose(out[:, 112:], 3.0)
    # upsampling copies the covering pixel
    small = np.arange(4.0).reshape(2, 2) + 1
    up = resize_depth(small)[0].numpy()
    assert up[0, 0] == 1 and up[-1, -1] == 4 and up[0, -1] == 2


def test_depth_batch_equals_single_maps():
    rng = np.random.default_rng(3)
    maps = [
        rng.uniform(0.2, 5, shape) * (rng.random(shape) > 0.3) for shape in ((48, 64), (30, 30), (48, 64))
    ]
    batch = resize_depths(maps)
    assert batch.shape == (3, 1, 224, 224)
    for i, m in enumerate(maps):
        assert torch.equal(batch[i], resize_depth(m))


def test_depth_output(tiny):
    imgs = [np.zeros((48, 64, 3), np.uint8), np.zeros((20, 20, 3), np.uint8)]
    depths = [np.full((48, 64), 1.5, np.float32), torch.full((20, 20), 4.0)]
    out = tiny(images=imgs, text=["a", "b"], depth=depths)
    assert out["depth"].shape == (2, 1, 224, 224) and out["depth"].dtype == torch.float32
    assert torch.allclose(out["depth"][0], torch.tensor(1.5)) and torch.allclose(
        out["depth"][1], torch.tensor(4.0)
    )
    with pytest.raises(ValueError, match="depth maps"):
        tiny(images=imgs, text=["a", "b"], depth=depths[:1])


# ---------------------------------------------------------------------------------------------- save / load
def _state(p):
    return (p.statistics, p.bin_policy, p.intrinsic_config, p.action_config, p.action_chunk_size,
            p.num_obs_steps, p.obs_delta, p.min_sigma, p.action_token_begin_idx, p.num_image_tokens)  # fmt: skip


def test_save_load_round_trip(fx, tmp_path):
    proc, _, _, npz = fx
    first, second = tmp_path / "a", tmp_path / "b"
    proc.save_pretrained(first)
    cfg = json.loads((first / "processor_config.json").read_text())
    assert cfg["auto_map"] == {"AutoProcessor": "processing_spatialvla.SpatialVLAProcessor"}
    original = json.loads((FIXTURE / "checkpoint" / "processor_config.json").read_text())
    for key in (
        "statistics",
        "bin_policy",
        "intrinsic_config",
        "action_config",
        "action_chunk_size",
        "min_sigma",
    ):
        assert cfg[key] == original[key], key
    assert cfg["image_processor"]["do_normalize"] is False
    assert (first / "processing_spatialvla.py").is_file() and (first / "action_tokenizer.py").is_file()
    back = SpatialVLAProcessor.from_pretrained(first)
    assert _state(back) == _state(proc)
    assert back.action_tokenizer.bin_policy == proc.action_tokenizer.bin_policy
    back.save_pretrained(second)
    for name in sorted(os.listdir(first)):
        assert filecmp.cmp(first / name, second / name, shallow=False), name
    images, texts, actions, key, _ = _call_inputs(fx, 1)
    a = proc(images=images, text=texts, unnorm_key=key, suffix_actions=actions)
    b = back(images=images, text=texts, unnorm_key=key, suffix_actions=actions)
    assert all(torch.equal(a[n], b[n]) for n in a)


def test_add_statistics_persists(tiny, tmp_path):
    stats = _stats(np.full(7, -0.5), np.full(7, 0.5))
    cam = {"intrinsic": np.array([[50.0, 0, 25], [0, 50, 25], [0, 0, 1]]), "height": 50, "width": 50}
    tiny.add_statistics("c/1", stats, intrinsic=cam)
    try:
        assert tiny.unnorm_keys == ["a/1", "b/1", "c/1"]
        tiny.save_pretrained(tmp_path)
        back = SpatialVLAProcessor.from_pretrained(tmp_path)
        assert back.unnorm_keys == ["a/1", "b/1", "c/1"] and _state(back) == _state(tiny)
        np.testing.assert_allclose(back.intrinsic_for("c/1")[0], [224, 0, 112])
        with pytest.raises(ValueError, match="q01"):
            tiny.add_statistics("bad", {"action": {"q99": [1] * 7}})
    finally:
        tiny.statistics.pop("c/1")
        tiny.intrinsic_config.pop("c/1")


def test_auto_map_survives_save_and_load(tiny, tmp_path):
    own = {"AutoProcessor": "processing_spatialvla.SpatialVLAProcessor"}
    assert tiny.to_dict()["auto_map"] == own  # built from its parts: the entry save_pretrained writes
    tiny.save_pretrained(tmp_path)
    back = SpatialVLAProcessor.from_pretrained(tmp_path)
    assert back.auto_map == own and back.to_dict() == tiny.to_dict()
    cfg = json.loads((tmp_path / "processor_config.json").read_text())
    cfg["auto_map"]["AutoTokenizer"] = "tokenization_x.XTokenizer"  # an entry of another auto class is kept
    (tmp_path / "processor_config.json").write_text(json.dumps(cfg))
    kept = SpatialVLAProcessor.from_pretrained(tmp_path)
    assert kept.to_dict()["auto_map"] == {**own, "AutoTokenizer": "tokenization_x.XTokenizer"}


def test_rescale_options_are_honoured_with_a_warning(tiny):
    image = [np.random.default_rng(3).integers(0, 256, (40, 50, 3), np.uint8)]
    plain = tiny(images=image, text=["put"])["pixel_values"]
    assert 0.0 <= float(plain.min()) and float(plain.max()) <= 1.0
    with pytest.warns(UserWarning, match=r"rescale_factor=-1\.0 .*outside \[0, 1\]"):
        flipped = tiny(images=image, text=["put"], rescale_factor=-1.0)["pixel_values"]
    torch.testing.assert_close(flipped, -255.0 * plain, rtol=1e-5, atol=1e-4)
    with pytest.warns(UserWarning, match=r"do_rescale=False .*\[0, 255\]"):
        raw = tiny(images=image, text=["put"], images_kwargs={"do_rescale": False})["pixel_values"]
    torch.testing.assert_close(raw, 255.0 * plain, rtol=1e-5, atol=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        same = tiny(images=image, text=["put"], rescale_factor=1 / 255, do_rescale=True)["pixel_values"]
    assert torch.equal(same, plain)


def test_image_processor_with_another_rescale_warns(tiny):
    ip = type(tiny.image_processor)(**{**tiny.image_processor.to_dict(), "rescale_factor": -1.0})
    with pytest.warns(UserWarning, match=r"the image processor has: rescale_factor=-1\.0"):
        proc = SpatialVLAProcessor(
            image_processor=ip, tokenizer=tiny.tokenizer, statistics=tiny.statistics,
            bin_policy=tiny.bin_policy, intrinsic_config=tiny.intrinsic_config, action_config=tiny.action_config,
        )  # fmt: skip
    pixels = proc(images=[np.full((8, 8, 3), 51, np.uint8)], text=["put"])["pixel_values"]
    torch.testing.assert_close(pixels, torch.full_like(pixels, -51.0))


def test_nested_one_image_per_sample_equals_flat(tiny):
    images = [np.random.default_rng(i).integers(0, 256, (30, 40, 3), np.uint8) for i in range(2)]
    flat = tiny(images=images, text=["put", "pick the cube"])
    nested = tiny(images=[[im] for im in images], text=["put", "pick the cube"])
    assert set(flat) == set(nested) and all(torch.equal(flat[k], nested[k]) for k in flat)


def test_unknown_image_option_names_the_valid_ones(tiny):
    match = r"images_kwargs \['resampel'\] are not options .*valid: .*'resample'"
    with pytest.raises(TypeError, match=match):
        tiny(images=[np.zeros((8, 8, 3), np.uint8)], text=["put"], images_kwargs={"resampel": 0})


@pytest.mark.slow
def test_auto_processor_remote_code_without_package(fx, tmp_path):
    proc, _, _, _ = fx
    proc.save_pretrained(tmp_path)
    code = textwrap.dedent(
        f"""
        import importlib.abc, sys
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name == "spatialvla" or name.startswith("spatialvla."):
                    raise ImportError("blocked " + name)
        sys.meta_path.insert(0, Block())
        import numpy as np
        from transformers import AutoProcessor
        p = AutoProcessor.from_pretrained({str(tmp_path)!r}, trust_remote_code=True)
        out = p(images=[np.zeros((48, 64, 3), np.uint8)], text=["put the cube"], unnorm_key="bridge_orig/1.0.0")
        d = p.decode_actions(out["input_ids"][:, :0].new_tensor([[1262, 1346, 1367]]), unnorm_key="bridge_orig/1.0.0")
        print(type(p).__name__, tuple(out["input_ids"].shape), tuple(d["actions"].shape), "spatialvla" in sys.modules)
        """
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1] == "SpatialVLAProcessor (1, 261) (1, 1, 7) False"


def test_model_input_names(tiny):
    assert {"input_ids", "attention_mask", "pixel_values", "intrinsic"} <= set(tiny.model_input_names)


def test_rejects_tokenizer_without_action_tokens(tiny):
    from spatialvla.tiny_tokenizer import build_tiny_tokenizer

    with pytest.raises(ValueError, match="action tokens"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        SpatialVLAProcessor(
            image_processor=tiny.image_processor, tokenizer=build_tiny_tokenizer(num_action_tokens=3),
            statistics=tiny.statistics, bin_policy=tiny.bin_policy, action_config=tiny.action_config,
        )  # fmt: skip


@settings(max_examples=40, deadline=None)
@given(
    lens=st.lists(st.integers(0, 6), min_size=1, max_size=5),
    suffix_len=st.integers(0, 4),
    left=st.booleans(),
)
def test_place_rows_matches_naive_padding(lens, suffix_len, left):
    rows = [list(range(100 * i + 1, 100 * i + 1 + n)) for i, n in enumerate(lens)]
    suffix = np.arange(len(lens) * suffix_len, dtype=np.int64).reshape(len(lens), suffix_len) + 1000
    out, prompt_mask, suffix_mask = place_rows(rows, suffix if suffix_len else None, -1, left)
    width = max(lens) + suffix_len
    for i, row in enumerate(rows):
        seq = row + suffix[i].tolist()
        pad = [-1] * (width - len(seq))
        assert out[i].tolist() == (pad + seq if left else seq + pad)
        assert prompt_mask[i].sum() == len(row) and suffix_mask[i].sum() == suffix_len


def test_released_8194_token_layout(fx):
    """The released grid size (8194 action tokens) through a tiny-tokenizer processor."""
    proc, _, expected, npz = fx
    real = expected["act_real"]
    grids = SpatialActionTokenizer.from_bin_policy(real["bin_policy"], num_bins=real["num_bins"])
    big = build_tiny_processor(grids, proc.statistics, intrinsic_config=proc.intrinsic_config)
    assert big.action_tokenizer.vocab_size == 8194 and big.action_token_begin_idx == 1239
    ids = big.encode_actions(npz["act/actions_f32"].reshape(250, 4, 7))
    np.testing.assert_array_equal((ids - 1239).reshape(1000, 3), npz["act_real/token_offsets"])
    out = big.decode_actions(ids, unnorm_key=BRIDGE)
    np.testing.assert_allclose(
        out["actions_norm"].reshape(1000, 7), npz["act_real/roundtrip_decoded"], atol=1e-9
    )


def test_pickles_for_dataloader_workers(tiny):
    import pickle

    clone = pickle.loads(pickle.dumps(tiny))
    begin = tiny.action_token_begin_idx
    ids = np.array([[begin + lo for lo, _ in tiny.action_tokenizer.slot_ranges]])
    np.testing.assert_array_equal(
        clone.decode_actions(ids, unnorm_key="a/1")["actions"],
        tiny.decode_actions(ids, unnorm_key="a/1")["actions"],
    )
