"""``spatialvla-eval``: closed-loop evaluation of a policy on held-out MetaWorld configurations.

    spatialvla-eval --policy examples/metaworld_policy --tasks reach push --episodes 50 --seed 0 --out runs/eval
    spatialvla-eval --policy expert --tasks reach --episodes 50 --out runs/eval_expert
    spatialvla-eval --policy examples/metaworld_policy --server ws://127.0.0.1:8000 --api-key KEY --tasks reach --out runs/eval_ws

``--policy`` is ``expert`` (MetaWorld's scripted expert), ``random`` or a SpatialVLA checkpoint folder
(loaded with ``AutoModel`` / ``AutoProcessor.from_pretrained(..., trust_remote_code=True)``). Episode ``e``
of a task runs held-out configuration ``e`` of ``--seed`` (``split="heldout"``: never a configuration that
``spatialvla-collect --seed S`` used, for any S). ``--num-envs K`` steps K environments in lockstep and
calls the model once per step for all of them that need a chunk; the model is batch-invariant, so the
per-episode results equal one-at-a-time evaluation (``--num-envs 1``). ``spatialvla-eval --server URL``
(also spelt ``spatialvla-eval-remote``; :mod:`spatialvla.serve.sim_client`) is the same evaluation with the
chunks from a policy server (``--api-key KEY`` or ``$SPATIALVLA_API_KEY`` for a keyed one).

The camera (name, image size, crop) and the robot's largest step (``action_scale_m``) default to the
checkpoint's ``metaworld.json`` (written by the shipped policy's training script); ``--camera`` /
``--image-size`` / ``--crop`` / ``--action-scale-m`` given on the command line replace them (a camera other
than the checkpoint's warns: e.g. the eval-time centre crop of a policy trained with crop augmentation).

``DIR/report.json``: ``{"tasks": {TASK: {"success_rate", "ci95", "episodes", "successes",
"mean_steps_to_success", "mean_return", "episode_success", "episode_steps", "episode_returns"}}, "policy",
"seed", "execution", ..., "seconds", "episodes_per_min"}``; ``DIR/videos/TASK_epE.mp4`` (+ ``.gif``) for the
first ``--videos`` episodes of each task, instruction and outcome overlaid; with ``--blank-image`` /
``--blank-depth`` every frame also carries an amber band saying so (the video shows the real scene, the
policy was given the blank input).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..atomic import write_json
from .metaworld_env import ACTION_SCALE_M, CameraSpec, make_envs
from .policies import EXECUTIONS, ExpertPolicy, ModelBatchPolicy, PerEnvPolicy, RandomPolicy

__all__ = [
    "wilson_interval",
    "evaluate_task",
    "evaluate",
    "TaskResult",
    "load_model_policy",
    "policy_options",
    "print_report",
    "main",
]


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score 95% interval of a binomial proportion (``(0, 1)`` for ``n == 0``)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    # exact at the ends (the closed form gives 0 and 1 there; floating point gives 1 - 1e-16)
    return (0.0 if successes == 0 else lo), (1.0 if successes == n else hi)


@dataclass
class TaskResult:
    """Per-episode outcomes of one task (index = held-out configuration)."""

    task: str
    success: list[bool] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)

    def summary(self) -> dict:
        n, k = len(self.success), int(sum(self.success))
        lo, hi = wilson_interval(k, n)
        ok_steps = [s for s, ok in zip(self.steps, self.success) if ok]
        return {
            "success_rate": k / n if n else 0.0,
            "ci95": [lo, hi],
            "episodes": n,
            "successes": k,
            "mean_steps_to_success": float(np.mean(ok_steps)) if ok_steps else None,
            "mean_return": float(np.mean(self.returns)) if self.returns else None,
            "episode_success": [bool(v) for v in self.success],
            "episode_steps": [int(v) for v in self.steps],
            "episode_returns": [round(float(v), 4) for v in self.returns],
        }


def _frame_lines(instruction: str, task: str, episode: int, step: int) -> list[str]:
    return [instruction, f"{task}  episode {episode}  step {step}"]


def evaluate_task(
    task: str,
    policy,
    episodes: int,
    seed: int = 0,
    num_envs: int = 1,
    camera: CameraSpec | Sequence[CameraSpec] | None = None,
    max_steps: int = 200,
    videos: int = 0,
    video_dir: Path | None = None,
    progress=None,
    action_scale_m: float = ACTION_SCALE_M,
    video_marks: Sequence[str] = (),
) -> TaskResult:
    """Run ``episodes`` held-out episodes of ``task`` with a batch policy (``reset(n, ids)`` / ``act``);
    ``action_scale_m``: the robot's largest step (``MetaWorldEnv``); ``video_marks``: lines on every video
    frame's amber band (:func:`input_check_marks`: what the policy was given instead of the scene).
    ``camera``: one camera or several (the policy's view order; videos show the first)."""
    from .video import annotate, write_gif, write_mp4

    camera = camera or CameraSpec()
    n_envs = max(1, min(int(num_envs), int(episodes)))
    envs = make_envs(
        task, n_envs, seed, "heldout", camera, max_steps, max(episodes, 1), action_scale_m=action_scale_m
    )
    result = TaskResult(task)
    outcomes: dict[int, tuple[bool, int, float]] = {}
    try:
        for start in range(0, episodes, n_envs):
            ids = list(range(start, min(start + n_envs, episodes)))
            group = envs[: len(ids)]
            obs = [env.reset(options={"config_index": e})[0] for env, e in zip(group, ids)]
            policy.reset(len(ids), ids)
            done = [False] * len(ids)
            ret = [0.0] * len(ids)
            frames: dict[int, list[np.ndarray]] = {e: [] for e in ids if e < videos}
            while not all(done):
                actions = policy.act([None if d else o for o, d in zip(obs, done)])
                for j, (env, e) in enumerate(zip(group, ids)):
                    if done[j]:
                        continue
                    if e in frames:
                        lines = _frame_lines(env.instruction, task, e, env.steps)
                        frames[e].append(annotate(obs[j]["image"], lines, marks=video_marks))
                    obs[j], reward, terminated, truncated, info = env.step(actions[j])
                    ret[j] += reward
                    if terminated or truncated:
                        done[j] = True
                        outcomes[e] = (bool(info["success"]), env.steps, ret[j])
                        if e in frames:
                            ok = bool(info["success"])
                            lines = _frame_lines(env.instruction, task, e, env.steps)
                            last = annotate(obs[j]["image"], lines, ok, marks=video_marks)
                            frames[e].extend([last] * 10)
                            name = f"{task}_ep{e:03d}_{'success' if ok else 'failure'}"
                            write_mp4(video_dir / f"{name}.mp4", frames[e])
                            write_gif(video_dir / f"{name}.gif", frames[e])
                        if progress is not None:
                            progress.update(1)
    finally:
        for env in envs:
            env.close()  # the first one owns the shared renderer and frees it
    for e in range(episodes):
        ok, steps, ret_e = outcomes[e]
        result.success.append(ok)
        result.steps.append(steps)
        result.returns.append(ret_e)
    return result


def input_check_marks(blank_image: bool, blank_depth: bool) -> list[str]:
    """The video band lines of the input checks: what the policy sees instead of the rendered scene."""
    marks = []
    if blank_image:
        marks.append("POLICY SEES A BLANK IMAGE (constant grey)")
    if blank_depth:
        marks.append("POLICY SEES A BLANK DEPTH MAP (one plane)")
    return marks


def load_model_policy(path: str | Path, **policy_kwargs) -> ModelBatchPolicy:
    """A :class:`ModelBatchPolicy` over a checkpoint folder, loaded as a Hub user would."""
    import torch
    from transformers import AutoModel, AutoProcessor

    processor = AutoProcessor.from_pretrained(str(path), trust_remote_code=True)
    model = AutoModel.from_pretrained(str(path), trust_remote_code=True, dtype=torch.float32).eval()
    return ModelBatchPolicy(model, processor, **policy_kwargs)


def policy_metaworld_json(policy: str) -> dict | None:
    """The checkpoint folder's ``metaworld.json`` (its training setup), or None without one."""
    meta = Path(policy) / "metaworld.json"
    return json.loads(meta.read_text()) if meta.is_file() else None


def camera_for_policy(
    policy: str, camera: str | None, image_size: int | None, crop: tuple[float, float, float, float] | None
) -> CameraSpec:
    """The camera to render: the checkpoint's ``metaworld.json`` camera (the one it was trained on), with
    each of ``camera`` / ``image_size`` / ``crop`` that is given (not None) replacing that field; a given
    value that differs from the checkpoint's warns, naming both. Without ``metaworld.json``: the given
    values, defaulting to ``corner4``, 224 px, no crop."""
    given = {"name": camera, "image_size": image_size, "crop": None if crop is None else tuple(crop)}
    meta = policy_metaworld_json(policy)
    if meta is None:  # CameraSpec's own defaults fill what is not given
        return CameraSpec(**{k: v for k, v in given.items() if v is not None})
    cam = meta["camera"]
    trained = {
        "name": cam["name"],
        "image_size": int(cam["image_size"]),
        "crop": tuple(cam["crop"]) if cam.get("crop") else None,
    }
    changed = {k: v for k, v in given.items() if v is not None and v != trained[k]}
    if changed:
        warnings.warn(
            f"camera {changed} overrides the one {policy} was trained on {trained} (its metaworld.json): "
            "the policy sees images it was not trained on",
            stacklevel=2,
        )
    return CameraSpec(**{**trained, **changed})


def cameras_for_policy(
    policy: str, camera: str | None, image_size: int | None, crop: tuple[float, float, float, float] | None
) -> list[CameraSpec]:
    """The cameras to render, in the policy's view order: a several-camera checkpoint's ``metaworld.json``
    ``camera_specs`` (``cameras`` names them in order; ``--camera`` / ``--image-size`` / ``--crop`` then
    raise: they describe one camera), else the one camera of :func:`camera_for_policy`."""
    meta = policy_metaworld_json(policy) or {}
    specs = meta.get("camera_specs")
    if not specs or len(specs) == 1:
        return [camera_for_policy(policy, camera, image_size, crop)]
    given = {"--camera": camera, "--image-size": image_size, "--crop": crop}
    if any(v is not None for v in given.values()):
        raise ValueError(
            f"{sorted(k for k, v in given.items() if v is not None)} describe one camera, but {policy} takes "
            f"{len(specs)}: {meta.get('cameras')} (its metaworld.json); leave them out"
        )
    return [
        CameraSpec(
            name=c["name"], image_size=int(c["image_size"]), crop=tuple(c["crop"]) if c.get("crop") else None
        )
        for c in specs
    ]


def camera_record(cameras: list[CameraSpec]) -> dict:
    """The report's camera fields: ``camera`` (the first, as before) and ``cameras`` (all, in order)."""
    specs = [{"name": c.name, "image_size": c.image_size, "crop": c.crop} for c in cameras]
    return {"camera": specs[0], "cameras": specs}


def action_scale_for_policy(policy: str, action_scale_m: float | None) -> float:
    """``--action-scale-m`` when given, else the checkpoint's ``metaworld.json`` value, else MetaWorld's; a
    given value other than the checkpoint's warns (the policy's actions were learned at its own scale)."""
    meta = policy_metaworld_json(policy)
    trained = float((meta or {}).get("action_scale_m", ACTION_SCALE_M))
    if action_scale_m is None:
        return trained
    if meta is not None and float(action_scale_m) != trained:
        warnings.warn(
            f"--action-scale-m {action_scale_m} overrides the {trained} m per unit action "
            f"{policy} was trained with (its metaworld.json)",
            stacklevel=2,
        )
    return float(action_scale_m)


def make_policy(args) -> object:
    """``expert`` | ``random`` | checkpoint folder -> a batch policy (None for ``expert``: built per task)."""
    if args.policy in ("expert", "random") and (args.blank_image or args.blank_depth):
        raise ValueError(
            f"--blank-image / --blank-depth replace what a model sees; --policy {args.policy} looks at no "
            "image or depth: give a checkpoint folder"
        )
    if args.policy == "expert":
        return None  # built per task
    if args.policy == "random":
        return PerEnvPolicy(lambda e: RandomPolicy(seed=(args.seed * 1_000_003 + e)))
    if not Path(args.policy).is_dir():
        raise FileNotFoundError(
            f"--policy must be 'expert', 'random' or a checkpoint folder; {args.policy!r} is none of these"
        )
    return load_model_policy(args.policy, **policy_options(args))


def policy_options(args) -> dict:
    """The statistics key, chunk execution and blank-input options of parsed ``args``, as the keywords of
    :func:`load_model_policy` and of the remote evaluation's ``ServerBatchPolicy``."""
    return {
        "unnorm_key": args.unnorm_key,
        "execution": args.execution,
        "replan_every": args.replan_every,
        "ensemble_decay": args.ensemble_decay,
        "sticky_gripper": args.sticky_gripper,
        "blank_images": args.blank_image,
        "blank_depths": args.blank_depth,
    }


def evaluate(args, policy=None) -> dict:
    """Run the evaluation described by parsed ``args``; writes and returns the report. ``policy``: a batch
    policy to evaluate instead of the one ``args.policy`` names (which then only picks the camera)."""
    from tqdm.auto import tqdm

    cameras = cameras_for_policy(args.policy, args.camera, args.image_size, args.crop)
    camera = cameras[0] if len(cameras) == 1 else cameras
    scale_m = action_scale_for_policy(args.policy, args.action_scale_m)
    policy = make_policy(args) if policy is None else policy  # a bad --policy fails before --out is made
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    report: dict = {"tasks": {}}
    bar = tqdm(total=args.episodes * len(args.tasks), desc="eval", unit="ep", disable=args.quiet)
    # what the policy really replaces (a model or server policy; expert and random look at no image)
    marks = input_check_marks(getattr(policy, "blank_images", False), getattr(policy, "blank_depths", False))
    for task in args.tasks:
        bar.set_postfix(task=task)
        if policy is None and args.policy == "expert":
            task_policy = PerEnvPolicy(lambda e, t=task: ExpertPolicy(t, action_scale_m=scale_m))
        else:
            task_policy = policy
        res = evaluate_task(
            task,
            task_policy,
            args.episodes,
            seed=args.seed,
            num_envs=args.num_envs,
            camera=camera,
            max_steps=args.max_steps,
            videos=args.videos,
            video_dir=out / "videos",
            progress=bar,
            action_scale_m=scale_m,
            video_marks=marks,
        )
        report["tasks"][task] = res.summary()
    bar.close()
    seconds = time.perf_counter() - t0
    rates = [t["success_rate"] for t in report["tasks"].values()]
    report.update(
        policy=str(args.policy),
        seed=args.seed,
        split="heldout",
        execution=args.execution,
        replan_every=getattr(policy, "replan_every", None),
        ensemble_decay=args.ensemble_decay if args.execution == "ensemble" else None,
        sticky_gripper=args.sticky_gripper,
        blank_image=bool(args.blank_image),
        blank_depth=bool(args.blank_depth),
        num_envs=args.num_envs,
        max_steps=args.max_steps,
        **camera_record(cameras),
        action_scale_m=scale_m,
        mean_success_rate=float(np.mean(rates)) if rates else 0.0,
        seconds=round(seconds, 2),
        episodes_per_min=round(60 * args.episodes * len(args.tasks) / max(seconds, 1e-9), 2),
        model_calls=getattr(policy, "num_model_calls", None),
        mean_batch_size=float(np.mean(policy.batch_sizes)) if getattr(policy, "batch_sizes", None) else None,
    )
    write_json(out / "report.json", report)
    return report


REMOTE_EPILOG = """\
policy server:
  --server ws://HOST:PORT [--api-key KEY]
                        take the chunks from spatialvla-serve instead of running the policy here
                        (every other option the same; --policy then only names the checkpoint for the
                        camera and the report; the key defaults to $SPATIALVLA_API_KEY). The same as
                        spatialvla-eval-remote (its --help lists the server options)."""


def build_parser() -> argparse.ArgumentParser:
    """The options of ``spatialvla-eval`` (``spatialvla-eval-remote`` adds the server's)."""
    from ..cli_errors import DefaultsHelpFormatter
    from .collect import parse_crop

    p = argparse.ArgumentParser(
        prog="spatialvla-eval", description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter
    )
    p.add_argument("--policy", required=True, help="expert | random | CHECKPOINT_DIR")
    p.add_argument("--tasks", nargs="+", required=True, help="MetaWorld task names")
    p.add_argument("--episodes", type=int, default=50, help="held-out episodes per task")
    p.add_argument("--seed", type=int, default=0, help="held-out configuration seed")
    p.add_argument(
        "--num-envs", type=int, default=10, help="environments stepped in lockstep (one model batch)"
    )
    p.add_argument("--execution", choices=EXECUTIONS, default="chunk", help="chunk execution strategy")
    p.add_argument(
        "--replan-every",
        type=int,
        default=None,
        help="receding: actions executed per chunk (default: half the chunk, T // 2)",
    )
    p.add_argument("--ensemble-decay", type=float, default=0.8, help="ensemble: weight exp(-decay * age)")
    p.add_argument("--sticky-gripper", type=int, default=0, help="hold a gripper change this many steps")
    p.add_argument(
        "--blank-image",
        action="store_true",
        help="replace every image the model sees by a constant grey one: the vision check (videos still "
        "show the scene, with a band saying so)",
    )
    p.add_argument(
        "--blank-depth",
        action="store_true",
        help="replace every depth map by a constant one (its median valid depth): the depth check",
    )
    p.add_argument("--unnorm-key", default=None, help="statistics key (default: the checkpoint's only one)")
    p.add_argument("--max-steps", type=int, default=200, help="episode length limit")
    p.add_argument(
        "--camera",
        default=None,
        help="MuJoCo camera (default: the checkpoint's metaworld.json, else corner4)",
    )
    p.add_argument(
        "--action-scale-m",
        type=float,
        default=None,
        help="metres per unit MetaWorld action (default: the checkpoint's metaworld.json, else 0.01)",
    )
    p.add_argument(
        "--image-size",
        type=int,
        default=None,
        help="pixels (default: the checkpoint's metaworld.json, else 224)",
    )
    p.add_argument(
        "--crop",
        type=parse_crop,
        default=None,
        help="top,left,height,width fractions of the rendered frame (default: the checkpoint's metaworld.json, "
        "else none); a value other than the checkpoint's warns",
    )
    p.add_argument("--videos", type=int, default=2, help="episodes per task recorded as MP4 + GIF")
    p.add_argument("--out", required=True, help="output folder (report.json, videos/)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def print_report(report: dict, out: str | Path) -> None:
    """One line per task (successes, rate, 95% interval) and the report's path."""
    for task, r in report["tasks"].items():
        lo, hi = r["ci95"]
        print(
            f"{task:24s} success {r['successes']}/{r['episodes']} = {r['success_rate']:.2f}  [{lo:.2f}, {hi:.2f}]"
        )
    print(f"report: {Path(out) / 'report.json'}")


def main(argv: Sequence[str] | None = None) -> int:
    """The in-process evaluation. The ``spatialvla-eval`` command sends ``--server`` arguments to
    :func:`spatialvla.serve.sim_client.main` before this runs (``spatialvla.cli.eval_command``); here
    (``python -m spatialvla.sim.evaluate``, or a direct call) ``--server`` is an error naming the commands."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a == "--server" or a.startswith("--server=") for a in argv):
        raise SystemExit(
            "this entry runs the policy in this process; to take the chunks from a policy server run "
            "spatialvla-eval --server ws://HOST:PORT (or spatialvla-eval-remote --server ws://HOST:PORT) "
            "with the same other arguments"
        )
    parser = build_parser()
    parser.epilog = REMOTE_EPILOG
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    print_report(evaluate(args), args.out)
    return 0


if __name__ == "__main__":
    from ..cli_errors import run_main

    sys.exit(run_main(main, "spatialvla-eval"))
