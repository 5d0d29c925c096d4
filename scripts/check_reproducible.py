"""Is the shipped policy's reproduction deterministic? Two cheap checks against a finished run.

    python scripts/check_reproducible.py --workdir runs/metaworld [--episodes 2] [--steps 50] [--threads 2]
        [--checkpoint-step 1000]

1. Collection: the first ``--episodes`` demos of every task, collected again from nothing with the
   reproduction script's settings, equal the run's dataset (actions, states, depth, K) bit for bit.
2. Training: the run's training command (its recorded recipe: augmentation, depth dropout, ...), started
   again from nothing on the run's data, logs the same losses as the run for its first ``--steps`` steps;
   with ``--checkpoint-step K`` it goes on to its step-K save and compares every tensor of that checkpoint
   with the run's bit for bit (the rerun is stopped there).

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

CLONE = Path(__file__).resolve().parents[1]  # holds recipes/ (the MetaWorld recipe is not installed)
if str(CLONE) not in sys.path:
    sys.path.append(str(CLONE))


def _episode_columns(root: Path, keys: list[str]) -> dict[tuple[str, int], dict[str, np.ndarray]]:
    """{(task, k-th episode of that task): {key: (L, ...) array}} of a LeRobot dataset."""
    from spatialvla.lerobot_io import LeRobotDataset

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
    from recipes.metaworld.collect import collected_noise_m
    from recipes.metaworld.records import COLLECT, TASKS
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


def same_tensors(a: Path, b: Path) -> dict:
    """``compare_runs.compare_weights`` of two ``model.safetensors`` files, plus whether they are equal
    tensor for tensor (same names, every value identical)."""
    from compare_runs import compare_weights  # the sibling script: scripts/ is on sys.path when run

    out = compare_weights(a, b)
    return {**out, "all_equal": out["identical"] == out["tensors"] and not out["only_in_one"]}


def check_training(work: Path, steps: int, threads: int, checkpoint_step: int | None = None) -> dict:
    from recipes.metaworld.records import read_recipe
    from recipes.metaworld.train import TrainRecipe, train_argv
    from spatialvla.train.checkpoints import list_checkpoints

    state = json.loads((list_checkpoints(work / "train")[-1] / "trainer_state.json").read_text())
    reference = {r["step"]: r["loss"] for r in state["log_history"] if "loss" in r and r["step"] <= steps}
    record = read_recipe(work)
    options = record["options"] if record is not None else {}
    seed = options.get("seeds", [0])[0]
    saved = work / "train" / f"checkpoint-{checkpoint_step}" / "model.safetensors"
    if checkpoint_step is not None and not saved.exists():
        raise FileNotFoundError(f"--checkpoint-step {checkpoint_step}: the run has no {saved}")
    # a save is complete once the next loss is logged: the Trainer saves inside its step loop
    stop_at = steps if checkpoint_step is None else max(steps, checkpoint_step + state["logging_steps"])
    with tempfile.TemporaryDirectory() as tmp:
        recipe = TrainRecipe.from_options(options)
        argv = train_argv(work / "data", Path(tmp) / "train", state["max_steps"], seed, recipe)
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
                if logged * state["logging_steps"] >= stop_at:
                    break
        proc.kill()
        proc.wait()
        out = {"recipe": options, "seed": seed}
        if checkpoint_step is not None:
            rerun = Path(tmp) / "train" / f"checkpoint-{checkpoint_step}" / "model.safetensors"
            if not rerun.exists():
                raise RuntimeError(f"the rerun stopped before its step-{checkpoint_step} save")
            out[f"checkpoint_{checkpoint_step}"] = same_tensors(saved, rerun)
    pairs = {s: (reference[s], again.get(s)) for s in sorted(reference)}
    # the Trainer prints losses rounded to 4 significant digits; the state holds them in full
    same = all(v is not None and abs(r - v) <= 5e-4 * max(abs(r), 1e-6) for r, v in pairs.values())
    return {**out, "steps_compared": sorted(pairs), "losses": pairs, "all_equal_to_printed_precision": same}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", default="runs/metaworld")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--skip", choices=["collection", "training"], default=None)
    p.add_argument(
        "--checkpoint-step",
        type=int,
        default=None,
        help="also train to this saved step (a multiple of the run's save interval) and compare its weights",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="OMP threads of the training (default: the recipe's per seed)",
    )
    args = p.parse_args(argv)
    if args.threads is None:
        from recipes.metaworld.records import SEEDS
        from recipes.metaworld.train import default_threads

        args.threads = default_threads(len(SEEDS))
    work = Path(args.workdir).resolve()
    out = {}
    if args.skip != "collection":
        out["collection"] = check_collection(work, args.episodes)
    if args.skip != "training":
        out["training"] = check_training(work, args.steps, args.threads, args.checkpoint_step)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
