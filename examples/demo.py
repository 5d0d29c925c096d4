"""The README's main job: the shipped SpatialVLA policy controlling MetaWorld, closed loop, on a CPU.

    spatialvla-demo [--episodes 3] [--tasks reach push ...] [--out runs/demo]

Loads ``examples/metaworld_policy`` (a policy trained from scratch by ``python -m recipes.metaworld``)
through ``AutoModel`` / ``AutoProcessor`` with ``trust_remote_code=True``, runs a few *held-out*
configurations per task (never seen in training) in the real simulator from RGB + metric depth + K and
the instruction, prints per-task success, and writes ``report.json`` plus a rollout video (MP4 + GIF) per
task. No network. The random-weights pipeline demo is ``python -m spatialvla.examples.random_model_demo``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
POLICY_DIR = HERE / "metaworld_policy"


def build_parser() -> argparse.ArgumentParser:
    """The options of ``spatialvla-demo``."""
    from ..cli_errors import DefaultsHelpFormatter

    p = argparse.ArgumentParser(
        prog="spatialvla-demo", description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter
    )
    p.add_argument(
        "--policy", default=str(POLICY_DIR), help="checkpoint folder (default: the shipped policy)"
    )
    p.add_argument(
        "--tasks", nargs="+", default=None, help="MetaWorld tasks (default: the policy's, its metaworld.json)"
    )
    p.add_argument("--episodes", type=int, default=3, help="held-out episodes per task")
    p.add_argument("--seed", type=int, default=0, help="held-out configuration seed")
    p.add_argument("--out", default="runs/demo", help="report.json and videos/ go here")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    meta_path = Path(args.policy) / "metaworld.json"
    if not meta_path.is_file():
        raise SystemExit(f"{args.policy} has no metaworld.json: not a MetaWorld policy folder")
    meta = json.loads(meta_path.read_text())
    from ..sim.evaluate import build_parser as eval_parser
    from ..sim.evaluate import evaluate

    tasks = args.tasks or meta["tasks"]
    eval_args = eval_parser().parse_args(
        [
            "--policy",
            args.policy,
            "--tasks",
            *tasks,
            "--episodes",
            str(args.episodes),
            "--seed",
            str(args.seed),
            "--num-envs",
            str(args.episodes),
            "--videos",
            "1",
            "--out",
            args.out,
            "--max-steps",
            str(meta["max_steps"]),
        ]
    )
    t0 = time.perf_counter()
    report = evaluate(eval_args)
    print(f"\nSpatialVLA ({args.policy}) on held-out MetaWorld configurations (seed {args.seed}):")
    for task, r in report["tasks"].items():
        lo, hi = r["ci95"]
        print(f"  {task:22s} {r['successes']}/{r['episodes']} succeeded  (Wilson 95% [{lo:.2f}, {hi:.2f}])")
    videos = sorted((Path(args.out) / "videos").glob("*.mp4"))
    print(f"report: {Path(args.out) / 'report.json'}\nvideos: {', '.join(str(v) for v in videos)}")
    print(f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    from ..cli_errors import run_main

    sys.exit(run_main(main, "spatialvla-demo"))
