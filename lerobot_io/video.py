"""mp4 streams of a LeRobot dataset through PyAV: codec choice, an appending encoder, RGB conversion.

Frames are converted with ``frame.reformat(format="rgb24", threads=1)`` where PyAV offers threaded
reformatting (PyAV >= 17): swscale slice threads deadlock forked DataLoader workers. Older PyAV converts on
the calling thread only and takes no ``threads`` argument.
"""

from __future__ import annotations

import fractions
import os
from pathlib import Path

import av
import numpy as np

from .depth import DEPTH_PIX_FMT, DEPTH_X265_PARAMS

#: PyAV >= 17 converts frames on several threads unless told ``threads=1`` (older versions take no
#: ``threads`` argument and always convert on the calling thread).
REFORMAT_TAKES_THREADS = int(av.__version__.split(".")[0]) >= 17


def frame_to_rgb(frame: av.VideoFrame) -> np.ndarray:
    """A decoded frame as (H, W, 3) uint8 RGB, converted on the calling thread only."""
    if REFORMAT_TAKES_THREADS:
        return frame.reformat(format="rgb24", threads=1).to_ndarray()
    return frame.reformat(format="rgb24").to_ndarray()


def frame_to_depth_codes(frame: av.VideoFrame) -> np.ndarray:
    """A decoded depth-video frame as (H, W) uint16 12-bit codes (``gray12le``; see ``depth.py``)."""
    return frame.to_ndarray(format=DEPTH_PIX_FMT)


def depth_video_encoder() -> str:
    """The lossless 12-bit encoder of depth videos (x265, as LeRobot uses); RuntimeError naming the
    alternative when PyAV's FFmpeg lacks it."""
    for encoder in ("libx265", "hevc"):
        if encoder in av.codecs_available:
            return encoder
    raise RuntimeError(
        "PyAV's FFmpeg has no HEVC (x265) encoder, needed for LeRobot depth videos; store depth as uint16 "
        "millimetres instead (depth_storage='uint16')"
    )


#: SVT-AV1 as bundled with PyAV 15 (LeRobot 0.6's PyAV) dies with SIGFPE on frames narrower than ~28 px
#: (PyAV 18's runs at 16 px): narrower videos are written as H.264
AV1_MIN_WIDTH = 32


def pick_video_codec(width: int | None = None) -> tuple[str, str]:
    """Return ``(encoder_name, codec_label)``: AV1 when PyAV's FFmpeg has an encoder (and ``width``, in
    pixels, is at least ``AV1_MIN_WIDTH``), else H.264."""
    if width is not None and int(width) < AV1_MIN_WIDTH:
        return "libx264", "h264"
    for encoder in ("libsvtav1", "libaom-av1"):
        if encoder in av.codecs_available:
            try:
                av.codec.Codec(encoder, "w")
                return encoder, "av1"
            except Exception:  # pragma: no cover - encoder listed but unusable
                continue
    return "libx264", "h264"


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


class VideoEncoder:
    """One mp4 stream; episodes are appended with continuous pts (time base 1/fps).

    ``depth=True``: a LeRobot depth video, ``add`` takes (L, H, W) uint16 12-bit codes (``depth.py``),
    encoded ``gray12le`` by lossless x265 (``encoder`` must be an HEVC encoder, ``crf`` is unused).
    """

    def __init__(
        self, path: Path, fps: int, height: int, width: int, encoder: str, crf: int, depth: bool = False
    ) -> None:
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner otherwise
        path.parent.mkdir(parents=True, exist_ok=True)
        self.depth = depth
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(encoder, rate=fps)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = DEPTH_PIX_FMT if depth else "yuv420p"
        self.stream.time_base = fractions.Fraction(1, fps)
        opts = {"g": str(max(1, fps))}  # a key frame at least every second
        if depth:
            opts["x265-params"] = DEPTH_X265_PARAMS + ":log-level=error"
        else:
            opts["crf"] = str(crf)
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
        """Append (L, H, W, 3) uint8 frames (depth videos: (L, H, W) uint16 codes)."""
        fmt = DEPTH_PIX_FMT if self.depth else "rgb24"
        for k, f in enumerate(frames_rgb):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format=fmt)
            if k == 0:  # every episode starts on a key frame: episode decodes never reach back
                vf.pict_type = av.video.frame.PictureType.I
            vf.pts = self.num_frames
            self.num_frames += 1
            self._mux(self.stream.encode(vf))
        restore_normal_scheduling()

    def close(self) -> None:
        self._mux(self.stream.encode())
        self.container.close()
