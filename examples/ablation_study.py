"""The paper's claims measured closed loop on MetaWorld, at the shipped policy's scale, on a CPU.

    python -m spatialvla.examples.ablation_study --workdir runs/ablation

One command runs the whole study; every run and every evaluation is cached on disk, so re-running the
command continues where it stopped (``--resume_from_checkpoint last`` inside a training run), and each
finished evaluation is appended to ``results.jsonl`` as it comes. Order (the most informative first):

1. ``collect``: scripted-expert demos of :data:`STUDY_TASKS` in the shipped setup (corner4 camera,
   MetaWorld's 1 cm step), the shipped recipe (noise, seed, 128 px).
2. ``grid`` runs, per seed: ``spatialvla.train.pretrain --preset metaworld`` with the same data, steps,
   batch and seed, varying one thing (:data:`VARIANTS`): Gaussian adaptive grids (the paper's), uniform
   grids with the same token count, linear 256 bins per dimension (7 tokens per step), no Ego3D, and
   empirical-quantile grids. Each is evaluated on the same :data:`EPISODES` held-out configurations per task.
3. ``adapt`` runs: a *new setup* (corner3 camera, a robot moving up to 1.5 cm per step instead of 1 cm, so
   the expert's action distribution changes shape) with :data:`NEW_SETUP` ``episodes`` demos per task;
   starting from the seed's Gaussian model, LoRA with spatial embedding adaptation (``--adapt_grids``),
   LoRA on the old grids, and a model trained from scratch on the few demos, all for the same steps.
4. ``report``: ``results.md`` (success per task with Wilson 95% intervals, the mean over tasks and seeds)
   and ``results.png`` (bars with the intervals), from every cached evaluation.

Budget per run: ``--steps`` (2,500 of batch 32 by default, about 17 minutes on the 2-core development
machine at 2.4 steps/s with 2 threads); the table records each run's training wall time, summed over
resumed invocations (``study_time.json`` in the run folder).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ..atomic import write_json
from ..sim.evaluate import policy_metaworld_json, wilson_interval
from .train_metaworld import (
    COLLECT,
    DATASET_KEY,
    _run,
    cached_eval,
    collect_dataset,
    train_argv,
    write_camera,
)

STUDY_TASKS = ["reach", "button-press-topdown", "drawer-close"]
EVAL_SEED = 0
EPISODES = 50
NEW_KEY = "newrobot"


@dataclass(frozen=True)
class Setup:
    """Where demos come from: the camera (``crop`` of the rendered frame) and the robot's largest step."""

    camera: str
    crop: tuple[float, float, float, float] | None
    action_scale_m: float
    episodes: tuple[str, ...]


PRETRAIN_SETUP = Setup("corner4", COLLECT["crop"], 0.01, ("140", "reach=220"))
NEW_SETUP = Setup("corner3", (0.08, 0.22, 0.68, 0.68), 0.015, ("20",))

#: pre-training variants: extra ``pretrain`` options (everything else identical)
VARIANTS: dict[str, list[str]] = {
    "gaussian": [],
    "linear256": ["--grid", "linear256"],
    "no_ego3d": ["--no_ego3d"],
    "uniform": ["--grid", "uniform"],
    "quantile": ["--grid", "quantile"],
}
ADAPTATIONS = ("lora_adapt", "lora_old_grids", "scratch")
LABELS = {
    "gaussian": "Gaussian grids (paper)",
    "linear256": "linear 256 bins",
    "no_ego3d": "no Ego3D",
    "uniform": "uniform grids",
    "quantile": "quantile grids",
    "lora_adapt": "LoRA + spatial embedding adaptation",
    "lora_old_grids": "LoRA, old grids",
    "scratch": "from scratch",
}


# ------------------------------------------------------------------------------------------------ runs
def run_dir(work: Path, name: str, seed: int) -> Path:
    return work / "runs" / f"{name}-s{seed}"


def finished(out: Path) -> bool:
    """A training run is done once the Trainer wrote its final metrics (after the model / adapter)."""
    return (out / "train_results.json").is_file()


def _train(module: str, argv: list[str], out: Path, threads: int) -> None:
    """Run (or resume) one training; its wall time is summed over invocations in ``study_time.json`` (the
    Trainer's ``train_runtime`` only counts the last one)."""
    if finished(out):
        print(f"train: {out} done, skipped")
        return
    t0 = time.perf_counter()
    _run([sys.executable, "-m", module, *argv], env={"OMP_NUM_THREADS": str(threads)})
    timing = out / "study_time.json"
    spent = json.loads(timing.read_text())["train_wall_s"] if timing.exists() else 0.0
    write_json(timing, {"train_wall_s": round(spent + time.perf_counter() - t0, 1)}, indent=None)


def _save_steps(steps: int) -> str:
    """Checkpoint every fifth of a run (what a resumed run loses at most)."""
    return str(max(steps // 5, 1))


def _with_options(argv: list[str], options: dict[str, str]) -> list[str]:
    """``argv`` with the values of ``options`` replaced (or appended)."""
    argv = list(argv)
    for key, value in options.items():
        if key in argv:
            argv[argv.index(key) + 1] = value
        else:
            argv += [key, value]
    return argv


def train_variant(work: Path, data: Path, name: str, seed: int, steps: int, threads: int) -> Path:
    out = run_dir(work, name, seed)
    argv = train_argv(data, out, steps, seed) + VARIANTS[name]
    argv = _with_options(argv, {"--save_steps": _save_steps(steps)})
    _train("spatialvla.train.pretrain", argv, out, threads)
    write_camera(out, STUDY_TASKS, PRETRAIN_SETUP.camera, PRETRAIN_SETUP.crop, DATASET_KEY)
    return out


def train_adaptation(
    work: Path, new_data: Path, base: Path | None, name: str, seed: int, steps: int, threads: int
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
        "--save_steps": _save_steps(steps),
    }
    argv = _with_options(train_argv(new_data, out, steps, seed), options)
    module = "spatialvla.train.pretrain"
    if name != "scratch":
        at = argv.index("--preset")
        argv[at : at + 2] = ["--model", str(base)]
        argv += ["--adapt_grids"] if name == "lora_adapt" else []
        module = "spatialvla.train.finetune"
    _train(module, argv, out, threads)
    write_camera(out, STUDY_TASKS, NEW_SETUP.camera, NEW_SETUP.crop, NEW_KEY, NEW_SETUP.action_scale_m)
    return out


def evaluate_run(
    work: Path, policy: Path, name: str, seed: int, episodes: int, jobs: int, max_steps: int
) -> dict:
    """Every study task on the same held-out configurations (seed :data:`EVAL_SEED`), one cached report
    per task, ``jobs`` tasks at a time, episodes of at most ``max_steps``; returns ``{task: task report}``."""
    unnorm = policy_metaworld_json(str(policy))["unnorm_key"]

    def one(task: str) -> dict:
        out = work / "eval" / f"{name}-s{seed}" / task
        extra = ("--videos", "1", "--quiet", "--unnorm-key", unnorm, "--max-steps", str(max_steps))
        return cached_eval(policy, [task], episodes, EVAL_SEED, out, *extra)["tasks"][task]

    with ThreadPoolExecutor(max(1, jobs)) as pool:
        return dict(zip(STUDY_TASKS, pool.map(one, STUDY_TASKS)))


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
    if not any(r["run"] == name and r["seed"] == seed for r in _all_rows(work)):
        with (work / "results.jsonl").open("a") as f:
            f.write(json.dumps(row) + "\n")
    return row


# ------------------------------------------------------------------------------------------------ report
def pooled(rows: list[dict], task: str | None = None) -> tuple[int, int]:
    """(successes, episodes) summed over ``rows`` (seeds) and, without ``task``, over every task."""
    picked = [r["tasks"][t] for r in rows for t in r["tasks"] if task is None or t == task]
    return sum(p["successes"] for p in picked), sum(p["episodes"] for p in picked)


def _cell(successes: int, episodes: int) -> str:
    if episodes == 0:
        return "-"
    lo, hi = wilson_interval(successes, episodes)
    return f"{successes / episodes:.2f} [{lo:.2f}, {hi:.2f}]"


def results_table(rows: list[dict]) -> str:
    """Markdown: one line per run, success per task and over all tasks (pooled over seeds, Wilson 95%)."""
    lines = [
        "| group | run | seeds | " + " | ".join(STUDY_TASKS) + " | all tasks | longest run, min |",
        "|---|---|---|" + "---|" * (len(STUDY_TASKS) + 2),
    ]
    order = list(VARIANTS) + list(ADAPTATIONS)
    for name in order:
        mine = [r for r in rows if r["run"] == name]
        if not mine:
            continue
        cells = [_cell(*pooled(mine, t)) for t in STUDY_TASKS]
        minutes = max(r.get("train_wall_s") or r["train_runtime_s"] for r in mine) / 60
        seeds = ",".join(str(r["seed"]) for r in sorted(mine, key=lambda r: r["seed"]))
        lines.append(
            f"| {mine[0]['group']} | {LABELS[name]} | {seeds} | " + " | ".join(cells)
            + f" | {_cell(*pooled(mine))} | {minutes:.1f} |"
        )  # fmt: skip
    return "\n".join(lines)


def compare(rows: list[dict], a: str, b: str) -> str | None:
    """One sentence: ``a`` vs ``b`` over all tasks and seeds, and whether the Wilson intervals overlap."""
    ra, rb = [r for r in rows if r["run"] == a], [r for r in rows if r["run"] == b]
    if not ra or not rb:
        return None
    (sa, na), (sb, nb) = pooled(ra), pooled(rb)
    (la, ha), (lb, hb) = wilson_interval(sa, na), wilson_interval(sb, nb)
    pa, pb = sa / na, sb / nb
    if ha < lb or hb < la:
        verdict = "holds" if pa > pb else "does not hold (the reverse is significant)"
    else:
        verdict = "not resolved at this sample size (the 95% intervals overlap)" + (
            f"; the point estimate favours {LABELS[a] if pa > pb else LABELS[b]}" if pa != pb else ""
        )
    return (
        f"{LABELS[a]} {sa}/{na} = {pa:.2f} [{la:.2f}, {ha:.2f}] vs {LABELS[b]} {sb}/{nb} = {pb:.2f} "
        f"[{lb:.2f}, {hb:.2f}]: {verdict}."
    )


CLAIMS = [
    ("adaptive Gaussian grids beat linear 256-bin tokens", "gaussian", "linear256"),
    ("adaptive Gaussian grids beat uniform grids", "gaussian", "uniform"),
    ("adaptive Gaussian grids vs empirical-quantile grids", "gaussian", "quantile"),
    ("Ego3D position encoding helps", "gaussian", "no_ego3d"),
    ("spatial embedding adaptation beats LoRA on the old grids", "lora_adapt", "lora_old_grids"),
    ("post-training beats training from scratch on the few demos", "lora_adapt", "scratch"),
]


def claims_text(rows: list[dict]) -> str:
    lines = []
    for claim, a, b in CLAIMS:
        sentence = compare(rows, a, b)
        lines.append(f"- {claim}: " + (sentence or "not measured yet (run the study further)."))
    return "\n".join(lines)


def plot_results(rows: list[dict], path: Path) -> Path | None:
    """Grouped bars: success per task (and over all) per run, Wilson 95% intervals as error bars."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("plot skipped: matplotlib is not installed (pip install matplotlib)")
        return None
    import numpy as np

    groups = [("grid", list(VARIANTS)), ("adapt", list(ADAPTATIONS))]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw={"width_ratios": [5, 3]})
    columns = [*STUDY_TASKS, "all"]
    for ax, (group, names) in zip(axes, groups):
        names = [n for n in names if any(r["run"] == n for r in rows)]
        width = 0.8 / max(len(names), 1)
        for i, name in enumerate(names):
            mine = [r for r in rows if r["run"] == name]
            counts = [pooled(mine, t) for t in STUDY_TASKS] + [pooled(mine)]
            rate = np.array([s / n for s, n in counts])
            ci = np.array([wilson_interval(s, n) for s, n in counts])
            x = np.arange(len(columns)) + (i - (len(names) - 1) / 2) * width
            ax.bar(x, rate, width, yerr=[rate - ci[:, 0], ci[:, 1] - rate], capsize=2, label=LABELS[name])
        ax.set_xticks(np.arange(len(columns)), columns, fontsize=8)
        title = "pre-training variants" if group == "grid" else "post-training on a new setup"
        ax.set(ylim=(0, 1.05), ylabel="held-out success", title=title)
        if names:
            ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(work: Path, rows: list[dict], budget: dict, episodes: int, max_steps: int) -> None:
    text = (
        "# SpatialVLA ablations on MetaWorld\n\n"
        f"Tasks {STUDY_TASKS}; {episodes} held-out configurations per task (seed {EVAL_SEED}, episode limit "
        f"{max_steps} steps) for every run; success pooled over seeds, Wilson 95% intervals. Budget: "
        f"{json.dumps(budget)}.\n\n"
        f"{results_table(rows)}\n\n## The claims at this scale\n\n{claims_text(rows)}\n"
    )
    (work / "results.md").write_text(text)
    (work / "results.json").write_text(json.dumps(rows, indent=2))
    plot_results(rows, work / "results.png")
    print(text)


# ------------------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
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
    args = p.parse_args(argv)
    work = Path(args.workdir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    from tqdm.auto import tqdm

    budget = {"steps": args.steps, "adapt_steps": args.adapt_steps, "batch": 32, "threads": args.threads}
    if not args.report_only:
        t0 = time.perf_counter()
        data = collect_dataset(work / "data", STUDY_TASKS, list(PRETRAIN_SETUP.episodes),
                               PRETRAIN_SETUP.camera, PRETRAIN_SETUP.crop)  # fmt: skip
        # up front, so that study processes started later on the same workdir find both datasets
        new_data = collect_dataset(work / "data_new", STUDY_TASKS, list(NEW_SETUP.episodes), NEW_SETUP.camera,
                                   NEW_SETUP.crop, NEW_SETUP.action_scale_m) if args.adaptations else None  # fmt: skip
        plan = [("grid", v, s) for s in args.seeds for v in args.variants]
        plan += [("adapt", a, s) for s in args.seeds for a in args.adaptations]
        bar = tqdm(plan, desc="study", unit="run")
        for group, name, seed in bar:
            bar.set_postfix(run=f"{name}-s{seed}")
            if group == "grid":
                policy = train_variant(work, data, name, seed, args.steps, args.threads)
            else:  # the LoRA runs start from the seed's Gaussian model; scratch needs none
                base = (
                    None
                    if name == "scratch"
                    else train_variant(work, data, "gaussian", seed, args.steps, args.threads)
                )
                policy = train_adaptation(work, new_data, base, name, seed, args.adapt_steps, args.threads)
            tasks = evaluate_run(work, policy, name, seed, args.episodes, args.eval_jobs, args.episode_steps)
            record(work, group, name, seed, policy, tasks)
            write_report(work, _all_rows(work), budget, args.episodes, args.episode_steps)
        budget["wall_s"] = round(time.perf_counter() - t0, 1)
    write_report(work, _all_rows(work), budget, args.episodes, args.episode_steps)
    return 0


def _all_rows(work: Path) -> list[dict]:
    log = work / "results.jsonl"
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


if __name__ == "__main__":
    sys.exit(main())
