"""``spatialvla-collect``: MetaWorld scripted-expert demonstrations -> a LeRobot v3 dataset.

    spatialvla-collect --tasks reach push --episodes 50 push=80 --seed 0 --image-size 224 --camera corner4 \
        --workers 2 --action-noise-m 0.002 --out data/mw
    spatialvla-collect --tasks push --episodes 50 --cameras corner4 gripperPOV --image-size 128 \
        --crop 0.14,0.28,0.68,0.68 none --out data/mw2

Features (one dataset frame per environment step, no action repeat). One camera (``--camera``):

- ``observation.images.image``: video, upright RGB (H, W, 3)
- ``observation.depth``: depth in millimetres (H, W), 0 = invalid (background); LeRobot's depth video or
  uint16 (``--depth-storage``)
- ``observation.intrinsic``: float32 K of the stored image, [9] row-major (read back as (3, 3))

Several cameras (``--cameras A B ...``, any number, also one), per camera ``<cam>``:

- ``observation.images.<cam>``, ``observation.depth.<cam>``, ``observation.intrinsic.<cam>`` as above
- ``observation.extrinsic.<cam>``: float32 [16] row-major ``T_robot_from_cam`` of the frame (OpenCV camera
  axes, metres; MetaWorld's world frame is the robot frame; a hand camera's moves every step)

Both layouts:

- ``observation.state``: float32 (4,) robot state ``[hand_x, hand_y, hand_z, gripper_opening]`` (hand
  position in metres, robot frame; MetaWorld's normalised finger distance); no object or goal positions
- ``action``: float32 (7,) our action (``sim.metaworld_env.from_metaworld_action`` of the expert's clipped
  action): xyz metres per step, zero rotation, gripper 1 = open
- the episode's task is the instruction.

Configurations come from the ``train`` split of ``--seed`` (``spatialvla-eval`` uses the held-out split).
An episode that does not reach ``info["success"]`` within ``--max-steps`` is dropped (counted in the
summary) and the next configuration is tried, so every task gets ``--episodes`` successful demos (up to
``--max-attempts`` configurations). ``meta/collect.json`` records the settings (cameras included), counts and timing.
"""

from __future__ import annotations

import argparse
import itertools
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
from .metaworld_env import ACTION_SCALE_M, STATE_NAMES, CameraSpec, MetaWorldEnv, check_camera_names
from .tasks import task_instruction

__all__ = [
    "collect",
    "main",
    "dataset_features",
    "camera_feature_keys",
    "camera_specs",
    "rollout_expert",
    "parse_crop",
    "parse_episodes",
    "EXTRINSIC_NAMES",
    "LAYOUTS",
]

#: "single": today's one-camera names (``observation.images.image`` ...); "cameras": per-camera names
LAYOUTS = ("single", "cameras")
#: names of a flat (16,) extrinsic feature: T_robot_from_cam row-major
EXTRINSIC_NAMES = [f"t{row}{col}" for row in range(4) for col in range(4)]
Crop = tuple[float, float, float, float]


def camera_feature_keys(camera: str, layout: str) -> dict[str, str]:
    """{"image", "depth", "intrinsic"[, "extrinsic"]} -> the feature names of camera ``camera``."""
    if layout == "single":
        return {
            "image": "observation.images.image",
            "depth": "observation.depth",
            "intrinsic": "observation.intrinsic",
        }
    if layout == "cameras":
        return {
            role: f"observation.{prefix}.{camera}"
            for role, prefix in (
                ("image", "images"),
                ("depth", "depth"),
                ("intrinsic", "intrinsic"),
                ("extrinsic", "extrinsic"),
            )
        }
    raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")


def _layout_of(specs: Sequence[CameraSpec], layout: str | None) -> str:
    layout = layout or ("single" if len(specs) == 1 else "cameras")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if layout == "single" and len(specs) != 1:
        raise ValueError(f"the single-camera layout holds one camera, got {[s.name for s in specs]}")
    return layout


def dataset_features(
    cameras: int | CameraSpec | Sequence[CameraSpec], layout: str | None = None
) -> dict[str, dict]:
    """The LeRobot feature table of a collected dataset.

    ``cameras``: the cameras in order (an int: one ``corner4`` camera of that image size). ``layout``:
    ``"single"`` (today's names; one camera) or ``"cameras"`` (per-camera names with extrinsics); default
    ``"single"`` for one camera, else ``"cameras"``.
    """
    if isinstance(cameras, int):
        cameras = CameraSpec(image_size=int(cameras))
    specs = [cameras] if isinstance(cameras, CameraSpec) else list(cameras)
    layout = _layout_of(specs, layout)
    features: dict[str, dict] = {}
    for spec in specs:
        s = int(spec.image_size)
        keys = camera_feature_keys(spec.name, layout)
        features[keys["image"]] = {
            "dtype": "video",
            "shape": [s, s, 3],
            "names": ["height", "width", "channels"],
        }
        features[keys["depth"]] = {"dtype": "uint16", "shape": [s, s], "names": ["height", "width"]}
        features[keys["intrinsic"]] = {"dtype": "float32", "shape": [3, 3], "names": None}
        if "extrinsic" in keys:
            features[keys["extrinsic"]] = {"dtype": "float32", "shape": [16], "names": list(EXTRINSIC_NAMES)}
    features["observation.state"] = {
        "dtype": "float32",
        "shape": [len(STATE_NAMES)],
        "names": list(STATE_NAMES),
    }
    features["action"] = {"dtype": "float32", "shape": [7], "names": list(ACTION_DIM_NAMES)}
    return features


def _frame(obs: dict, camera_names: Sequence[str], layout: str) -> dict[str, np.ndarray]:
    """One observation -> {feature: value} (depth as uint16 millimetres, extrinsic flat row-major)."""
    out = {"observation.state": obs["state"]}
    for name in camera_names:
        cam, keys = obs["cameras"][name], camera_feature_keys(name, layout)
        out[keys["image"]] = cam["image"]
        out[keys["depth"]] = depth_to_mm(cam["depth_m"])
        out[keys["intrinsic"]] = cam["intrinsic"]
        if "extrinsic" in keys:
            out[keys["extrinsic"]] = cam["extrinsic"].reshape(16)
    return out


def rollout_expert(
    env: MetaWorldEnv,
    config_index: int,
    max_steps: int,
    action_noise_m: float = 0.0,
    rng: np.random.Generator | None = None,
    layout: str | None = None,
) -> tuple[dict[str, np.ndarray], bool]:
    """One expert episode from configuration ``config_index``: (frames by feature, success).

    The frames hold every feature of ``dataset_features(env.camera_specs, layout)`` (L, *shape) and
    ``metaworld_obs`` (L, 39) float32, the MetaWorld vector the expert read (not a dataset feature: it
    holds object and goal positions).

    ``action_noise_m`` > 0 executes the expert's action plus N(0, action_noise_m^2) metres per step on xyz
    (clipped to the action box) while recording the expert's clean action (DART-style noise injection: the
    demos then cover the small drifts a learned policy makes, each labelled with the expert's correction).
    """
    if action_noise_m < 0:
        raise ValueError(f"action_noise_m must be >= 0 metres, got {action_noise_m}")
    if action_noise_m > 0 and rng is None:
        raise ValueError("action_noise_m > 0 needs an rng (seeded per episode for reproducible demos)")
    layout = _layout_of(env.camera_specs, layout)
    obs, _ = env.reset(options={"config_index": config_index})
    frames: dict[str, list] = {k: [] for k in [*dataset_features(env.camera_specs, layout), "metaworld_obs"]}
    success = False
    for _ in range(max_steps):
        action = env.expert_action()
        for key, value in _frame(obs, env.camera_names, layout).items():
            frames[key].append(value)
        frames["metaworld_obs"].append(obs["metaworld_obs"])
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
    episode = {k: np.stack(v) for k, v in frames.items()}
    _check_depth(episode, env, config_index, layout)
    return episode, success


def _check_depth(episode: dict[str, np.ndarray], env: MetaWorldEnv, config_index: int, layout: str) -> None:
    """The renderer's metres -> millimetres, once per episode and camera (a frame subsample)."""
    from ..inputs_spatialvla import check_depth_plausible  # imports torch: not at module level

    for name in env.camera_names:
        check_depth_plausible(
            episode[camera_feature_keys(name, layout)["depth"]], declared_unit="mm", opt_out=None,
            name=f"{env.task}: simulator depth of configuration {config_index} (camera {name!r})",
        )  # fmt: skip


#: configurations a worker rolls out per job: a job's demos (about 10 MB per episode and camera at 128 px)
#: travel to the writer as soon as the block is done, so memory does not grow with a task's demo count
BLOCK_CONFIGURATIONS = 8

#: a worker process's environments, one per (task, cameras, settings): built once, reused by its blocks
_WORKER_ENVS: dict[str, MetaWorldEnv] = {}


def _worker_env(job: dict) -> MetaWorldEnv:
    key = json.dumps(
        {k: job[k] for k in ("task", "seed", "specs", "max_steps", "attempts", "action_scale_m")}
    )
    if key not in _WORKER_ENVS:
        _WORKER_ENVS[key] = MetaWorldEnv(
            job["task"],
            job["seed"],
            "train",
            [CameraSpec(**spec) for spec in job["specs"]],
            max_episode_steps=job["max_steps"],
            num_configurations=job["attempts"],
            action_scale_m=job["action_scale_m"],
        )
    return _WORKER_ENVS[key]


def bounded_imap(pool, fn, items, window: int):
    """``pool.imap(fn, items)`` with at most ``window`` results in flight: the writer (video encoding, in
    this process) is slower than the workers, and ``imap`` would buffer every finished block in memory."""
    from collections import deque

    items = iter(items)
    pending = deque(pool.apply_async(fn, (item,)) for item in itertools.islice(items, window))
    while pending:
        result = pending.popleft().get()
        for item in itertools.islice(items, 1):
            pending.append(pool.apply_async(fn, (item,)))
        yield result


def _close_worker_envs() -> None:
    for env in _WORKER_ENVS.values():
        env.close()
    _WORKER_ENVS.clear()


def _collect_block(job: dict) -> list[tuple[int, dict[str, np.ndarray] | None]]:
    """Expert rollouts of configurations ``job["first"]`` .. ``job["stop"] - 1`` of one task (in a worker
    process when ``workers`` > 1): ``(configuration, frames or None if it failed)`` in order. Each episode's
    noise generator is seeded by (seed, task, configuration), so a dataset does not depend on the number of
    workers or on the block size."""
    import zlib

    env = _worker_env(job)
    features = dataset_features(env.camera_specs, job["layout"])
    task_key = zlib.crc32(job["task"].encode())
    out: list[tuple[int, dict[str, np.ndarray] | None]] = []
    for i in range(job["first"], job["stop"]):
        rng = np.random.default_rng([job["seed"], task_key, i])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the experts warn that their gains exceed the action box
            frames, success = rollout_expert(
                env, i, job["max_steps"], job["action_noise_m"], rng, layout=job["layout"]
            )
        out.append((i, {k: frames[k] for k in features} if success else None))
    return out


def _collect_task(job: dict, run_blocks, write) -> dict:
    """The first ``job["episodes"]`` successful demos of one task, configuration by configuration (blocks of
    :data:`BLOCK_CONFIGURATIONS` run by ``run_blocks``, an ordered map; each kept episode goes to ``write``
    at once). Returns the task's summary; the demos are those a one-by-one loop would keep."""
    want, attempts = job["episodes"], job["attempts"]
    kept_lengths: list[int] = []
    dropped: list[int] = []
    first = 0
    while len(kept_lengths) < want and first < attempts:
        need = want - len(kept_lengths)  # at least this many more configurations; failures add blocks
        stop = min(attempts, first + need)
        blocks = [
            {**job, "first": a, "stop": min(stop, a + BLOCK_CONFIGURATIONS)}
            for a in range(first, stop, BLOCK_CONFIGURATIONS)
        ]
        for block in run_blocks(_collect_block, blocks):
            for index, frames in block:
                if len(kept_lengths) == want:
                    break
                if frames is None:
                    dropped.append(index)
                else:
                    write(frames)
                    kept_lengths.append(len(frames["action"]))
        first = stop
    return {
        "episodes": len(kept_lengths),
        "dropped": len(dropped),
        "dropped_config_indices": dropped,
        "frames": int(sum(kept_lengths)),
        "mean_length": float(np.mean(kept_lengths)) if kept_lengths else None,
    }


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


def parse_crop(text: str | None) -> Crop | None:
    """``"top,left,height,width"`` fractions -> tuple (None for None / "none")."""
    if text is None or text.lower() == "none":
        return None
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(
            f"--crop needs 4 comma-separated fractions top,left,height,width (or none); got {text!r}"
        )
    return tuple(parts)  # type: ignore[return-value]


def _is_crop(value) -> bool:
    return value is None or (
        isinstance(value, Sequence) and len(value) == 4 and all(isinstance(v, (int, float)) for v in value)
    )


def _per_camera_crops(crop: Crop | None | Sequence[Crop | None], n: int) -> list[Crop | None]:
    """One crop for every camera, or one per camera (``None``: the whole frame)."""
    if _is_crop(crop):
        return [None if crop is None else tuple(float(v) for v in crop)] * n  # type: ignore[union-attr]
    crops = list(crop)  # type: ignore[arg-type]
    if not all(_is_crop(c) for c in crops) or len(crops) not in (1, n):
        raise ValueError(
            f"crop: give one (top, left, height, width) crop or None for every camera, or one per camera "
            f"({n}); got {crop!r}"
        )
    return [None if c is None else tuple(float(v) for v in c) for c in crops] * (n // len(crops))


def camera_specs(
    camera: str | None,
    cameras: Sequence[str] | None,
    image_size: int,
    crop: Crop | None | Sequence[Crop | None] = None,
) -> tuple[list[CameraSpec], str]:
    """(the cameras to render, the dataset layout) of ``collect``'s camera arguments: ``camera`` (one,
    today's ``single`` layout; default corner4) or ``cameras`` (any number, the ``cameras`` layout), each
    at ``image_size`` with ``crop`` (one for all, or one per camera)."""
    if camera is not None and cameras is not None:
        raise ValueError(f"give camera ({camera!r}) or cameras ({list(cameras)}), not both")
    if cameras is not None and (isinstance(cameras, str) or len(cameras) == 0):
        raise ValueError(f"cameras must be a non-empty list of camera names, got {cameras!r}")
    names, layout = ([camera or "corner4"], "single") if cameras is None else (list(cameras), "cameras")
    crops = _per_camera_crops(crop, len(names))
    return [CameraSpec(name=n, image_size=int(image_size), crop=c) for n, c in zip(names, crops)], layout


def collect(
    tasks: Sequence[str],
    episodes: int | Mapping[str, int] | Sequence[str],
    out: str | Path,
    seed: int = 0,
    image_size: int = 224,
    camera: str | None = None,
    crop: Crop | None | Sequence[Crop | None] = None,
    max_steps: int = 200,
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    action_noise_m: float = 0.0,
    workers: int = 1,
    action_scale_m: float = ACTION_SCALE_M,
    depth_storage: str = "video",
    cameras: Sequence[str] | None = None,
) -> dict:
    """Collect successful expert demos per task into a LeRobot v3 dataset at ``out``.

    ``episodes``: one count for every task, {task: count}, or ``--episodes`` strings (see
    ``parse_episodes``). ``camera``: one camera (default corner4), today's feature names; ``cameras``:
    several (or one) with per-camera names and extrinsics (module docstring); ``crop``: one crop for every
    camera or one per camera. ``workers`` > 1 rolls tasks out in that many processes (rendering and the
    expert run there; the writer, video encoding included, stays here), the dataset identical to
    ``workers=1``. ``action_scale_m``: the robot's largest step in metres (``MetaWorldEnv``; another value =
    another robot). ``depth_storage``: ``"video"`` (LeRobot's native depth video, 12-bit log codes,
    <= 1.4 mm off between 0.2 and 5 m) or ``"uint16"`` (lossless millimetres, the layout the shipped policy
    was trained on), for every camera. Returns the summary written to ``meta/collect.json`` (kept / dropped
    per task, frames, seconds).
    """
    from tqdm.auto import tqdm

    from ..lerobot_io import LeRobotWriter

    counts = dict(episodes) if isinstance(episodes, Mapping) else parse_episodes(episodes, tasks)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    specs, layout = camera_specs(camera, cameras, image_size, crop)
    for task in tasks:
        check_camera_names(task, [s.name for s in specs])
    out = Path(out)
    if (out / "meta" / "info.json").exists() and not overwrite:
        raise FileExistsError(f"{out} already holds a dataset; pass --overwrite to replace it")
    if out.exists():
        shutil.rmtree(out)
    spec_dicts = [{"name": s.name, "image_size": s.image_size, "crop": s.crop} for s in specs]
    jobs = [
        {
            "task": task,
            "episodes": counts[task],
            "attempts": int(max_attempts or 2 * counts[task]),
            "seed": seed,
            "specs": spec_dicts,
            "layout": layout,
            "max_steps": max_steps,
            "action_noise_m": float(action_noise_m),
            "action_scale_m": float(action_scale_m),
        }
        for task in tasks
    ]
    writer = LeRobotWriter(
        out,
        fps=80,
        features=dataset_features(specs, layout),
        robot_type="sawyer_metaworld",
        depth_storage=depth_storage,
    )
    summary: dict = {"tasks": {}, "seed": seed, "image_size": image_size}
    if layout == "single":  # the keys of a single-camera collection, as before
        summary.update(camera=specs[0].name, crop=specs[0].crop)
    summary.update(
        cameras=spec_dicts,
        camera_layout=layout,
        max_steps=max_steps,
        action_noise_m=float(action_noise_m),
        action_scale_m=float(action_scale_m),
        split="train",
    )
    t0 = time.perf_counter()
    bar = tqdm(total=len(tasks), desc="collect", unit="task", disable=not progress)
    pool = None
    if workers > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(int(workers))

        def run_blocks(fn, blocks):  # ordered: episodes are written in configuration order
            return bounded_imap(pool, fn, blocks, window=2 * int(workers))

    else:
        run_blocks = map
    try:
        for job in jobs:
            instruction = task_instruction(job["task"])
            task_summary = {"instruction": instruction}
            task_summary.update(
                _collect_task(job, run_blocks, lambda frames, t=instruction: writer.add_episode(frames, t))
            )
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
        _close_worker_envs()  # the environments of a one-process collection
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
    p.add_argument("--image-size", type=int, default=224, help="stored image side in pixels (every camera)")
    views = p.add_mutually_exclusive_group()
    views.add_argument(
        "--camera",
        default="corner4",
        help="one MetaWorld camera, single-camera feature names (observation.images.image ...)",
    )
    views.add_argument(
        "--cameras",
        nargs="+",
        default=None,
        metavar="CAMERA",
        help="MetaWorld cameras in order (corner4 gripperPOV ...): per-camera features observation.images.<cam>, "
        "observation.depth.<cam>, observation.intrinsic.<cam>, observation.extrinsic.<cam>",
    )
    p.add_argument(
        "--crop",
        type=parse_crop,
        nargs="+",
        default=None,
        metavar="CROP",
        help="crop of the rendered frame before resizing: top,left,height,width fractions or none; one for "
        "every camera or one per camera of --cameras",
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
        camera=None if args.cameras else args.camera,  # --camera and --cameras exclude each other
        cameras=args.cameras,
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
