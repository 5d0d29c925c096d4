"""LeRobot ``stats.json`` statistics: per-feature min / max / mean / std / count / quantiles."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from .depth import is_depth_video
from .layout import NUMERIC_DTYPES, QUANTILES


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


def feature_stats(name: str, ft: Mapping[str, Any], values: np.ndarray) -> dict[str, np.ndarray] | None:
    """Stats for one feature; videos/images in [0, 1] with shape (3,1,1); depth videos ((L, H, W) uint16 mm)
    in millimetres with shape (1,1,1), as LeRobot records them (its ``depth_unit``); big 2-D features as
    scalars."""
    dtype = ft["dtype"]
    if is_depth_video(ft):  # <= ~8 frames, every 2nd pixel, invalid (0) pixels included as LeRobot does
        sub = values[:: max(1, len(values) // 8), ::2, ::2].reshape(-1, 1)
        st = array_stats(sub.astype(np.float32))
        return {k: (v.reshape(1, 1, 1) if k != "count" else np.array([len(values)])) for k, v in st.items()}
    if dtype in ("video", "image"):
        # <= ~8 frames, every 2nd pixel: (n, 3) pixels in [0, 1]
        sub = values[:: max(1, len(values) // 8), ::2, ::2].reshape(-1, values.shape[-1])
        st = array_stats(sub.astype(np.float32) / 255.0)
        st = {k: (v.reshape(3, 1, 1) if k != "count" else np.array([len(values)])) for k, v in st.items()}
        return st
    if dtype not in NUMERIC_DTYPES:
        return None
    x = values.reshape(len(values), -1) if values.ndim > 1 else values.reshape(-1, 1)
    if values.ndim > 2 and x.shape[1] > 64:  # e.g. depth maps: one scalar summary over <= 16 frames
        sub = x[:: max(1, len(x) // 16)]
        return array_stats(sub.reshape(-1, 1)) | {"count": np.array([len(values)])}
    st = array_stats(x)
    shape = tuple(ft["shape"])
    return {k: (v.reshape(shape) if k != "count" else v) for k, v in st.items()}


def jsonable(d: Mapping[str, Any]) -> Any:
    if isinstance(d, Mapping):
        return {k: jsonable(v) for k, v in d.items()}
    if isinstance(d, np.ndarray):
        return d.tolist()
    if isinstance(d, np.generic):
        return d.item()
    return d


def aggregate_stats(per_feature_values: Mapping[str, np.ndarray], features: Mapping[str, Any]) -> dict:
    """Dataset-level ``stats.json`` content computed over all frames."""
    out = {}
    for name, values in per_feature_values.items():
        st = feature_stats(name, features[name], values)
        if st is not None:
            out[name] = st
    return out
