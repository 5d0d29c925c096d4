"""One run of the study: its training (resumable, timed over invocations), its evaluation on the study's
tasks and its row in ``results.jsonl``. The command lines, the collection, the cached evaluation and the
camera record are the MetaWorld recipe's (``recipes.metaworld``)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from spatialvla.atomic import write_json
from spatialvla.sim.evaluate import policy_metaworld_json

from ..metaworld.evaluate import cached_eval, write_camera
from ..metaworld.records import DATASET_KEY
from ..metaworld.runner import parallel, run_command
from ..metaworld.train import train_argv
from .study import EVAL_SEED, NEW_KEY, VARIANTS, Study


def run_dir(work: Path, name: str, seed: int) -> Path:
    """The training output folder of run ``name`` with training seed ``seed``."""
    return work / "runs" / f"{name}-s{seed}"


def finished(out: Path) -> bool:
    """A training run is done once the Trainer wrote its final metrics (after the model / adapter)."""
    return (out / "train_results.json").is_file()


def train_timed(module: str, argv: list[str], out: Path, threads: int) -> None:
    """Run (or resume) one training; its wall time is summed over invocations in ``study_time.json`` (the
    Trainer's ``train_runtime`` only counts the last one)."""
    if finished(out):
        print(f"train: {out} done, skipped")
        return
    t0 = time.perf_counter()
    run_command([sys.executable, "-m", module, *argv], env={"OMP_NUM_THREADS": str(threads)})
    timing = out / "study_time.json"
    spent = json.loads(timing.read_text())["train_wall_s"] if timing.exists() else 0.0
    write_json(timing, {"train_wall_s": round(spent + time.perf_counter() - t0, 1)}, indent=None)


def frame_cache_argv(work: Path) -> list[str]:
    """Every run of the study maps its decoded frames from one folder (``--frame_cache_dir``; named by
    the source files, so the pre-training and the new setup's demos keep their own files there): each
    collection is decoded once for all variants and seeds, not once per run."""
    return ["--frame_cache_dir", str(work / "frame-cache")]


def save_steps(steps: int) -> str:
    """Checkpoint every fifth of a run (what a resumed run loses at most)."""
    return str(max(steps // 5, 1))


def with_options(argv: list[str], options: dict[str, str]) -> list[str]:
    """``argv`` with the values of ``options`` replaced (or appended)."""
    argv = list(argv)
    for key, value in options.items():
        if key in argv:
            argv[argv.index(key) + 1] = value
        else:
            argv += [key, value]
    return argv


def train_variant(
    work: Path, data: Path, name: str, seed: int, steps: int, threads: int, study: Study
) -> Path:
    """One pre-training variant (``VARIANTS[name]`` added to the shipped recipe's command line)."""
    out = run_dir(work, name, seed)
    argv = train_argv(data, out, steps, seed) + VARIANTS[name] + frame_cache_argv(work)
    argv = with_options(argv, {"--save_steps": save_steps(steps)})
    train_timed("spatialvla.train.pretrain", argv, out, threads)
    write_camera(out, list(study.tasks), study.pretrain.camera, study.pretrain.crop, DATASET_KEY)
    return out


def train_adaptation(
    work: Path,
    new_data: Path,
    base: Path | None,
    name: str,
    seed: int,
    steps: int,
    threads: int,
    study: Study,
) -> Path:
    """One post-training run on the new setup's few demos: the shipped recipe's command line (same batch,
    scheduler, seed) with the same steps and learning rate for all three; ``scratch`` keeps
    ``--preset metaworld`` (a new model), the LoRA runs start from ``base`` instead."""
    out = run_dir(work, name, seed)
    options = {
        "--dataset": f"{NEW_KEY}={new_data}",
        "--max_steps": str(steps),
        "--learning_rate": "2e-3",
        "--warmup_steps": str(max(steps // 20, 1)),
        "--save_steps": save_steps(steps),
    }
    argv = with_options(train_argv(new_data, out, steps, seed), options) + frame_cache_argv(work)
    module = "spatialvla.train.pretrain"
    if name != "scratch":
        at = argv.index("--preset")
        argv[at : at + 2] = ["--model", str(base)]
        argv += ["--adapt_grids"] if name == "lora_adapt" else []
        module = "spatialvla.train.finetune"
    train_timed(module, argv, out, threads)
    new = study.new
    write_camera(out, list(study.tasks), new.camera, new.crop, NEW_KEY, new.action_scale_m)
    return out


def evaluate_run(
    work: Path, policy: Path, name: str, seed: int, episodes: int, jobs: int, max_steps: int, study: Study
) -> dict:
    """Every study task on the same held-out configurations (seed ``EVAL_SEED``), one cached report
    per task, ``jobs`` tasks at a time, episodes of at most ``max_steps``; returns ``{task: task report}``."""
    unnorm = policy_metaworld_json(str(policy))["unnorm_key"]

    def one(task: str) -> dict:
        out = work / "eval" / f"{name}-s{seed}" / task
        extra = ("--videos", "1", "--quiet", "--unnorm-key", unnorm, "--max-steps", str(max_steps))
        return cached_eval(policy, [task], episodes, EVAL_SEED, out, *extra)["tasks"][task]

    reports = parallel(jobs, [(lambda t=task: one(t)) for task in study.tasks])
    return dict(zip(study.tasks, reports))


def all_rows(work: Path) -> list[dict]:
    """Every row of ``results.jsonl`` so far (none before the first evaluation)."""
    log = work / "results.jsonl"
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def record(work: Path, group: str, name: str, seed: int, policy: Path, tasks: dict) -> dict:
    """One result row; appended to ``results.jsonl`` the first time it is seen."""
    train = json.loads((policy / "train_results.json").read_text())
    timing = policy / "study_time.json"
    row = {
        "group": group,
        "run": name,
        "seed": seed,
        "train_runtime_s": round(float(train.get("train_runtime", 0.0)), 1),
        "train_wall_s": json.loads(timing.read_text())["train_wall_s"] if timing.exists() else None,
        "tasks": {
            t: {k: r[k] for k in ("successes", "episodes", "success_rate", "ci95")} for t, r in tasks.items()
        },
    }
    if not any(r["run"] == name and r["seed"] == seed for r in all_rows(work)):
        with (work / "results.jsonl").open("a") as f:
            f.write(json.dumps(row) + "\n")
    return row
