"""Training data with several cameras and a robot state: samples, statistics, bad inputs, the one-camera
layout's samples, the collator, and a tiny pre-training run that saves, reloads and predicts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from spatialvla.lerobot_io import LeRobotDataset, LeRobotWriter, synthetic_episode
from spatialvla.train.data import AugmentConfig, SpatialVLAFrameDataset
from spatialvla.train.stats import compute_statistics
from spatialvla.validation import rigid_transforms_valid

LENGTHS = (6, 7)
T = 4
FRONT, WRIST = "observation.images.front", "observation.images.wrist"
CAMERAS = [FRONT, WRIST]
DEPTHS = ["observation.depth.front", "observation.depth.wrist"]
INTRINSICS = ["observation.intrinsic.front", "observation.intrinsic.wrist"]
EXTRINSICS = ["observation.extrinsic.front", "observation.extrinsic.wrist"]
STATE = "observation.state"
SIZES_HW = {"front": (48, 64), "wrist": (40, 40)}
#: extra [16] features of the dataset, each rigid except at frame BAD_FRAME of episode 1
BAD_EXTRINSICS = ("scaled", "last_row", "reflection")
BAD_FRAME = 3


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def _T(R: np.ndarray, t) -> np.ndarray:
    T_ = np.eye(4)
    T_[:3, :3], T_[:3, 3] = R, t
    return T_


def _extrinsics(length: int, episode: int) -> dict[str, np.ndarray]:
    """T_robot_from_cam per frame, flat [16] row-major: a fixed front camera looking down at the table, a
    wrist camera turning with the frame; and the BAD_EXTRINSICS variants of the front one."""
    front = _T(_rot_x(np.pi * 0.75), [0.0, 0.9, 0.6])
    wrist = np.stack(
        [_T(_rot_z(0.1 * k + episode) @ _rot_x(np.pi), [0.1 * k, 0.5, 0.3]) for k in range(length)]
    )
    out = {"front": np.repeat(front[None], length, 0), "wrist": wrist}
    for name in BAD_EXTRINSICS:
        bad = np.repeat(front[None], length, 0).copy()
        if episode == 1:
            if name == "scaled":
                bad[BAD_FRAME, :3, :3] *= 1.01
            elif name == "last_row":
                bad[BAD_FRAME, 3] = [0.0, 0.0, 0.1, 1.0]
            else:
                bad[BAD_FRAME, :3, 0] *= -1  # a left-handed camera frame
        out[name] = bad
    return {k: v.reshape(length, 16).astype(np.float32) for k, v in out.items()}


def _features() -> dict[str, dict]:
    features = {"action": {"dtype": "float32", "shape": [7], "names": None}}
    for cam, (h, w) in SIZES_HW.items():
        features[f"observation.images.{cam}"] = {"dtype": "video", "shape": [h, w, 3], "names": None}
        features[f"observation.depth.{cam}"] = {"dtype": "uint16", "shape": [h, w], "names": None}
    # front K flat [9] as given (no K names: read back as (N, 9)); wrist (3, 3), stored flat with K_NAMES
    features["observation.intrinsic.front"] = {"dtype": "float32", "shape": [9], "names": None}
    features["observation.intrinsic.wrist"] = {"dtype": "float32", "shape": [3, 3], "names": None}
    for name in ("front", "wrist", *BAD_EXTRINSICS):
        features[f"observation.extrinsic.{name}"] = {"dtype": "float32", "shape": [16], "names": None}
    features[STATE] = {
        "dtype": "float32",
        "shape": [4],
        "names": ["hand_x", "hand_y", "hand_z", "gripper_opening"],
    }
    return features


def write_multiview_dataset(root: Path, seed: int = 0) -> tuple[Path, dict[str, np.ndarray]]:
    """A 2-camera LeRobot dataset (per-frame K, extrinsics, a [4] state); returns (root, written columns)."""
    rng = np.random.default_rng(seed)
    writer = LeRobotWriter(root, 10, _features(), robot_type="synthetic")
    written: dict[str, list[np.ndarray]] = {}
    tasks = ["push the button", "open the drawer"]
    for e, length in enumerate(LENGTHS):
        frames: dict[str, np.ndarray] = {}
        for cam, (h, w) in SIZES_HW.items():
            K = np.array([[0.8 * w + 3 * e, 0, w / 2], [0, 0.8 * w + 3 * e, h / 2], [0, 0, 1]], np.float32)
            ep = synthetic_episode(length, h, w, rng, K=K)
            frames["action"] = ep["action"]
            frames[f"observation.images.{cam}"] = ep["observation.images.image"]
            scale = 1.0 if cam == "front" else 0.7  # the wrist camera is nearer the table
            frames[f"observation.depth.{cam}"] = np.round(ep["observation.depth"] * scale).astype(np.uint16)
            K_frames = ep["observation.intrinsic"] * np.linspace(1.0, 1.05, length)[:, None, None]
            K_frames[:, 2, 2] = 1.0
            frames[f"observation.intrinsic.{cam}"] = (
                K_frames.reshape(length, 9) if cam == "front" else K_frames
            ).astype(np.float32)
        for name, T_flat in _extrinsics(length, e).items():
            frames[f"observation.extrinsic.{name}"] = T_flat
        frames[STATE] = np.concatenate(
            [rng.uniform(-0.5, 0.5, (length, 3)), rng.uniform(0, 1, (length, 1))], 1
        ).astype(np.float32)
        writer.add_episode(frames, tasks[e % len(tasks)])
        for k, v in frames.items():
            written.setdefault(k, []).append(v)
    return writer.finalize(), {k: np.concatenate(v) for k, v in written.items()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_multiview_dataset(tmp_path_factory.mktemp("multiview") / "mv")


@pytest.fixture(scope="module")
def lerobot(dataset):
    return LeRobotDataset(dataset[0])


def _views(lerobot, **kw):
    kw.setdefault("camera_keys", CAMERAS)
    kw.setdefault("depth_keys", DEPTHS)
    kw.setdefault("intrinsic_features", INTRINSICS)
    kw.setdefault("extrinsic_features", EXTRINSICS)
    kw.setdefault("state_key", STATE)
    return SpatialVLAFrameDataset(lerobot, dataset_key="mv", horizon=T, **kw)


# ---------------------------------------------------------------------------------------------- samples
def test_multiview_sample_keys_shapes_and_values(lerobot, dataset):
    _, written = dataset
    ds = _views(lerobot)
    assert ds.num_views == 2 and ds.state_dim == 4 and ds.camera_names == ["front", "wrist"]
    for index in (0, 5, len(ds) - 1):
        s = ds[index]
        assert s["camera_names"] == ["front", "wrist"]
        for key in ("images", "depths_m", "intrinsics", "extrinsics"):
            assert isinstance(s[key], list) and len(s[key]) == 2, key
        assert not {"image", "depth_m", "intrinsic"} & set(s)
        for v, cam in enumerate(SIZES_HW):
            h, w = SIZES_HW[cam]
            assert s["images"][v].shape == (h, w, 3) and s["images"][v].dtype == np.uint8
            assert s["depths_m"][v].shape == (h, w) and s["depths_m"][v].dtype == np.float32
            assert s["intrinsics"][v].dtype == np.float32 and s["extrinsics"][v].dtype == np.float32
            K_written = written[f"observation.intrinsic.{cam}"][index].reshape(3, 3)
            np.testing.assert_array_equal(s["intrinsics"][v], K_written)
            T_written = written[f"observation.extrinsic.{cam}"][index].reshape(4, 4)  # row-major [16]
            np.testing.assert_array_equal(s["extrinsics"][v], T_written)
            # the camera's depth: the written millimetres as metres (depth video: 12-bit log quantisation)
            mm = written[f"observation.depth.{cam}"][index].astype(np.float64)
            valid = mm > 0
            np.testing.assert_array_equal(s["depths_m"][v] > 0, valid)
            np.testing.assert_allclose(s["depths_m"][v][valid], mm[valid] / 1000, rtol=2e-3)
        assert s["state"].shape == (4,) and s["state"].dtype == np.float32
        np.testing.assert_array_equal(s["state"], written[STATE][index])
        np.testing.assert_array_equal(s["actions"][0], written["action"][index])
        assert s["actions_norm"].shape == (T, 7) and s["action_mask"].shape == (T,)
    # the wrist camera moves: its extrinsic differs between frames, the fixed front one does not
    assert not np.array_equal(ds[0]["extrinsics"][1], ds[1]["extrinsics"][1])
    np.testing.assert_array_equal(ds[0]["extrinsics"][0], ds[1]["extrinsics"][0])


def test_optional_per_camera_features_can_be_left_out(lerobot):
    s = _views(lerobot, depth_keys=None, extrinsic_features=None, state_key=None)[2]
    assert {"images", "intrinsics", "camera_names"} <= set(s)
    assert not {"depths_m", "extrinsics", "state"} & set(s)


def test_multiview_augmentation_crops_each_view_with_its_own_box(lerobot):
    cfg = AugmentConfig(color=False, crop_scale=0.6)
    plain, aug = _views(lerobot), _views(lerobot, train=True, augment=cfg, seed=3)
    boxes = []
    for index in range(4):
        s0, s1 = plain[index], aug[index]
        assert s1["crop_boxes"].shape == (2, 4)
        boxes.append(s1["crop_boxes"])
        for v in range(2):
            top, left, h, w = (int(x) for x in s1["crop_boxes"][v])
            H, W = s0["images"][v].shape[:2]
            assert s1["images"][v].shape == s0["images"][v].shape
            K0, K1 = s0["intrinsics"][v], s1["intrinsics"][v]
            # K follows its own view's crop: principal point shifted by the box, scaled back to (H, W)
            np.testing.assert_allclose(K1[0, 0], K0[0, 0] * W / w, rtol=1e-5)
            np.testing.assert_allclose(K1[1, 1], K0[1, 1] * H / h, rtol=1e-5)
            np.testing.assert_allclose(K1[0, 2], (K0[0, 2] - left) * W / w, rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(K1[1, 2], (K0[1, 2] - top) * H / h, rtol=1e-5, atol=1e-4)
            np.testing.assert_array_equal(s1["extrinsics"][v], s0["extrinsics"][v])  # a crop moves no camera
        np.testing.assert_array_equal(s1["state"], s0["state"])
    # each view draws its own box (the two cameras' crops are not one box)
    boxes = np.stack(boxes)
    assert (boxes[:, 0, :2] != boxes[:, 1, :2]).any()


def test_multiview_depth_dropout_makes_each_view_its_own_median_plane(lerobot):
    cfg = AugmentConfig(crop=False, color=False, depth_dropout=0.99)
    plain, aug = _views(lerobot), _views(lerobot, train=True, augment=cfg)
    s0, s1 = plain[0], aug[0]
    for v in range(2):
        d0, d1 = s0["depths_m"][v], s1["depths_m"][v]
        np.testing.assert_array_equal(d1, np.full_like(d0, np.median(d0[d0 > 0])))
    assert s1["depths_m"][0][0, 0] != s1["depths_m"][1][0, 0]  # per view: its own median


def test_one_camera_layout_samples_equal_the_image_key_samples(lerobot):
    """``camera_keys`` with one camera gives, per key, the arrays of the ``image_key`` samples (same crop, jitter
    and dropout draws), so the one-camera path and the view path read and augment alike."""
    cfg = AugmentConfig(depth_dropout=0.5)
    for train in (False, True):
        single = SpatialVLAFrameDataset(
            lerobot, dataset_key="mv", horizon=T, image_key=FRONT, depth_key=DEPTHS[0],
            intrinsic_feature=INTRINSICS[0], train=train, augment=cfg, seed=5,
        )  # fmt: skip
        views = _views(lerobot, camera_keys=[FRONT], depth_keys=DEPTHS[:1], intrinsic_features=INTRINSICS[:1],
                       extrinsic_features=None, state_key=None, train=train, augment=cfg, seed=5)  # fmt: skip
        for index in range(len(single)):
            a, b = single[index], views[index]
            assert set(a) == {"image", "depth_m", "intrinsic", "instruction", "actions", "actions_norm",
                              "action_mask", "dataset_key", "intrinsics_key", "index"} | ({"crop_box"} if train else set())  # fmt: skip
            np.testing.assert_array_equal(a["image"], b["images"][0])
            np.testing.assert_array_equal(a["depth_m"], b["depths_m"][0])
            np.testing.assert_array_equal(a["intrinsic"], b["intrinsics"][0])
            if train:
                np.testing.assert_array_equal(a["crop_box"], b["crop_boxes"][0])
            for key in ("actions", "actions_norm", "action_mask"):
                np.testing.assert_array_equal(a[key], b[key])


def test_state_key_adds_state_to_one_camera_samples(lerobot, dataset):
    ds = SpatialVLAFrameDataset(lerobot, dataset_key="mv", image_key=FRONT, state_key=STATE)
    np.testing.assert_array_equal(ds[4]["state"], dataset[1][STATE][4])
    assert "image" in ds[4] and "images" not in ds[4]


# ---------------------------------------------------------------------------------------------- statistics
def test_state_statistics_equal_numpy_quantiles_of_the_column(lerobot, dataset):
    root, written = dataset
    # independent reference: the column as the parquet files hold it (and as it was written)
    column = np.concatenate(
        [
            np.stack(pq.read_table(f, columns=[STATE]).column(0).to_pylist())
            for f in sorted(root.glob("data/*/*.parquet"))
        ]
    ).astype(np.float64)
    np.testing.assert_array_equal(column, written[STATE].astype(np.float64))
    st = compute_statistics(lerobot, state_key=STATE)["state"]
    np.testing.assert_allclose(st["q01"], np.quantile(column, 0.01, axis=0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(st["q99"], np.quantile(column, 0.99, axis=0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(st["mean"], column.mean(0), rtol=1e-12)
    np.testing.assert_allclose(st["std"], column.std(0), rtol=1e-12)
    np.testing.assert_array_equal(st["min"], column.min(0))
    np.testing.assert_array_equal(st["max"], column.max(0))
    assert "state" not in compute_statistics(lerobot)  # only when asked for
    # the frame dataset computes the same entry and the processor-facing statistics pass validation
    assert _views(lerobot).statistics["state"] == st


def test_stats_cli_writes_the_state_entry(dataset, tmp_path):
    from spatialvla.train.stats import main

    for option in ("--state_key", "--state-key"):
        out = tmp_path / option
        assert main([str(dataset[0]), "--out", str(out), "--key", "mv", option, STATE, "--no-plot"]) == 0
        stats = json.loads((out / "statistics.json").read_text())["mv"]
        assert len(stats["state"]["q01"]) == 4 and set(stats["state"]) == {
            "mean",
            "std",
            "min",
            "max",
            "q01",
            "q99",
        }


def test_statistics_without_state_entry_are_refused_with_state_key(lerobot):
    stats = compute_statistics(lerobot)
    with pytest.raises(
        ValueError, match=r"no 'state' entry .*spatialvla-stats --state_key observation.state"
    ):
        _views(lerobot, statistics=stats)
    state = compute_statistics(lerobot, state_key=STATE)["state"]
    wrong = dict(stats, state={k: v[:3] for k, v in state.items()})  # another feature's (3-D) statistics
    with pytest.raises(ValueError, match=r"\['state'\]\['q01'\] has 3 values but state_key .* 4 dimensions"):
        _views(lerobot, statistics=wrong)


# ---------------------------------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"depth_keys": DEPTHS[:1]}, ValueError, r"depth_keys has 1 entries .* for the 2 camera_keys"),
        ({"intrinsic_features": [*INTRINSICS, INTRINSICS[0]]}, ValueError, r"intrinsic_features has 3 entries"),
        ({"extrinsic_features": EXTRINSICS[:1]}, ValueError, r"extrinsic_features has 1 entries"),
        ({"camera_keys": [FRONT, "observation.images.nope"]}, KeyError,
         r"camera_keys entry 'observation.images.nope' is not a feature.*observation.images.front"),
        ({"depth_keys": [DEPTHS[0], "observation.depth.nope"]}, KeyError, r"depth_keys entry 'observation.depth.nope'"),
        ({"extrinsic_features": [EXTRINSICS[0], "observation.extrinsic.nope"]}, KeyError,
         r"extrinsic_features entry 'observation.extrinsic.nope' is not a feature"),
        ({"state_key": "observation.nope"}, KeyError, r"state feature 'observation.nope' is not a feature.*observation.state"),
        ({"state_key": DEPTHS[0]}, ValueError, r"state feature 'observation.depth.front' .* has dtype 'video'"),
        ({"extrinsic_features": [EXTRINSICS[0], STATE]}, ValueError, r"has shape \[4\], expected a flat row-major \[16\]"),
        ({"camera_keys": [FRONT, DEPTHS[1]]}, ValueError, r"is a depth map video .*one of --depth_keys"),
        ({"camera_keys": [FRONT, FRONT]}, ValueError, r"names \['observation.images.front'\] more than once"),
        ({"camera_keys": [FRONT, "front"]}, ValueError, r"camera names \['front', 'front'\] .* every camera needs its own"),
        ({"image_key": FRONT}, ValueError, r"camera_keys .* drop the one-camera options \['image_key'\]"),
        ({"camera_keys": None}, ValueError, r"depth_keys, intrinsic_features, extrinsic_features list one feature per camera"),
        ({"camera_keys": FRONT}, TypeError, r"camera_keys is a list of feature names, one per camera"),
        ({"depth_keys": [DEPTHS[1], DEPTHS[0]]}, ValueError, r"is 40x40 but its camera 'observation.images.front' is 48x64"),
    ],
)  # fmt: skip
def test_bad_view_options_raise_naming_the_problem(lerobot, kwargs, error, match):
    with pytest.raises(error, match=match):
        _views(lerobot, **kwargs)


@pytest.mark.parametrize(
    ("name", "match"),
    [
        ("scaled", r"rotation block is not orthonormal \(max \|R\^T R - I\| = 0.0201 > 0.001\)"),
        ("last_row", r"last row is \[0.0, 0.0, 0.1, 1.0\], not exactly \[0, 0, 0, 1\]"),
        ("reflection", r"rotation block is a reflection \(det -1"),
    ],
)
def test_non_rigid_extrinsic_names_the_frame(lerobot, name, match):
    key = f"observation.extrinsic.{name}"
    frame = rf"episode 1, frame {BAD_FRAME} \(global index {LENGTHS[0] + BAD_FRAME}\)"
    with pytest.raises(
        ValueError, match=rf"{key}' at .*{frame} is not a rigid transform T_robot_from_cam: its {match}"
    ):
        _views(lerobot, extrinsic_features=[key, EXTRINSICS[1]])


def test_rigid_transforms_valid_is_the_models_rule():
    """The data check accepts and refuses exactly what the model's input check does."""
    from spatialvla.validation import rigid_problems

    T_ = np.repeat(_T(_rot_z(0.3), [1, 2, 3])[None], 5, 0)
    for i, shear in ((1, 6e-4), (2, 1.2e-3)):  # |R^T R - I| = shear, det 1: within 1e-3, then not
        E = np.eye(3)
        E[0, 1] = shear
        T_[i, :3, :3] = T_[i, :3, :3] @ E
    T_[3, 3, 2] = 1e-7  # the last row must be exactly [0, 0, 0, 1]
    T_[4, :3, :3] *= 1.0005  # det 1.0015
    assert rigid_transforms_valid(T_).tolist() == [True, True, False, False, False]
    for T_i, ok in zip(T_, rigid_transforms_valid(T_)):
        assert (rigid_problems(T_i[None]) is None) == ok


# ---------------------------------------------------------------------------------------------- collator
def _tiny(frames, **kw):
    from spatialvla.train.builders import fit_grids, pooled_actions_norm, tiny_model_and_processor
    from spatialvla.train.presets import TINY_NUM_BINS

    grids = fit_grids(pooled_actions_norm(frames), TINY_NUM_BINS, 0.5)
    return tiny_model_and_processor(frames, grids, **kw)


def test_collator_gives_the_model_every_view_and_the_normalised_state(lerobot):
    from spatialvla.train.collator import SpatialVLACollator

    ds = _views(lerobot)
    model, processor = _tiny({"mv": ds}, ego3d_center_m="0,0.6,0.15", ego3d_scale_m=0.5)
    cfg = model.config
    assert (cfg.num_views, cfg.use_extrinsics, cfg.state_dim) == (2, True, 4)
    assert cfg.ego3d_center_m == [0.0, 0.6, 0.15] and cfg.ego3d_scale_m == 0.5
    assert processor.camera_names == ["front", "wrist"] and processor.state_dim == 4
    assert processor.statistics["mv"]["state"] == ds.statistics["state"]
    samples = [ds[0], ds[3], ds[8]]
    batch = SpatialVLACollator(processor)(samples)
    S = processor.image_size
    assert batch["pixel_values"].shape == (3, 2, 3, S, S)
    assert batch["depth"].shape == (3, 2, 1, S, S) and batch["intrinsic"].shape == (3, 2, 3, 3)
    for i, s in enumerate(samples):
        for v in range(2):
            np.testing.assert_array_equal(batch["extrinsic"][i, v].numpy(), s["extrinsics"][v])
            h, w = s["images"][v].shape[:2]  # K rescaled from the view's own size to S x S
            np.testing.assert_allclose(
                batch["intrinsic"][i, v, 0, 0].item(), s["intrinsics"][v][0, 0] * S / w, rtol=1e-5
            )
            np.testing.assert_allclose(
                batch["intrinsic"][i, v, 1, 1].item(), s["intrinsics"][v][1, 1] * S / h, rtol=1e-5
            )
    st = ds.statistics["state"]
    raw = np.stack([s["state"] for s in samples]).astype(np.float64)
    want = 2 * (raw - np.asarray(st["q01"])) / (np.asarray(st["q99"]) - np.asarray(st["q01"])) - 1
    np.testing.assert_allclose(batch["state"].numpy(), want, rtol=1e-5, atol=1e-6)
    loss = model(**batch).loss
    assert torch.isfinite(loss)
    # camera order is the processor's; a batch mixing the two layouts is refused
    _, swapped = _tiny({"mv": _views(lerobot, camera_keys=CAMERAS[::-1], depth_keys=DEPTHS[::-1],
                                     intrinsic_features=INTRINSICS[::-1], extrinsic_features=EXTRINSICS[::-1])})  # fmt: skip
    with pytest.raises(
        ValueError,
        match=r"sample 0 .* has the cameras \['front', 'wrist'\], the processor \['wrist', 'front'\]",
    ):
        SpatialVLACollator(swapped)(samples)
    single = SpatialVLAFrameDataset(lerobot, dataset_key="mv", image_key=FRONT)
    with pytest.raises(ValueError, match="lack 'images'"):
        SpatialVLACollator(processor)([samples[0], single[0]])


def test_one_camera_collation_is_the_released_batch(lerobot):
    """A one-camera dataset collates exactly as before: 4-D pixel values, (B, 3, 3) K, no state."""
    from spatialvla.train.collator import SpatialVLACollator

    single = SpatialVLAFrameDataset(lerobot, dataset_key="mv", image_key=FRONT, depth_key=DEPTHS[0],
                                    intrinsic_feature=INTRINSICS[0], horizon=T)  # fmt: skip
    model, processor = _tiny({"mv": single})
    assert (model.config.num_views, model.config.state_dim, processor.camera_names) == (1, 0, ["image"])
    samples = [single[i] for i in (0, 4)]
    batch = SpatialVLACollator(processor)(samples)
    direct = processor(
        images=[s["image"] for s in samples], text=[s["instruction"] for s in samples], unnorm_key=["mv", "mv"],
        suffix_actions=np.stack([s["actions_norm"] for s in samples]),
        action_mask=np.stack([s["action_mask"] for s in samples]),
        intrinsic=np.stack([s["intrinsic"] for s in samples]), depth=[s["depth_m"] for s in samples],
        padding_side="right",
    )  # fmt: skip
    assert set(batch) == set(direct) and "state" not in batch and batch["pixel_values"].ndim == 4
    for k in direct:
        assert torch.equal(batch[k], direct[k]), k


# ---------------------------------------------------------------------------------------------- options
def _data_args(root, **kw):
    from spatialvla.train.arguments import DataArguments

    base = dict(dataset=[f"mv={root}"], camera_keys=",".join(CAMERAS), depth_keys=",".join(DEPTHS),
                intrinsic_features=",".join(INTRINSICS), extrinsic_features=",".join(EXTRINSICS), state_key=STATE)  # fmt: skip
    return DataArguments(**{**base, **kw})


def test_build_frame_datasets_reads_the_comma_separated_view_options(dataset):
    from spatialvla.train.builders import build_frame_datasets, model_view_fields, view_layout

    frames = build_frame_datasets(_data_args(dataset[0]), horizon=T, seed=0)
    d = frames["mv"]
    assert d.camera_keys == CAMERAS and d.extrinsic_features == EXTRINSICS and d.state_dim == 4
    assert view_layout(frames) == {"camera_names": ["front", "wrist"], "use_extrinsics": True, "state_dim": 4}
    assert model_view_fields(frames, "0, 0.6, 0.15", 0.5) == {
        "num_views": 2, "use_extrinsics": True, "state_dim": 4, "ego3d_center_m": [0.0, 0.6, 0.15], "ego3d_scale_m": 0.5,
    }  # fmt: skip


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"image_key": FRONT}, r"drop the one-camera options \['--image_key'\]"),
        ({"intrinsics_json": "cams.json"}, r"drop the one-camera options \['--intrinsics_json'\]"),
        ({"depth_keys": DEPTHS[0]}, r"--depth_keys has 1 entries \['observation.depth.front'\] for the 2 --camera_keys"),
        ({"camera_keys": None}, r"--depth_keys, --intrinsic_features, --extrinsic_features list one feature per camera"),
        ({"intrinsic_features": None}, r"several cameras need --intrinsic_features"),
        ({"camera_keys": f"{FRONT},,{WRIST}"}, r"--camera_keys is a comma-separated list"),
        ({"camera_keys": f"{FRONT},{FRONT}"}, r"--camera_keys names \['observation.images.front'\] more than once"),
        ({"camera_keys": f"{FRONT},front"}, r"--camera_keys .* camera names \['front', 'front'\]"),
        ({"extrinsic_features": f"{EXTRINSICS[0]},{EXTRINSICS[0]}"}, r"--extrinsic_features names .* more than once"),
        ({"depth_dropout": 0.2, "depth_keys": None}, r"needs a depth map: give --depth_key \(--depth_keys"),
    ],
)  # fmt: skip
def test_bad_view_command_line_options(dataset, kw, match):
    from spatialvla.train.builders import build_frame_datasets

    with pytest.raises(ValueError, match=match):
        build_frame_datasets(_data_args(dataset[0], **kw), horizon=T, seed=0)


@pytest.mark.parametrize("center", ["0,0.6", "0,a,1", "0,0,inf"])
def test_bad_ego3d_center(center):
    from spatialvla.train.builders import parse_center_m

    with pytest.raises(ValueError, match="--ego3d_center_m is three finite numbers"):
        parse_center_m(center)


# ---------------------------------------------------------------------------------------------- end to end
def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TOKENIZERS_PARALLELISM="false", HF_HUB_OFFLINE="1")
    return env


def test_pretrain_two_cameras_and_state_saves_reloads_and_predicts(dataset, lerobot, tmp_path):
    from transformers import AutoModel, AutoProcessor

    root = dataset[0]
    out = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "spatialvla.train.pretrain", "--tiny", "--dataset", f"mv={root}",
        "--camera_keys", ",".join(CAMERAS), "--depth_keys", ",".join(DEPTHS),
        "--intrinsic_features", ",".join(INTRINSICS), "--extrinsic_features", ",".join(EXTRINSICS),
        "--state_key", STATE, "--ego3d_center_m", "0,0.6,0.15", "--ego3d_scale_m", "0.5",
        "--output_dir", str(out), "--max_steps", "3", "--per_device_train_batch_size", "2",
        "--learning_rate", "1e-3", "--use_cpu", "--report_to", "none", "--disable_tqdm", "true",
        "--dataloader_num_workers", "0", "--save_steps", "3", "--seed", "0", "--logging_steps", "1",
    ]  # fmt: skip
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, f"--- stdout\n{res.stdout[-3000:]}\n--- stderr\n{res.stderr[-6000:]}"
    assert (out / "checkpoint-3" / "processor_config.json").is_file()  # 3 optimizer steps, saved at the last
    saved = json.loads((out / "processor_config.json").read_text())
    assert saved["camera_names"] == ["front", "wrist"] and saved["state_dim"] == 4
    assert len(saved["statistics"]["mv"]["state"]["q01"]) == 4

    model = AutoModel.from_pretrained(out, trust_remote_code=True).eval()
    processor = AutoProcessor.from_pretrained(out, trust_remote_code=True)
    cfg = model.config
    assert (cfg.num_views, cfg.use_extrinsics, cfg.state_dim) == (2, True, 4)
    assert cfg.ego3d_center_m == [0.0, 0.6, 0.15] and cfg.ego3d_scale_m == 0.5
    assert processor.camera_names == ["front", "wrist"]

    samples = [_views(lerobot)[i] for i in (0, 7)]
    named = {
        name: {
            "images": [s["images"][v] for s in samples],
            "depth": [s["depths_m"][v] for s in samples],
            "intrinsic": [s["intrinsics"][v] for s in samples],
            "extrinsic": [s["extrinsics"][v] for s in samples],
        }
        for v, name in enumerate(["front", "wrist"])
    }
    inputs = processor(
        images={c: named[c]["images"] for c in ("wrist", "front")},  # the named form, any order
        text=[s["instruction"] for s in samples],
        depth={c: named[c]["depth"] for c in named},
        intrinsic={c: named[c]["intrinsic"] for c in named},
        extrinsic={c: named[c]["extrinsic"] for c in named},
        state=np.stack([s["state"] for s in samples]),
        unnorm_key="mv",
    )
    with torch.no_grad():
        ids = model.predict_action(**inputs)["action_token_ids"]
    decoded = processor.decode_actions(ids, unnorm_key="mv")
    actions = np.asarray(decoded["actions"])
    assert actions.shape == (2, processor.action_chunk_size, 7) and np.isfinite(actions).all()

    # a checkpoint of two cameras and a state refuses one-camera data for further training
    from spatialvla.train.builders import build_frame_datasets, check_model_views, load_model_and_processor

    one_camera = build_frame_datasets(
        _data_args(root, camera_keys=None, depth_keys=None, intrinsic_features=None, extrinsic_features=None,
                   state_key=None, image_key=FRONT, intrinsic_feature=INTRINSICS[0]),
        horizon=T, seed=0,
    )  # fmt: skip
    model, processor = load_model_and_processor(out)
    with pytest.raises(
        ValueError, match=r"cameras: the checkpoint has \['front', 'wrist'\], the data gives None.*state_dim"
    ):
        check_model_views(model, processor, one_camera)
    check_model_views(model, processor, build_frame_datasets(_data_args(root), horizon=T, seed=0))
