"""Rollout contact sheets (``spatialvla.sim.video.contact_sheet`` and research/failure_contact_sheet.py): the
tile at row i, column j is frame ``frame_ids[j]`` of video i, read back from a real MP4."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("av")

from spatialvla.sim.video import contact_sheet, read_mp4, write_mp4  # noqa: E402

H, W = 32, 48


def numbered_video(n_frames: int, channel: int) -> np.ndarray:
    """Frame k is a flat image with value 5 * k in ``channel`` (other channels 0): its id is readable
    from any pixel after a lossy round trip."""
    frames = np.zeros((n_frames, H, W, 3), np.uint8)
    frames[..., channel] = (5 * np.arange(n_frames, dtype=np.uint8))[:, None, None]
    return frames


def frame_id(tile: np.ndarray, channel: int) -> int:
    return int(round(float(np.median(tile[..., channel])) / 5))


def test_tile_ij_is_frame_j_of_video_i_after_an_mp4_round_trip(tmp_path, research_module):
    paths = [write_mp4(tmp_path / f"v{c}.mp4", list(numbered_video(41, c))) for c in (0, 1)]
    decoded = read_mp4(paths[0])
    assert decoded.shape == (41, H, W, 3)
    ids = [0, 7, 20, 40]
    out = research_module("failure_contact_sheet").build_sheet(paths, ids, tmp_path / "sheet.png")
    sheet = np.asarray(Image.open(out).convert("RGB"))
    assert sheet.shape == (2 * H, len(ids) * W, 3)
    for row, channel in enumerate((0, 1)):
        for col, want in enumerate(ids):
            tile = sheet[row * H : (row + 1) * H, col * W : (col + 1) * W]
            assert frame_id(tile, channel) == want
            assert np.median(tile[..., 2]) < 8  # the other channels stay dark: no mixed-up rows


def test_a_frame_past_the_end_or_a_size_mismatch_is_an_error():
    short, long = numbered_video(10, 0), numbered_video(30, 0)
    with pytest.raises(ValueError, match=r"video 0 has 10 frames \(ids 0..9\)"):
        contact_sheet([short, long], [0, 20])
    with pytest.raises(ValueError, match="sizes must match"):
        contact_sheet([long, long[:, :16]], [0])
    with pytest.raises(ValueError, match="at least one video"):
        contact_sheet([], [0])


def test_the_script_names_a_missing_video(tmp_path, research_module, capsys):
    with pytest.raises(SystemExit):
        research_module("failure_contact_sheet").main([str(tmp_path / "nope.mp4"), "--out", "x.png"])
    assert "no such video" in capsys.readouterr().err
