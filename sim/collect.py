"""``spatialvla-collect``: MetaWorld scripted-expert demonstrations -> a LeRobot v3 dataset.

    spatialvla-collect --tasks reach push --episodes 50 push=80 --seed 0 --image-size 224 --camera corner4 \
        --workers 2 --action-noise-m 0.002 --out data/mw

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
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..atomic import write_json
from ..conventions import ACTION_DIM_NAMES
from ..lerobot_io import depth_to_mm
from .metaworld_env import ACTION_SCALE_M, CameraSpec, MetaWorldEnv

__all__ = ["collect", "main", "dataset_features", "rollout_expert", "parse_crop", "parse_episodes"]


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
            "names": list(ACTION_DIM_NAMES),
        },
    }


def rollout_expert(
    env: MetaWorldEnv,
    config_index: int,
    max_steps: int,
    action_noise_m: float = 0.0,
    rng: np.random.Generator | None = None,
) -> tuple[dict[str, np.ndarray], bool]:
    """One expert episode from configuration ``config_index``: (frames by feature, success).

    ``action_noise_m`` > 0 executes the expert's action plus N(0, action_noise_m^2) metres per step on xyz
    (clipped to the action box) while recording the expert's clean action (DART-style noise injection: the
    demos then cover the small drifts a learned policy makes, each labelled with the expert's correction).
    """
    if action_noise_m < 0:
        raise ValueError(f"action_noise_m must be >= 0 metres, got {action_noise_m}")
    if action_noise_m > 0 and rng is None:
        raise ValueError("action_noise_m > 0 needs an rng (seeded per episode for reproducible demos)")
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
        executed = action
        if action_noise_m > 0:
            executed = action.copy()
            noise = rng.normal(0.0, action_noise_m, size=3)
            executed[:3] = np.clip(action[:3] + noise, -env.action_scale_m, env.action_scale_m)
        obs, _, terminated, truncated, info = env.step(executed)
        if info["success"]:
            success = True
            break
        if terminated or truncated:
            break
    from ..inputs_spatialvla import check_depth_plausible  # imports torch: not at module level

    episode = {k: np.stack(v) for k, v in frames.items()}
    check_depth_plausible(  # the renderer's metres -> millimetres, once per episode (a frame subsample)
        episode["observation.depth"], declared_unit="mm", opt_out=None,
        name=f"{env.task}: simulator depth of configuration {config_index} (camera {env.renderer.spec.name!r})",
    )  # fmt: skip
    return episode, success


def _collect_task(job: dict) -> tuple[list[dict[str, np.ndarray]], dict]:
    """Successful demos of one task (runs in a worker process when ``workers`` > 1).

    Returns (episodes' frames, the task's summary). Each episode's noise generator is seeded by
    (seed, task, configuration) so a dataset does not depend on the number of workers.
    """
    import zlib

    task, episodes, attempts = job["task"], job["episodes"], job["attempts"]
    env = MetaWorldEnv(
        task,
        job["seed"],
        "train",
        CameraSpec(**job["spec"]),
        max_episode_steps=job["max_steps"],
        num_configurations=attempts,
        action_scale_m=job["action_scale_m"],
    )
    kept: list[dict[str, np.ndarray]] = []
    dropped: list[int] = []
    task_key = zlib.crc32(task.encode())
    for i in range(attempts):
        if len(kept) == episodes:
            break
        rng = np.random.default_rng([job["seed"], task_key, i])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the experts warn that their gains exceed the action box
            frames, success = rollout_expert(env, i, job["max_steps"], job["action_noise_m"], rng)
        if success:
            kept.append(frames)
        else:
            dropped.append(i)
    instruction = env.instruction
    env.close()
    lengths = [len(f["action"]) for f in kept]
    summary = {
        "instruction": instruction,
        "episodes": len(kept),
        "dropped": len(dropped),
        "dropped_config_indices": dropped,
        "frames": int(sum(lengths)),
        "mean_length": float(np.mean(lengths)) if lengths else None,
    }
    return kept, summary


def parse_episodes(items: Sequence[str] | int, tasks: Sequence[str]) -> dict[str, int]:
    """``--episodes`` values -> {task: demos}: a bare integer is the default, ``TASK=N`` overrides one task.

    ``["150", "reach=300"]`` with tasks (reach, push) -> {reach: 300, push: 150}.
    """
    if isinstance(items, int):
        items = [str(items)]
    default: int | None = None
    per_task: dict[str, int] = {}
    for item in items:
        name, sep, value = str(item).rpartition("=")
        try:
            n = int(value)
        except ValueError:
            raise ValueError(f"--episodes: {item!r} is neither N nor TASK=N") from None
        if n < 1:
            raise ValueError(f"--episodes: {item!r} asks for {n} demos; give at least 1")
        if not sep:
            default = n
        elif name not in tasks:
            raise ValueError(f"--episodes: {name!r} is not one of --tasks {list(tasks)}")
        else:
            per_task[name] = n
    missing = [t for t in tasks if t not in per_task and default is None]
    if missing:
        raise ValueError(f"--episodes: no count for {missing}; give a default N or TASK=N for each")
    return {t: per_task.get(t, default) for t in tasks}  # type: ignore[misc]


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
    episodes: int | Mapping[str, int] | Sequence[str],
    out: str | Path,
    seed: int = 0,
    image_size: int = 224,
    camera: str = "corner4",
    crop: tuple[float, float, float, float] | None = None,
    max_steps: int = 200,
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    action_noise_m: float = 0.0,
    workers: int = 1,
    action_scale_m: float = ACTION_SCALE_M,
    depth_storage: str = "video",
) -> dict:
    """Collect successful expert demos per task into a LeRobot v3 dataset at ``out``.

    ``episodes``: one count for every task, {task: count}, or ``--episodes`` strings (see
    ``parse_episodes``). ``workers`` > 1 rolls tasks out in that many processes (rendering and the expert
    run there; the writer, video encoding included, stays here), the dataset identical to ``workers=1``.
    ``action_scale_m``: the robot's largest step in metres (``MetaWorldEnv``; another value = another robot).
    ``depth_storage``: ``"video"`` (LeRobot's native depth video, 12-bit log codes, <= 1.4 mm off between
    0.2 and 5 m) or ``"uint16"`` (lossless millimetres, the layout the shipped policy was trained on).
    Returns the summary written to ``meta/collect.json`` (kept / dropped per task, frames, seconds).
    """
    from tqdm.auto import tqdm

    from ..lerobot_io import LeRobotWriter

    counts = dict(episodes) if isinstance(episodes, Mapping) else parse_episodes(episodes, tasks)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    if (out / "meta" / "info.json").exists() and not overwrite:
        raise FileExistsError(f"{out} already holds a dataset; pass --overwrite to replace it")
    if out.exists():
        shutil.rmtree(out)
    spec = CameraSpec(name=camera, image_size=int(image_size), crop=crop)
    jobs = [
        {
            "task": task,
            "episodes": counts[task],
            "attempts": int(max_attempts or 2 * counts[task]),
            "seed": seed,
            "spec": {"name": spec.name, "image_size": spec.image_size, "crop": spec.crop},
            "max_steps": max_steps,
            "action_noise_m": float(action_noise_m),
            "action_scale_m": float(action_scale_m),
        }
        for task in tasks
    ]
    writer = LeRobotWriter(
        out,
        fps=80,
        features=dataset_features(image_size),
        robot_type="sawyer_metaworld",
        depth_storage=depth_storage,
    )
    summary: dict = {
        "tasks": {},
        "seed": seed,
        "image_size": image_size,
        "camera": camera,
        "crop": crop,
        "max_steps": max_steps,
        "action_noise_m": float(action_noise_m),
        "action_scale_m": float(action_scale_m),
        "split": "train",
    }
    t0 = time.perf_counter()
    bar = tqdm(total=len(tasks), desc="collect", unit="task", disable=not progress)
    pool = None
    if workers > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(min(workers, len(jobs)))
        results = pool.imap(_collect_task, jobs)  # ordered: episodes are written in task order
    else:
        results = map(_collect_task, jobs)
    try:
        for job, (kept, task_summary) in zip(jobs, results):
            for frames in kept:
                writer.add_episode(frames, task_summary["instruction"])
            summary["tasks"][job["task"]] = task_summary
            if task_summary["episodes"] < job["episodes"]:
                warnings.warn(
                    f"{job['task']}: only {task_summary['episodes']} successful demos in "
                    f"{job['attempts']} configurations",
                    stacklevel=2,
                )
            bar.update(1)
            bar.set_postfix(task=job["task"], episodes=task_summary["episodes"])
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    bar.close()
    writer.finalize()
    seconds = time.perf_counter() - t0
    total = sum(t["frames"] for t in summary["tasks"].values())
    summary.update(frames=total, seconds=round(seconds, 2), frames_per_s=round(total / max(seconds, 1e-9), 1))
    write_json(out / "meta" / "collect.json", summary)
    return summary


def build_parser() -> argparse.ArgumentParser:
    from ..cli_errors import DefaultsHelpFormatter

    p = argparse.ArgumentParser(
        prog="spatialvla-collect",
        description=__doc__.split("\n\n")[0],
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("--tasks", nargs="+", required=True, help="MetaWorld task names (reach push ...)")
    p.add_argument(
        "--episodes",
        nargs="+",
        default=["50"],
        help="successful demos per task: N for every task and/or TASK=N overrides (150 reach=300)",
    )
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
    p.add_argument(
        "--action-noise-m",
        type=float,
        default=0.0,
        help="std (metres/step) of Gaussian noise added to the executed xyz; the clean expert action is stored",
    )
    p.add_argument(
        "--action-scale-m",
        type=float,
        default=ACTION_SCALE_M,
        help="metres the hand moves per unit MetaWorld action (its largest step; MetaWorld's 0.01): another robot",
    )
    p.add_argument("--workers", type=int, default=1, help="processes rolling tasks out in parallel")
    p.add_argument(
        "--depth-storage",
        choices=("video", "uint16"),
        default="video",
        help="depth as LeRobot's native depth video (12-bit log codes) or as lossless uint16 millimetres",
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
        action_noise_m=args.action_noise_m,
        workers=args.workers,
        action_scale_m=args.action_scale_m,
        depth_storage=args.depth_storage,
    )
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    from ..cli_errors import run_main

    sys.exit(run_main(main, "spatialvla-collect"))
