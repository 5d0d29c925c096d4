"""``spatialvla-collect``: MetaWorld scripted-expert demonstrations -> a LeRobot v3 dataset.

    spatialvla-collect --tasks reach push --episodes 50 --seed 0 --image-size 224 --camera corner4 --out data/mw

Features (one dataset frame per environment step, no action repeat):

- ``observation.images.image``: video, upright RGB (H, W, 3)
- ``observation.depth``: uint16 millimetres (H, W), 0 = invalid (background)
- ``observation.intrinsic``: float32 (3, 3) K of the stored image
- ``observation.state``: float32 (39,) MetaWorld observation vector (hand xyz first)
- ``action``: float32 (7,) our action (``sim.metaworld_env.from_metaworld_action`` of the expert's clipped
  action): xyz metres per step, zero rotation, gripper 1 = open
- the episode's task is the instruction.

Configurations come from the ``train`` split of ``--seed`` (``spatialvla-eval`` uses the held-out split).
An episode that does not reach ``info["success"]`` within ``--max-steps`` is dropped (counted in the
summary) and the next configuration is tried, so every task gets ``--episodes`` successful demos (up to
``--max-attempts`` configurations). ``meta/collect.json`` records the command, counts and timing.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .metaworld_env import CameraSpec, MetaWorldEnv

__all__ = ["collect", "main", "dataset_features", "rollout_expert", "parse_crop"]


def dataset_features(image_size: int) -> dict[str, dict]:
    """The LeRobot feature table of a collected dataset."""
    s = int(image_size)
    return {
        "observation.images.image": {
            "dtype": "video",
            "shape": [s, s, 3],
            "names": ["height", "width", "channels"],
        },
        "observation.depth": {"dtype": "uint16", "shape": [s, s], "names": ["height", "width"]},
        "observation.intrinsic": {"dtype": "float32", "shape": [3, 3], "names": None},
        "observation.state": {"dtype": "float32", "shape": [39], "names": None},
        "action": {
            "dtype": "float32",
            "shape": [7],
            "names": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"],
        },
    }


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres (0 = invalid) -> uint16 millimetres (0 = invalid); raises if a depth exceeds 65.535 m."""
    if np.nanmax(depth_m, initial=0.0) > 65.535:
        raise ValueError("depth beyond 65.535 m cannot be stored as uint16 millimetres")
    return np.round(np.nan_to_num(depth_m, nan=0.0) * 1000.0).astype(np.uint16)


def rollout_expert(
    env: MetaWorldEnv, config_index: int, max_steps: int
) -> tuple[dict[str, np.ndarray], bool]:
    """One expert episode from configuration ``config_index``: (frames by feature, success)."""
    obs, _ = env.reset(options={"config_index": config_index})
    frames: dict[str, list] = {k: [] for k in dataset_features(env.renderer.spec.image_size)}
    success = False
    for _ in range(max_steps):
        action = env.expert_action()
        frames["observation.images.image"].append(obs["image"])
        frames["observation.depth"].append(depth_to_mm(obs["depth_m"]))
        frames["observation.intrinsic"].append(obs["intrinsic"])
        frames["observation.state"].append(obs["state"])
        frames["action"].append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if info["success"]:
            success = True
            break
        if terminated or truncated:
            break
    return {k: np.stack(v) for k, v in frames.items()}, success


def parse_crop(text: str | None) -> tuple[float, float, float, float] | None:
    """``"top,left,height,width"`` fractions -> tuple (None for None / "none")."""
    if text is None or text.lower() == "none":
        return None
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(
            f"--crop needs 4 comma-separated fractions top,left,height,width; got {text!r}"
        )
    return tuple(parts)  # type: ignore[return-value]


def collect(
    tasks: Sequence[str],
    episodes: int,
    out: str | Path,
    seed: int = 0,
    image_size: int = 224,
    camera: str = "corner4",
    crop: tuple[float, float, float, float] | None = None,
    max_steps: int = 200,
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Collect ``episodes`` successful expert demos per task into a LeRobot v3 dataset at ``out``.

    Returns the summary written to ``meta/collect.json`` (kept / dropped per task, frames, seconds).
    """
    from tqdm.auto import tqdm

    from ..train.lerobot_dataset import LeRobotWriter

    out = Path(out)
    if (out / "meta" / "info.json").exists() and not overwrite:
        raise FileExistsError(f"{out} already holds a dataset; pass --overwrite to replace it")
    if out.exists():
        shutil.rmtree(out)
    attempts = int(max_attempts or 2 * episodes)
    spec = CameraSpec(name=camera, image_size=int(image_size), crop=crop)
    writer = LeRobotWriter(out, fps=80, features=dataset_features(image_size), robot_type="sawyer_metaworld")
    summary: dict = {
        "tasks": {},
        "seed": seed,
        "image_size": image_size,
        "camera": camera,
        "crop": crop,
        "max_steps": max_steps,
        "split": "train",
    }
    t0 = time.perf_counter()
    bar = tqdm(total=episodes * len(tasks), desc="collect", unit="ep", disable=not progress)
    for task in tasks:
        env = MetaWorldEnv(
            task, seed, "train", spec, max_episode_steps=max_steps, num_configurations=attempts
        )
        kept, dropped, frames_n, lengths = 0, [], 0, []
        for i in range(attempts):
            if kept == episodes:
                break
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the experts warn that their gains exceed the action box
                frames, success = rollout_expert(env, i, max_steps)
            if not success:
                dropped.append(i)
                continue
            writer.add_episode(frames, env.instruction)
            kept += 1
            frames_n += len(frames["action"])
            lengths.append(len(frames["action"]))
            bar.update(1)
            bar.set_postfix(task=task, dropped=len(dropped))
        env.close()
        summary["tasks"][task] = {
            "instruction": env.instruction,
            "episodes": kept,
            "dropped": len(dropped),
            "dropped_config_indices": dropped,
            "frames": frames_n,
            "mean_length": float(np.mean(lengths)) if lengths else None,
        }
        if kept < episodes:
            warnings.warn(f"{task}: only {kept} successful demos in {attempts} configurations", stacklevel=2)
    bar.close()
    writer.finalize()
    seconds = time.perf_counter() - t0
    total = sum(t["frames"] for t in summary["tasks"].values())
    summary.update(frames=total, seconds=round(seconds, 2), frames_per_s=round(total / max(seconds, 1e-9), 1))
    (out / "meta" / "collect.json").write_text(json.dumps(summary, indent=2))
    return summary


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="spatialvla-collect", description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", required=True, help="MetaWorld task names (reach push ...)")
    p.add_argument("--episodes", type=int, default=50, help="successful demos per task")
    p.add_argument("--seed", type=int, default=0, help="configuration seed (train split)")
    p.add_argument("--image-size", type=int, default=224, help="stored image side in pixels")
    p.add_argument("--camera", default="corner4", help="MetaWorld camera name")
    p.add_argument(
        "--crop",
        type=parse_crop,
        default=None,
        help="crop of the rendered frame before resizing: top,left,height,width fractions",
    )
    p.add_argument("--max-steps", type=int, default=200, help="an episode longer than this is dropped")
    p.add_argument(
        "--max-attempts", type=int, default=None, help="configurations tried per task (2x episodes)"
    )
    p.add_argument("--out", required=True, help="output dataset folder")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    summary = collect(
        args.tasks,
        args.episodes,
        args.out,
        seed=args.seed,
        image_size=args.image_size,
        camera=args.camera,
        crop=args.crop,
        max_steps=args.max_steps,
        max_attempts=args.max_attempts,
        overwrite=args.overwrite,
    )
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
