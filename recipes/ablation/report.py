"""The study's report from every cached evaluation: ``results.md`` (the table and the claims, each with
Wilson 95% intervals), ``results.json`` and ``results.png`` (grouped bars)."""

from __future__ import annotations

import json
from pathlib import Path

from spatialvla.sim.evaluate import wilson_interval

from ..metaworld.report import pyplot, save_figure
from .study import ADAPTATIONS, EVAL_SEED, LABELS, VARIANTS


def pooled(rows: list[dict], task: str | None = None) -> tuple[int, int]:
    """(successes, episodes) summed over ``rows`` (seeds) and, without ``task``, over every task."""
    picked = [r["tasks"][t] for r in rows for t in r["tasks"] if task is None or t == task]
    return sum(p["successes"] for p in picked), sum(p["episodes"] for p in picked)


def _cell(successes: int, episodes: int) -> str:
    if episodes == 0:
        return "-"
    lo, hi = wilson_interval(successes, episodes)
    return f"{successes / episodes:.2f} [{lo:.2f}, {hi:.2f}]"


def results_table(rows: list[dict], tasks: tuple[str, ...]) -> str:
    """Markdown: one line per run, success per ``tasks`` and over all tasks (pooled over seeds, Wilson 95%)."""
    lines = [
        "| group | run | seeds | " + " | ".join(tasks) + " | all tasks | longest run, min |",
        "|---|---|---|" + "---|" * (len(tasks) + 2),
    ]
    order = list(VARIANTS) + list(ADAPTATIONS)
    for name in order:
        mine = [r for r in rows if r["run"] == name]
        if not mine:
            continue
        cells = [_cell(*pooled(mine, t)) for t in tasks]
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


def plot_results(rows: list[dict], tasks: tuple[str, ...], path: Path) -> Path | None:
    """Grouped bars: success per task of ``tasks`` (and over all) per run, Wilson 95% intervals as error bars."""
    plt = pyplot()
    if plt is None:
        return None
    import numpy as np

    groups = [("grid", list(VARIANTS)), ("adapt", list(ADAPTATIONS))]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw={"width_ratios": [5, 3]})
    columns = [*tasks, "all"]
    for ax, (group, names) in zip(axes, groups):
        names = [n for n in names if any(r["run"] == n for r in rows)]
        width = 0.8 / max(len(names), 1)
        for i, name in enumerate(names):
            mine = [r for r in rows if r["run"] == name]
            counts = [pooled(mine, t) for t in tasks] + [pooled(mine)]
            rate = np.array([s / n for s, n in counts])
            ci = np.array([wilson_interval(s, n) for s, n in counts])
            x = np.arange(len(columns)) + (i - (len(names) - 1) / 2) * width
            ax.bar(x, rate, width, yerr=[rate - ci[:, 0], ci[:, 1] - rate], capsize=2, label=LABELS[name])
        ax.set_xticks(np.arange(len(columns)), columns, fontsize=8)
        title = "pre-training variants" if group == "grid" else "post-training on a new setup"
        ax.set(ylim=(0, 1.05), ylabel="held-out success", title=title)
        if names:
            ax.legend(fontsize=7, loc="upper left")
    return save_figure(fig, path)


def write_report(
    work: Path, rows: list[dict], tasks: tuple[str, ...], budget: dict, episodes: int, max_steps: int
) -> None:
    """``results.md``, ``results.json`` and ``results.png`` of ``rows``; the markdown is printed too."""
    text = (
        "# SpatialVLA ablations on MetaWorld\n\n"
        f"Tasks {list(tasks)}; {episodes} held-out configurations per task (seed {EVAL_SEED}, episode limit "
        f"{max_steps} steps) for every run; success pooled over seeds, Wilson 95% intervals. Budget: "
        f"{json.dumps(budget)}.\n\n"
        f"{results_table(rows, tasks)}\n\n## The claims at this scale\n\n{claims_text(rows)}\n"
    )
    (work / "results.md").write_text(text)
    (work / "results.json").write_text(json.dumps(rows, indent=2))
    plot_results(rows, tasks, work / "results.png")
    print(text)
