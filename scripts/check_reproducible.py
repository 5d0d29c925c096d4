"""Is the shipped policy's reproduction deterministic? Two cheap checks against a finished run.

    python scripts/check_reproducible.py --workdir runs/metaworld [--episodes 2] [--steps 50] [--threads 2]

1. Collection: the first ``--episodes`` demos of every task, collected again from nothing with the
   reproduction script's settings, equal the run's dataset (actions, states, depth, K) bit for bit.
2. Training: the reproduction's training command, started again from nothing on the run's data, logs the
   same losses as the run for its first ``--steps`` steps (the run is stopped there).

Prints one JSON object. Together they say a full rerun with the same seed retraces the run (same data,
same updates), short of running all of it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def _episode_columns(root: Path, keys: list[str]) -> dict[tuple[str, int], dict[str, np.ndarray]]:
    """{(task, k-th episode of that task): {key: (L, ...) array}} of a LeRobot dataset."""
    from spatialvla.train.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(root)
    cols = {k: ds.column(k) for k in keys}
    out, seen = {}, {}
    for ep in range(ds.num_episodes):
        lo, hi = ds.episode_bounds(ep)
        task = ds.task_of(lo)
        k = seen[task] = seen.get(task, -1) + 1
        out[(task, k)] = {key: v[lo:hi] for key, v in cols.items()}
    return out


def check_collection(work: Path, episodes: int) -> dict:
    from spatialvla.examples.train_metaworld import COLLECT, TASKS, collected_noise_m
    from spatialvla.sim.collect import collect

    keys = ["action", "observation.state", "observation.depth", "observation.intrinsic"]
    with tempfile.TemporaryDirectory() as tmp:
        collect(
            TASKS, episodes, Path(tmp) / "data", seed=COLLECT["seed"], image_size=COLLECT["image_size"],
            camera=COLLECT["camera"], crop=COLLECT["crop"], max_steps=COLLECT["max_steps"], progress=False,
            action_noise_m=collected_noise_m(work), workers=COLLECT["workers"],
        )  # fmt: skip
        again = _episode_columns(Path(tmp) / "data", keys)
    original = _episode_columns(work / "data", keys)
    equal = {f"{t}/{k}": all(np.array_equal(v, original[(t, k)][key]) for key, v in cols.items())
             for (t, k), cols in again.items()}  # fmt: skip
    return {"episodes_compared": len(equal), "all_equal": all(equal.values()), "per_episode": equal}


def check_training(work: Path, steps: int, threads: int) -> dict:
    from spatialvla.examples.train_metaworld import checkpoints, train_argv

    state = json.loads((checkpoints(work / "train")[-1] / "trainer_state.json").read_text())
    reference = {r["step"]: r["loss"] for r in state["log_history"] if "loss" in r and r["step"] <= steps}
    with tempfile.TemporaryDirectory() as tmp:
        argv = train_argv(work / "data", Path(tmp) / "train", state["max_steps"], 0)
        proc = subprocess.Popen(
            [sys.executable, "-m", "spatialvla.train.pretrain", *argv, "--disable_tqdm", "true"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "OMP_NUM_THREADS": str(threads)},
        )  # fmt: skip
        again: dict[int, float] = {}
        logged = 0
        for line in proc.stdout:
            if "'loss'" in line:
                logged += 1
                again[logged * state["logging_steps"]] = float(
                    re.search(r"'loss': '?([0-9.eE+-]+)", line).group(1)
                )
                if logged * state["logging_steps"] >= steps:
                    break
        proc.kill()
        proc.wait()
    pairs = {s: (reference[s], again.get(s)) for s in sorted(reference)}
    # the Trainer prints losses rounded to 4 significant digits; the state holds them in full
    same = all(v is not None and abs(r - v) <= 5e-4 * max(abs(r), 1e-6) for r, v in pairs.values())
    return {"steps_compared": sorted(pairs), "losses": pairs, "all_equal_to_printed_precision": same}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", default="runs/metaworld")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--skip", choices=["collection", "training"], default=None)
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="OMP threads of the training (default: the recipe's per seed)",
    )
    args = p.parse_args(argv)
    if args.threads is None:
        from spatialvla.examples.train_metaworld import SEEDS, default_threads

        args.threads = default_threads(len(SEEDS))
    work = Path(args.workdir).resolve()
    out = {}
    if args.skip != "collection":
        out["collection"] = check_collection(work, args.episodes)
    if args.skip != "training":
        out["training"] = check_training(work, args.steps, args.threads)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
