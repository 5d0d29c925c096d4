"""The command line of the ablation study (``python -m recipes.ablation``): options and the run loop."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..metaworld.collect import collect_dataset
from ..metaworld.records import COLLECT
from .report import write_report
from .runs import all_rows, evaluate_run, record, train_adaptation, train_variant
from .study import ADAPTATIONS, DEFAULT_STUDY, EPISODES, VARIANTS, Study

DESCRIPTION = "The paper's claims measured closed loop on MetaWorld, at the shipped policy's scale, on a CPU."


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m recipes.ablation", description=DESCRIPTION)
    p.add_argument("--workdir", default="runs/ablation", help="data, runs, evaluations and results go here")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (one full pass each)")
    p.add_argument("--steps", type=int, default=2500, help="pre-training steps per variant (batch 32)")
    p.add_argument("--adapt-steps", type=int, default=600, help="post-training steps on the new setup")
    p.add_argument("--episodes", type=int, default=EPISODES, help="held-out episodes per task and run")
    p.add_argument(
        "--episode-steps", type=int, default=COLLECT["max_steps"], help="episode limit of the evaluations"
    )
    p.add_argument("--threads", type=int, default=2, help="OMP threads of each training process")
    p.add_argument("--eval-jobs", type=int, default=2, help="tasks evaluated in parallel processes")
    p.add_argument(
        "--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS), help="pre-training variants"
    )
    p.add_argument(
        "--adaptations", nargs="*", default=list(ADAPTATIONS), choices=list(ADAPTATIONS),
        help="post-training comparisons (need the seed's gaussian run)",
    )  # fmt: skip
    p.add_argument("--report-only", action="store_true", help="only rebuild results.md / .png from the cache")
    return p


def run_study(work: Path, args: argparse.Namespace, study: Study, budget: dict) -> None:
    """Collect both datasets, then train, evaluate and record every planned run (each cached), rewriting
    the report after each."""
    from tqdm.auto import tqdm

    tasks, old, new = list(study.tasks), study.pretrain, study.new
    data = collect_dataset(work / "data", tasks, list(old.episodes), old.camera, old.crop)  # MetaWorld's step
    # up front, so that study processes started later on the same workdir find both datasets
    new_data = (
        collect_dataset(
            work / "data_new", tasks, list(new.episodes), new.camera, new.crop, new.action_scale_m
        )
        if args.adaptations
        else None
    )
    plan = [("grid", v, s) for s in args.seeds for v in args.variants]
    plan += [("adapt", a, s) for s in args.seeds for a in args.adaptations]
    bar = tqdm(plan, desc="study", unit="run")
    for group, name, seed in bar:
        bar.set_postfix(run=f"{name}-s{seed}")
        policy = train_run(work, args, study, group, name, seed, data, new_data)
        reports = evaluate_run(
            work, policy, name, seed, args.episodes, args.eval_jobs, args.episode_steps, study
        )
        record(work, group, name, seed, policy, reports)
        write_report(work, all_rows(work), study.tasks, budget, args.episodes, args.episode_steps)


def train_run(
    work: Path,
    args: argparse.Namespace,
    study: Study,
    group: str,
    name: str,
    seed: int,
    data: Path,
    new_data: Path | None,
) -> Path:
    """The trained folder of one planned run (trained now unless cached); the LoRA runs of the ``adapt``
    group start from the seed's Gaussian model (trained first if needed), ``scratch`` needs none."""
    if group == "grid":
        return train_variant(work, data, name, seed, args.steps, args.threads, study)
    base = (
        None
        if name == "scratch"
        else train_variant(work, data, "gaussian", seed, args.steps, args.threads, study)
    )
    return train_adaptation(work, new_data, base, name, seed, args.adapt_steps, args.threads, study)


def main(argv: list[str] | None = None, study: Study = DEFAULT_STUDY) -> int:
    """Run (or continue) the study of ``study`` (default: the full one) and write its report."""
    args = build_parser().parse_args(argv)
    work = Path(args.workdir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    budget = {"steps": args.steps, "adapt_steps": args.adapt_steps, "batch": 32, "threads": args.threads}
    if not args.report_only:
        t0 = time.perf_counter()
        run_study(work, args, study, budget)
        budget["wall_s"] = round(time.perf_counter() - t0, 1)
    write_report(work, all_rows(work), study.tasks, budget, args.episodes, args.episode_steps)
    return 0
