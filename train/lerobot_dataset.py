"""LeRobot v3.0 dataset writer and reader on pyarrow / ``datasets`` features + PyAV.

The ``lerobot`` package is not a dependency; the layout follows ``LEROBOT_FORMAT.md``::

    ROOT/meta/info.json, meta/stats.json, meta/tasks.parquet,
    ROOT/meta/episodes/chunk-000/file-000.parquet
    ROOT/data/chunk-000/file-000.parquet                 (one row per frame, global index order)
    ROOT/videos/<video_key>/chunk-000/file-000.mp4       (episodes concatenated)

Frame ``k`` of episode ``e`` lives at ``from_timestamp + k / fps`` in its mp4; decoded frames are matched
by pts within ``PTS_TOL_S``. Frames are converted with ``frame.reformat(format="rgb24", threads=1)``
because swscale slice threads deadlock forked DataLoader workers; containers are opened per decode call
and closed again, so no decoder threads are ever inherited across ``fork``.

The writer keeps one data file and one mp4 per video key (no roll-over at 100 / 200 MB): it targets
the small and medium datasets this project creates. The reader handles any number of files.
"""

from __future__ import annotations

import collections
import fractions
import io
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
PTS_TOL_S = 1e-4
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
_NUMERIC_DTYPES = {"float32", "float64", "int64", "int32", "int16", "uint8", "uint16", "bool"}


def pick_video_codec() -> tuple[str, str]:
    """Return ``(encoder_name, codec_label)``: AV1 when PyAV's FFmpeg has an encoder, else H.264."""
    for encoder in ("libsvtav1", "libaom-av1"):
        if encoder in av.codecs_available:
            try:
                av.codec.Codec(encoder, "w")
                return encoder, "av1"
            except Exception:  # pragma: no cover - encoder listed but unusable
                continue
    return "libx264", "h264"


# ----------------------------------------------------------------------------------------------- stats
def array_stats(values: np.ndarray, reduce_axes: tuple[int, ...] = (0,)) -> dict[str, np.ndarray]:
    """LeRobot stats {min,max,mean,std,count,q01..q99} of ``values`` reduced over ``reduce_axes``.

    Args:
        values: (N, ...) numeric array (cast to float64 for the moments).
        reduce_axes: axes to reduce; the remaining axes keep their shape.
    """
    x = np.asarray(values, dtype=np.float64)
    out = {
        "min": x.min(axis=reduce_axes),
        "max": x.max(axis=reduce_axes),
        "mean": x.mean(axis=reduce_axes),
        "std": x.std(axis=reduce_axes),
        "count": np.array([x.shape[0]], dtype=np.int64),
    }
    qs = np.quantile(x, QUANTILES, axis=reduce_axes)
    for q, qv in zip(QUANTILES, qs):
        out[f"q{int(round(q * 100)):02d}"] = qv
    return out


def _feature_stats(name: str, ft: Mapping[str, Any], values: np.ndarray) -> dict[str, np.ndarray] | None:
    """Stats for one feature; videos/images in [0, 1] with shape (3,1,1); big 2-D features as scalars."""
    dtype = ft["dtype"]
    if dtype in ("video", "image"):
        # <= ~8 frames, every 2nd pixel: (n, 3) pixels in [0, 1]
        sub = values[:: max(1, len(values) // 8), ::2, ::2].reshape(-1, values.shape[-1])
        st = array_stats(sub.astype(np.float32) / 255.0)
        st = {k: (v.reshape(3, 1, 1) if k != "count" else np.array([len(values)])) for k, v in st.items()}
        return st
    if dtype not in _NUMERIC_DTYPES:
        return None
    x = values.reshape(len(values), -1) if values.ndim > 1 else values.reshape(-1, 1)
    if values.ndim > 2 and x.shape[1] > 64:  # e.g. depth maps: one scalar summary over <= 16 frames
        sub = x[:: max(1, len(x) // 16)]
        return array_stats(sub.reshape(-1, 1)) | {"count": np.array([len(values)])}
    st = array_stats(x)
    shape = tuple(ft["shape"])
    return {k: (v.reshape(shape) if k != "count" else v) for k, v in st.items()}


def _jsonable(d: Mapping[str, Any]) -> Any:
    if isinstance(d, Mapping):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, np.ndarray):
        return d.tolist()
    if isinstance(d, np.generic):
        return d.item()
    return d


def aggregate_stats(per_feature_values: Mapping[str, np.ndarray], features: Mapping[str, Any]) -> dict:
    """Dataset-level ``stats.json`` content computed over all frames."""
    out = {}
    for name, values in per_feature_values.items():
        st = _feature_stats(name, features[name], values)
        if st is not None:
            out[name] = st
    return out


# ---------------------------------------------------------------------------------------------- writer
def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres (0 / NaN = invalid) -> the stored depth format, uint16 millimetres (0 = invalid); raises if a
    depth exceeds 65.535 m."""
    if np.nanmax(depth_m, initial=0.0) > 65.535:
        raise ValueError("depth beyond 65.535 m cannot be stored as uint16 millimetres")
    return np.round(np.nan_to_num(depth_m, nan=0.0) * 1000.0).astype(np.uint16)


def encode_png(image: np.ndarray) -> bytes:
    """(H,W,3) uint8 -> PNG bytes (lossless)."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    """PNG (or any PIL-readable) bytes -> (H,W,3) uint8."""
    with Image.open(io.BytesIO(data)) as img:
        return np.asarray(img.convert("RGB"), dtype=np.uint8)


def _hf_feature(ft: Mapping[str, Any]):
    """datasets feature for a LeRobot feature spec (scalar / fixed-size list / Array2D)."""
    import datasets

    dtype, shape = ft["dtype"], list(ft["shape"])
    if dtype == "image":
        return datasets.Image()
    if dtype == "string":
        return datasets.Value("string")
    if len(shape) == 1 and shape[0] == 1:
        return datasets.Value(dtype)
    if len(shape) == 1:
        return datasets.List(datasets.Value(dtype), length=shape[0])
    if len(shape) == 2:
        return datasets.Array2D(tuple(shape), dtype)
    if len(shape) == 3:
        return datasets.Array3D(tuple(shape), dtype)
    raise ValueError(f"unsupported shape {shape}")


def _arrow_column(values: np.ndarray, ft: Mapping[str, Any], arrow_type: pa.DataType) -> pa.Array:
    """Arrow array of type ``arrow_type`` (from the datasets Features schema) for (N, *shape) ``values``."""
    shape = list(ft["shape"])
    if ft["dtype"] == "image":  # struct{bytes: PNG, path}
        png = pa.array(list(values), pa.binary())
        return pa.StructArray.from_arrays([png, pa.nulls(len(png), pa.string())], fields=list(arrow_type))
    if ft["dtype"] == "string":
        return pa.array([str(x) for x in np.asarray(values).reshape(-1)], pa.string())
    np_dtype = np.dtype(ft["dtype"]) if ft["dtype"] != "bool" else np.dtype(bool)
    v = np.ascontiguousarray(values, dtype=np_dtype)
    n = v.shape[0]
    if len(shape) == 1 and shape[0] == 1:
        return pa.array(v.reshape(n))
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), shape[0])
    # Array2D/3D: storage is nested variable-size lists.
    storage: pa.Array = pa.array(v.reshape(-1))
    dims = [n, *shape]
    for depth in range(len(dims) - 1, 0, -1):
        count = int(np.prod(dims[:depth]))
        offsets = np.arange(count + 1, dtype=np.int32) * dims[depth]
        storage = pa.ListArray.from_arrays(pa.array(offsets), storage)
    return pa.ExtensionArray.from_storage(arrow_type, storage)


def restore_normal_scheduling() -> int:
    """Put every thread of this process back on the normal (SCHED_OTHER) scheduler; returns how many moved.

    SVT-AV1, run as root, switches its worker threads *and the calling thread* to SCHED_FIFO priority 99:
    a collection job then starves every other process on a small machine (a concurrent training run on
    2 cores slowed ~10x). Called after each encode; a no-op where threads already run normally.
    """
    if not hasattr(os, "sched_setscheduler") or not os.path.isdir("/proc/self/task"):
        return 0
    moved = 0
    for tid in os.listdir("/proc/self/task"):
        try:
            if os.sched_getscheduler(int(tid)) != os.SCHED_OTHER:
                os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
                moved += 1
        except OSError:  # the thread ended meanwhile
            continue
    return moved


class _VideoEncoder:
    """One mp4 stream; episodes are appended with continuous pts (time base 1/fps)."""

    def __init__(self, path: Path, fps: int, height: int, width: int, encoder: str, crf: int) -> None:
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner otherwise
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(encoder, rate=fps)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = fractions.Fraction(1, fps)
        opts = {"crf": str(crf), "g": str(max(1, fps))}  # a key frame at least every second
        if encoder == "libsvtav1":
            opts["preset"] = "10"
        elif encoder == "libx264":
            opts["preset"] = "fast"
        self.stream.options = opts
        self.num_frames = 0
        self.num_bytes = 0

    def _mux(self, packets) -> None:
        for p in packets:
            self.num_bytes += p.size
            self.container.mux(p)

    def add(self, frames_rgb: np.ndarray) -> None:
        """Append (L, H, W, 3) uint8 frames."""
        for k, f in enumerate(frames_rgb):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            if k == 0:  # every episode starts on a key frame: episode decodes never reach back
                vf.pict_type = av.video.frame.PictureType.I
            vf.pts = self.num_frames
            self.num_frames += 1
            self._mux(self.stream.encode(vf))
        restore_normal_scheduling()

    def close(self) -> None:
        self._mux(self.stream.encode())
        self.container.close()


def _file_position(file_number: int, chunks_size: int) -> tuple[int, int]:
    """(chunk_index, file_index) of the ``file_number``-th file of a kind."""
    return divmod(file_number, chunks_size)


class LeRobotWriter:
    """Write a LeRobot v3.0 dataset.

    Args:
        root: output folder (created).
        fps: frames per second of every episode.
        features: {name: {"dtype", "shape", "names"?}}; dtype "video" features take (L, H, W, 3) uint8
            (encoded to mp4), dtype "image" (L, H, W, 3) uint8 (PNG in the parquet), numeric features
            (L, *shape); the five bookkeeping features are added automatically. Depth: dtype "uint16",
            shape [H, W], millimetres, 0 = invalid (stored losslessly as Array2D).
        robot_type: recorded in info.json.
        video_crf: encoder quality (lower = better).
        data_files_size_in_mb / video_files_size_in_mb: a new data parquet / mp4 starts at the next
            episode once the current one holds this much; files are numbered file-000.. within
            chunk-000.. (``chunks_size`` files per chunk). Video size counts muxed packets, which lag
            the encoder's lookahead by a few dozen frames.

    Dataset-level ``stats.json`` is exact for features of <= 64 values per frame (actions, state,
    intrinsics); images, videos and larger 2-D features (depth) use a frame subsample.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str = "unknown",
        video_crf: int = 30,
        data_files_size_in_mb: float = 100,
        video_files_size_in_mb: float = 200,
        chunks_size: int = CHUNKS_SIZE,
    ) -> None:
        import datasets

        self.root = Path(root)
        self.fps = int(fps)
        self.robot_type = robot_type
        self.encoder, self.codec = pick_video_codec()
        self.crf = video_crf
        self.data_mb, self.video_mb = float(data_files_size_in_mb), float(video_files_size_in_mb)
        self.chunks_size = int(chunks_size)
        self.features: dict[str, dict[str, Any]] = {}
        for name, ft in features.items():
            ft = dict(ft)
            ft["shape"] = list(ft["shape"])
            ft.setdefault("names", None)
            if ft["dtype"] == "video":
                h, w, c = ft["shape"]
                ft["info"] = {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": self.codec,
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": c,
                    "has_audio": False,
                }
            self.features[name] = ft
        for name, ft in DEFAULT_FEATURES.items():
            self.features.setdefault(name, dict(ft))
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self._data_names = [k for k, f in self.features.items() if f["dtype"] != "video"]
        self._schema = datasets.Features(
            {k: _hf_feature(self.features[k]) for k in self._data_names}
        ).arrow_schema
        self._columns: dict[str, list[np.ndarray]] = collections.defaultdict(list)  # current data file
        self._data_bytes = 0
        self._data_file = 0
        self._stats_values: dict[str, list[np.ndarray]] = collections.defaultdict(list)
        self._episodes: list[dict[str, Any]] = []
        self._tasks: dict[str, int] = {}
        self._encoders: dict[str, _VideoEncoder] = {}
        self._video_file: dict[str, int] = {}
        self._num_frames = 0
        self._finalized = False

    # ------------------------------------------------------------------ files
    def _flush_data(self) -> None:
        """Write the current data parquet (if it holds rows) and start the next one."""
        if not self._columns:
            return
        arrays = [
            _arrow_column(np.concatenate(self._columns[k]), self.features[k], self._schema.field(k).type)
            for k in self._data_names
        ]
        chunk, file = _file_position(self._data_file, self.chunks_size)
        path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_arrays(arrays, schema=self._schema), path)
        self._columns.clear()
        self._data_bytes = 0
        self._data_file += 1

    def _encoder(self, name: str) -> _VideoEncoder:
        """The open encoder of a video key, rolled over to a new mp4 past ``video_files_size_in_mb``."""
        enc = self._encoders.get(name)
        if enc is not None and enc.num_bytes >= self.video_mb * 1e6:
            enc.close()
            self._video_file[name] += 1
            enc = None
        if enc is None:
            self._video_file.setdefault(name, 0)
            chunk, file = _file_position(self._video_file[name], self.chunks_size)
            h, w, _ = self.features[name]["shape"]
            path = self.root / VIDEO_PATH.format(video_key=name, chunk_index=chunk, file_index=file)
            enc = self._encoders[name] = _VideoEncoder(path, self.fps, h, w, self.encoder, self.crf)
        return enc

    # ------------------------------------------------------------------ episodes
    def add_episode(self, frames: Mapping[str, np.ndarray], task: str) -> int:
        """Add one episode; ``frames[name]`` is (L, *shape). Returns the episode index."""
        if self._finalized:
            raise RuntimeError("writer already finalized")
        user_keys = [k for k in self.features if k not in DEFAULT_FEATURES]
        missing = set(user_keys) - set(frames)
        if missing:
            raise KeyError(f"episode lacks features {sorted(missing)}")
        lengths = {k: len(frames[k]) for k in user_keys}
        length = next(iter(lengths.values()))
        if any(v != length for v in lengths.values()) or length == 0:
            raise ValueError(f"inconsistent or empty episode lengths {lengths}")
        if self._data_bytes >= self.data_mb * 1e6:
            self._flush_data()
        ep = len(self._episodes)
        task_index = self._tasks.setdefault(task, len(self._tasks))
        data_chunk, data_file = _file_position(self._data_file, self.chunks_size)
        row: dict[str, Any] = {
            "episode_index": ep,
            "tasks": [task],
            "length": length,
            "data/chunk_index": data_chunk,
            "data/file_index": data_file,
            "dataset_from_index": self._num_frames,
            "dataset_to_index": self._num_frames + length,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
        }
        book = {
            "timestamp": np.arange(length, dtype=np.float32) / self.fps,
            "frame_index": np.arange(length, dtype=np.int64),
            "episode_index": np.full(length, ep, dtype=np.int64),
            "index": np.arange(self._num_frames, self._num_frames + length, dtype=np.int64),
            "task_index": np.full(length, task_index, dtype=np.int64),
        }
        for name, ft in self.features.items():
            values = book[name] if name in book else np.asarray(frames[name])
            if ft["shape"] == [1] and ft["dtype"] not in ("video", "image"):
                values = values.reshape(length)
            if ft["dtype"] in ("video", "image"):
                h, w, c = ft["shape"]
                if values.shape[1:] != (h, w, c) or values.dtype != np.uint8:
                    raise ValueError(
                        f"{name}: expected (L,{h},{w},{c}) uint8, got {values.shape} {values.dtype}"
                    )
            elif ft["shape"] != [1] and list(values.shape[1:]) != ft["shape"]:
                raise ValueError(f"{name}: expected (L, *{ft['shape']}), got {values.shape}")
            if ft["dtype"] == "video":
                enc = self._encoder(name)
                chunk, file = _file_position(self._video_file[name], self.chunks_size)
                row[f"videos/{name}/chunk_index"] = chunk
                row[f"videos/{name}/file_index"] = file
                row[f"videos/{name}/from_timestamp"] = enc.num_frames / self.fps
                enc.add(values)
                row[f"videos/{name}/to_timestamp"] = enc.num_frames / self.fps
            elif ft["dtype"] == "image":
                png = np.empty(length, dtype=object)
                png[:] = [encode_png(f) for f in values]
                self._columns[name].append(png)
                self._data_bytes += sum(len(b) for b in png)
            else:
                self._columns[name].append(values)
                self._data_bytes += values.nbytes
            big = ft["dtype"] in ("video", "image") or (
                len(ft["shape"]) > 1 and int(np.prod(ft["shape"])) > 64
            )
            self._stats_values[name].append(values[:: max(1, length // 8)] if big else values)
            st = _feature_stats(name, ft, values)
            if st is not None:
                for stat_name, v in st.items():
                    row[f"stats/{name}/{stat_name}"] = np.asarray(v, dtype=np.float64).reshape(-1).tolist()
        self._episodes.append(row)
        self._num_frames += length
        return ep

    def finalize(self) -> Path:
        """Write the remaining data, close the videos, write the metadata; returns the dataset root."""
        if self._finalized:
            return self.root
        self._finalized = True
        self._flush_data()
        for enc in self._encoders.values():
            enc.close()
        meta = self.root / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self._episodes), self.root / EPISODES_PATH)
        tasks = sorted(self._tasks.items(), key=lambda kv: kv[1])
        task_table = pa.table(
            {
                "task_index": pa.array([i for _, i in tasks], pa.int64()),
                "__index_level_0__": [t for t, _ in tasks],
            }
        )
        pq.write_table(task_table, meta / "tasks.parquet")

        stats = aggregate_stats({k: np.concatenate(v) for k, v in self._stats_values.items()}, self.features)
        for st in stats.values():  # subsampled features: count all frames
            st["count"] = np.array([self._num_frames])
        (meta / "stats.json").write_text(json.dumps(_jsonable(stats), indent=2))
        n_ep = len(self._episodes)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": n_ep,
            "total_frames": self._num_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_mb,
            "video_files_size_in_mb": self.video_mb,
            "fps": self.fps,
            "splits": {"train": f"0:{n_ep}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video_keys else None,
            "features": self.features,
        }
        (meta / "info.json").write_text(json.dumps(info, indent=2))
        return self.root


# ---------------------------------------------------------------------------------------------- reader
def _column_to_numpy(col: pa.ChunkedArray, shape: Sequence[int]) -> np.ndarray:
    """(N, *shape) numpy array from a scalar / fixed-size-list / Array2D(-storage) arrow column."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if isinstance(arr, pa.ExtensionArray):
        arr = arr.storage
    n = len(arr)
    while (
        pa.types.is_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
        or pa.types.is_large_list(arr.type)
    ):
        arr = arr.flatten()
    flat = arr.to_numpy(zero_copy_only=False)
    shape = list(shape)
    if shape == [1]:
        return flat.reshape(n)
    return flat.reshape(n, *shape)


def _is_numeric(ft: Mapping[str, Any]) -> bool:
    return ft["dtype"] in _NUMERIC_DTYPES


class LeRobotDataset:
    """Random-access reader of a LeRobot v3.0 dataset.

    Attributes:
        fps, features (info.json), info, episodes (list of dicts, one per episode), tasks (list[str] by
        task_index), stats (stats.json, numpy arrays), video_keys, num_frames, num_episodes.

    Columns are read from the parquet files and converted to numpy once, lazily per key (shared
    copy-on-write by fork workers).
    Videos are decoded episode-wise into a small LRU cache (``cache_episodes`` episodes per video key), so
    sequential access decodes each frame once; ``cache_episodes=0`` decodes single frames instead (seek to
    the preceding key frame, decode up to the target), which suits fully shuffled access to long episodes.
    """

    def __init__(self, root: str | os.PathLike, cache_episodes: int = 4, decode_threads: int = 1) -> None:
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not self.root.is_dir():
            raise FileNotFoundError(f"LeRobot dataset root {self.root} does not exist (or is not a folder)")
        if not info_path.is_file():
            raise FileNotFoundError(
                f"{self.root} is not a LeRobot v3.0 dataset: it has no meta/info.json (it holds: "
                f"{sorted(p.name for p in self.root.iterdir())[:20]})"
            )
        try:
            self.info: dict[str, Any] = json.loads(info_path.read_text())
        except ValueError as err:
            raise ValueError(f"corrupt {info_path}: {err}") from None
        self.fps = int(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        stats_path = self.root / "meta" / "stats.json"
        raw_stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
        self.stats = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in raw_stats.items()}
        tasks = pq.read_table(self.root / "meta" / "tasks.parquet").to_pydict()
        names = tasks.get("__index_level_0__") or tasks.get("task")
        self.tasks = [""] * len(tasks["task_index"])
        for t, i in zip(names, tasks["task_index"]):
            self.tasks[int(i)] = t
        ep_files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        ep_rows: list[dict[str, Any]] = []
        for f in ep_files:
            ep_rows.extend(pq.read_table(f).to_pylist())
        self.episodes = sorted(ep_rows, key=lambda r: int(r["episode_index"]))
        self.num_episodes = len(self.episodes)
        self._ep_from = np.array([int(e["dataset_from_index"]) for e in self.episodes], dtype=np.int64)
        self._ep_to = np.array([int(e["dataset_to_index"]) for e in self.episodes], dtype=np.int64)

        files = sorted({(int(e["data/chunk_index"]), int(e["data/file_index"])) for e in self.episodes})
        self._data_files = [
            self.root / self.info["data_path"].format(chunk_index=c, file_index=f) for c, f in files
        ]
        rows = [pq.ParquetFile(f).metadata.num_rows for f in self._data_files]
        self._file_starts = np.cumsum([0, *rows])[:-1].astype(np.int64)
        self.num_frames = int(sum(rows))
        self._columns: dict[str, np.ndarray] = {}
        order = self.column("index")
        if not np.array_equal(order, np.arange(self.num_frames)):
            raise ValueError("data parquet rows are not in global index order")
        self._frame_episode = self.column("episode_index").astype(np.int64)
        self.cache_episodes = cache_episodes
        self.decode_threads = decode_threads
        self._video_cache: collections.OrderedDict[tuple[str, int], np.ndarray] = collections.OrderedDict()

    def __len__(self) -> int:
        return self.num_frames

    # ------------------------------------------------------------------ numeric columns
    def _read_column(self, key: str) -> pa.ChunkedArray:
        chunks = []
        for f in self._data_files:
            chunks.extend(pq.read_table(f, columns=[key]).column(0).chunks)
        return pa.chunked_array(chunks)

    def _check_key(self, key: str, kinds: Sequence[str] | None = None, what: str = "feature") -> None:
        """``KeyError`` listing the features when ``key`` is not one (of dtype ``kinds``, when given)."""
        ft = self.features.get(key) if isinstance(key, str) else None
        if ft is not None and (kinds is None or ft["dtype"] in kinds):
            return
        if not isinstance(key, str):
            raise TypeError(f"{what} must be a feature name (str), got {type(key).__name__} {key!r}")
        candidates = [k for k, f in self.features.items() if kinds is None or f["dtype"] in kinds]
        if key not in self.features:
            raise KeyError(
                f"{what} {key!r} is not a feature of the dataset {self.root}; features: {candidates}"
            )
        if kinds is not None and self.features[key]["dtype"] not in kinds:
            raise ValueError(
                f"{what} {key!r} of {self.root} has dtype {self.features[key]['dtype']!r}, expected one of "
                f"{list(kinds)}; such features: {candidates}"
            )

    def locate(self, index: int) -> str:
        """``"data/chunk-000/file-000.parquet, episode 3, frame 17 (global index 123)"`` for messages."""
        index = int(index)
        file = self._data_files[int(np.searchsorted(self._file_starts, index, side="right")) - 1]
        e = self.episode_of(index)
        return (
            f"{file.relative_to(self.root)}, episode {e}, frame {index - self.episode_bounds(e)[0]} "
            f"(global index {index})"
        )

    def check_finite(self, key: str, values: np.ndarray | None = None) -> None:
        """Raise ``ValueError`` when a numeric feature holds NaN/inf, naming the dataset, file, episode,
        frame, feature and dimension of the first bad value and how many frames are affected."""
        v = self.column(key) if values is None else values
        v = np.asarray(v)
        if v.dtype.kind not in "fc":
            return
        flat = v.reshape(len(v), -1)
        finite = np.isfinite(flat)
        if finite.all():
            return
        bad_rows = ~finite.all(axis=1)
        first = int(np.argmax(bad_rows))
        dim = int(np.argmax(~finite[first]))
        names = self.features.get(key, {}).get("names")
        dim_text = f"dimension {dim}"
        if isinstance(names, (list, tuple)) and len(names) == flat.shape[1] and isinstance(names[dim], str):
            dim_text += f" ({names[dim]})"
        raise ValueError(
            f"feature {key!r} of the dataset {self.root} holds NaN/inf in {int(bad_rows.sum())} frame(s); the "
            f"first: {self.locate(first)}, {dim_text} = {flat[first, dim]}. Fix or drop those frames (nothing "
            "is computed from non-finite data)"
        )

    def _check_index(self, index: int) -> int:
        index = int(index)
        if not 0 <= index < self.num_frames:
            raise IndexError(f"frame index {index} out of range [0, {self.num_frames}) of {self.root}")
        return index

    def column(self, key: str) -> np.ndarray:
        """Whole column as (N, *shape) numpy (cached); image features: (N,) object array of PNG bytes."""
        if key not in self._columns and key not in self.features:
            columns = pq.read_schema(self._data_files[0]).names if self._data_files else []
            if key not in columns:
                self._check_key(key)
        if key not in self._columns:
            col = self._read_column(key)
            if key in self.features and self.features[key]["dtype"] == "image":
                values = col.combine_chunks().field("bytes").to_numpy(zero_copy_only=False)
            else:
                values = _column_to_numpy(col, self.features[key]["shape"] if key in self.features else [1])
            self._columns[key] = values
        return self._columns[key]

    def episode_bounds(self, episode_index: int) -> tuple[int, int]:
        """Global [from, to) frame indices of an episode."""
        if not 0 <= int(episode_index) < self.num_episodes:
            raise IndexError(f"episode {episode_index} out of range [0, {self.num_episodes}) of {self.root}")
        return int(self._ep_from[episode_index]), int(self._ep_to[episode_index])

    def episode_of(self, index: int) -> int:
        return int(self._frame_episode[index])

    def task_of(self, index: int) -> str:
        return self.tasks[int(self.column("task_index")[index])]

    # ------------------------------------------------------------------ video
    def _video_path(self, key: str, ep: Mapping[str, Any]) -> Path:
        return self.root / self.info["video_path"].format(
            video_key=key,
            chunk_index=int(ep[f"videos/{key}/chunk_index"]),
            file_index=int(ep[f"videos/{key}/file_index"]),
        )

    def decode_video(
        self, key: str, episode_index: int, start: int = 0, stop: int | None = None
    ) -> np.ndarray:
        """Decode frames [start, stop) of an episode as (n, H, W, 3) uint8 (no cache)."""
        ep = self.episodes[episode_index]
        length = int(ep["length"])
        stop = length if stop is None else min(stop, length)
        from_ts = float(ep[f"videos/{key}/from_timestamp"])
        h, w = self.features[key]["shape"][:2]
        out = np.empty((stop - start, h, w, 3), dtype=np.uint8)
        filled = np.zeros(stop - start, dtype=bool)
        with av.open(str(self._video_path(key, ep))) as container:
            stream = container.streams.video[0]
            stream.codec_context.thread_count = self.decode_threads
            target_ts = from_ts + start / self.fps
            container.seek(
                int(max(target_ts - PTS_TOL_S, 0.0) / stream.time_base), stream=stream, backward=True
            )
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                ts = float(frame.pts * stream.time_base)
                k = int(round((ts - from_ts) * self.fps))
                if abs(ts - (from_ts + k / self.fps)) > PTS_TOL_S or k < start:
                    continue
                if k >= stop:
                    break
                out[k - start] = frame.reformat(format="rgb24", threads=1).to_ndarray()
                filled[k - start] = True
        if not filled.all():
            missing = (np.flatnonzero(~filled) + start).tolist()
            raise RuntimeError(f"{key} episode {episode_index}: frames {missing[:8]} not found in the video")
        return out

    def episode_video(self, key: str, episode_index: int) -> np.ndarray:
        """All frames of an episode (L, H, W, 3) uint8, through the LRU cache."""
        ck = (key, episode_index)
        if ck in self._video_cache:
            self._video_cache.move_to_end(ck)
            return self._video_cache[ck]
        frames = self.decode_video(key, episode_index)
        frames.flags.writeable = False  # callers get views of the cache: copy before modifying
        self._video_cache[ck] = frames
        while len(self._video_cache) > self.cache_episodes * max(1, len(self.video_keys)):
            self._video_cache.popitem(last=False)
        return frames

    # ------------------------------------------------------------------ access
    def get_value(self, key: str, index: int) -> np.ndarray | str:
        """One feature of one frame (video frames (H,W,3) uint8)."""
        if key == "task":
            return self.task_of(index)
        self._check_key(key)
        index = self._check_index(index)
        if self.features[key]["dtype"] == "video":
            e = self.episode_of(index)
            k = index - self.episode_bounds(e)[0]
            if self.cache_episodes <= 0:
                return self.decode_video(key, e, k, k + 1)[0]
            return self.episode_video(key, e)[k]
        if self.features[key]["dtype"] == "image":
            return decode_png(self.column(key)[index])
        return self.column(key)[index]

    def get_frame(self, index: int, keys: Iterable[str] | None = None) -> dict[str, Any]:
        """All (or ``keys``) features of global frame ``index`` plus ``task`` (str)."""
        index = self._check_index(index)
        keys = list(self.features) if keys is None else list(keys)
        out: dict[str, Any] = {k: self.get_value(k, index) for k in keys}
        out["task"] = self.task_of(index)
        return out

    def chunk_indices(self, index: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Global indices ``index .. index+horizon-1`` clamped to the episode end, and the valid mask.

        Returns:
            indices (horizon,) int64: past the episode end the last frame is repeated.
            mask (horizon,) bool: False where the index was clamped (padding).
        """
        index = self._check_index(index)
        if isinstance(horizon, bool) or int(horizon) < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        _, stop = self.episode_bounds(self.episode_of(index))
        raw = index + np.arange(horizon, dtype=np.int64)
        mask = raw < stop
        return np.minimum(raw, stop - 1), mask

    def get_chunk(self, index: int, keys: Iterable[str], horizon: int) -> dict[str, np.ndarray]:
        """Features ``keys`` at frames ``index .. index+horizon-1`` of the same episode.

        Returns {key: (horizon, *shape)} padded by repeating the episode's last frame, plus
        ``"is_pad"`` (horizon,) bool, True on padded steps (LeRobot's ``<key>_is_pad``).
        """
        idx, mask = self.chunk_indices(index, horizon)
        out: dict[str, np.ndarray] = {}
        for k in keys:
            if self.features[k]["dtype"] == "video":
                e = self.episode_of(index)
                local = idx - self.episode_bounds(e)[0]
                if self.cache_episodes <= 0:
                    out[k] = self.decode_video(k, e, int(local[0]), int(local[-1]) + 1)[local - local[0]]
                else:
                    out[k] = self.episode_video(k, e)[local]
            elif self.features[k]["dtype"] == "image":
                out[k] = np.stack([decode_png(self.column(k)[i]) for i in idx])
            else:
                out[k] = self.column(k)[idx]
        out["is_pad"] = ~mask
        return out


# ---------------------------------------------------------------------------------------------- synthetic
def synthetic_episode(
    length: int, height: int, width: int, rng: np.random.Generator, K: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """One synthetic episode for tests and benchmarks (smooth images, so video codec error stays small).

    Returns {"observation.images.image": (L,H,W,3) uint8, "action": (L,7) float32 (xyz/rpy deltas and a
    0/1 gripper), "observation.state": (L,8) float32, "observation.depth": (L,H,W) uint16 mm of a tilted
    plane, "observation.intrinsic": (L,3,3) float32}.
    """
    if K is None:
        K = np.array([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1]], dtype=np.float32)
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    t = np.arange(length, dtype=np.float32)[:, None, None]
    phase = rng.uniform(0, 2 * np.pi, size=3)
    img = np.stack(
        [
            127 + 100 * np.sin(u / width * 2 * np.pi + phase[0] + 0.3 * t),
            127 + 100 * np.cos(v / height * 2 * np.pi + phase[1] + 0.2 * t),
            127 + 100 * np.sin((u + v) / (width + height) * 2 * np.pi + phase[2] - 0.25 * t),
        ],
        axis=-1,
    )
    images = np.clip(img, 0, 255).astype(np.uint8)
    # Depth of the plane n . X = d0 seen through K (metres -> uint16 mm), with an invalid corner.
    n = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    rays = np.einsum(
        "ij,hwj->hwi", np.linalg.inv(K.astype(np.float64)), np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1)
    )
    depth_m = 1.5 / (rays @ n)
    depth_mm = np.round(depth_m * 1000).astype(np.uint16)
    depth_mm[: height // 8, : width // 8] = 0
    xyz = np.cumsum(rng.normal(0, 0.01, size=(length, 3)), 0) + rng.normal(0, 0.005, size=(length, 3))
    rpy = rng.normal(0, 0.05, size=(length, 3))
    grip = (np.arange(length) >= rng.integers(1, max(2, length))).astype(np.float64)[:, None]
    action = np.concatenate([xyz, rpy, grip], 1).astype(np.float32)
    state = np.concatenate([np.cumsum(xyz, 0), rpy, grip, grip], 1).astype(np.float32)
    return {
        "observation.images.image": images,
        "action": action,
        "observation.state": state,
        "observation.depth": np.repeat(depth_mm[None], length, 0),
        "observation.intrinsic": np.repeat(K[None].astype(np.float32), length, 0),
    }


def write_synthetic_dataset(
    root: str | os.PathLike,
    lengths: Sequence[int] = (10, 14, 18),
    height: int = 64,
    width: int = 64,
    fps: int = 10,
    seed: int = 0,
    depth: bool = True,
) -> Path:
    """Write a small synthetic LeRobot v3.0 dataset (see ``synthetic_episode``); returns its root."""
    rng = np.random.default_rng(seed)
    features: dict[str, dict[str, Any]] = {
        "observation.images.image": {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
        },
        "action": {
            "dtype": "float32",
            "shape": [7],
            "names": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"],
        },
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
        "observation.intrinsic": {"dtype": "float32", "shape": [3, 3], "names": None},
    }
    if depth:
        features["observation.depth"] = {
            "dtype": "uint16",
            "shape": [height, width],
            "names": ["height", "width"],
        }
    writer = LeRobotWriter(root, fps, features, robot_type="synthetic")
    tasks = ["pick up the red block", "open the drawer", "push the button"]
    for e, length in enumerate(lengths):
        frames = synthetic_episode(int(length), height, width, rng)
        if not depth:
            frames.pop("observation.depth")
        writer.add_episode(frames, tasks[e % len(tasks)])
    return writer.finalize()
