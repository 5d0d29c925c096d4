"""``LeRobotDataset``: random access to the frames, chunks and videos of a LeRobot v3.0 dataset."""

from __future__ import annotations

import collections
import hashlib
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .depth import DepthQuantizer, is_depth_video
from .images import decode_png
from .layout import PTS_TOL_S, TASKS_PATH, column_to_numpy, is_flat_intrinsic, read_tasks
from .video import frame_to_depth_codes, frame_to_rgb


class LeRobotDataset:
    """Random-access reader of a LeRobot v3.0 dataset.

    Attributes:
        fps, features (info.json), info, episodes (list of dicts, one per episode), tasks (list[str] by
        task_index; ``meta/tasks.parquet`` in LeRobot's or the older layout), stats (stats.json, numpy
        arrays), video_keys, depth_keys (LeRobot ``is_depth_map`` videos), camera_keys (video / image
        features that are not depth), depth_quantizers ({depth key: ``DepthQuantizer``}), num_frames,
        num_episodes.

    Depth videos decode to (H, W) float32 metres (0 = invalid; ``depth_m``); flat intrinsics features
    (shape [9], names ``K_NAMES``) come back as (3, 3) from ``column`` / ``get_value``.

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
        self.depth_keys = [k for k, f in self.features.items() if is_depth_video(f)]
        self.camera_keys = [
            k
            for k, f in self.features.items()
            if f["dtype"] in ("video", "image") and k not in self.depth_keys
        ]
        self.depth_quantizers = {
            k: DepthQuantizer.from_info(self.features[k].get("info")) for k in self.depth_keys
        }
        stats_path = self.root / "meta" / "stats.json"
        raw_stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
        self.stats = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in raw_stats.items()}
        self.tasks = read_tasks(self.root / TASKS_PATH)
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
        # video key -> every frame (N, H, W, 3) / (N, H, W) in global frame order (``preload``)
        self._decoded: dict[str, np.ndarray] = {}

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
            elif key in self.features and is_flat_intrinsic(self.features[key]):
                values = column_to_numpy(col, [3, 3])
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
        """Decode frames [start, stop) of an episode as (n, H, W, 3) uint8 (no cache); depth videos as
        (n, H, W) uint16 12-bit codes (``depth_quantizers[key].dequantize_m`` gives metres)."""
        ep = self.episodes[episode_index]
        length = int(ep["length"])
        stop = length if stop is None else min(stop, length)
        from_ts = float(ep[f"videos/{key}/from_timestamp"])
        h, w = self.features[key]["shape"][:2]
        depth = key in self.depth_quantizers
        out = np.empty(
            (stop - start, h, w) if depth else (stop - start, h, w, 3), dtype=np.uint16 if depth else np.uint8
        )
        convert = frame_to_depth_codes if depth else frame_to_rgb
        filled = np.zeros(stop - start, dtype=bool)
        target_ts = from_ts + start / self.fps
        self._decode_into(key, ep, from_ts, target_ts, start, stop, out, filled, convert)
        if not filled.all() and target_ts > from_ts:
            # A seek lands on the key frame *decoded* before the target (mp4 indexes decode time): with
            # B-frames (LeRobot's HEVC depth videos) that can be the next GOP's open key frame, whose leading
            # frames cannot be decoded from there. Each episode starts on a key frame: decode from its start.
            self._decode_into(key, ep, from_ts, from_ts, start, stop, out, filled, convert)
        if not filled.all():
            missing = (np.flatnonzero(~filled) + start).tolist()
            raise RuntimeError(f"{key} episode {episode_index}: frames {missing[:8]} not found in the video")
        return out

    def _decode_into(self, key, ep, from_ts, seek_ts, start, stop, out, filled, convert) -> None:
        """Seek to ``seek_ts`` (seconds), decode forward and fill ``out[k - start]`` / ``filled`` for the
        episode's frames k in [start, stop) (matched by pts within ``PTS_TOL_S``)."""
        with av.open(str(self._video_path(key, ep))) as container:
            stream = container.streams.video[0]
            stream.codec_context.thread_count = self.decode_threads
            container.seek(
                int(max(seek_ts - PTS_TOL_S, 0.0) / stream.time_base), stream=stream, backward=True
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
                out[k - start] = convert(frame)
                filled[k - start] = True

    def episode_video(self, key: str, episode_index: int) -> np.ndarray:
        """All frames of an episode (L, H, W, 3) uint8 (depth videos: (L, H, W) uint16 codes), through the
        LRU cache."""
        if key in self._decoded:
            start, stop = self.episode_bounds(episode_index)
            return self._decoded[key][start:stop]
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

    def preload(
        self,
        video_keys: Sequence[str] | None = None,
        column_keys: Sequence[str] = (),
        cache_dir: str | os.PathLike | None = None,
        progress: bool = True,
    ) -> None:
        """Decode every frame of ``video_keys`` (default: all video features) once and keep them for the
        reader's life: frame reads never touch the decoder again (shuffled access to a small dataset).

        Without ``cache_dir`` the frames live in this process (H*W*3 bytes per frame and camera). With it,
        each key's frames (and each of ``column_keys``, numeric columns such as uint16 depth) are written
        once to an ``.npy`` file there and memory-mapped read-only, so processes that preload the same
        dataset (training seeds side by side) share one copy in the page cache instead of one each. A
        cache file is named by the key and a digest of the path, size and modification time of every file
        it was read from: it is reused while those files are unchanged (hard-linked or
        ``cp -a`` copies of a dataset share it) and written anew after any change. Writes go to a
        temporary file renamed into place, so concurrent preloads never read a partial file.
        """
        keys = list(self.video_keys if video_keys is None else video_keys)
        for key in keys:
            self._check_key(key, kinds=("video",), what="video feature")
        for key in column_keys:
            self._check_key(key, what="column")
            if self.features[key]["dtype"] in ("video", "image", "string"):
                raise ValueError(
                    f"column_keys takes numeric columns; {key!r} of {self.root} is a {self.features[key]['dtype']!r} "
                    "feature (videos go in video_keys)"
                )
        cache = None if cache_dir is None else Path(cache_dir)
        if cache is not None:
            cache.mkdir(parents=True, exist_ok=True)
        for key in keys:
            shape = (self.num_frames, *self._stored_frame_shape(key))
            dtype = np.dtype(np.uint16 if key in self.depth_quantizers else np.uint8)
            if cache is None:
                frames = np.empty(shape, dtype)
                self._decode_all(key, frames, progress)
                frames.flags.writeable = False
            else:
                files = sorted({self._video_path(key, ep) for ep in self.episodes})
                path = cache / self._cache_name(key, files)
                if not path.is_file():
                    self._write_cached(
                        path, shape, dtype, lambda out, k=key: self._decode_all(k, out, progress)
                    )
                frames = np.load(path, mmap_mode="r")
            self._decoded[key] = frames
        for key in column_keys if cache is not None else ():  # without a cache ``column`` keeps them already
            path = cache / self._cache_name(key, self._data_files)
            if not path.is_file():
                values = self._columns.pop(key, None)
                values = self.column(key) if values is None else values
                self._write_cached(path, values.shape, values.dtype, lambda out, v=values: np.copyto(out, v))
                del values
            self._columns[key] = np.load(path, mmap_mode="r")
        self._video_cache.clear()

    def _stored_frame_shape(self, key: str) -> tuple[int, ...]:
        h, w = self.features[key]["shape"][:2]
        return (h, w) if key in self.depth_quantizers else (h, w, 3)

    def _decode_all(self, key: str, out: np.ndarray, progress: bool) -> None:
        """Fill ``out`` (N, *frame shape) with every episode's decoded frames of ``key``, in global order."""
        from tqdm.auto import tqdm

        for e in tqdm(range(self.num_episodes), desc=f"decode {key}", unit="ep", disable=not progress):
            start, stop = self.episode_bounds(e)
            out[start:stop] = self.decode_video(key, e)

    def _cache_name(self, key: str, files: Sequence[Path]) -> str:
        """``<key>-<digest>.npy``; the digest covers the key and each source file's path in the dataset, size
        and mtime (the files fix the shape and dtype)."""
        stats = [(f.relative_to(self.root).as_posix(), f.stat().st_size, f.stat().st_mtime_ns) for f in files]
        digest = hashlib.sha256(json.dumps([key, stats]).encode()).hexdigest()[:16]
        return f"{re.sub(r'[^A-Za-z0-9_.-]', '_', key)}-{digest}.npy"

    @staticmethod
    def _write_cached(path: Path, shape, dtype, fill) -> None:
        """Write an ``.npy`` of ``shape`` / ``dtype`` filled by ``fill(out)`` through a temporary file."""
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            out = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=tuple(shape))
            fill(out)
            out.flush()
            del out
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)

    # ------------------------------------------------------------------ access
    def _video_frame(self, key: str, index: int) -> np.ndarray:
        """Frame ``index`` of a video feature as stored (RGB uint8 or depth codes), through the cache."""
        if key in self._decoded:
            return self._decoded[key][index]
        e = self.episode_of(index)
        k = index - self.episode_bounds(e)[0]
        if self.cache_episodes <= 0:
            return self.decode_video(key, e, k, k + 1)[0]
        return self.episode_video(key, e)[k]

    def depth_m(self, key: str, index: int) -> np.ndarray:
        """Depth feature ``key`` at frame ``index`` as (H, W) float32 metres, 0 = invalid.

        A LeRobot depth video is dequantised (code 0 = invalid, see ``depth.py``); a uint16 column is
        millimetres; a float column is metres as stored (NaN / negative values raise ValueError).
        """
        self._check_key(key, what="depth feature")
        index = self._check_index(index)
        ft = self.features[key]
        if key in self.depth_quantizers:
            if ft["dtype"] != "video":
                raise ValueError(
                    f"depth feature {key!r} of {self.root} is stored as {ft['dtype']!r} depth images; only depth "
                    "videos and uint16 / float depth columns are read"
                )
            return self.depth_quantizers[key].dequantize_m(self._video_frame(key, index))
        depth = self.column(key)[index]
        if np.issubdtype(depth.dtype, np.integer):
            return depth.astype(np.float32) * np.float32(1e-3)
        depth_m = depth.astype(np.float32)
        if not (depth_m >= 0).all():
            raise ValueError(
                f"depth feature {key!r} holds NaN or negative values at {self.locate(index)} of {self.root}; "
                "depth must be metres >= 0 with 0 = no reading"
            )
        return depth_m

    def depth_sample(self, key: str, frames: int = 64) -> tuple[np.ndarray, str]:
        """Depth feature ``key`` at up to ``frames`` frames spread evenly over the dataset, as stored:
        ``(values (n, H, W), unit)``, unit "mm" for an integer column, "m" for a float column or a depth
        video (dequantised by :meth:`depth_m`; at most 16 frames, each decoded alone, not whole episodes).
        For dataset-level depth checks and summaries."""
        self._check_key(key, what="depth feature")
        video = key in self.depth_quantizers or self.features[key]["dtype"] in ("video", "image")
        n = min(int(frames), self.num_frames, 16 if video else self.num_frames)
        if n <= 0:
            return np.zeros((0, 1, 1), np.float32), "m"
        idx = np.unique(np.linspace(0, self.num_frames - 1, n).round().astype(np.int64))
        if not video:
            values = self.column(key)[idx]
            return values, "mm" if values.dtype.kind in "iu" else "m"
        cache, self.cache_episodes = self.cache_episodes, 0  # single-frame decodes, the cache untouched
        try:
            return np.stack([self.depth_m(key, int(i)) for i in idx]), "m"
        finally:
            self.cache_episodes = cache

    def check_depth(self, key: str, allow_implausible: bool = False, frames: int = 64) -> float:
        """Median valid depth (metres, NaN when no sampled pixel is valid) of depth feature ``key`` over
        :meth:`depth_sample`; ``ValueError`` naming the dataset, the feature and the likely unit mistake
        when it is implausible (``inputs_spatialvla.check_depth_plausible``), unless ``allow_implausible``."""
        from ..inputs_spatialvla import check_depth_plausible  # imports torch: only where depth is checked

        values, unit = self.depth_sample(key, frames)
        return check_depth_plausible(
            values,
            declared_unit=unit,
            name=f"depth feature {key!r} of the dataset {self.root}",
            allow_implausible=allow_implausible,
            opt_out="allow_implausible_depth=True (training: --allow_implausible_depth True)",
        )

    def get_value(self, key: str, index: int) -> np.ndarray | str:
        """One feature of one frame (video frames (H,W,3) uint8; depth videos (H,W) float32 metres)."""
        if key == "task":
            return self.task_of(index)
        self._check_key(key)
        index = self._check_index(index)
        if key in self.depth_quantizers:
            return self.depth_m(key, index)
        if self.features[key]["dtype"] == "video":
            return self._video_frame(key, index)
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

        Returns {key: (horizon, *shape)} (depth videos: (horizon, H, W) float32 metres) padded by repeating
        the episode's last frame, plus
        ``"is_pad"`` (horizon,) bool, True on padded steps (LeRobot's ``<key>_is_pad``).
        """
        idx, mask = self.chunk_indices(index, horizon)
        out: dict[str, np.ndarray] = {}
        for k in keys:
            if self.features[k]["dtype"] == "video":
                e = self.episode_of(index)
                local = idx - self.episode_bounds(e)[0]
                if self.cache_episodes <= 0 and k not in self._decoded:
                    out[k] = self.decode_video(k, e, int(local[0]), int(local[-1]) + 1)[local - local[0]]
                else:
                    out[k] = self.episode_video(k, e)[local]
                if k in self.depth_quantizers:
                    out[k] = self.depth_quantizers[k].dequantize_m(out[k])
            elif self.features[k]["dtype"] == "image":
                out[k] = np.stack([decode_png(self.column(k)[i]) for i in idx])
            else:
                out[k] = self.column(k)[idx]
        out["is_pad"] = ~mask
        return out
