"""LeRobot v3.0 layout: file paths, bookkeeping features, and the arrow / ``datasets`` column types.

See ``docs/LEROBOT_FORMAT.md`` for the layout these constants name.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASKS_PATH = "meta/tasks.parquet"
#: names of a flat (9,) intrinsics feature: K row-major (docs/LEROBOT_FORMAT.md, "Intrinsics")
K_NAMES = ["k00", "k01", "k02", "k10", "k11", "k12", "k20", "k21", "k22"]
PTS_TOL_S = 1e-4
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
#: the dtypes of numeric (non-visual, non-string) features
NUMERIC_DTYPES = ("float32", "float64", "int64", "int32", "int16", "uint8", "uint16", "bool")


def file_position(file_number: int, chunks_size: int) -> tuple[int, int]:
    """(chunk_index, file_index) of the ``file_number``-th file of a kind."""
    return divmod(file_number, chunks_size)


def hf_feature(ft: Mapping[str, Any]):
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


def arrow_column(values: np.ndarray, ft: Mapping[str, Any], arrow_type: pa.DataType) -> pa.Array:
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


def column_to_numpy(col: pa.ChunkedArray, shape: Sequence[int]) -> np.ndarray:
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


# ---------------------------------------------------------------------------------------------- tasks
def write_tasks(path: str | os.PathLike, tasks: Sequence[str]) -> None:
    """Write ``meta/tasks.parquet`` as LeRobot 0.6.1 does (``DataFrame.to_parquet`` of a frame with column
    ``task_index`` and the task strings as its index, named ``task``: LeRobot looks a task string up in that
    index). ``tasks[i]`` is the task of ``task_index`` i. pandas comes with ``datasets``."""
    import pandas as pd

    frame = pd.DataFrame(
        {"task_index": np.arange(len(tasks), dtype=np.int64)},
        index=pd.Index([str(t) for t in tasks], name="task"),
    )
    frame.to_parquet(path)


def read_tasks(path: str | os.PathLike) -> list[str]:
    """Task strings by ``task_index`` from ``meta/tasks.parquet`` in either layout: LeRobot's (the string in
    the pandas index column, ``task`` for LeRobot 0.6) or the older ``__index_level_0__`` column without
    pandas metadata. ValueError when it has no task column or the indices are not 0..n-1."""
    table = pq.read_table(path)
    names = table.column_names
    meta = (table.schema.metadata or {}).get(b"pandas")
    candidates = []
    if meta:
        candidates += [c for c in json.loads(meta).get("index_columns", []) if isinstance(c, str)]
    candidates += ["task", "__index_level_0__"]
    column = next((c for c in candidates if c in names and c != "task_index"), None)
    if column is None or "task_index" not in names:
        raise ValueError(f"{path}: no task strings (columns {names}; expected task_index and task)")
    indices = [int(i) for i in table.column("task_index").to_pylist()]
    if sorted(indices) != list(range(len(indices))):
        raise ValueError(f"{path}: task_index values {sorted(indices)[:20]} are not 0..{len(indices) - 1}")
    tasks = [""] * len(indices)
    for i, t in zip(indices, table.column(column).to_pylist()):
        tasks[i] = str(t)
    return tasks


def is_flat_intrinsic(ft: Mapping[str, Any]) -> bool:
    """A (9,) float feature whose names are ``K_NAMES``: a row-major K stored flat."""
    return (
        list(ft.get("shape", ())) == [9]
        and list(ft.get("names") or []) == K_NAMES
        and "float" in str(ft.get("dtype"))
    )
