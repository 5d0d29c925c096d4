"""LeRobot v3.0 layout: file paths, bookkeeping features, and the arrow / ``datasets`` column types.

See ``docs/LEROBOT_FORMAT.md`` for the layout these constants name.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa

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
