"""``LeRobotDataset``: random access to the frames, chunks and videos of a LeRobot v3.0 dataset."""

from __future__ import annotations

import collections
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .images import decode_png
from .layout import PTS_TOL_S, column_to_numpy
from .video import frame_to_rgb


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
                values = column_to_numpy(col, self.features[key]["shape"] if key in self.features else [1])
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
                out[k - start] = frame_to_rgb(frame)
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
