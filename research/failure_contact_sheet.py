"""A contact sheet of rollout videos: one row per MP4, the same frames of each, side by side.

    python research/failure_contact_sheet.py VIDEO.mp4 [VIDEO.mp4 ...] --out sheet.png [--frames 0 40 80 ...]

The videos are the ones ``spatialvla-eval --videos N`` writes (``DIR/videos/TASK_epEEE_OUTCOME.mp4``), whose
frames already carry the instruction, episode and step. Frame ``k`` is the observation before step ``k``,
the last one the observation after the final step, so the default ``--frames 0 40 ... 200`` shows a
200-step failed episode from start to end. A frame past a video's end is an error (a success that ends
early needs smaller ids): the sheet never shows a step that did not happen.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from PIL import Image

DEFAULT_FRAMES = (0, 40, 80, 120, 160, 200)


def build_sheet(videos: list[Path], frame_ids: list[int], out: Path) -> Path:
    """Read ``videos``, tile frames ``frame_ids`` of each (one row per video) and write the PNG ``out``
    (256-colour palette)."""
    from spatialvla.sim.video import contact_sheet, read_mp4

    sheet = contact_sheet([read_mp4(v) for v in videos], frame_ids)
    out.parent.mkdir(parents=True, exist_ok=True)
    # a 256-colour palette halves the file against RGB; the renders have few colours
    Image.fromarray(sheet).quantize(256, method=Image.Quantize.MEDIANCUT).save(out, optimize=True)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("videos", nargs="+", type=Path, help="MP4 files, one row each, top to bottom")
    p.add_argument("--out", required=True, type=Path, help="PNG to write")
    p.add_argument("--frames", nargs="+", type=int, default=list(DEFAULT_FRAMES), help="frame ids per row")
    args = p.parse_args(argv)
    missing = [str(v) for v in args.videos if not v.is_file()]
    if missing:
        p.error(f"no such video: {', '.join(missing)}")
    print(build_sheet(args.videos, args.frames, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
