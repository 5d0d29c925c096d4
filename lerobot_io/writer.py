"""``LeRobotWriter``: episodes -> a LeRobot v3.0 dataset (parquet + mp4 + meta)."""

from __future__ import annotations

import collections
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .depth import DepthQuantizer, depth_video_feature, is_depth_video
from .images import encode_png
from .layout import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    EPISODES_PATH,
    K_NAMES,
    TASKS_PATH,
    VIDEO_PATH,
    arrow_column,
    file_position,
    hf_feature,
    write_tasks,
)
from .stats import aggregate_stats, feature_stats, jsonable
from .video import VideoEncoder, depth_video_encoder, pick_video_codec

DEPTH_STORAGE = ("video", "uint16")
INTRINSIC_STORAGE = ("flat", "matrix")


class LeRobotWriter:
    """Write a LeRobot v3.0 dataset.

    Args:
        root: output folder (created).
        fps: frames per second of every episode.
        features: {name: {"dtype", "shape", "names"?}}; dtype "video" features take (L, H, W, 3) uint8
            (encoded to mp4), dtype "image" (L, H, W, 3) uint8 (PNG in the parquet), numeric features
            (L, *shape); the five bookkeeping features are added automatically. Depth: dtype "uint16",
            shape [H, W], millimetres, 0 = invalid, stored as ``depth_storage`` says; or a LeRobot depth
            video spec (``depth.depth_video_feature``) fed the same (L, H, W) uint16 millimetres.
            Intrinsics: a float32 [3, 3] feature, stored as ``intrinsic_storage`` says.
        robot_type: recorded in info.json.
        depth_storage: "video" (default): 2-D uint16 depth becomes LeRobot's native depth video
            (``is_depth_map``, 12-bit log codes, lossless HEVC; ``depth.py``), which LeRobot's loader and
            tools read; "uint16": a lossless (H, W) Array2D column (LeRobot's tools cannot process it).
        intrinsic_storage: "flat" (default): a (3, 3) float feature is stored as shape [9] row-major with
            names ``K_NAMES`` (the reader gives it back as (3, 3)); "matrix": as a (3, 3) Array2D.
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
        depth_storage: str = "video",
        intrinsic_storage: str = "flat",
    ) -> None:
        import datasets

        if depth_storage not in DEPTH_STORAGE:
            raise ValueError(f"depth_storage must be one of {DEPTH_STORAGE}, got {depth_storage!r}")
        if intrinsic_storage not in INTRINSIC_STORAGE:
            raise ValueError(
                f"intrinsic_storage must be one of {INTRINSIC_STORAGE}, got {intrinsic_storage!r}"
            )
        self.root = Path(root)
        self.fps = int(fps)
        self.robot_type = robot_type
        self.encoder, self.codec = pick_video_codec()
        self.crf = video_crf
        self.data_mb, self.video_mb = float(data_files_size_in_mb), float(video_files_size_in_mb)
        self.chunks_size = int(chunks_size)
        self.features: dict[str, dict[str, Any]] = {}
        self._quantizers: dict[str, DepthQuantizer] = {}  # depth videos
        self._flat_K: set[str] = set()
        for name, ft in features.items():
            ft = dict(ft)
            ft["shape"] = list(ft["shape"])
            ft.setdefault("names", None)
            if ft["dtype"] == "uint16" and len(ft["shape"]) == 2 and depth_storage == "video":
                ft = depth_video_feature(*ft["shape"], fps=self.fps)
            elif ft["dtype"].startswith("float") and ft["shape"] == [3, 3] and intrinsic_storage == "flat":
                ft = {"dtype": ft["dtype"], "shape": [9], "names": list(K_NAMES)}
                self._flat_K.add(name)
            if is_depth_video(ft):
                if ft["dtype"] != "video" or len(ft["shape"]) != 3 or ft["shape"][2] != 1:
                    raise ValueError(
                        f"{name}: a depth map feature must be a video of shape [H, W, 1], got {ft}"
                    )
                self._quantizers[name] = DepthQuantizer.from_info(ft.get("info"))
                self.depth_encoder = depth_video_encoder()
            elif ft["dtype"] == "video":
                h, w, c = ft["shape"]
                ft["info"] = {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": pick_video_codec(w)[1],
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
            {k: hf_feature(self.features[k]) for k in self._data_names}
        ).arrow_schema
        self._columns: dict[str, list[np.ndarray]] = collections.defaultdict(list)  # current data file
        self._data_bytes = 0
        self._data_file = 0
        self._stats_values: dict[str, list[np.ndarray]] = collections.defaultdict(list)
        self._episodes: list[dict[str, Any]] = []
        self._tasks: dict[str, int] = {}
        self._encoders: dict[str, VideoEncoder] = {}
        self._video_file: dict[str, int] = {}
        self._num_frames = 0
        self._finalized = False

    # ------------------------------------------------------------------ files
    def _flush_data(self) -> None:
        """Write the current data parquet (if it holds rows) and start the next one."""
        if not self._columns:
            return
        arrays = [
            arrow_column(np.concatenate(self._columns[k]), self.features[k], self._schema.field(k).type)
            for k in self._data_names
        ]
        chunk, file = file_position(self._data_file, self.chunks_size)
        path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_arrays(arrays, schema=self._schema), path)
        self._columns.clear()
        self._data_bytes = 0
        self._data_file += 1

    def _encoder(self, name: str) -> VideoEncoder:
        """The open encoder of a video key, rolled over to a new mp4 past ``video_files_size_in_mb``."""
        enc = self._encoders.get(name)
        if enc is not None and enc.num_bytes >= self.video_mb * 1e6:
            enc.close()
            self._video_file[name] += 1
            enc = None
        if enc is None:
            self._video_file.setdefault(name, 0)
            chunk, file = file_position(self._video_file[name], self.chunks_size)
            h, w, _ = self.features[name]["shape"]
            path = self.root / VIDEO_PATH.format(video_key=name, chunk_index=chunk, file_index=file)
            depth = name in self._quantizers
            enc = self._encoders[name] = VideoEncoder(
                path,
                self.fps,
                h,
                w,
                self.depth_encoder if depth else pick_video_codec(w)[0],
                self.crf,
                depth=depth,
            )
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
        data_chunk, data_file = file_position(self._data_file, self.chunks_size)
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
            if name in self._flat_K and values.shape[1:] == (3, 3):
                values = values.reshape(length, 9)
            if name in self._quantizers:
                h, w, _ = ft["shape"]
                if values.shape[1:] == (h, w, 1):
                    values = values[..., 0]
                if values.shape[1:] != (h, w) or values.dtype != np.uint16:
                    raise ValueError(
                        f"{name}: a depth video takes (L,{h},{w}) uint16 millimetres (0 = invalid), got "
                        f"{values.shape} {values.dtype}"
                    )
                try:
                    codes = self._quantizers[name].quantize_mm(values)
                except ValueError as err:
                    raise ValueError(f"{name}, episode {len(self._episodes)}: {err}") from None
            elif ft["dtype"] in ("video", "image"):
                h, w, c = ft["shape"]
                if values.shape[1:] != (h, w, c) or values.dtype != np.uint8:
                    raise ValueError(
                        f"{name}: expected (L,{h},{w},{c}) uint8, got {values.shape} {values.dtype}"
                    )
            elif ft["shape"] != [1] and list(values.shape[1:]) != ft["shape"]:
                raise ValueError(f"{name}: expected (L, *{ft['shape']}), got {values.shape}")
            if ft["dtype"] == "video":
                enc = self._encoder(name)
                chunk, file = file_position(self._video_file[name], self.chunks_size)
                row[f"videos/{name}/chunk_index"] = chunk
                row[f"videos/{name}/file_index"] = file
                row[f"videos/{name}/from_timestamp"] = enc.num_frames / self.fps
                enc.add(codes if name in self._quantizers else values)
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
            # a copy: a strided view would keep the whole episode's frames alive until finalize()
            self._stats_values[name].append(values[:: max(1, length // 8)].copy() if big else values)
            st = feature_stats(name, ft, values)
            if st is not None:
                for stat_name, v in st.items():
                    row[f"stats/{name}/{stat_name}"] = np.asarray(v, dtype=np.float64).reshape(-1).tolist()
        self._episodes.append(row)
        self._num_frames += length
        return ep

    def abort(self) -> None:
        """Give up a write that failed: close the open video encoders (an encoder left open reports on stderr
        when it is garbage collected) and accept nothing more. Errors of the failed write matter more than
        these, so closing errors are ignored; removing the folder is the caller's choice."""
        if self._finalized:
            return
        self._finalized = True
        for enc in self._encoders.values():
            try:
                enc.close()
            except Exception:  # noqa: BLE001 - best effort on the error path
                pass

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
        write_tasks(self.root / TASKS_PATH, [t for t, _ in sorted(self._tasks.items(), key=lambda kv: kv[1])])

        stats = aggregate_stats({k: np.concatenate(v) for k, v in self._stats_values.items()}, self.features)
        for st in stats.values():  # subsampled features: count all frames
            st["count"] = np.array([self._num_frames])
        (meta / "stats.json").write_text(json.dumps(jsonable(stats), indent=2))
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
