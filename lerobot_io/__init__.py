"""LeRobot v3.0 dataset I/O: a writer and a random-access reader on pyarrow / ``datasets`` features + PyAV
(the ``[data]`` extra). ``spatialvla.train`` reads its datasets with it, ``spatialvla.sim`` writes them.

The ``lerobot`` package is not a dependency (the two share an environment: ``tests_lerobot/`` checks that
LeRobot 0.6.1 reads what this writes and the other way round); the layout follows
``docs/LEROBOT_FORMAT.md``::

    ROOT/meta/info.json, meta/stats.json, meta/tasks.parquet (LeRobot's pandas-index layout),
    ROOT/meta/episodes/chunk-000/file-000.parquet
    ROOT/data/chunk-000/file-000.parquet                 (one row per frame, global index order)
    ROOT/videos/<video_key>/chunk-000/file-000.mp4       (episodes concatenated)

Frame ``k`` of episode ``e`` lives at ``from_timestamp + k / fps`` in its mp4; decoded frames are matched
by pts within ``PTS_TOL_S``. Frames are converted to RGB on the calling thread only (``video.frame_to_rgb``)
because swscale slice threads deadlock forked DataLoader workers; containers are opened per decode call
and closed again, so no decoder threads are ever inherited across ``fork``.

The writer starts a new data parquet / mp4 at the next episode once the current one passes its size
limit; the reader handles any number of files.

By default depth is LeRobot's native depth video (``is_depth_map``, 12-bit log codes, read back as metres)
and K a flat row-major (9,) feature, since LeRobot's dataset tools cannot handle 2-D parquet features;
the older uint16 (H, W) depth and (3, 3) K columns are still read, and written on request.

Modules: ``layout`` (paths, bookkeeping features, arrow column types, ``tasks.parquet``), ``stats``
(``stats.json``), ``depth`` (LeRobot's depth quantiser), ``images`` (depth millimetres, PNG), ``video``
(codec, encoder, RGB / depth-code conversion), ``writer``, ``reader``, ``synthetic`` (small datasets for
tests and benchmarks).
"""

from ..extras import require_extra

require_extra("data", "spatialvla.lerobot_io")

from .depth import DepthQuantizer, depth_video_feature, is_depth_video  # noqa: E402
from .images import decode_png, depth_to_mm, encode_png  # noqa: E402
from .layout import CODEBASE_VERSION, DATA_PATH, EPISODES_PATH, K_NAMES, VIDEO_PATH, read_tasks, write_tasks  # noqa: E402
from .reader import LeRobotDataset  # noqa: E402
from .stats import aggregate_stats, array_stats  # noqa: E402
from .synthetic import synthetic_episode, write_synthetic_dataset  # noqa: E402
from .video import VideoEncoder, pick_video_codec, restore_normal_scheduling  # noqa: E402
from .writer import LeRobotWriter  # noqa: E402

__all__ = [
    "CODEBASE_VERSION",
    "DATA_PATH",
    "DepthQuantizer",
    "EPISODES_PATH",
    "K_NAMES",
    "VIDEO_PATH",
    "LeRobotDataset",
    "LeRobotWriter",
    "VideoEncoder",
    "aggregate_stats",
    "array_stats",
    "decode_png",
    "depth_to_mm",
    "depth_video_feature",
    "encode_png",
    "is_depth_video",
    "pick_video_codec",
    "read_tasks",
    "restore_normal_scheduling",
    "synthetic_episode",
    "write_synthetic_dataset",
    "write_tasks",
]
