"""What the card and the plots say, from the measured files of a run: the learning curve, the results
table, the summary sentences, the budget, the validation choice and the training recipe."""

from __future__ import annotations

import json
from pathlib import Path

from spatialvla.train.checkpoints import list_checkpoints

from .records import CURVE_SEED, MAX_STEPS, kernel_suffix, read_recipe
from .select import read_selection
from .train import TrainRecipe, train_argv


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend, or None (with a message) when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("plot skipped: matplotlib is not installed (pip install matplotlib)")
        return None
    return plt


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` to ``path`` (PNG, 110 dpi; parent folders made) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_learning_curve(work: Path, dirs: dict[int, Path], points: list[dict], path: Path) -> Path | None:
    """Closed-loop success per task vs step (the chosen seed's run; the mean success of every other seed
    dashed), and training loss / action-token accuracy of every seed (``dirs``: {seed: training folder})."""
    plt = pyplot()
    if plt is None:
        return None
    seeds = list(dirs)
    chosen = read_selection(work)
    shown = chosen.get("seed", seeds[0]) if chosen else seeds[0]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.8))
    _plot_validation(ax0, points, seeds, shown, chosen)
    _plot_training(ax1, dirs, shown)
    return save_figure(fig, path)


def _plot_validation(ax0, points: list[dict], seeds: list[int], shown: int, chosen: dict | None) -> None:
    """Validation success vs step: per task and the mean for seed ``shown`` (its averages as stars), the
    mean of every other seed dashed, and the chosen candidate's step."""
    of_seed = [p for p in points if p.get("seed", seeds[0]) == shown]
    plain = [p for p in of_seed if p.get("kind", "checkpoint") == "checkpoint"]
    averages = [p for p in of_seed if p.get("kind") == "average"]
    steps = [p["step"] for p in plain]
    for task in plain[0]["success"] if plain else []:
        (line,) = ax0.plot(steps, [p["success"][task] for p in plain], marker="o", label=task)
        for avg in averages:
            ax0.plot([avg["step"]], [avg["success"][task]], marker="*", ms=11, color=line.get_color())
    mean_label = "mean" if len(seeds) == 1 else f"mean, training seed {shown}"
    ax0.plot(steps, [p["mean_success"] for p in plain], "k--", lw=2, label=mean_label)
    for avg in averages:
        ax0.plot(
            [avg["step"]], [avg["mean_success"]], "k*", ms=13, label=f"{Path(avg['folder']).name} (stars)"
        )
    for seed in seeds:
        other = [
            p
            for p in points
            if p.get("seed", seeds[0]) == seed and p.get("kind", "checkpoint") == "checkpoint"
        ]
        if seed != shown and other:
            ax0.plot([p["step"] for p in other], [p["mean_success"] for p in other], ls="--", color="grey",
                     lw=1.5, label=f"mean, training seed {seed}")  # fmt: skip
    if chosen is not None:
        name = Path(chosen["folder"]).name + ("" if len(seeds) == 1 else f" of seed {shown}")
        ax0.axvline(chosen["step"], color="grey", lw=1.2, ls=":", label=f"chosen on validation: {name}")
    ax0.set(
        xlabel="training step", ylabel="validation success (seed 1)", ylim=(-0.02, 1.02), title="closed loop"
    )
    # below the axes: inside, it covers curves and the chosen-candidate label
    ax0.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, frameon=False)


def _plot_training(ax1, dirs: dict[int, Path], shown: int) -> None:
    """Training loss (log scale) and action-token accuracy vs step of every seed, from the last
    checkpoint's ``trainer_state.json``."""
    seeds = list(dirs)
    twin = ax1.twinx()
    for seed, d in dirs.items():
        state = json.loads((list_checkpoints(d)[-1] / "trainer_state.json").read_text())
        logs = [r for r in state["log_history"] if "loss" in r]
        suffix = "" if len(seeds) == 1 else f", seed {seed}"
        ax1.plot([r["step"] for r in logs], [r["loss"] for r in logs], lw=1, label=f"loss{suffix}")
        twin.plot([r["step"] for r in logs], [float(r["action_accuracy"]) for r in logs], "g", lw=1,
                  alpha=1.0 if seed == shown else 0.5, label=f"action accuracy{suffix}")  # fmt: skip
    ax1.set(xlabel="training step", ylabel="loss", yscale="log", title="training")
    twin.set(ylabel="action-token accuracy", ylim=(0, 1))


def _rate(report: dict | None, task: str) -> str:
    r = (report or {}).get("tasks", {}).get(task)
    return "-" if r is None else f"{r['success_rate']:.2f}"


def results_table(final: dict) -> str:
    """Markdown table: per task success (Wilson 95%) of the shipped setting and the compared ones."""

    def head(name: str, label: str) -> str:
        rep = final.get(name)
        return f"{label} ({next(iter(rep['tasks'].values()))['episodes']} ep.)" if rep else label

    lines = [
        f"| task | {head('main', 'success, chunk')} | Wilson 95% | mean steps to success "
        f"| {head('last', 'last checkpoint')} | {head('receding', 'receding k=2')} "
        f"| {head('ensemble', 'ensemble')} | {head('blank', 'blank image')} "
        f"| {head('blank_depth', 'blank depth')} | {head('blank_both', 'blank image + depth')} |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task, r in final["main"]["tasks"].items():
        lo, hi = r["ci95"]
        steps = "-" if r["mean_steps_to_success"] is None else f"{r['mean_steps_to_success']:.0f}"
        lines.append(
            f"| {task} | {r['successes']}/{r['episodes']} = {r['success_rate']:.2f} | [{lo:.2f}, {hi:.2f}] | {steps} "
            f"| {_rate(final.get('last'), task)} | {_rate(final.get('receding'), task)} "
            f"| {_rate(final.get('ensemble'), task)} | {_rate(final.get('blank'), task)} "
            f"| {_rate(final.get('blank_depth'), task)} | {_rate(final.get('blank_both'), task)} |"
        )
    return "\n".join(lines)


def summary_text(final: dict, target: float = 0.8) -> str:
    """Plain sentences from the measured reports: which tasks reach ``target``, what the blank image
    costs, and how the chunk executions compare on the shared episodes."""
    main = final["main"]["tasks"]
    good = [t for t, r in main.items() if r["success_rate"] >= target]
    below = {t: r["success_rate"] for t, r in main.items() if r["success_rate"] < target}
    lines = [
        f"Tasks at >= {target:.0%} held-out success: {', '.join(good) or 'none'}"
        + (f"; below: {', '.join(f'{t} {v:.2f}' for t, v in below.items())}." if below else ".")
    ]
    checks = {
        "blank": "Vision check (a constant image, depth and instruction kept",
        "blank_depth": "Depth check (a constant depth map, image and instruction kept",
        "blank_both": "Instruction only (constant image and depth",
    }
    for name, words in checks.items():
        rep = final.get(name)
        if not rep:
            continue
        n = next(iter(rep["tasks"].values()))["episodes"]
        pairs = [f"{t} {_first_n_successes(final['main'], t, n)}/{n} -> {r['successes']}/{n}"
                 for t, r in rep["tasks"].items()]  # fmt: skip
        lines.append(f"{words}; first {n} episodes of each task, real -> blanked): " + ", ".join(pairs) + ".")
    totals = {
        name: sum(r["successes"] for r in rep["tasks"].values())
        for name, rep in final.items()
        if name in ("receding", "ensemble") and rep
    }
    if totals:
        n = next(iter(final["receding" if "receding" in totals else "ensemble"]["tasks"].values()))[
            "episodes"
        ]
        chunk = sum(_first_n_successes(final["main"], t, n) for t in main)
        others = ", ".join(f"{name} {v}" for name, v in totals.items())
        lines.append(
            f"Chunk execution (all 4 actions, then re-plan) on the same first {n} episodes per task: chunk {chunk} "
            f"successes of {n * len(main)}, {others} (receding re-plans every 2 steps, ensemble every step)."
        )
    return " ".join(lines)


def _first_n_successes(report: dict, task: str, n: int) -> int:
    """Successes among the first ``n`` episodes of ``task`` in a report (episode records in order)."""
    return int(sum(bool(s) for s in report["tasks"][task]["episode_success"][:n]))


def measured_budget(work: Path, dirs: dict[int, Path]) -> dict:
    """Seconds spent collecting (``meta/collect.json``) and training (the Trainer's ``train_runtime``; the
    longest seed's, since the seeds train at the same time; for a resumed run, the sum of the timed
    invocations of ``recipe.json``), the number of training seeds and, from ``recipe.json``, the machines
    the training ran on."""
    out = {}
    collect = work / "data" / "meta" / "collect.json"
    if collect.exists():
        c = json.loads(collect.read_text())
        out.update(collect_s=c["seconds"], frames=c["frames"])
    # written by the Trainer at the end (runtime of its last invocation)
    runtimes = [json.loads(log.read_text()).get("train_runtime") for d in dirs.values()
                if (log := d / "train_results.json").exists()]  # fmt: skip
    if runtimes:
        out.update(train_s=max(runtimes), training_seeds=len(dirs))
    recipe = read_recipe(work)
    invocations = recipe["train_invocations"] if recipe is not None else []
    if len(invocations) > 1:  # resumed: the Trainer's runtime is its last invocation's only
        timed = [i.get("seconds") for i in invocations]
        if None in timed:
            out["train_s_note"] = (
                f"the last of {len(invocations)} training invocations only: the earlier ones were not timed"
            )
        else:
            out.update(
                train_s=round(sum(timed), 1),
                train_s_by_invocation=timed,
                train_s_note=f"wall time of {len(timed)} training invocations (resumed), data loading included",
            )
    if recipe is not None:  # every machine the training ran on (a resume may run on another)
        machines = [i["machine"] for i in invocations]
        out["trained_on"] = sorted(
            {
                f"{m['cpu']}, {m['logical_cores']} cores, torch {m['torch']}" + kernel_suffix(m)
                for m in machines
            }
        )
    return out


def selection_text(work: Path) -> str:
    """One sentence for the card: which candidate was exported and its validation (seed 1) success per task."""
    chosen = read_selection(work)
    if chosen is None:
        return "Checkpoint: the last one (no validation curve was run)."
    points = json.loads((work / "curve" / "curve.json").read_text())
    n = len(points)
    scores = ", ".join(f"{t} {v:.2f}" for t, v in chosen["success"].items())
    seeds = sorted({p.get("seed", 0) for p in points})
    of_seed = f" of training seed {chosen['seed']}" if len(seeds) > 1 else ""
    among = f"{n} candidates" + (f" from training seeds {seeds}" if len(seeds) > 1 else "")
    kind = "weight average, " if chosen["kind"] == "average" else ""
    return (
        f"Checkpoint: `{Path(chosen['folder']).name}`{of_seed} ({kind}step {chosen['step']}), chosen among "
        f"{among} on validation configurations of seed {CURVE_SEED} ({chosen['rule']}): {scores}."
    )


def write_final_summary(work: Path, final: dict) -> Path | None:
    """``final/summary.md``: the ``final`` stage's table (every run side by side) and ``summary_text``'s
    sentences (each check against the same first episodes of the shipped setting), also printed; None
    before the shipped setting (``main``) was evaluated."""
    if "main" not in final:
        return None
    text = f"{results_table(final)}\n\n{summary_text(final)}\n"
    path = work / "final" / "summary.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(text)
    return path


def training_text(work: Path, options: dict) -> str:
    """The card's sentence on how the policy was trained: optimiser, steps and augmentation (the recorded
    recipe's options, else ``options``)."""
    record = read_recipe(work)
    options = record["options"] if record is not None else options
    recipe = TrainRecipe.from_options(options)
    argv = train_argv(work / "data", work / "train", options.get("max_steps", MAX_STEPS), 0, recipe)
    value = {  # the options pretrain gets; switches such as --use_cpu have no value
        flag: nxt
        for flag, nxt in zip(argv[:-1], argv[1:])
        if flag.startswith("--") and not nxt.startswith("--")
    }
    wd = value["--weight_decay"]
    decay = "no weight decay" if float(wd) == 0 else f"weight decay {wd}"
    augmentation = "colour jitter only (no crop)" if not recipe.crop_augment else (
        "a random crop of 90% of the image's area resized back (K follows the crop) + colour jitter"
    )  # fmt: skip
    if recipe.depth_dropout:
        augmentation += (
            f"; depth dropout: each sample's depth map is one plane at its median depth with probability "
            f"{recipe.depth_dropout:g}"
        )
        if recipe.depth_dropout_tasks:
            *head, last = recipe.depth_dropout_tasks
            augmentation += f", on the samples of {', '.join(head) + ' and ' if head else ''}{last} only"
    return (
        f"Training: `spatialvla.train.pretrain --preset {value['--preset']}`, {value['--max_steps']} steps of "
        f"batch {value['--per_device_train_batch_size']}, AdamW at learning rate {value['--learning_rate']} with "
        f"{value['--warmup_steps']} warm-up steps and {value['--lr_scheduler_type']} decay, {decay}; "
        f"augmentation: {augmentation}."
    )
