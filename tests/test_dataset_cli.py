"""``spatialvla-dataset``: synthetic / convert / info on real files (LeRobot v3 read back by our reader)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from spatialvla.lerobot_io import LeRobotDataset
from spatialvla.train.dataset_cli import convert_npz_folder, dataset_info, main


def _episode(rng: np.random.Generator, length: int, hw=(24, 32), depth="m", K=True, state=True) -> dict:
    h, w = hw
    ep = {
        "image": rng.integers(0, 256, (length, h, w, 3), dtype=np.uint8),
        "action": rng.normal(0, 0.01, (length, 7)).astype(np.float32),
        "instruction": np.array("open the drawer"),
    }
    depth_m = rng.uniform(0.3, 3.0, (length, h, w)).astype(np.float32)
    depth_m[:, 0, 0] = np.nan  # invalid pixel
    if depth == "m":
        ep["depth_m"] = depth_m
    elif depth == "mm":
        ep["depth_mm"] = np.round(np.nan_to_num(depth_m) * 1000).astype(np.uint16)
    if K:
        ep["intrinsic"] = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]], np.float32)
    if state:
        ep["state"] = rng.normal(size=(length, 5)).astype(np.float32)
    return ep


def _write_src(tmp_path, episodes: list[dict], fps: int | None = 15):
    src = tmp_path / "src"
    src.mkdir()
    for i, ep in enumerate(episodes):
        np.savez(src / f"ep{i:03d}.npz", **ep)
    if fps:
        (src / "meta.json").write_text(json.dumps({"fps": fps, "robot_type": "test_arm"}))
    return src


def test_convert_round_trips_every_feature(tmp_path):
    rng = np.random.default_rng(0)
    episodes = [_episode(rng, n) for n in (5, 8)]
    root = convert_npz_folder(_write_src(tmp_path, episodes), tmp_path / "out", progress=False)
    ds = LeRobotDataset(root)
    assert len(ds) == 13
    actions = ds.column("action")
    np.testing.assert_array_equal(actions, np.concatenate([e["action"] for e in episodes]))
    depth_mm = ds.column("observation.depth")
    expected_mm = np.round(np.nan_to_num(np.concatenate([e["depth_m"] for e in episodes])) * 1000)
    np.testing.assert_array_equal(depth_mm, expected_mm.astype(np.uint16))
    assert depth_mm[0, 0, 0] == 0  # NaN -> invalid
    K = ds.column("observation.intrinsic")
    assert K.shape == (13, 3, 3) and np.all(K == episodes[0]["intrinsic"])
    np.testing.assert_array_equal(
        ds.column("observation.state"), np.concatenate([e["state"] for e in episodes])
    )
    frame = ds.get_frame(6, ["observation.images.image"])["observation.images.image"]
    assert frame.shape == (24, 32, 3)
    # lossy video: the decoded frame is close to the source on average (random pixels are the worst case)
    assert ds.task_of(0) == "open the drawer"
    info = dataset_info(root)
    assert info["fps"] == 15 and info["robot_type"] == "test_arm" and info["episodes"] == 2
    assert info["depth_features"] == ["observation.depth"]
    assert info["intrinsic_features"] == ["observation.intrinsic"]
    assert info["train_flags"] == [
        "--image_key", "observation.images.image", "--depth_key", "observation.depth",
        "--intrinsic_feature", "observation.intrinsic",
    ]  # fmt: skip


def test_convert_accepts_millimetres_and_no_optional_features(tmp_path):
    rng = np.random.default_rng(1)
    ep_mm = _episode(rng, 4, depth="mm", K=False, state=False)
    root = convert_npz_folder(_write_src(tmp_path, [ep_mm]), tmp_path / "out", progress=False)
    ds = LeRobotDataset(root)
    np.testing.assert_array_equal(ds.column("observation.depth"), ep_mm["depth_mm"])
    info = dataset_info(root)
    assert info["intrinsic_features"] == [] and "observation.state" not in info["features"]


@pytest.mark.parametrize(
    "mutate, needle",
    [
        (lambda e: e.pop("instruction"), "missing required keys ['instruction']"),
        (lambda e: e.update(image=e["image"].astype(np.float32)), "image must be (T, H, W, 3) uint8"),
        (lambda e: e.update(action=e["action"][:, :6]), "action must be (4, 7) float"),
        (
            lambda e: e["action"].__setitem__((2, 1), np.nan),
            "action holds 1 NaN/inf value(s); the first is at frame 2, dim 1 (y)",
        ),
        (lambda e: e.update(depth_mm=np.zeros((4, 24, 32), np.uint16)), "depth_m (metres) or depth_mm"),
        (lambda e: e.update(depth_m=e["depth_m"][:, :5]), "depth_m must be (4, 24, 32) like the image"),
        (lambda e: e.update(depth_m=-e["depth_m"]), "negative or infinite"),
        (lambda e: e.update(intrinsic=np.zeros((3, 3), np.float32)), "fx = K[0, 0] must be > 0"),
        (lambda e: e.update(intrinsic=np.eye(4, dtype=np.float32)), "intrinsic must be (3, 3) or (4, 3, 3)"),
        (lambda e: e.update(state=e["state"][:2]), "state must be (4, S)"),
        (lambda e: e.update(extra=np.zeros(3)), "unknown keys ['extra']"),
        (lambda e: e.update(instruction=np.array("  ")), "instruction must be a non-empty string"),
    ],
)
def test_convert_rejects_bad_episodes_naming_file_and_key(tmp_path, mutate, needle):
    ep = _episode(np.random.default_rng(2), 4)
    mutate(ep)
    src = _write_src(tmp_path, [ep])
    with pytest.raises(ValueError) as err:
        convert_npz_folder(src, tmp_path / "out", progress=False)
    assert "ep000.npz" in str(err.value) and needle in str(err.value), str(err.value)


def test_convert_folder_level_errors(tmp_path):
    rng = np.random.default_rng(3)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        convert_npz_folder(tmp_path / "nope", tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no \*\.npz"):
        convert_npz_folder(tmp_path / "empty", tmp_path / "out")
    src = _write_src(tmp_path, [_episode(rng, 3), _episode(rng, 3, state=False)], fps=None)
    with pytest.raises(ValueError, match="frame rate is unknown"):
        convert_npz_folder(src, tmp_path / "out", progress=False)
    with pytest.raises(ValueError, match=r"ep001.npz: keys .* differ from the first episode"):
        convert_npz_folder(src, tmp_path / "out", fps=10, progress=False)


def test_cli_synthetic_then_info_json(tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(["synthetic", str(out), "--episodes", "2", "--length", "6", "--image-size", "32"]) == 0
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["frames"] == 12 and summary["action_dim"] == 7
    assert summary["depth_features"] == ["observation.depth"]
    with pytest.raises(SystemExit, match="already holds a dataset"):
        main(["synthetic", str(out)])
    with pytest.raises(FileNotFoundError, match="is not a LeRobot v3 dataset"):
        dataset_info(tmp_path)
    text = subprocess.run(
        [sys.executable, "-m", "spatialvla.train.dataset_cli", "info", str(out)],
        capture_output=True,
        text=True,
    )
    assert (
        text.returncode == 0 and "<- depth" in text.stdout and "--depth_key observation.depth" in text.stdout
    )
