"""MetaWorld harness benchmark; prints one JSON object.

    python -m spatialvla.bench.bench_sim [--policy examples/metaworld_policy] [--quick]

Measures, in one run: environment steps/s with RGB-D rendered every step (224 px full frame and the
shipped 128 px workspace crop) against MetaWorld's own default renderer (``render_mode="rgb_array"``) on
the same steps, collection frames/s (expert + rendering + LeRobot encoding), and evaluation
episodes/min with the expert and with a model, batched (``--num-envs 10``) vs one at a time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

if __package__ in (None, ""):
    from spatialvla.sim.collect import collect
    from spatialvla.sim.evaluate import build_parser, evaluate
    from spatialvla.sim.metaworld_env import CameraSpec, MetaWorldEnv
else:
    from ..sim.collect import collect
    from ..sim.evaluate import build_parser, evaluate
    from ..sim.metaworld_env import CameraSpec, MetaWorldEnv

SHIPPED = Path(__file__).resolve().parents[1] / "examples" / "metaworld_policy"


def env_steps_per_s(spec: CameraSpec, steps: int) -> float:
    env = MetaWorldEnv("push", seed=0, camera=spec, max_episode_steps=10_000)
    try:
        env.reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(env.expert_action())
        return steps / (time.perf_counter() - t0)
    finally:
        env.close()


def default_renderer_steps_per_s(size: int, steps: int) -> float:
    """MetaWorld's gymnasium renderer (shadows, multi-sampling), RGB only, same task and actions."""
    import metaworld
    from metaworld.policies import ENV_POLICY_MAP

    mt1 = metaworld.MT1("push-v3", seed=0)
    env = mt1.train_classes["push-v3"](
        render_mode="rgb_array", camera_name="corner4", width=size, height=size
    )
    env.set_task(mt1.train_tasks[0])
    obs, _ = env.reset()
    expert = ENV_POLICY_MAP["push-v3"]()
    env.max_path_length = 10_000
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, *_ = env.step(np.clip(expert.get_action(obs), -1, 1))
        env.render()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def eval_rate(policy: str, tasks: list[str], episodes: int, num_envs: int, out: Path, max_steps: int) -> dict:
    args = build_parser().parse_args(
        [
            "--policy",
            policy,
            "--tasks",
            *tasks,
            "--episodes",
            str(episodes),
            "--num-envs",
            str(num_envs),
            "--videos",
            "0",
            "--out",
            str(out),
            "--quiet",
            "--max-steps",
            str(max_steps),
        ]  # camera: the checkpoint's metaworld.json, else spatialvla-eval's default (corner4, 224 px)
    )
    rep = evaluate(args)
    return {
        "episodes_per_min": rep["episodes_per_min"],
        "mean_success_rate": rep["mean_success_rate"],
        "model_calls": rep["model_calls"],
        "episode_returns": {t: r["episode_returns"] for t, r in rep["tasks"].items()},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", default=str(SHIPPED), help="model checkpoint for the model-eval rows")
    p.add_argument("--quick", action="store_true", help="fewer steps and episodes")
    args = p.parse_args(argv)
    steps = 100 if args.quick else 400
    episodes = 4 if args.quick else 10
    import torch

    out: dict = {"machine": platform.processor() or platform.machine(), "threads": torch.get_num_threads()}
    full, crop = CameraSpec("corner4", 224), CameraSpec("corner4", 128, crop=(0.14, 0.28, 0.68, 0.68))
    out["env_steps_per_s_rgbd_224"] = round(env_steps_per_s(full, steps), 1)
    out["env_steps_per_s_rgbd_128_crop"] = round(env_steps_per_s(crop, steps), 1)
    out["env_steps_per_s_default_renderer_rgb_224"] = round(default_renderer_steps_per_s(224, steps // 4), 1)
    out["speedup_vs_default_renderer"] = round(
        out["env_steps_per_s_rgbd_224"] / out["env_steps_per_s_default_renderer_rgb_224"], 2
    )
    with tempfile.TemporaryDirectory() as tmp:
        s = collect(
            ["reach", "push"],
            episodes=2 if args.quick else 5,
            out=Path(tmp) / "ds",
            image_size=224,
            progress=False,
        )
        out["collect_frames_per_s_224"] = s["frames_per_s"]
        out["eval_expert"] = eval_rate("expert", ["reach", "push"], episodes, 10, Path(tmp) / "e1", 200)
        if Path(args.policy, "config.json").exists():
            # the shipped policy uses its own camera (metaworld.json); batched vs one env at a time
            batched = eval_rate(args.policy, ["reach"], episodes, 10, Path(tmp) / "m10", 200)
            single = eval_rate(args.policy, ["reach"], episodes, 1, Path(tmp) / "m1", 200)
            out["eval_model_batched"] = {k: v for k, v in batched.items() if k != "episode_returns"}
            out["eval_model_one_at_a_time"] = {k: v for k, v in single.items() if k != "episode_returns"}
            out["eval_model_batched_speedup"] = round(
                batched["episodes_per_min"] / single["episodes_per_min"], 2
            )
            out["eval_model_batched_identical"] = batched["episode_returns"] == single["episode_returns"]
        out["eval_expert"].pop("episode_returns")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
