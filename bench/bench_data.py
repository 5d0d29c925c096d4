"""Data-loading benchmark: samples/s of ``SpatialVLAFrameDataset`` (video decode + augmentation).

Creates a synthetic 224x224 LeRobot v3 dataset in a temp dir and prints one JSON object with samples/s for
0 and 2 DataLoader workers (fork), sequential and shuffled order, plus raw episode decode frames/s.

    python -m spatialvla.bench.bench_data [--episodes 12 --length 40 --batch-size 16]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np
import torch

from spatialvla.lerobot_io import LeRobotDataset, pick_video_codec, write_synthetic_dataset
from spatialvla.train.data import SpatialVLAFrameDataset


def _loader_rate(ds: SpatialVLAFrameDataset, workers: int, batch_size: int, shuffle: bool) -> float:
    """Samples/s of one full pass (worker start-up included)."""
    gen = torch.Generator().manual_seed(0)
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=batch_size,
        shuffle=shuffle,
        generator=gen,
        num_workers=workers,
        multiprocessing_context="fork" if workers else None,
        timeout=120 if workers else 0,
    )
    t0 = time.perf_counter()
    n = sum(len(b["actions"]) for b in loader)
    return n / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--length", type=int, default=40)
    p.add_argument("--batch-size", type=int, default=16)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        root = write_synthetic_dataset(
            os.path.join(tmp, "bench"), lengths=[args.length] * args.episodes, height=224, width=224
        )
        write_s = time.perf_counter() - t0
        lr = LeRobotDataset(root, cache_episodes=0)
        t0 = time.perf_counter()
        for e in range(lr.num_episodes):
            lr.decode_video("observation.images.image", e)
        decode_fps = len(lr) / (time.perf_counter() - t0)
        result: dict = {
            "benchmark": "data_loading",
            "dataset": {
                "frames": len(lr),
                "episodes": lr.num_episodes,
                "image_hw": [224, 224],
                "codec": pick_video_codec()[1],
                "depth": "uint16 mm 224x224",
                "write_s": round(write_s, 2),
            },
            "episode_decode_frames_per_s": round(decode_fps, 1),
            "batch_size": args.batch_size,
            "samples_per_s": {},
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        }
        for order in ("sequential", "shuffled"):
            for mode, cache in (("episode_cache", 4), ("frame_seek", 0)):
                if order == "sequential" and mode == "frame_seek":
                    continue
                for workers in (0, 2):
                    ds = SpatialVLAFrameDataset(
                        LeRobotDataset(root, cache_episodes=cache),
                        depth_key="observation.depth",
                        intrinsic_feature="observation.intrinsic",
                        horizon=4,
                        train=True,
                        seed=0,
                    )
                    rate = _loader_rate(ds, workers, args.batch_size, order == "shuffled")
                    result["samples_per_s"][f"{order}/{mode}/workers={workers}"] = round(rate, 1)
        ds = SpatialVLAFrameDataset(LeRobotDataset(root), horizon=4, train=False)
        result["samples_per_s"]["sequential/episode_cache/workers=0/no_augment"] = round(
            _loader_rate(ds, 0, args.batch_size, False), 1
        )
        sample = ds[0]
        result["sample_shapes"] = {
            k: list(np.shape(v)) for k, v in sample.items() if isinstance(v, np.ndarray)
        }
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
