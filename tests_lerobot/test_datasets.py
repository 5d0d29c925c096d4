"""Dataset interoperability with LeRobot 0.6.1 itself (run inside an environment holding ``lerobot[dataset]``).

(a) A dataset written by LeRobot's own ``LeRobotDataset.create / add_frame / save_episode / finalize`` (RGB
video, native depth video, 7-D actions, state, two tasks): ``spatialvla-dataset info`` describes it, our
reader and the training samples read it (depth in metres within LeRobot's 12-bit quantisation), and frames,
actions and tasks equal what was written.
(b) Datasets this project writes (``spatialvla-dataset synthetic``; the writer call and features of
``spatialvla-collect``, whose simulator is not installed here): LeRobot's loader returns every value and
the instructions as strings; its ``merge``, ``delete_episodes`` and ``recompute_stats`` work on them, and
our reader reads their outputs.

Small on purpose (16-32 px, a few frames): these run in CI.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

lerobot = pytest.importorskip("lerobot")

from lerobot.datasets import dataset_tools  # noqa: E402
from lerobot.datasets.depth_utils import quantize_depth  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset as LeRobotsDataset  # noqa: E402
from lerobot.datasets.video_utils import decode_video_frames_pyav  # noqa: E402

from spatialvla.lerobot_io import LeRobotDataset, LeRobotWriter, synthetic_episode  # noqa: E402
from spatialvla.lerobot_io.layout import K_NAMES  # noqa: E402

RGB, DEPTH_NATIVE, DEPTH = "observation.images.image", "observation.images.depth", "observation.depth"
TASKS = ["pick up the red block", "open the drawer"]
logging.getLogger("lerobot").setLevel(logging.WARNING)


def _half_quantum_mm(depth_mm):
    """Half a code of LeRobot's default quantiser (12-bit log over 0.01..10 m, shift 3.5 m), millimetres."""
    return 500.0 * (np.asarray(depth_mm, np.float64) / 1000.0 + 3.5) * np.log(13.5 / 3.51) / 4095


def _load(root: Path) -> LeRobotsDataset:
    """LeRobot's loader on a local dataset (PyAV decoding: torchcodec needs a matching system FFmpeg)."""
    return LeRobotsDataset(f"local/{root.name}", root=root, video_backend="pyav")


def _items(ds: LeRobotsDataset) -> list[dict]:
    return [ds[i] for i in range(len(ds))]


def _info(root: Path) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "spatialvla.train.dataset_cli", "info", str(root), "--json"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    return json.loads(out.stdout)


# ------------------------------------------------------------------------------------ (a) LeRobot writes
@pytest.fixture(scope="module")
def native(tmp_path_factory):
    """A LeRobot-written dataset: the depth video listed first, 2 episodes of 6 frames at 32 x 32."""
    root = tmp_path_factory.mktemp("native") / "native"
    h = w = 32
    features = {
        DEPTH_NATIVE: {"dtype": "video", "shape": [h, w, 1], "names": ["height", "width", "channels"],
                       "info": {"is_depth_map": True}},
        RGB: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
    }  # fmt: skip
    ds = LeRobotsDataset.create("local/native", fps=10, features=features, root=root, use_videos=True)
    rng = np.random.default_rng(0)
    src = {k: [] for k in (RGB, DEPTH_NATIVE, "action", "observation.state", "task")}
    for e in range(2):
        ep = synthetic_episode(6, h, w, rng)  # smooth frames: the lossy RGB video stays close
        for k in range(6):
            depth_mm = rng.integers(200, 5001, size=(h, w)).astype(np.uint16)  # 0.2 - 5 m
            depth_mm[:4, :4] = 0  # invalid
            frame = {
                RGB: ep[RGB][k], DEPTH_NATIVE: depth_mm[..., None], "action": ep["action"][k],
                "observation.state": ep["observation.state"][k], "task": TASKS[e],
            }  # fmt: skip
            for key in src:
                src[key].append(frame[key])
            ds.add_frame(dict(frame))
        ds.save_episode()
    ds.finalize()
    src[DEPTH_NATIVE] = np.stack(src[DEPTH_NATIVE])[..., 0]
    return root, {k: (np.stack(v) if k != "task" else v) for k, v in src.items()}


def test_info_describes_a_lerobot_written_dataset(native):
    root, src = native
    info = _info(root)
    assert info["tasks"] == TASKS and info["episodes"] == 2 and info["frames"] == 12
    assert info["depth_features"] == [DEPTH_NATIVE] and info["image_features"] == [RGB]
    assert info["depth_videos"][DEPTH_NATIVE]["unit"] == "mm"
    assert info["train_flags"] == ["--image_key", RGB, "--depth_key", DEPTH_NATIVE]


def test_our_reader_reads_what_lerobot_wrote(native):
    root, src = native
    ds = LeRobotDataset(root)
    assert ds.tasks == TASKS and [ds.task_of(i) for i in range(12)] == src["task"]
    np.testing.assert_array_equal(ds.column("action"), src["action"])
    np.testing.assert_array_equal(ds.column("observation.state"), src["observation.state"])
    assert ds.camera_keys == [RGB] and ds.depth_keys == [DEPTH_NATIVE]
    theirs = _items(_load(root))
    n_exact = 0
    for i in range(12):
        rgb = ds.get_value(RGB, i)
        # the same decoded frame as LeRobot's loader (float CHW in [0, 1]), and close to the source
        lr_rgb = np.rint(theirs[i][RGB].numpy().transpose(1, 2, 0) * 255).astype(np.uint8)
        np.testing.assert_array_equal(rgb, lr_rgb)
        assert np.abs(rgb.astype(np.int16) - src[RGB][i]).mean() < 6.0
        # depth: the stored 12-bit codes exactly as LeRobot's decoder gives them, dequantised to metres
        e = ds.episode_of(i)
        codes = ds.decode_video(DEPTH_NATIVE, e)[i - ds.episode_bounds(e)[0]]
        p = root / "videos" / DEPTH_NATIVE / "chunk-000/file-000.mp4"
        ts = (
            float(ds.episodes[e][f"videos/{DEPTH_NATIVE}/from_timestamp"])
            + (i - ds.episode_bounds(e)[0]) / 10
        )
        np.testing.assert_array_equal(
            codes, decode_video_frames_pyav(p, [ts], 1e-4, is_depth=True)[0, 0].numpy()
        )
        got_mm = ds.depth_m(DEPTH_NATIVE, i).astype(np.float64) * 1000
        valid = src[DEPTH_NATIVE][i] > 0
        np.testing.assert_array_equal(got_mm > 0, valid)  # invalid stays invalid (0)
        # against the source: within half a code wherever the video holds LeRobot's quantisation of it.
        # LeRobot's x265 "lossless=1" with B-frames is not bit-exact: a few pixels per frame differ from its own
        # quantiser's codes (our writer turns B-frames off and is exact, tests/test_lerobot_dataset.py).
        exact = codes == quantize_depth(src[DEPTH_NATIVE][i], video_backend=None)
        n_exact += int(exact.sum())
        ok = valid & exact
        assert np.all(
            np.abs(got_mm - src[DEPTH_NATIVE][i])[ok] <= _half_quantum_mm(src[DEPTH_NATIVE][i][ok]) + 5e-3
        )
        # LeRobot itself: millimetres rounded, and depth_min (10 mm) where the pixel was invalid
        lr_mm = theirs[i][DEPTH_NATIVE].numpy()[0]
        assert np.all(np.abs(lr_mm[valid] - got_mm[valid]) <= 0.5 + 1e-3) and np.all(lr_mm[~valid] == 10.0)
        assert theirs[i]["task"] == src["task"][i]
    assert n_exact >= 0.9 * src[DEPTH_NATIVE].size  # the frames line up (a shifted frame matches ~0 %)


def test_training_samples_read_lerobots_native_depth(native):
    from spatialvla.train.data import SpatialVLAFrameDataset

    root, src = native
    K = np.array([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]], np.float32)
    frames = SpatialVLAFrameDataset(root, depth_key=DEPTH_NATIVE, intrinsic=K, horizon=4)
    assert frames.image_key == RGB  # the depth video is listed first, never the camera
    for i in (0, 5, 7):
        s = frames[i]
        assert s["instruction"] == src["task"][i] and s["image"].shape == (32, 32, 3)
        np.testing.assert_array_equal(s["actions"][0], src["action"][i])
        d_mm, ref = s["depth_m"].astype(np.float64) * 1000, src[DEPTH_NATIVE][i]
        np.testing.assert_array_equal(d_mm > 0, ref > 0)
        assert np.all(np.abs(d_mm - ref)[ref > 0] <= _half_quantum_mm(ref[ref > 0]) + 5e-3)


# ------------------------------------------------------------------------------------ (b) we write
def _synthetic(root: Path, seed: int) -> Path:
    subprocess.run(
        [sys.executable, "-m", "spatialvla.train.dataset_cli", "synthetic", str(root), "--episodes", "2",
         "--length", "5", "--image-size", "16", "--seed", str(seed)],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    return root


def _collect_layout(root: Path) -> Path:
    """What ``spatialvla-collect`` writes (its features and writer call; MetaWorld frames replaced by
    synthetic ones, 4-D robot state), 2 episodes at 16 px."""
    from spatialvla.sim.collect import dataset_features

    rng = np.random.default_rng(4)
    writer = LeRobotWriter(root, fps=80, features=dataset_features(16), robot_type="sawyer_metaworld")
    for e, task in enumerate(["Reach a goal position", "Press a button from the top"]):
        ep = synthetic_episode(4 + e, 16, 16, rng)
        ep["observation.state"] = rng.normal(size=(4 + e, 4)).astype(np.float32)
        writer.add_episode(ep, task)
    return writer.finalize()


@pytest.fixture(scope="module")
def ours(tmp_path_factory):
    base = tmp_path_factory.mktemp("ours")
    return _synthetic(base / "syn_a", 0), _synthetic(base / "syn_b", 1), _collect_layout(base / "collect")


def _assert_lerobot_reads_ours(root: Path) -> None:
    """Every frame of LeRobot's loader equals our reader: values, frames, depth (LeRobot: mm, 10 mm where
    invalid), K (flat row-major) and the instruction as a string."""
    mine, theirs = LeRobotDataset(root), _items(_load(root))
    assert len(theirs) == len(mine)
    for i, item in enumerate(theirs):
        assert isinstance(item["task"], str) and item["task"] == mine.task_of(i)
        for key in ("action", "observation.state", "timestamp", "frame_index", "episode_index", "index"):
            np.testing.assert_array_equal(item[key].numpy(), np.asarray(mine.get_value(key, i)))
        np.testing.assert_array_equal(
            item["observation.intrinsic"].numpy(), mine.get_value("observation.intrinsic", i).reshape(9)
        )
        np.testing.assert_array_equal(
            np.rint(item[RGB].numpy().transpose(1, 2, 0) * 255).astype(np.uint8), mine.get_value(RGB, i)
        )
        lr_mm, my_mm = item[DEPTH].numpy()[0], mine.depth_m(DEPTH, i) * 1000.0
        valid = my_mm > 0
        assert np.all(np.abs(lr_mm[valid] - my_mm[valid]) <= 0.5 + 1e-3) and np.all(lr_mm[~valid] == 10.0)


@pytest.mark.parametrize("which", [0, 2], ids=["synthetic", "collect"])
def test_lerobot_loads_what_we_write(ours, which):
    root = ours[which]
    ds = _load(root)
    assert ds.meta.depth_keys == [DEPTH] and ds.meta.features["observation.intrinsic"]["names"] == K_NAMES
    assert list(ds.meta.tasks.index) == LeRobotDataset(root).tasks
    _assert_lerobot_reads_ours(root)


def test_lerobots_merge_of_two_of_our_datasets(ours, tmp_path):
    a, b, _ = ours
    merged = dataset_tools.merge_datasets(
        [_load(a), _load(b)], output_repo_id="local/merged", output_dir=tmp_path / "merged"
    )
    assert merged.meta.total_episodes == 4 and sorted(merged.meta.tasks.index) == sorted(
        LeRobotDataset(a).tasks
    )
    _assert_lerobot_reads_ours(tmp_path / "merged")
    got, parts = LeRobotDataset(tmp_path / "merged"), [LeRobotDataset(a), LeRobotDataset(b)]
    np.testing.assert_array_equal(got.column("action"), np.concatenate([p.column("action") for p in parts]))
    assert [got.task_of(i) for i in range(len(got))] == [p.task_of(i) for p in parts for i in range(len(p))]
    pairs = [(part, j) for part in parts for j in range(len(part))]
    for i, (part, j) in enumerate(pairs):
        np.testing.assert_array_equal(
            got.depth_m(DEPTH, i), part.depth_m(DEPTH, j)
        )  # copied, not re-quantised
        np.testing.assert_array_equal(
            got.column("observation.intrinsic")[i], part.column("observation.intrinsic")[j]
        )


def test_lerobots_delete_episodes_and_recompute_stats_on_our_dataset(ours, tmp_path):
    a, _, _ = ours
    src = LeRobotDataset(a)
    kept = dataset_tools.delete_episodes(_load(a), [0], output_dir=tmp_path / "kept", repo_id="local/kept")
    assert kept.meta.total_episodes == 1 and list(kept.meta.tasks.index) == [src.tasks[1]]
    _assert_lerobot_reads_ours(tmp_path / "kept")
    mine = LeRobotDataset(tmp_path / "kept")
    lo, hi = src.episode_bounds(1)
    np.testing.assert_array_equal(mine.column("action"), src.column("action")[lo:hi])
    assert mine.tasks == [src.tasks[1]] and mine.task_of(0) == src.tasks[1]
    for i in range(hi - lo):
        np.testing.assert_allclose(mine.depth_m(DEPTH, i), src.depth_m(DEPTH, lo + i), atol=1.5e-3)
    for skip in (True, False):
        ds = dataset_tools.recompute_stats(_load(a), skip_image_video=skip)
        stats = ds.meta.stats
        np.testing.assert_allclose(
            stats["action"]["mean"], src.column("action").mean(0), rtol=1e-5, atol=1e-7
        )
        assert np.asarray(stats[DEPTH]["mean"]).size == 1
    again = LeRobotDataset(a)  # still ours to read after LeRobot rewrote its stats
    np.testing.assert_array_equal(again.column("action"), src.column("action"))


def test_pretrain_takes_lerobots_depth_video_as_depth_key(native, tmp_path):
    """``python -m spatialvla.train.pretrain --depth_key <LeRobot depth video>``: a tiny run on the LeRobot-written
    dataset (no K feature there: the camera comes from an intrinsics table)."""
    from spatialvla.train import pretrain

    root, _ = native
    table = tmp_path / "intrinsics.json"
    table.write_text(
        json.dumps(
            {"default": {"intrinsic": [[30, 0, 16], [0, 30, 16], [0, 0, 1]], "height": 32, "width": 32}}
        )
    )
    argv = ["--tiny", "--dataset", f"native={root}", "--depth_key", DEPTH_NATIVE, "--intrinsics_json", str(table),
            "--output_dir", str(tmp_path / "run"), "--max_steps", "2", "--per_device_train_batch_size", "2",
            "--use_cpu", "--report_to", "none", "--save_strategy", "no", "--logging_steps", "1"]  # fmt: skip
    assert pretrain.main(argv) == 0
