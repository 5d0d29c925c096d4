"""LeRobot's native depth: 1-channel ``is_depth_map`` videos of 12-bit log-quantised depth codes.

LeRobot 0.6 stores a depth camera as a video feature of shape ``[H, W, 1]`` whose ``info`` holds
``is_depth_map: true``, ``depth_unit`` ("mm" or "m", the unit the frames were recorded in) and the
quantiser ``video.depth_min`` / ``video.depth_max`` / ``video.shift`` (metres) / ``video.use_log``;
frames are ``gray12le`` HEVC (x265 ``lossless=1``), so the only loss is the quantisation:

    code = rint(4095 * (log(d + shift) - log(depth_min + shift)) / (log(depth_max + shift) - log(depth_min + shift)))

clipped to [0, 4095] (``use_log`` false: linear in d). LeRobot decodes code 0 as ``depth_min`` (10 mm by
default); here code 0 is *invalid* (0 m): an invalid input pixel (0 mm) quantises to code 0, and a real
depth that small does not occur. The writer refuses depths that would clip (0 < d < depth_min + half a
quantum, or d > depth_max) rather than store them wrongly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

DEPTH_QMAX = 4095  # 12-bit codes
DEPTH_PIX_FMT = "gray12le"
#: x265 settings of the depth videos we write: lossless like LeRobot's, and without B-frames / open GOPs so a
#: frame is decodable from the key frame a seek lands on (recorded in the feature's ``video.extra_options``)
DEPTH_X265_PARAMS = "lossless=1:bframes=0:open-gop=0"
MM_PER_M = 1000.0


@dataclass(frozen=True)
class DepthQuantizer:
    """LeRobot's depth quantiser (``lerobot.configs.video.DepthEncoderConfig`` defaults).

    depth_min_m / depth_max_m: metres at code 0 / ``DEPTH_QMAX``; shift_m: the pre-log offset (metres);
    use_log: logarithmic (True) or linear codes.
    """

    depth_min_m: float = 0.01
    depth_max_m: float = 10.0
    shift_m: float = 3.5
    use_log: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.depth_min_m) and math.isfinite(self.depth_max_m)):
            raise ValueError(f"depth_min / depth_max must be finite metres, got {self}")
        if not 0 <= self.depth_min_m < self.depth_max_m:
            raise ValueError(f"need 0 <= depth_min < depth_max (metres), got {self}")
        if self.use_log and self.depth_min_m + self.shift_m <= 0:
            raise ValueError(f"log quantisation needs depth_min + shift > 0 metres, got {self}")

    @classmethod
    def from_info(cls, info: Mapping[str, Any] | None) -> DepthQuantizer:
        """From a feature's ``info`` block (``video.depth_min`` ...; missing keys take LeRobot's defaults)."""
        info = info or {}
        d = cls()
        get = lambda k, default: default if info.get(f"video.{k}") is None else info[f"video.{k}"]  # noqa: E731
        return cls(
            float(get("depth_min", d.depth_min_m)),
            float(get("depth_max", d.depth_max_m)),
            float(get("shift", d.shift_m)),
            bool(get("use_log", d.use_log)),
        )

    def info(self) -> dict[str, Any]:
        """The ``video.*`` quantiser entries of a feature's ``info`` block."""
        return {
            "video.depth_min": self.depth_min_m,
            "video.depth_max": self.depth_max_m,
            "video.shift": self.shift_m,
            "video.use_log": self.use_log,
        }

    def _scale_offset(self) -> tuple[float, float]:
        """(scale, offset) with t = code * scale + offset; depth = exp(t) - shift (log) or t (linear)."""
        if self.use_log:
            lo, hi = math.log(self.depth_min_m + self.shift_m), math.log(self.depth_max_m + self.shift_m)
        else:
            lo, hi = self.depth_min_m, self.depth_max_m
        return (hi - lo) / DEPTH_QMAX, lo

    def quantize_mm(self, depth_mm: np.ndarray) -> np.ndarray:
        """(..., H, W) uint16 millimetres (0 = invalid) -> (..., H, W) uint16 codes in [0, 4095] (0 = invalid).

        The arithmetic is LeRobot 0.6.1's ``quantize_depth`` for millimetre input (float32, in millimetres),
        so the codes are the ones LeRobot itself writes. Raises ValueError when a valid depth would clip
        (below ``depth_min`` + half a quantum, i.e. code 0, or above ``depth_max``).
        """
        depth_mm = np.asarray(depth_mm)
        if depth_mm.dtype != np.uint16:
            raise TypeError(f"depth must be uint16 millimetres (0 = invalid), got {depth_mm.dtype}")
        d = depth_mm.astype(np.float32)
        lo, hi = np.float32(self.depth_min_m * MM_PER_M), np.float32(self.depth_max_m * MM_PER_M)
        shift = np.float32(self.shift_m * MM_PER_M)
        if self.use_log:
            log_min, log_max = math.log(float(lo + shift)), math.log(float(hi + shift))
            norm = (np.log(d + shift) - log_min) / (log_max - log_min)
        else:
            norm = (d - lo) / (hi - lo)
        codes = np.rint(norm * DEPTH_QMAX).clip(0, DEPTH_QMAX).astype(np.uint16)
        valid = depth_mm > 0
        bad = valid & ((codes == 0) | (d > hi))
        if bad.any():
            vals = depth_mm[bad]
            smallest = self.dequantize_m(np.array([1], np.uint16))[0] * MM_PER_M
            raise ValueError(
                f"{int(bad.sum())} depth pixel(s) ({int(vals.min())}..{int(vals.max())} mm) lie outside the depth "
                f"video's range (~{smallest:.1f}..{float(hi):.0f} mm: depth_min {self.depth_min_m} m, depth_max "
                f"{self.depth_max_m} m); mark such pixels invalid (0), widen the feature's info 'video.depth_min' / "
                "'video.depth_max', or store depth as uint16 (depth_storage='uint16')"
            )
        codes[~valid] = 0
        return codes

    def dequantize_m(self, codes: np.ndarray) -> np.ndarray:
        """(..., H, W) integer codes -> (..., H, W) float32 metres, code 0 -> 0.0 (invalid)."""
        codes = np.asarray(codes)
        scale, offset = self._scale_offset()
        t = codes.astype(np.float32) * np.float32(scale) + np.float32(offset)
        depth_m = np.exp(t) - np.float32(self.shift_m) if self.use_log else t
        depth_m = np.clip(depth_m, np.float32(self.depth_min_m), np.float32(self.depth_max_m))
        return np.where(codes == 0, np.float32(0.0), depth_m).astype(np.float32)

    def max_error_mm(self, depth_m: float) -> float:
        """Half the quantum at ``depth_m`` metres, in millimetres (the worst-case rounding error there)."""
        scale, _ = self._scale_offset()
        step_m = (depth_m + self.shift_m) * scale if self.use_log else scale
        return 0.5 * step_m * MM_PER_M


def is_depth_video(ft: Mapping[str, Any]) -> bool:
    """True for a LeRobot ``is_depth_map`` video/image feature (``info.is_depth_map`` or the legacy
    ``info.video.is_depth_map`` / ``video_info.video.is_depth_map``)."""
    info = ft.get("info") or {}
    video_info = ft.get("video_info") or {}
    return ft.get("dtype") in ("video", "image") and bool(
        info.get("is_depth_map") or info.get("video.is_depth_map") or video_info.get("video.is_depth_map")
    )


def depth_video_feature(
    height: int, width: int, fps: int, quantizer: DepthQuantizer | None = None, codec: str = "hevc"
) -> dict[str, Any]:
    """The ``info.json`` feature entry of a depth video as LeRobot 0.6.1 writes it (millimetre input)."""
    q = quantizer or DepthQuantizer()
    return {
        "dtype": "video",
        "shape": [int(height), int(width), 1],
        "names": ["height", "width", "channels"],
        "info": {
            "is_depth_map": True,
            "depth_unit": "mm",
            "video.height": int(height),
            "video.width": int(width),
            "video.codec": codec,
            "video.pix_fmt": DEPTH_PIX_FMT,
            "video.fps": int(fps),
            "video.channels": 1,
            "has_audio": False,
            "video.g": max(1, int(fps)),  # a key frame every second, as our RGB videos
            "video.crf": 30,
            "video.preset": None,
            "video.fast_decode": 0,
            "video.video_backend": "pyav",
            "video.extra_options": {"x265-params": DEPTH_X265_PARAMS},
            **q.info(),
        },
    }
