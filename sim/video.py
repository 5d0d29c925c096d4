"""Rollout videos: frames with the instruction, step and outcome overlaid -> MP4 (H.264/AV1) and a small GIF."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

__all__ = [
    "MARK_BAND_RGB",
    "MARK_TEXT_RGB",
    "annotate",
    "write_mp4",
    "write_gif",
    "read_mp4",
    "contact_sheet",
]


#: colours of the input-check band (``marks``): amber band, yellow text
MARK_BAND_RGB = (110, 70, 0)
MARK_TEXT_RGB = (255, 220, 0)


def annotate(
    frame_rgb: np.ndarray,
    lines: Sequence[str],
    success: bool | None = None,
    scale: int = 2,
    marks: Sequence[str] = (),
) -> np.ndarray:
    """Upscale ``frame_rgb`` (H, W, 3) uint8 by ``scale`` and write ``lines`` on a dark band at the top;
    a green (success) or red (failure) border when ``success`` is known. ``marks`` (e.g. ``"POLICY SEES A
    BLANK IMAGE"``) go on an amber band (:data:`MARK_BAND_RGB`) at the bottom: the frame shows the real
    scene, the band says that the policy was given something else. Returns (scale*H, scale*W, 3) uint8."""
    img = Image.fromarray(frame_rgb).resize(
        (frame_rgb.shape[1] * scale, frame_rgb.shape[0] * scale), Image.NEAREST
    )
    draw = ImageDraw.Draw(img)
    band = 12 * len(lines) + 4
    draw.rectangle([0, 0, img.width, band], fill=(0, 0, 0))
    for k, line in enumerate(lines):
        draw.text((4, 2 + 12 * k), line, fill=(255, 255, 255))
    if marks:
        top = img.height - (12 * len(marks) + 4)
        draw.rectangle([0, top, img.width, img.height], fill=MARK_BAND_RGB)
        for k, mark in enumerate(marks):
            draw.text((4, top + 2 + 12 * k), mark, fill=MARK_TEXT_RGB)
    if success is not None:
        color = (40, 200, 40) if success else (220, 40, 40)
        draw.rectangle([0, 0, img.width - 1, img.height - 1], outline=color, width=4)
    return np.asarray(img)


def write_mp4(path: str | Path, frames: Sequence[np.ndarray], fps: int = 20) -> Path:
    """Encode (H, W, 3) uint8 frames as an MP4: H.264 where PyAV has it (plays in every browser), else
    the encoder LeRobot datasets use here. Odd sizes lose their last row / column."""
    import av

    from ..lerobot_io import VideoEncoder, pick_video_codec

    path = Path(path)
    encoder = "libx264" if "libx264" in av.codecs_available else pick_video_codec()[0]
    h, w = frames[0].shape[:2]
    h, w = h - h % 2, w - w % 2
    video = VideoEncoder(path, fps, h, w, encoder, crf=23)  # libx264's default quality
    video.add(np.stack([f[:h, :w] for f in frames]))
    video.close()
    return path


def write_gif(
    path: str | Path, frames: Sequence[np.ndarray], fps: int = 10, every: int = 2, max_side: int = 256
) -> Path:
    """A small looping GIF of every ``every``-th frame, downscaled to ``max_side`` pixels."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    picked = list(frames[::every]) or list(frames[:1])
    h, w = picked[0].shape[:2]
    s = min(1.0, max_side / max(h, w))
    images = [Image.fromarray(f).resize((int(w * s), int(h * s)), Image.BILINEAR) for f in picked]
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0, optimize=True
    )
    return path


def read_mp4(path: str | Path) -> np.ndarray:
    """All frames of a video as (T, H, W, 3) uint8 RGB."""
    import av

    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    if not frames:
        raise ValueError(f"{path}: the video has no frames")
    return np.stack(frames)


def contact_sheet(videos: Sequence[np.ndarray], frame_ids: Sequence[int]) -> np.ndarray:
    """One row per video (each (T, H, W, 3) uint8, all the same H, W), one column per entry of
    ``frame_ids``: frame ``frame_ids[j]`` of video ``i`` at row ``i``, column ``j``. Returns
    (rows * H, len(frame_ids) * W, 3) uint8. A frame id past a video's end is an error, not the last
    frame, so a sheet never shows a step that did not happen."""
    if not videos or not frame_ids:
        raise ValueError("contact_sheet needs at least one video and one frame id")
    h, w = videos[0].shape[1:3]
    ids = np.asarray(frame_ids)
    for i, video in enumerate(videos):
        if video.shape[1:3] != (h, w):
            raise ValueError(f"video {i} is {video.shape[1:3]}, video 0 is {(h, w)}: sizes must match")
        if ids.min() < 0 or ids.max() >= len(video):
            raise ValueError(
                f"video {i} has {len(video)} frames (ids 0..{len(video) - 1}); asked for {list(frame_ids)}"
            )
    tiles = np.stack([video[ids] for video in videos])  # (rows, cols, H, W, 3)
    return tiles.transpose(0, 2, 1, 3, 4).reshape(len(videos) * h, len(ids) * w, 3)
