"""Small synthetic LeRobot datasets for tests and benchmarks (smooth images, a tilted depth plane)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..conventions import ACTION_DIM_NAMES
from .writer import LeRobotWriter


def synthetic_episode(
    length: int, height: int, width: int, rng: np.random.Generator, K: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """One synthetic episode for tests and benchmarks (smooth images, so video codec error stays small).

    Returns {"observation.images.image": (L,H,W,3) uint8, "action": (L,7) float32 (xyz/rpy deltas and a
    0/1 gripper), "observation.state": (L,8) float32, "observation.depth": (L,H,W) uint16 mm of a tilted
    plane, "observation.intrinsic": (L,3,3) float32}.
    """
    if K is None:
        K = np.array([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1]], dtype=np.float32)
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    t = np.arange(length, dtype=np.float32)[:, None, None]
    phase = rng.uniform(0, 2 * np.pi, size=3)
    img = np.stack(
        [
            127 + 100 * np.sin(u / width * 2 * np.pi + phase[0] + 0.3 * t),
            127 + 100 * np.cos(v / height * 2 * np.pi + phase[1] + 0.2 * t),
            127 + 100 * np.sin((u + v) / (width + height) * 2 * np.pi + phase[2] - 0.25 * t),
        ],
        axis=-1,
    )
    images = np.clip(img, 0, 255).astype(np.uint8)
    # Depth of the plane n . X = d0 seen through K (metres -> uint16 mm), with an invalid corner.
    n = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    rays = np.einsum(
        "ij,hwj->hwi", np.linalg.inv(K.astype(np.float64)), np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1)
    )
    depth_m = 1.5 / (rays @ n)
    depth_mm = np.round(depth_m * 1000).astype(np.uint16)
    depth_mm[: height // 8, : width // 8] = 0
    xyz = np.cumsum(rng.normal(0, 0.01, size=(length, 3)), 0) + rng.normal(0, 0.005, size=(length, 3))
    rpy = rng.normal(0, 0.05, size=(length, 3))
    grip = (np.arange(length) >= rng.integers(1, max(2, length))).astype(np.float64)[:, None]
    action = np.concatenate([xyz, rpy, grip], 1).astype(np.float32)
    state = np.concatenate([np.cumsum(xyz, 0), rpy, grip, grip], 1).astype(np.float32)
    return {
        "observation.images.image": images,
        "action": action,
        "observation.state": state,
        "observation.depth": np.repeat(depth_mm[None], length, 0),
        "observation.intrinsic": np.repeat(K[None].astype(np.float32), length, 0),
    }


def write_synthetic_dataset(
    root: str | os.PathLike,
    lengths: Sequence[int] = (10, 14, 18),
    height: int = 64,
    width: int = 64,
    fps: int = 10,
    seed: int = 0,
    depth: bool = True,
    depth_storage: str = "video",
    intrinsic_storage: str = "flat",
) -> Path:
    """Write a small synthetic LeRobot v3.0 dataset (see ``synthetic_episode``); returns its root.

    ``depth_storage`` / ``intrinsic_storage``: as ``LeRobotWriter`` (default: LeRobot's depth video and a
    flat K, the layout LeRobot's loader and tools handle)."""
    rng = np.random.default_rng(seed)
    features: dict[str, dict[str, Any]] = {
        "observation.images.image": {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
        },
        "action": {
            "dtype": "float32",
            "shape": [7],
            "names": list(ACTION_DIM_NAMES),
        },
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
        "observation.intrinsic": {"dtype": "float32", "shape": [3, 3], "names": None},
    }
    if depth:
        features["observation.depth"] = {
            "dtype": "uint16",
            "shape": [height, width],
            "names": ["height", "width"],
        }
    writer = LeRobotWriter(
        root,
        fps,
        features,
        robot_type="synthetic",
        depth_storage=depth_storage,
        intrinsic_storage=intrinsic_storage,
    )
    tasks = ["pick up the red block", "open the drawer", "push the button"]
    for e, length in enumerate(lengths):
        frames = synthetic_episode(int(length), height, width, rng)
        if not depth:
            frames.pop("observation.depth")
        writer.add_episode(frames, tasks[e % len(tasks)])
    return writer.finalize()
