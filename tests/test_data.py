"""Per-frame samples: chunks, normalisation, crop/K consistency, determinism, workers, mixture."""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

from spatialvla.lerobot_io import LeRobotDataset, synthetic_episode, write_synthetic_dataset
from spatialvla.train.data import (
    AugmentConfig,
    MixtureDataset,
    MixtureSampler,
    SpatialVLAFrameDataset,
    color_jitter,
    crop_resize_intrinsics,
    hsv_to_rgb,
    load_mixture_weights,
    resized_crop,
    rgb_to_hsv,
)
from spatialvla.train.stats import compute_statistics

LENGTHS = (10, 14, 18)
T = 4
MIXTURE_JSON = Path(__file__).resolve().parents[1] / "assets" / "reference" / "pretrain_mixture.json"


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_synthetic_dataset(
        tmp_path_factory.mktemp("data") / "syn", lengths=LENGTHS, height=56, width=56
    )


@pytest.fixture(scope="module")
def lerobot(root):
    return LeRobotDataset(root)


def _frame_ds(lerobot, **kw):
    kw.setdefault("depth_key", "observation.depth")
    kw.setdefault("intrinsic_feature", "observation.intrinsic")
    return SpatialVLAFrameDataset(lerobot, dataset_key="syn", horizon=T, **kw)


def test_chunks_padded_and_masked_never_substituted(lerobot):
    ds = _frame_ds(lerobot)
    actions = lerobot.column("action")
    for e, length in enumerate(LENGTHS):
        start, stop = lerobot.episode_bounds(e)
        assert stop - start == length
        for k in range(length):
            s = ds[start + k]
            valid = min(T, length - k)
            assert s["action_mask"].tolist() == [True] * valid + [False] * (T - valid)
            np.testing.assert_array_equal(s["actions"][:valid], actions[start + k : start + k + valid])
            # padding rule: repeat the episode's last action (masked out of the loss)
            np.testing.assert_array_equal(
                s["actions"][valid:], np.repeat(actions[stop - 1 : stop], T - valid, 0)
            )
    # Exactly the last T-1 frames of each episode carry padding.
    masks = np.stack([ds[i]["action_mask"] for i in range(len(ds))])
    padded = ~masks.all(1)
    expected = np.zeros(len(ds), bool)
    for e in range(len(LENGTHS)):
        expected[lerobot.episode_bounds(e)[1] - (T - 1) : lerobot.episode_bounds(e)[1]] = True
    np.testing.assert_array_equal(padded, expected)


def test_episodes_shorter_than_horizon(tmp_path):
    root = write_synthetic_dataset(tmp_path / "short", lengths=(1, 2, 5), height=32, width=32, depth=False)
    ds = SpatialVLAFrameDataset(root, horizon=T)
    masks = [ds[i]["action_mask"].tolist() for i in range(len(ds))]
    f, t = False, True
    expected = [[t, f, f, f]]  # episode 0 (1 frame)
    expected += [[t, t, f, f], [t, f, f, f]]  # episode 1 (2 frames)
    expected += [[t, t, t, t], [t, t, t, t], [t, t, t, f], [t, t, f, f], [t, f, f, f]]  # episode 2 (5)
    assert masks == expected
    a = ds.ds.column("action")
    np.testing.assert_array_equal(ds[0]["actions"], np.repeat(a[:1], T, 0))  # 1-frame episode
    np.testing.assert_array_equal(ds[1]["actions"], a[[1, 2, 2, 2]])


def test_a_depth_video_is_never_the_camera_and_is_read_as_metres(tmp_path):
    """LeRobot's native depth listed first: the default camera is still the RGB video; ``depth_key`` takes the
    depth video (metres, 0 = invalid), refuses a colour video, and ``image_key`` refuses the depth video."""
    from spatialvla.lerobot_io import LeRobotWriter

    rng = np.random.default_rng(5)
    ep = synthetic_episode(6, 32, 32, rng)
    feats = {
        "observation.images.depth": {"dtype": "uint16", "shape": [32, 32]},  # -> a LeRobot depth video
        "observation.images.image": {"dtype": "video", "shape": [32, 32, 3]},
        "action": {"dtype": "float32", "shape": [7]},
        "observation.intrinsic": {"dtype": "float32", "shape": [3, 3]},  # -> flat (9,)
    }
    w = LeRobotWriter(tmp_path / "d", 10, feats)
    w.add_episode(
        {
            "observation.images.depth": ep["observation.depth"],
            "observation.images.image": ep["observation.images.image"],
            "action": ep["action"],
            "observation.intrinsic": ep["observation.intrinsic"],
        },
        "t",
    )
    root = w.finalize()
    ds = SpatialVLAFrameDataset(
        root, depth_key="observation.images.depth", intrinsic_feature="observation.intrinsic", horizon=2
    )
    assert ds.image_key == "observation.images.image"
    s = ds[2]
    assert (
        s["image"].shape == (32, 32, 3)
        and s["depth_m"].shape == (32, 32)
        and s["depth_m"].dtype == np.float32
    )
    src_mm = ep["observation.depth"][2].astype(np.float64)
    np.testing.assert_array_equal(s["depth_m"] == 0, src_mm == 0)
    assert np.abs(s["depth_m"] * 1000.0 - src_mm).max() < 1.0  # a 1.5 m plane: half a code is ~0.82 mm
    np.testing.assert_array_equal(s["intrinsic"], ep["observation.intrinsic"][2])
    with pytest.raises(ValueError, match="is a video feature without is_depth_map"):
        SpatialVLAFrameDataset(root, depth_key="observation.images.image")
    with pytest.raises(ValueError, match="is a depth map video"):
        SpatialVLAFrameDataset(root, image_key="observation.images.depth")


def test_sample_fields_and_normalisation(lerobot):
    ds = _frame_ds(lerobot)
    s = ds[3]
    assert s["image"].shape == (56, 56, 3) and s["image"].dtype == np.uint8
    assert s["depth_m"].dtype == np.float32 and s["intrinsic"].shape == (3, 3)
    # the stored depth is LeRobot's 12-bit log depth video of the synthetic plane: metres within half a quantum
    # of the source millimetres (the plane depends on K only), invalid pixels exactly 0
    src_mm = synthetic_episode(1, 56, 56, np.random.default_rng(0))["observation.depth"][0].astype(np.float64)
    assert lerobot.features["observation.depth"]["info"]["is_depth_map"]
    np.testing.assert_array_equal(s["depth_m"] == 0, src_mm == 0)
    half_quantum_mm = 500 * (src_mm / 1000 + 3.5) * np.log(13.5 / 3.51) / 4095  # LeRobot's default quantiser
    assert np.all(np.abs(s["depth_m"] * 1000.0 - src_mm) <= half_quantum_mm + 5e-3)  # + float32 rounding
    assert s["instruction"] == "pick up the red block" and s["dataset_key"] == "syn"
    st = compute_statistics(lerobot)["action"]
    q01, q99 = np.array(st["q01"]), np.array(st["q99"])
    a = s["actions"].astype(np.float64)
    expect = np.clip(2 * (a[:, :6] - q01[:6]) / (q99[:6] - q01[:6]) - 1, -1, 1)
    np.testing.assert_allclose(s["actions_norm"][:, :6], expect, atol=1e-6)
    np.testing.assert_array_equal(s["actions_norm"][:, 6], (a[:, 6] >= 0.5).astype(np.float32))
    assert st["mask"] == [True] * 6 + [False]
    # The released {key: statistics} file works too and selects by dataset_key.
    other = {"action": dict(st, q01=[-1.0] * 7, q99=[1.0] * 7)}
    s2 = _frame_ds(lerobot, statistics={"syn": other, "zzz": {}})[3]
    np.testing.assert_allclose(s2["actions_norm"][:, :6], np.clip(a[:, :6], -1, 1), atol=1e-6)


def test_fixed_intrinsic_from_table_is_rescaled(lerobot):
    table = {
        "intrinsic": [[623.588, 0, 319.501], [0, 623.588, 239.545], [0, 0, 1]],
        "height": 480,
        "width": 640,
    }
    ds = SpatialVLAFrameDataset(lerobot, intrinsic=table, horizon=T)
    K = ds[0]["intrinsic"]
    np.testing.assert_allclose(K[0], np.array(table["intrinsic"][0]) * 56 / 640, rtol=1e-5)
    np.testing.assert_allclose(K[1], np.array(table["intrinsic"][1]) * 56 / 480, rtol=1e-5)
    whole = {"default": table, "syn": dict(table, intrinsic=[[50.0, 0, 320], [0, 50.0, 240], [0, 0, 1]])}
    K2 = SpatialVLAFrameDataset(lerobot, intrinsic=whole, intrinsics_key="syn", horizon=T)[0]["intrinsic"]
    assert K2[0, 0] == pytest.approx(50.0 * 56 / 640)
    K3 = SpatialVLAFrameDataset(lerobot, intrinsic=whole, intrinsics_key="other", horizon=T)[0]["intrinsic"]
    np.testing.assert_allclose(K3, K, rtol=1e-6)


def _fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane n . X = d of (N,3) points (unit n with n_z > 0)."""
    c = points.mean(0)
    n = np.linalg.svd(points - c)[2][-1]
    n = n if n[2] > 0 else -n
    return n, float(n @ c)


def test_crop_updates_K_plane_preserved():
    from spatialvla.ego3d import backproject_patches

    h = w = 112
    K = np.array([[100.0, 0, 56.0], [0, 100.0, 56.0], [0, 0, 1]], dtype=np.float32)
    n_true = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
    d_true = 1.2
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1) @ np.linalg.inv(K.astype(np.float64)).T
    depth_m = (d_true / (rays @ n_true)).astype(np.float32)  # z-depth of the plane at pixel centres

    def plane(depth, K_):
        pts = backproject_patches(torch.tensor(depth)[None, None], torch.tensor(K_), 14, 2)
        return _fit_plane(pts.reshape(-1, 3).numpy().astype(np.float64))

    n0, d0 = plane(depth_m, K)
    assert np.degrees(np.arccos(min(1.0, n0 @ n_true))) < 0.1 and abs(d0 - d_true) < 2e-3

    box = (3, 9, 100, 100)  # top, left, height, width: 0.8 of the area, then resized back to 112x112
    depth_c = resized_crop(depth_m, box, nearest=True)
    K_c = crop_resize_intrinsics(K, box, (h, w))
    n1, d1 = plane(depth_c, K_c)
    ang = np.degrees(np.arccos(min(1.0, n1 @ n_true)))
    # measured: 0.012 deg and 1e-4 m (nearest-neighbour resampling of the depth map)
    assert ang < 0.1 and abs(d1 - d_true) / d_true < 1e-3, (ang, d1)
    # Keeping the uncropped K is detectably wrong (measured 2.2 deg): the check discriminates.
    n2, _ = plane(depth_c, K)
    assert np.degrees(np.arccos(min(1.0, n2 @ n_true))) > 1.0


def test_hsv_roundtrip_and_identity_jitter():
    rng = np.random.default_rng(0)
    rgb = rng.random((3, 16, 16))
    np.testing.assert_allclose(hsv_to_rgb(rgb_to_hsv(rgb)), rgb, atol=1e-9)
    import colorsys

    for px in rgb.reshape(3, -1).T[:20]:
        np.testing.assert_allclose(rgb_to_hsv(px[:, None])[:, 0], colorsys.rgb_to_hsv(*px), atol=1e-9)
    img = (rgb.transpose(1, 2, 0) * 255).astype(np.uint8)
    ident = AugmentConfig(brightness=0.0, contrast=(1.0, 1.0), saturation=(1.0, 1.0), hue=0.0)
    assert np.abs(color_jitter(img, rng, ident).astype(int) - img).max() <= 1


def test_augmentation_deterministic_per_seed(lerobot):
    a = _frame_ds(lerobot, train=True, seed=1)
    b = _frame_ds(lerobot, train=True, seed=1)
    c = _frame_ds(lerobot, train=True, seed=2)
    plain = _frame_ds(lerobot)
    for i in (0, 7, 20):
        sa, sb, sc = a[i], b[i], c[i]
        np.testing.assert_array_equal(sa["image"], sb["image"])
        np.testing.assert_array_equal(sa["intrinsic"], sb["intrinsic"])
        assert not np.array_equal(sa["image"], sc["image"])
        assert not np.array_equal(sa["image"], plain[i]["image"])
        np.testing.assert_array_equal(sa["actions"], plain[i]["actions"])  # labels untouched
        assert not np.allclose(sa["intrinsic"], plain[i]["intrinsic"])  # crop moved K
    e0 = a[5]["image"]
    a.set_epoch(1)
    assert not np.array_equal(a[5]["image"], e0)


def test_augment_crop_false_from_the_command_line_jitters_colour_and_keeps_the_frame(root):
    """``pretrain --augment_crop False``: depth and K are the stored ones (no crop) while the colours are
    still jittered; the default still crops (K moves)."""
    frames = partial(_frames_from_cli, root)
    uncropped, cropped, plain = frames("--augment_crop", "False"), frames(), frames("--augment", "False")
    for i in (0, 9, 30):
        u, c, p = uncropped[i], cropped[i], plain[i]
        assert "crop_box" not in u and "crop_box" in c
        np.testing.assert_array_equal(u["intrinsic"], p["intrinsic"])
        np.testing.assert_array_equal(u["depth_m"], p["depth_m"])
        assert not np.allclose(c["intrinsic"], p["intrinsic"])
        assert not np.array_equal(u["image"], p["image"])  # colour jitter still on


def _frames_from_cli(root, *extra):
    """The training frame dataset ``pretrain`` builds from these command-line options."""
    from transformers import TrainingArguments

    from spatialvla.train.arguments import DataArguments, ModelArguments, parse_training_cli
    from spatialvla.train.builders import build_frame_datasets

    argv = ["--tiny", "--dataset", f"syn={root}", "--depth_key", "observation.depth",
            "--intrinsic_feature", "observation.intrinsic", "--output_dir", str(root.parent / "o"), *extra]  # fmt: skip
    _, data_args, _ = parse_training_cli((ModelArguments, DataArguments, TrainingArguments), argv, "pretrain")
    return build_frame_datasets(data_args, horizon=T, seed=0)["syn"]


def test_depth_dropout_replaces_that_share_of_depth_maps_by_their_median_plane_and_nothing_else(root):
    """``--depth_dropout 0.5``: about half the samples get a constant depth map at the median of the stored
    frame's valid pixels (computed here from the un-augmented sample); the others keep the stored depth;
    images, K and actions are those of the same run without dropout."""
    dropped_ds = _frames_from_cli(root, "--augment_crop", "False", "--depth_dropout", "0.5")
    kept_ds = _frames_from_cli(root, "--augment_crop", "False")
    plain_ds = _frames_from_cli(root, "--augment", "False")
    n_dropped = 0
    for i in range(len(plain_ds)):
        d, k, p = dropped_ds[i], kept_ds[i], plain_ds[i]
        np.testing.assert_array_equal(d["image"], k["image"])
        np.testing.assert_array_equal(d["intrinsic"], p["intrinsic"])
        np.testing.assert_array_equal(d["actions"], p["actions"])
        depth_m = p["depth_m"]
        if np.array_equal(d["depth_m"], depth_m):
            continue
        n_dropped += 1
        assert d["depth_m"].dtype == np.float32 and d["depth_m"].shape == depth_m.shape
        np.testing.assert_array_equal(d["depth_m"], np.float32(np.median(depth_m[depth_m > 0])))
    assert 0.25 * len(plain_ds) <= n_dropped <= 0.75 * len(plain_ds), n_dropped


def test_depth_dropout_tasks_limits_it_to_those_instructions_and_moves_no_other_draw(root):
    """``--depth_dropout_tasks T``: samples of other tasks keep the stored depth; samples of T get exactly
    the maps of the unfiltered run (the dropout draw is made for every sample, so the filter shifts none)."""
    target = "open the drawer"
    everywhere = _frames_from_cli(root, "--augment_crop", "False", "--depth_dropout", "0.5")
    filtered = _frames_from_cli(
        root, "--augment_crop", "False", "--depth_dropout", "0.5", "--depth_dropout_tasks", target
    )
    plain = _frames_from_cli(root, "--augment", "False")
    n_target = n_dropped = 0
    for i in range(len(plain)):
        f, e, p = filtered[i], everywhere[i], plain[i]
        np.testing.assert_array_equal(f["image"], e["image"])
        if f["instruction"] == target:
            n_target += 1
            n_dropped += not np.array_equal(f["depth_m"], p["depth_m"])
            np.testing.assert_array_equal(f["depth_m"], e["depth_m"])
        else:
            np.testing.assert_array_equal(f["depth_m"], p["depth_m"])
    assert n_target > 0 and 0 < n_dropped < n_target, (n_target, n_dropped)


def test_depth_dropout_tasks_rejects_unknown_instructions_and_a_zero_rate(root):
    with pytest.raises(
        ValueError, match=r"not tasks of the given datasets; their tasks: \[.*'open the drawer'"
    ):
        _frames_from_cli(root, "--depth_dropout", "0.3", "--depth_dropout_tasks", "open the drawr")
    with pytest.raises(ValueError, match="depth_dropout is 0"):
        _frames_from_cli(root, "--depth_dropout_tasks", "open the drawer")
    with pytest.raises(TypeError, match="sequence of instructions"):
        AugmentConfig(depth_dropout=0.3, depth_dropout_tasks="open the drawer")


def test_depth_dropout_rejects_what_it_cannot_do(root):
    for bad in (1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match=r"depth_dropout is a probability in \[0, 1\)"):
            AugmentConfig(depth_dropout=bad)
    with pytest.raises(ValueError, match="needs --augment True"):
        _frames_from_cli(root, "--augment", "False", "--depth_dropout", "0.3")
    from spatialvla.ego3d import median_depth_plane

    with pytest.raises(ValueError, match="no valid pixel"):
        median_depth_plane(np.zeros((4, 4), np.float32))


def _collect(dataset, workers: int, sampler=None, batch_size: int = 4) -> list[dict]:
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        num_workers=workers,
        sampler=sampler,
        shuffle=False,
        multiprocessing_context="fork" if workers else None,
        timeout=60 if workers else 0,
    )
    return list(loader)


def test_dataloader_two_workers_equals_zero(lerobot):
    ds = _frame_ds(lerobot, train=True, seed=3)
    ds[0]  # decode in the parent first: fork workers must still not deadlock
    b0 = _collect(ds, 0)
    b2 = _collect(ds, 2)
    assert len(b0) == len(b2) == int(np.ceil(len(ds) / 4))
    for x, y in zip(b0, b2):
        for k in ("image", "depth_m", "intrinsic", "actions_norm", "action_mask"):
            assert torch.equal(x[k], y[k]), k
        assert x["instruction"] == y["instruction"]


# ----------------------------------------------------------------------------------------------- mixture
@pytest.fixture(scope="module")
def mixture_parts(tmp_path_factory, lerobot):
    other = write_synthetic_dataset(
        tmp_path_factory.mktemp("data2") / "b", lengths=(8, 9), height=56, width=56, seed=5
    )
    parts = {
        "a": SpatialVLAFrameDataset(
            lerobot, dataset_key="a", horizon=T, intrinsic_feature="observation.intrinsic"
        ),
        "b": SpatialVLAFrameDataset(other, dataset_key="b", horizon=T, intrinsic=np.eye(3)),
    }
    return parts


def test_mixture_frequencies_match_weights(mixture_parts):
    weights = {"a": 1.0, "b": 3.0}
    mix = MixtureDataset(mixture_parts, weights, seed=0, samples_per_epoch=20000, block_size=1024)
    which = mix.locate_many(np.arange(20000))
    p_b = 0.75
    freq_b = which.mean()
    assert abs(freq_b - p_b) < 4 * np.sqrt(p_b * (1 - p_b) / 20000)  # 4 sigma binomial tolerance
    frames_b = np.array([mix.locate(i)[1] for i in range(4000) if mix.locate(i)[0] == 1])
    assert frames_b.min() >= 0 and frames_b.max() < len(mixture_parts["b"])
    assert len(np.unique(frames_b)) == len(mixture_parts["b"])  # every frame reachable
    s = mix[int(np.flatnonzero(which == 1)[0])]
    assert s["dataset_key"] == "b" and s["image"].shape == (56, 56, 3)


def test_mixture_weights_file_and_determinism(mixture_parts):
    w = load_mixture_weights(json.loads(MIXTURE_JSON.read_text()))  # the authors' pre-training mixture
    assert w["bridge_orig/1.0.0"] == 1.0 and len(w) > 10
    m1 = MixtureDataset(mixture_parts, {"a": 1, "b": 1}, seed=4)
    m2 = MixtureDataset(mixture_parts, {"a": 1, "b": 1}, seed=4)
    m3 = MixtureDataset(mixture_parts, {"a": 1, "b": 1}, seed=5)
    seq = [m1.locate(i) for i in range(200)]
    assert seq == [m2.locate(i) for i in range(200)]
    assert seq != [m3.locate(i) for i in range(200)]
    with pytest.raises(KeyError):
        MixtureDataset(mixture_parts, {"a": 1, "zzz": 1})


def test_samples_per_epoch_acts_on_a_single_dataset(mixture_parts):
    """``--samples_per_epoch`` with one dataset used to be ignored silently (the frames were returned)."""
    from types import SimpleNamespace

    from spatialvla.train.builders import build_train_dataset

    one = {"a": mixture_parts["a"]}
    args = SimpleNamespace(mixture=None, mixture_name=None, samples_per_epoch=None)
    assert build_train_dataset(one, args, seed=0) is mixture_parts["a"]
    mix = build_train_dataset(one, SimpleNamespace(**{**vars(args), "samples_per_epoch": 37}), seed=0)
    assert isinstance(mix, MixtureDataset) and len(mix) == 37
    assert {mix.locate(i)[0] for i in range(37)} == {0}  # dataset number 0, the only one


def test_mixture_resume_continues_order(mixture_parts):
    mix = MixtureDataset(mixture_parts, {"a": 2.0, "b": 1.0}, seed=9, samples_per_epoch=64)
    full = MixtureSampler(mix)
    full.set_epoch(1)
    order = list(full)
    assert order == list(range(64, 128))
    # Run 5 batches of 4, "crash", resume from the saved state.
    s = MixtureSampler(mix)
    s.set_epoch(1)
    it = iter(s)
    first = [next(it) for _ in range(20)]
    state = s.state_dict()
    assert state == {"epoch": 1, "consumed": 20}
    resumed = MixtureSampler(mix)
    resumed.load_state_dict(state)
    assert first + list(resumed) == order
    # DDP shards partition the stream.
    shards = [list(MixtureSampler(mix, rank=r, world_size=2)) for r in (0, 1)]
    assert sorted(shards[0] + shards[1]) == list(range(64)) and len(shards[0]) == len(
        MixtureSampler(mix, 0, 2)
    )
    # Same positions -> same samples in a DataLoader with 2 workers as with 0.
    sampler = MixtureSampler(mix)
    sampler.load_state_dict({"epoch": 0, "consumed": 40})
    b0 = _collect(mix, 0, sampler)
    b2 = _collect(mix, 2, sampler)
    assert [b["position"].tolist() for b in b0] == [b["position"].tolist() for b in b2]
    assert b0[0]["position"].tolist() == [40, 41, 42, 43]
    assert all(torch.equal(x["actions"], y["actions"]) for x, y in zip(b0, b2))
