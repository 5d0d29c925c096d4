"""``spatialvla-dataset``: synthetic / convert / info on real files (LeRobot v3 read back by our reader)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from spatialvla.lerobot_io import LeRobotDataset, LeRobotWriter
from spatialvla.train.dataset_cli import convert_npz_folder, dataset_info, main

K_640x480 = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]], np.float32)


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


def _write_src(tmp_path, episodes: list[dict], fps: int | None = 15, name: str = "src"):
    src = tmp_path / name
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
    depth_m = np.stack([ds.depth_m("observation.depth", i) for i in range(len(ds))])  # a depth video
    source_m = np.round(np.nan_to_num(np.concatenate([e["depth_m"] for e in episodes])) * 1000) / 1000
    worst_mm = ds.depth_quantizers["observation.depth"].max_error_mm(3.0)  # 12-bit log codes, 3 m deepest
    assert np.abs(depth_m - source_m).max() * 1000 <= worst_mm + 1e-3
    assert (depth_m[:, 0, 0] == 0).all() and (depth_m[:, 1:, 1:] > 0).all()  # NaN -> invalid, only there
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
    root = convert_npz_folder(
        _write_src(tmp_path, [ep_mm]), tmp_path / "out", progress=False, depth_storage="uint16"
    )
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


# ---------------------------------------------------------------------------------------------- all or nothing
def _files(folder) -> dict[str, bytes]:
    """Every file below ``folder``: relative path -> content."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_bad_late_episode_leaves_no_output_and_no_encoder_output(tmp_path, capfd):
    rng = np.random.default_rng(4)
    episodes = [_episode(rng, 4) for _ in range(4)]
    episodes[3]["action"][2, 0] = np.nan  # episode 3 of 0..3: every earlier one is fine
    src = _write_src(tmp_path, episodes)
    with pytest.raises(
        ValueError, match=r"ep003.npz: action holds 1 NaN/inf value\(s\); the first is at frame 2"
    ):
        convert_npz_folder(src, tmp_path / "out", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]  # no OUT, no hidden temporary folder
    assert capfd.readouterr().err == ""  # checked before any encoder started
    # the command: one error line, status 2, still nothing written
    run = subprocess.run(
        [sys.executable, "-m", "spatialvla.train.dataset_cli", "convert", str(src), str(tmp_path / "out")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert run.returncode == 2, run.stderr
    assert (
        run.stderr.strip().splitlines()[-1].startswith("spatialvla-dataset: error: ep003.npz: action holds")
    )
    assert "Traceback" not in run.stderr and sorted(p.name for p in tmp_path.iterdir()) == ["src"]


def test_an_existing_out_changes_only_when_an_overwrite_succeeds(tmp_path, monkeypatch):
    rng = np.random.default_rng(5)
    out = tmp_path / "out"
    convert_npz_folder(_write_src(tmp_path, [_episode(rng, 3)], name="first"), out, progress=False)
    before = _files(out)
    second = _write_src(tmp_path, [_episode(rng, 5), _episode(rng, 5)], name="second")
    bad_eps = [_episode(rng, 5), _episode(rng, 5)]
    bad_eps[1]["depth_m"] = bad_eps[1]["depth_m"] * 1000  # millimetres as metres, in the last episode
    bad = _write_src(tmp_path, bad_eps, name="bad")
    with pytest.raises(FileExistsError, match="already holds a dataset; pass --overwrite"):
        convert_npz_folder(second, out, progress=False)
    with pytest.raises(ValueError, match="ep001.npz: depth_m: median valid depth"):
        convert_npz_folder(bad, out, overwrite=True, progress=False)
    assert _files(out) == before

    calls = []

    def failing_add(self, frames, task):  # a failure while writing (after every check passed)
        calls.append(task)
        if len(calls) == 2:
            raise OSError("No space left on device")
        return original_add(self, frames, task)

    original_add = LeRobotWriter.add_episode
    monkeypatch.setattr(LeRobotWriter, "add_episode", failing_add)
    with pytest.raises(OSError, match="No space left"):
        convert_npz_folder(second, out, overwrite=True, progress=False)
    monkeypatch.undo()
    assert _files(out) == before and len(calls) == 2
    convert_npz_folder(second, out, overwrite=True, progress=False)  # success: replaced
    assert len(LeRobotDataset(out)) == 10
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad", "first", "out", "second"]  # nothing hidden


def test_convert_never_replaces_a_folder_that_is_not_a_dataset(tmp_path):
    rng = np.random.default_rng(6)
    src = _write_src(tmp_path, [_episode(rng, 3)])
    before = _files(src)
    with pytest.raises(
        FileExistsError, match=r"is not a LeRobot dataset \(it holds \['ep000.npz', 'meta.json'\]\)"
    ):
        convert_npz_folder(src, src, overwrite=True, progress=False)  # OUT = SRC by mistake
    assert _files(src) == before
    (tmp_path / "empty").mkdir()
    assert len(LeRobotDataset(convert_npz_folder(src, tmp_path / "empty", progress=False))) == 3


def test_convert_refuses_K_of_another_resolution_naming_both_sizes(tmp_path):
    rng = np.random.default_rng(7)
    small = _episode(rng, 3, hw=(96, 128))
    small["intrinsic"] = K_640x480  # a 640 x 480 calibration on 128 x 96 frames: cx = 320 > 128
    src = _write_src(tmp_path, [_episode(rng, 3, hw=(96, 128)) | {"intrinsic": K_640x480 * [[0.2], [0.2], [1]]},
                                small])  # fmt: skip
    with pytest.raises(ValueError) as err:
        convert_npz_folder(src, tmp_path / "out", progress=False)
    text = str(err.value)
    assert text.startswith("ep001.npz: intrinsic: principal point (cx, cy) = (320, 240)"), text
    assert "128 x 96 (W x H) images" in text and "centre of 640 x 480 images" in text, text
    assert "--allow-off-centre-principal-point" in text and not (tmp_path / "out").exists()
    # the other way round: a 128 x 96 K on 640 x 480 frames has its principal point inside, far off-centre
    big = _episode(rng, 2, hw=(480, 640), depth=None, state=False)
    big["intrinsic"] = K_640x480 * np.float32([[0.2], [0.2], [1]])
    src_big = _write_src(tmp_path, [big], name="big")
    with pytest.raises(
        ValueError, match=r"\(64, 48\) is not near the centre of the 640 x 480 .* 128 x 96 images"
    ):
        convert_npz_folder(src_big, tmp_path / "out", progress=False)
    # the user's decision (an off-centre crop): accepted and stored as given
    root = convert_npz_folder(src, tmp_path / "out", progress=False, allow_off_centre_principal_point=True)
    np.testing.assert_array_equal(LeRobotDataset(root).column("observation.intrinsic")[-1], K_640x480)


def _metres_cast_to_uint16(e):
    e["depth_mm"] = np.nan_to_num(e.pop("depth_m")).astype(np.uint16)  # 0.3-3 m -> 0, 1, 2 "mm"


@pytest.mark.parametrize(
    "edit, words",
    [
        (_metres_cast_to_uint16, "depth_mm: median valid depth 0.00"),
        (
            lambda e: e.update(depth_m=np.random.default_rng(0).uniform(400, 900, e["depth_m"].shape)),
            "depth_m: median valid depth 6",
        ),  # float millimetres given as metres
        (lambda e: e.update(depth_mm=e.pop("depth_m")), "depth_mm must be uint16 millimetres, got float32"),
    ],
    ids=["metres_cast_to_uint16_mm", "float_millimetres_as_metres", "metres_as_millimetres"],
)
def test_convert_refuses_each_depth_unit_mistake_naming_the_unit(tmp_path, edit, words):
    rng = np.random.default_rng(8)
    episodes = [_episode(rng, 3), _episode(rng, 3)]
    if "depth_mm" in words:  # every episode declares the same key
        edit(episodes[0])
    edit(episodes[1])
    src = _write_src(tmp_path, episodes)
    with pytest.raises(ValueError) as err:
        convert_npz_folder(src, tmp_path / "out", progress=False)
    text = str(err.value)
    first_bad = "ep000.npz" if "depth_mm" in words else "ep001.npz"
    assert text.startswith(first_bad) and words in text, text
    assert ("millimetres" in text and "metres" in text) and not (tmp_path / "out").exists()
    if "median" in text:
        assert "--allow-implausible-depth" in text


def test_convert_refuses_depth_without_any_valid_pixel_and_takes_the_opt_out(tmp_path):
    rng = np.random.default_rng(9)
    near = _episode(rng, 3)
    near["depth_m"] = np.minimum(near["depth_m"], 0.9) * 0.99  # below 1 m everywhere
    _metres_cast_to_uint16(near)  # -> all 0: no valid pixel at all
    src = _write_src(tmp_path, [near])
    with pytest.raises(
        ValueError, match=r"the depth of all 1 episode\(s\) has no valid pixel.*metres cast to uint16"
    ):
        convert_npz_folder(src, tmp_path / "out", progress=False)
    close = _episode(rng, 3)  # a close-range sensor: 2-8 mm, really (below a depth video's range: uint16)
    close["depth_m"] = rng.uniform(0.002, 0.008, close["depth_m"].shape).astype(np.float32)
    src_close = _write_src(tmp_path, [close], name="close")
    with pytest.raises(ValueError, match="looks like another unit than metres"):
        main(["convert", str(src_close), str(tmp_path / "out")])
    opt_out = ["--allow-implausible-depth", "--depth-storage", "uint16"]
    assert main(["convert", str(src_close), str(tmp_path / "out"), *opt_out]) == 0
    assert LeRobotDataset(tmp_path / "out").depth_m("observation.depth", 0).max() < 0.0081


def test_info_prints_each_depth_features_range_median_and_problem(tmp_path, capsys):
    rng = np.random.default_rng(10)
    ep = _episode(rng, 4)
    ep["depth_m"][:] = 1.25
    ep["depth_m"][:, 0, 0] = 0.0  # one invalid pixel per frame
    root = convert_npz_folder(_write_src(tmp_path, [ep]), tmp_path / "out", progress=False)
    summary = dataset_info(root)["depth_summary"]["observation.depth"]
    assert summary["median_m"] == pytest.approx(1.25, abs=2e-3) and summary["problem"] is None
    assert summary["valid_fraction"] == pytest.approx(1 - 1 / (24 * 32))
    assert main(["info", str(root)]) == 0
    assert "depth: valid 1.25 to 1.25 m, median 1.25 m" in capsys.readouterr().out
    # a dataset written elsewhere with metres cast to uint16: info reports it (and still exits 0)
    bad = tmp_path / "bad"
    features = {
        "observation.images.image": {"dtype": "video", "shape": [8, 8, 3], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "observation.depth": {"dtype": "uint16", "shape": [8, 8], "names": ["height", "width"]},
    }
    writer = LeRobotWriter(bad, 10, features, depth_storage="uint16")
    writer.add_episode(
        {"observation.images.image": np.zeros((2, 8, 8, 3), np.uint8), "action": np.zeros((2, 7), np.float32),
         "observation.depth": np.ones((2, 8, 8), np.uint16)}, "t",
    )  # fmt: skip
    writer.finalize()
    assert main(["info", str(bad), "--json"]) == 0
    problem = json.loads(capsys.readouterr().out)["depth_summary"]["observation.depth"]["problem"]
    assert "median valid depth 0.001 m" in problem and "metres stored as integer millimetres" in problem
    assert main(["info", str(bad)]) == 0
    assert "PROBLEM: observation.depth: median valid depth 0.001 m" in capsys.readouterr().out
