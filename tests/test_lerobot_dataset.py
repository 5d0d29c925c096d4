"""LeRobot v3.0 writer/reader: bit-exact round trip, codec error bound, independent-writer layout."""

from __future__ import annotations

import fractions
import io
import json
from pathlib import Path

import av
import datasets
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from spatialvla.lerobot_io import (
    LeRobotDataset,
    LeRobotWriter,
    synthetic_episode,
    write_synthetic_dataset,
)

LENGTHS = (10, 14, 18)
IMG = "observation.images.image"

# Mean absolute pixel error bound (0-255 scale) for the lossy video round trip. LEROBOT_FORMAT.md measured
# 2.75/255 for AV1 at 224x224 on real images; our smooth synthetic frames at 64x64 measure ~1.5. A bound of
# 6 leaves > 2x margin for encoder versions while still failing on any frame/channel mix-up (a frame
# shifted by one step errs by ~16 here).
MAX_MEAN_ABS_ERR = 6.0


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    rng = np.random.default_rng(123)
    root = tmp_path_factory.mktemp("ours") / "ds"
    features = {
        IMG: {"dtype": "video", "shape": [64, 64, 3]},
        "action": {"dtype": "float32", "shape": [7]},
        "observation.depth": {"dtype": "uint16", "shape": [64, 64]},
        "observation.intrinsic": {"dtype": "float32", "shape": [3, 3]},
        "observation.images.wrist": {"dtype": "image", "shape": [24, 32, 3]},
    }
    # the older, lossless layout (uint16 (H, W) depth and (3, 3) K columns): still written on request, still read
    writer = LeRobotWriter(
        root,
        fps=10,
        features=features,
        robot_type="test_bot",
        depth_storage="uint16",
        intrinsic_storage="matrix",
    )
    episodes = []
    for e, length in enumerate(LENGTHS):
        fr = synthetic_episode(length, 64, 64, rng)
        fr.pop("observation.state")
        fr["action"] = rng.normal(size=(length, 7)).astype(np.float32)  # arbitrary float32 bits
        fr["observation.depth"] = rng.integers(0, 65535, size=(length, 64, 64), dtype=np.uint16)
        fr["observation.images.wrist"] = rng.integers(0, 256, size=(length, 24, 32, 3), dtype=np.uint8)
        episodes.append(fr)
        writer.add_episode(fr, f"task {e % 2}")
    writer.finalize()
    return root, episodes


def test_metadata(written):
    root, _ = written
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["total_episodes"] == 3 and info["total_frames"] == sum(LENGTHS) and info["total_tasks"] == 2
    assert info["splits"] == {"train": "0:3"} and info["robot_type"] == "test_bot"
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert k in info["features"]
    vinfo = info["features"][IMG]["info"]
    with av.open(str(root / "videos" / IMG / "chunk-000/file-000.mp4")) as c:
        decoder = c.streams.video[0].codec_context.name
        assert c.streams.video[0].codec_context.pix_fmt == "yuv420p"
    with av.open(str(root / "videos" / IMG / "chunk-000/file-000.mp4")) as c:
        st = c.streams.video[0]
        key_ts = {
            round(float(p.pts * st.time_base), 4) for p in c.demux(st) if p.is_keyframe and p.pts is not None
        }
    assert {0.0, 1.0, 2.4} <= key_ts  # every episode starts on a key frame
    assert vinfo["video.codec"] in ("av1", "h264")
    assert (vinfo["video.codec"] == "av1") == (decoder in ("libdav1d", "av1", "libaom-av1"))
    ds = LeRobotDataset(root)
    assert ds.tasks == ["task 0", "task 1"]
    assert [e["length"] for e in ds.episodes] == list(LENGTHS)
    assert ds.episodes[1]["dataset_from_index"] == 10 and ds.episodes[1]["dataset_to_index"] == 24
    assert ds.episodes[2][f"videos/{IMG}/from_timestamp"] == pytest.approx(2.4)


def test_parquet_schema(written):
    root, _ = written
    schema = pq.read_schema(root / "data/chunk-000/file-000.parquet")
    assert b"huggingface" in schema.metadata
    assert pa.types.is_fixed_size_list(schema.field("action").type)
    feats = datasets.Features.from_arrow_schema(schema)
    assert isinstance(feats["observation.intrinsic"], datasets.Array2D)
    assert isinstance(feats["observation.images.wrist"], datasets.Image)
    assert feats["observation.depth"].dtype == "uint16" and feats["observation.depth"].shape == (64, 64)
    assert IMG not in schema.names
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").column_names
    assert "stats/action/q99" in eps and f"videos/{IMG}/to_timestamp" in eps
    # LeRobot's layout: the task string is the pandas index (LeRobot looks tasks up in it)
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "task"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    frame = pd.read_parquet(root / "meta/tasks.parquet")
    assert frame.index.name == "task" and list(frame.index) == ["task 0", "task 1"]
    assert frame.loc["task 1", "task_index"] == 1 and list(frame.columns) == ["task_index"]


def test_roundtrip_bit_exact_and_video_error(written):
    root, episodes = written
    ds = LeRobotDataset(root)
    for key in ("action", "observation.depth", "observation.intrinsic"):
        ref = np.concatenate([e[key] for e in episodes])
        got = ds.column(key)
        assert got.dtype == ref.dtype and np.array_equal(got, ref), key
    wrist = np.stack([ds.get_value("observation.images.wrist", i) for i in range(len(ds))])
    np.testing.assert_array_equal(wrist, np.concatenate([e["observation.images.wrist"] for e in episodes]))
    chunk = ds.get_chunk(8, ["observation.images.wrist"], 3)["observation.images.wrist"]
    np.testing.assert_array_equal(chunk, episodes[0]["observation.images.wrist"][[8, 9, 9]])
    frame = ds.get_frame(12)
    assert frame["task"] == "task 1" and int(frame["frame_index"]) == 2
    assert np.array_equal(frame["observation.depth"], episodes[1]["observation.depth"][2])
    ref = np.concatenate([e[IMG] for e in episodes]).astype(np.int16)
    decoded = np.stack([ds.get_frame(i, [IMG])[IMG] for i in range(len(ds))]).astype(np.int16)
    err = np.abs(decoded - ref).mean(axis=(1, 2, 3))
    assert err.max() < MAX_MEAN_ABS_ERR, err
    # A wrong frame (off by one) would be far outside the bound: the check is discriminative.
    assert np.abs(decoded[1:10] - ref[0:9]).mean() > 2 * MAX_MEAN_ABS_ERR


def test_random_access_equals_sequential(written):
    root, _ = written
    ds = LeRobotDataset(root, cache_episodes=1)
    whole = ds.decode_video(IMG, 2)
    for k in (17, 0, 9):
        assert np.array_equal(ds.decode_video(IMG, 2, k, k + 1)[0], whole[k])
    frame_mode = LeRobotDataset(root, cache_episodes=0)  # single-frame seeks, no cache
    chunk = frame_mode.get_chunk(38, [IMG], 4)[IMG]
    np.testing.assert_array_equal(chunk, whole[[14, 15, 16, 17]])
    np.testing.assert_array_equal(frame_mode.get_chunk(40, [IMG], 4)[IMG], whole[[16, 17, 17, 17]])
    rng = np.random.default_rng(0)
    for i in rng.permutation(len(ds))[:12]:
        assert np.array_equal(frame_mode.get_value(IMG, int(i)), ds.get_value(IMG, int(i)))
        e = ds.episode_of(int(i))
        k = int(i) - ds.episode_bounds(e)[0]
        assert np.array_equal(ds.get_value(IMG, int(i)), ds.decode_video(IMG, e)[k])


def test_stats_json_matches_numpy(written):
    root, episodes = written
    stats = json.loads((root / "meta/stats.json").read_text())
    a = np.concatenate([e["action"] for e in episodes]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], a.mean(0), rtol=1e-9)
    np.testing.assert_allclose(stats["action"]["q99"], np.quantile(a, 0.99, axis=0), rtol=1e-9)
    assert np.asarray(stats[IMG]["mean"]).shape == (3, 1, 1)
    assert 0.0 <= np.min(stats[IMG]["min"]) and np.max(stats[IMG]["max"]) <= 1.0


def test_get_chunk_pads_past_episode_end(written):
    root, episodes = written
    ds = LeRobotDataset(root)
    last = LENGTHS[0] - 1  # final frame of episode 0
    chunk = ds.get_chunk(last - 1, ["action", IMG], horizon=4)
    assert chunk["is_pad"].tolist() == [False, False, True, True]
    np.testing.assert_array_equal(chunk["action"][:2], episodes[0]["action"][-2:])
    np.testing.assert_array_equal(chunk["action"][2:], np.repeat(episodes[0]["action"][-1:], 2, 0))
    assert chunk[IMG].shape == (4, 64, 64, 3)


# ------------------------------------------------------------------------- independent writer (no ours)
def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _independent_dataset(root: Path, lengths=(6, 9, 7), fps=15, hw=(48, 64)):
    """Lay out a v3.0 dataset by hand: H.264 video with a 1/90000 s time base, two data files."""
    rng = np.random.default_rng(7)
    h, w = hw
    feats = datasets.Features(
        {
            "action": datasets.List(datasets.Value("float32"), length=7),
            "observation.intrinsic": datasets.Array2D((3, 3), "float32"),
            "observation.images.top": datasets.Image(),
            "timestamp": datasets.Value("float32"),
            "frame_index": datasets.Value("int64"),
            "episode_index": datasets.Value("int64"),
            "index": datasets.Value("int64"),
            "task_index": datasets.Value("int64"),
        }
    )
    video = root / "videos/cam/chunk-000/file-000.mp4"
    video.parent.mkdir(parents=True)
    container = av.open(str(video), "w")
    stream = container.add_stream("libx264", rate=fps)
    stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
    stream.time_base = stream.codec_context.time_base = fractions.Fraction(1, 90000)
    frames, actions, rows, episodes = [], [], [], []
    gidx, t0 = 0, 0.0
    for e, n in enumerate(lengths):
        file_index = 0 if e < 2 else 1
        for k in range(n):
            img = np.zeros((h, w, 3), np.uint8)
            img[..., 0] = 20 + 10 * k
            img[..., 1] = 40 * e + 30
            img[: h // 2, : w // 2, 2] = 200
            vf = av.VideoFrame.from_ndarray(img, format="rgb24")
            vf.pts = int(round((t0 + k / fps) * 90000))
            for p in stream.encode(vf):
                container.mux(p)
            a = rng.normal(size=7).astype(np.float32)
            frames.append(img)
            actions.append(a)
            rows.append(
                {
                    "file": file_index,
                    "action": a,
                    "observation.intrinsic": np.eye(3, dtype=np.float32) * (e + 1),
                    "observation.images.top": {"bytes": _png(img[::2, ::2]), "path": None},
                    "timestamp": np.float32(k / fps),
                    "frame_index": k,
                    "episode_index": e,
                    "index": gidx + k,
                    "task_index": e % 2,
                }
            )
        episodes.append(
            {
                "episode_index": e,
                "tasks": [["stack cups", "wipe table"][e % 2]],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": file_index,
                "dataset_from_index": gidx,
                "dataset_to_index": gidx + n,
                "videos/cam/chunk_index": 0,
                "videos/cam/file_index": 0,
                "videos/cam/from_timestamp": t0,
                "videos/cam/to_timestamp": t0 + n / fps,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
        )
        gidx += n
        t0 += n / fps
    for p in stream.encode():
        container.mux(p)
    container.close()
    for f in (0, 1):
        sel = [{k: v for k, v in r.items() if k != "file"} for r in rows if r["file"] == f]
        table = datasets.Dataset.from_list(sel, features=feats).data.table
        path = root / f"data/chunk-000/file-{f:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(episodes), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(
        pa.table({"task_index": [0, 1], "__index_level_0__": ["stack cups", "wipe table"]}),
        root / "meta/tasks.parquet",
    )
    scalar = {"dtype": "int64", "shape": [1], "names": None}
    info = {
        "codebase_version": "v3.0",
        "robot_type": "hand",
        "total_episodes": len(lengths),
        "total_frames": gidx,
        "total_tasks": 2,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            "cam": {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": {"video.codec": "h264", "video.pix_fmt": "yuv420p", "video.fps": fps},
            },
            "action": {"dtype": "float32", "shape": [7], "names": None},
            "observation.intrinsic": {"dtype": "float32", "shape": [3, 3], "names": None},
            "observation.images.top": {"dtype": "image", "shape": [h // 2, w // 2, 3], "names": None},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": scalar,
            "episode_index": scalar,
            "index": scalar,
            "task_index": scalar,
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/stats.json").write_text(json.dumps({"action": {"mean": [0.0] * 7}}))
    return np.stack(frames), np.stack(actions)


def test_reads_independently_written_dataset(tmp_path):
    root = tmp_path / "hand"
    frames, actions = _independent_dataset(root)
    ds = LeRobotDataset(root)
    assert len(ds) == 22 and ds.num_episodes == 3 and ds.fps == 15
    np.testing.assert_array_equal(ds.column("action"), actions)
    assert ds.column("observation.intrinsic")[20][0, 0] == 3.0
    assert ds.get_frame(6)["task"] == "wipe table"
    decoded = np.stack([ds.get_value("cam", i) for i in range(len(ds))]).astype(np.int16)
    err = np.abs(decoded - frames.astype(np.int16)).mean(axis=(1, 2, 3))
    assert err.max() < MAX_MEAN_ABS_ERR, err
    top = np.stack([ds.get_value("observation.images.top", i) for i in range(len(ds))])
    np.testing.assert_array_equal(top, frames[:, ::2, ::2])  # PNG: lossless
    chunk = ds.get_chunk(20, ["action"], 4)
    assert chunk["is_pad"].tolist() == [False, False, True, True]


def test_file_rollover(tmp_path):
    rng = np.random.default_rng(3)
    features = {IMG: {"dtype": "video", "shape": [64, 64, 3]}, "action": {"dtype": "float32", "shape": [7]}}
    w = LeRobotWriter(
        tmp_path / "roll", 10, features, data_files_size_in_mb=1e-4, video_files_size_in_mb=1e-4
    )
    eps = [synthetic_episode(n, 64, 64, rng) for n in (40, 41, 42)]  # > the encoder's lookahead
    for e in eps:
        w.add_episode({IMG: e[IMG], "action": e["action"]}, "t")
    root = w.finalize()
    assert sorted(p.name for p in (root / "data/chunk-000").iterdir()) == [
        f"file-00{i}.parquet" for i in range(3)
    ]
    # Video size counts muxed packets, which lag the encoder's lookahead: at least one roll-over here.
    n_videos = len(list((root / "videos" / IMG / "chunk-000").iterdir()))
    ds = LeRobotDataset(root)
    vfiles = [int(e[f"videos/{IMG}/file_index"]) for e in ds.episodes]
    assert n_videos >= 2 and vfiles == sorted(vfiles) and vfiles[-1] == n_videos - 1
    for prev, e in zip(ds.episodes, ds.episodes[1:]):
        new_file = e[f"videos/{IMG}/file_index"] != prev[f"videos/{IMG}/file_index"]
        expect = 0.0 if new_file else prev[f"videos/{IMG}/to_timestamp"]
        assert e[f"videos/{IMG}/from_timestamp"] == pytest.approx(expect)
    np.testing.assert_array_equal(ds.column("action"), np.concatenate([e["action"] for e in eps]))
    decoded = np.stack([ds.get_value(IMG, i) for i in range(len(ds))]).astype(np.int16)
    ref = np.concatenate([e[IMG] for e in eps]).astype(np.int16)
    assert np.abs(decoded - ref).mean(axis=(1, 2, 3)).max() < MAX_MEAN_ABS_ERR


def test_writer_rejects_bad_shapes(tmp_path):
    w = LeRobotWriter(tmp_path / "bad", 10, {"action": {"dtype": "float32", "shape": [7]}})
    with pytest.raises(ValueError):
        w.add_episode({"action": np.zeros((5, 6), np.float32)}, "t")
    with pytest.raises(KeyError):
        w.add_episode({}, "t")


def test_synthetic_helper(tmp_path):
    root = write_synthetic_dataset(tmp_path / "syn", lengths=(5, 7), height=32, width=48)
    ds = LeRobotDataset(root)
    assert len(ds) == 12 and ds.get_frame(11)[IMG].shape == (32, 48, 3)
    assert ds.depth_keys == ["observation.depth"] and ds.camera_keys == [IMG]
    depth = ds.get_value("observation.depth", 11)
    assert depth.dtype == np.float32 and depth.shape == (32, 48) and depth[0, 0] == 0 and depth.max() > 1.0
    legacy = LeRobotDataset(write_synthetic_dataset(tmp_path / "old", lengths=(3,), depth_storage="uint16"))
    assert legacy.column("observation.depth").dtype == np.uint16 and legacy.depth_keys == []


def test_frame_conversion_without_threads_argument_gives_the_same_frames(written, monkeypatch):
    """PyAV < 17 takes no ``reformat(threads=)``: the guarded call converts to the same RGB frames."""
    from spatialvla.lerobot_io import video

    root, _ = written
    assert video.REFORMAT_TAKES_THREADS == (int(av.__version__.split(".")[0]) >= 17)
    with_threads = LeRobotDataset(root, cache_episodes=0).decode_video(IMG, 1)
    monkeypatch.setattr(video, "REFORMAT_TAKES_THREADS", False)
    without = LeRobotDataset(root, cache_episodes=0).decode_video(IMG, 1)
    assert with_threads.shape == (LENGTHS[1], 64, 64, 3)
    np.testing.assert_array_equal(without, with_threads)


def test_dataset_io_and_the_simulator_do_not_import_the_training_stack():
    """``spatialvla.lerobot_io`` (the [data] extra) and ``spatialvla.sim`` work without [train]."""
    import subprocess
    import sys

    from spatialvla.extras import missing_modules

    modules = ["spatialvla.lerobot_io"]
    if not missing_modules("sim"):  # the simulator's writers where [sim] is installed
        modules += ["spatialvla.sim.collect", "spatialvla.sim.video"]
    code = (
        f"import sys, {', '.join(modules)}; "
        "print(sorted(m for m in ('spatialvla.train', 'peft', 'accelerate') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# ------------------------------------------------------------------------- LeRobot's layout (the default)
DEPTH = "observation.depth"


def _half_quantum_mm(depth_mm: np.ndarray) -> np.ndarray:
    """Half a code of LeRobot 0.6's default depth quantiser (12-bit log over 0.01..10 m, shift 3.5 m) in mm:
    code = 4095 ln((d + 3.5) / 3.51) / ln(13.5 / 3.51), so a code spans (d + 3.5) ln(13.5 / 3.51) / 4095 m."""
    return 500.0 * (np.asarray(depth_mm, np.float64) / 1000.0 + 3.5) * np.log(13.5 / 3.51) / 4095


def _depth_ds(root: Path, depth_mm: np.ndarray, first: str | None = None) -> LeRobotDataset:
    """Write (L, H, W) uint16 mm as the default depth feature (and a black camera), read it back."""
    length, h, w = depth_mm.shape
    features = {
        IMG: {"dtype": "video", "shape": [h, w, 3]},
        "action": {"dtype": "float32", "shape": [7]},
        DEPTH: {"dtype": "uint16", "shape": [h, w]},
    }
    if first:  # the depth feature listed first
        features = {first: features.pop(first), **features}
    writer = LeRobotWriter(root, 10, features)
    writer.add_episode(
        {
            IMG: np.zeros((length, h, w, 3), np.uint8),
            "action": np.zeros((length, 7), np.float32),
            DEPTH: depth_mm,
        },
        "measure depth",
    )
    return LeRobotDataset(writer.finalize())


def test_default_layout_is_what_lerobots_tools_handle(tmp_path):
    """No 2-D parquet column (LeRobot 0.6.1's merge / delete_episodes / recompute_stats break on them): depth is
    a LeRobot depth video, K a flat row-major (9,) feature that reads back as (3, 3)."""
    root = write_synthetic_dataset(tmp_path / "syn", lengths=(4, 6), height=16, width=24)
    schema = pq.read_schema(root / "data/chunk-000/file-000.parquet")
    for field in schema:
        t = field.type
        flat = pa.types.is_fixed_size_list(t) and not pa.types.is_nested(t.value_type)
        assert flat or not pa.types.is_nested(t), (field.name, t)
    assert DEPTH not in schema.names
    info = json.loads((root / "meta/info.json").read_text())["features"]
    d = info[DEPTH]
    assert d["dtype"] == "video" and d["shape"] == [16, 24, 1]
    assert d["info"]["is_depth_map"] is True and d["info"]["depth_unit"] == "mm"
    assert d["info"]["video.pix_fmt"] == "gray12le" and d["info"]["video.extra_options"] == {
        "x265-params": "lossless=1:bframes=0:open-gop=0"
    }
    assert (d["info"]["video.depth_min"], d["info"]["video.depth_max"], d["info"]["video.shift"]) == (
        0.01,
        10.0,
        3.5,
    )
    with av.open(str(root / "videos" / DEPTH / "chunk-000/file-000.mp4")) as c:
        assert (
            c.streams.video[0].codec_context.name == "hevc" and c.streams.video[0].format.name == "gray12le"
        )
    assert info["observation.intrinsic"]["shape"] == [9]
    assert info["observation.intrinsic"]["names"] == [
        "k00",
        "k01",
        "k02",
        "k10",
        "k11",
        "k12",
        "k20",
        "k21",
        "k22",
    ]
    ds = LeRobotDataset(root)
    K = np.array([[0.9 * 24, 0, 12], [0, 0.9 * 24, 8], [0, 0, 1]], np.float32)  # synthetic_episode's K
    assert ds.column("observation.intrinsic").shape == (10, 3, 3)
    np.testing.assert_array_equal(ds.column("observation.intrinsic"), np.broadcast_to(K, (10, 3, 3)))
    flat = pq.read_table(root / "data/chunk-000/file-000.parquet").column("observation.intrinsic").to_pylist()
    np.testing.assert_array_equal(flat[0], K.reshape(-1))  # row-major on disk
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.asarray(stats[DEPTH]["mean"]).shape == (1, 1, 1) and 1000 < stats[DEPTH]["mean"][0][0][0] < 2000


def test_depth_video_round_trip_is_within_the_quantisation(tmp_path):
    """Every millimetre from 0.2 to 5 m through the depth video: within half a 12-bit log code of the uint16
    source (measured: max 1.39 mm, mean 0.50 mm), invalid (0) pixels stay exactly 0, the video is lossless."""
    from spatialvla.lerobot_io.depth import DepthQuantizer

    mm = np.arange(200, 5001, dtype=np.uint16)
    img = np.zeros(40 * 128, np.uint16)
    img[: mm.size] = mm  # the rest: invalid
    frames = np.stack([img.reshape(40, 128), np.roll(img, 7).reshape(40, 128)])
    ds = _depth_ds(tmp_path / "q", frames)
    for k in range(2):
        got_mm = ds.depth_m(DEPTH, k).astype(np.float64) * 1000.0
        assert ds.get_value(DEPTH, k).dtype == np.float32
        src = frames[k].astype(np.float64)
        np.testing.assert_array_equal(got_mm == 0, src == 0)
        err = np.abs(got_mm - src)[src > 0]
        assert np.all(err <= _half_quantum_mm(src[src > 0]) + 5e-3)  # + float32 rounding (~1e-3 mm at 10 m)
        assert err.max() < 1.4 and err.mean() < 0.6
    # the codes in the video are exactly the quantiser's (x265 lossless): the only loss is the quantisation
    codes = ds.decode_video(DEPTH, 0)
    assert codes.dtype == np.uint16 and codes.shape == (2, 40, 128)
    np.testing.assert_array_equal(codes, DepthQuantizer().quantize_mm(frames))
    chunk = ds.get_chunk(1, [DEPTH], 3)
    assert chunk["is_pad"].tolist() == [False, True, True] and chunk[DEPTH].dtype == np.float32
    np.testing.assert_array_equal(chunk[DEPTH][1], ds.depth_m(DEPTH, 1))
    single = LeRobotDataset(ds.root, cache_episodes=0)
    np.testing.assert_array_equal(single.depth_m(DEPTH, 1), ds.depth_m(DEPTH, 1))


def test_depth_video_refuses_depth_it_would_clip(tmp_path):
    ok = np.full((1, 8, 8), 1500, np.uint16)
    for bad_mm, where in ((10_001, "10001"), (4, "4..4")):
        frames = ok.copy()
        frames[0, 3, 3] = bad_mm
        with pytest.raises(ValueError, match=rf"{where} mm\) lie outside the depth video's range.*uint16"):
            _depth_ds(tmp_path / f"bad{bad_mm}", frames)
    with pytest.raises(ValueError, match="uint16 millimetres"):
        _depth_ds(tmp_path / "float", ok.astype(np.float32))
    with pytest.raises(ValueError, match="depth_storage must be one of"):
        LeRobotWriter(tmp_path / "x", 10, {}, depth_storage="png")


def test_lerobot_task_layout_written_by_pandas_and_the_older_one_both_read(tmp_path):
    """``meta/tasks.parquet`` as LeRobot writes it (``DataFrame(index=Index(tasks, name="task")).to_parquet``)
    and the older ``__index_level_0__`` column: the reader and ``spatialvla-dataset info`` take both, and ours
    is the same frame to pandas as LeRobot's."""
    from spatialvla.lerobot_io.layout import read_tasks, write_tasks
    from spatialvla.train.dataset_cli import dataset_info

    root = tmp_path / "hand"
    _independent_dataset(root)  # the older layout
    assert LeRobotDataset(root).tasks == ["stack cups", "wipe table"]
    assert dataset_info(root)["tasks"] == ["stack cups", "wipe table"]
    tasks = ["wipe table", "stack cups"]
    pd.DataFrame({"task_index": range(2)}, index=pd.Index(tasks, name="task")).to_parquet(
        root / "meta/tasks.parquet"
    )
    assert LeRobotDataset(root).tasks == tasks and dataset_info(root)["tasks"] == tasks
    assert LeRobotDataset(root).get_frame(6)["task"] == "stack cups"  # task_index 1
    write_tasks(tmp_path / "ours.parquet", tasks)
    pd.testing.assert_frame_equal(
        pd.read_parquet(tmp_path / "ours.parquet"), pd.read_parquet(root / "meta/tasks.parquet")
    )
    assert read_tasks(tmp_path / "ours.parquet") == tasks
    pq.write_table(pa.table({"task_index": [0, 2]}), tmp_path / "broken.parquet")
    with pytest.raises(ValueError, match="no task strings"):
        read_tasks(tmp_path / "broken.parquet")


def test_info_describes_both_layouts(written, tmp_path):
    from spatialvla.train.dataset_cli import dataset_info, format_info

    old = dataset_info(written[0])
    assert old["tasks"] == ["task 0", "task 1"] and old["depth_features"] == [DEPTH]
    assert old["depth_videos"] == {} and old["intrinsic_features"] == ["observation.intrinsic"]
    new = dataset_info(write_synthetic_dataset(tmp_path / "syn", lengths=(3,), height=16, width=16))
    assert new["depth_features"] == [DEPTH] and new["intrinsic_features"] == ["observation.intrinsic"]
    assert new["image_features"] == [IMG] and new["depth_videos"][DEPTH]["unit"] == "mm"
    assert new["depth_videos"][DEPTH]["max_error_mm_at_5m"] == pytest.approx(
        _half_quantum_mm(5000.0), abs=1e-3
    )
    assert new["train_flags"] == [
        "--image_key", IMG, "--depth_key", DEPTH, "--intrinsic_feature", "observation.intrinsic",
    ]  # fmt: skip
    assert "LeRobot depth video: 12-bit log codes" in format_info(new)


def test_single_frame_reads_of_a_b_frame_depth_video_equal_whole_episodes(tmp_path, monkeypatch):
    """LeRobot's own depth videos use x265 B-frames with open GOPs: a seek can land on the next GOP's key
    frame, from which the frames before it cannot be decoded; the reader then decodes from the episode start."""
    from spatialvla.lerobot_io import video

    monkeypatch.setattr(video, "DEPTH_X265_PARAMS", "lossless=1")  # LeRobot 0.6.1's x265-params
    rng = np.random.default_rng(2)
    frames = rng.integers(300, 4000, size=(24, 16, 16), dtype=np.uint16)
    ds = _depth_ds(tmp_path / "b", frames)
    with av.open(str(ds.root / "videos" / DEPTH / "chunk-000/file-000.mp4")) as c:
        packets = [p for p in c.demux(c.streams.video[0]) if p.pts is not None]
    assert any(p.pts != p.dts for p in packets)  # frames are reordered: B-frames
    single = LeRobotDataset(ds.root, cache_episodes=0)
    for i in range(len(ds)):
        np.testing.assert_array_equal(single.depth_m(DEPTH, i), ds.depth_m(DEPTH, i))


def test_writer_keeps_no_episode_frames_alive(tmp_path):
    """What the writer holds for its statistics after ``add_episode`` shares no memory with the episode's
    frames (a strided view would keep every frame of every episode until ``finalize``: a 920-demo,
    two-camera collection grew past 10 GB that way)."""
    rng = np.random.default_rng(0)
    writer = LeRobotWriter(
        tmp_path / "ds",
        fps=10,
        features={IMG: {"dtype": "video", "shape": [32, 32, 3]}, "action": {"dtype": "float32", "shape": [7]},
                  "observation.depth": {"dtype": "uint16", "shape": [32, 32]}},
        depth_storage="uint16",
    )  # fmt: skip
    fr = synthetic_episode(24, 32, 32, rng)
    fr.pop("observation.state")
    fr["observation.depth"] = rng.integers(200, 4000, size=(24, 32, 32), dtype=np.uint16)
    writer.add_episode(fr, "task")
    for key in (IMG, "observation.depth"):
        held = writer._stats_values[key]
        assert held and not any(np.shares_memory(h, fr[key]) for h in held)
    writer.finalize()
