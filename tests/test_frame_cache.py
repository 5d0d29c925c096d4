"""Preloaded frames (``LeRobotDataset.preload``): every read equals the decoder's, and the memory-mapped cache
is shared by readers of the same files, renewed when a file changes, and never seen half written."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from spatialvla.lerobot_io import LeRobotDataset, write_synthetic_dataset
from spatialvla.train.data import SpatialVLAFrameDataset

IMG = "observation.images.image"
DEPTH = "observation.depth"
LENGTHS = (7, 11, 9)


@pytest.fixture(scope="module", params=["uint16", "video"])
def root(request, tmp_path_factory):
    """A 3-episode dataset whose depth is a uint16 millimetre column or a LeRobot depth video."""
    return write_synthetic_dataset(
        tmp_path_factory.mktemp(f"ds-{request.param}") / "ds", LENGTHS, 32, 40, depth_storage=request.param
    )


def _depth_columns(ds: LeRobotDataset) -> list[str]:
    return [] if DEPTH in ds.video_keys else [DEPTH]


def _every_read(ds: LeRobotDataset) -> dict[str, np.ndarray]:
    """Every frame's image and depth by single-frame reads, and every frame's 3-step chunks."""
    n = len(ds)
    return {
        "image": np.stack([ds.get_value(IMG, i) for i in range(n)]),
        "depth_m": np.stack([ds.depth_m(DEPTH, i) for i in range(n)]),
        "chunk": np.stack([ds.get_chunk(i, [IMG, DEPTH], 3)[IMG] for i in range(n)]),
        "chunk_depth": np.stack([ds.get_chunk(i, [IMG, DEPTH], 3)[DEPTH] for i in range(n)]),
    }


@pytest.mark.parametrize("cached", [False, True], ids=["in-memory", "memory-mapped"])
def test_preloaded_reads_equal_the_decoders(root, tmp_path, cached):
    reference = _every_read(LeRobotDataset(root, cache_episodes=0))
    ds = LeRobotDataset(
        root, cache_episodes=0
    )  # no episode cache: every read the preload does not serve decodes
    ds.preload(ds.video_keys, _depth_columns(ds), cache_dir=tmp_path if cached else None, progress=False)
    got = _every_read(ds)
    for name, values in reference.items():
        np.testing.assert_array_equal(got[name], values, err_msg=name)
    frames = ds.episode_video(IMG, 1)
    assert not frames.flags.writeable  # callers get views of the shared frames
    if cached:
        assert isinstance(frames, np.memmap)  # a view of the mapped file, not a copy
        assert sorted(p.name.split("-")[0] for p in tmp_path.iterdir()) == sorted(
            k.replace("/", "_") for k in [*ds.video_keys, *_depth_columns(ds)]
        )


def _link_copy(src, dst):
    """A hard-linked copy of a dataset (as a second run folder of one collection holds it)."""
    shutil.copytree(src, dst, copy_function=os.link)
    return dst


def test_cache_is_reused_by_copies_and_renewed_when_a_file_changes(root, tmp_path):
    cache = tmp_path / "cache"
    first = LeRobotDataset(root)
    first.preload(first.video_keys, _depth_columns(first), cache_dir=cache, progress=False)
    files = {p.name: p.stat().st_mtime_ns for p in cache.iterdir()}
    copy = LeRobotDataset(_link_copy(root, tmp_path / "copy"))
    copy.preload(copy.video_keys, _depth_columns(copy), cache_dir=cache, progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in cache.iterdir()} == files  # read, not written again

    video = next((tmp_path / "copy" / "videos" / IMG).rglob("*.mp4"))
    os.utime(video, ns=(video.stat().st_atime_ns, video.stat().st_mtime_ns + 10**9))
    changed = LeRobotDataset(tmp_path / "copy")
    changed.preload([IMG], cache_dir=cache, progress=False)
    new = sorted(set(p.name for p in cache.iterdir()) - set(files))
    assert len(new) == 1 and new[0].startswith(IMG.replace("/", "_"))
    np.testing.assert_array_equal(changed.episode_video(IMG, 2), first.episode_video(IMG, 2))


def test_concurrent_preloads_share_one_complete_file(root, tmp_path):
    """Two processes preloading at once: both read full frames, and no temporary file is left behind."""
    cache = tmp_path / "cache"
    script = textwrap.dedent(
        f"""
        import sys, numpy as np
        from spatialvla.lerobot_io import LeRobotDataset
        ds = LeRobotDataset({str(root)!r})
        ds.preload([{IMG!r}], cache_dir={str(cache)!r}, progress=False)
        ref = LeRobotDataset({str(root)!r}, cache_episodes=0)
        ok = all(np.array_equal(ds.get_value({IMG!r}, i), ref.get_value({IMG!r}, i)) for i in range(len(ds)))
        sys.exit(0 if ok else 3)
        """
    )
    procs = [subprocess.Popen([sys.executable, "-c", script]) for _ in range(2)]
    assert [p.wait(timeout=300) for p in procs] == [0, 0]
    assert [p.name for p in cache.iterdir() if not p.name.startswith(".")] and not [
        p for p in cache.iterdir() if p.name.startswith(".")
    ]


def test_bad_preload_keys_name_the_problem(root):
    ds = LeRobotDataset(root)
    with pytest.raises(KeyError, match="not a feature"):
        ds.preload(["observation.images.nope"], progress=False)
    with pytest.raises(ValueError, match="expected one of"):
        ds.preload(["action"], progress=False)  # a numeric column is not a video
    with pytest.raises(ValueError, match="column_keys takes numeric columns"):
        ds.preload([], column_keys=[IMG], progress=False)


def test_training_samples_are_the_same_with_a_frame_cache(root, tmp_path):
    """The frame dataset with memory-mapped frames and depth gives the samples it gives without preloading."""
    common = dict(
        dataset_key="ds",
        depth_key=DEPTH,
        intrinsic_feature="observation.intrinsic",
        horizon=4,
        train=True,
        seed=3,
    )
    plain = SpatialVLAFrameDataset(LeRobotDataset(root), **common)
    cached = SpatialVLAFrameDataset(
        LeRobotDataset(root), preload_frames=True, frame_cache_dir=tmp_path, **common
    )
    assert cached.ds._columns.get(DEPTH) is None or isinstance(cached.ds._columns[DEPTH], np.memmap)
    for i in range(len(plain)):
        a, b = plain[i], cached[i]
        assert a.keys() == b.keys()
        for key, value in a.items():
            if isinstance(value, np.ndarray):
                np.testing.assert_array_equal(b[key], value, err_msg=f"{key} of frame {i}")
            else:
                assert b[key] == value, key
    with pytest.raises(ValueError, match="preload_frames=True"):
        SpatialVLAFrameDataset(LeRobotDataset(root), frame_cache_dir=tmp_path, **common)
