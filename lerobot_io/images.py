"""Per-frame encodings stored in the parquet files: depth as uint16 millimetres, images as PNG bytes."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image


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
