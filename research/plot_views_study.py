"""The several-camera study as a picture: success per task and variant, Wilson 95% intervals, each training
seed's own rate as a dot on its variant's bar.

    python research/plot_views_study.py      # writes results/media/views_study.png

Reads the study's records from ``results/runs.jsonl`` through ``make_results`` (the same pooling as the
table of docs/RESULTS.md: counts summed over each variant's seeds), so the picture and the table agree.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT_PATH = HERE.parent / "results" / "media" / "views_study.png"


def _make_results():
    spec = importlib.util.spec_from_file_location("make_results", HERE / "make_results.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _cells(mr, members: list[dict]) -> dict[str, tuple[int, int]]:
    """{task or "all tasks": (successes, episodes)} summed over ``members`` (``make_results.pooled_counts``)."""
    pooled, total = mr.pooled_counts(members, mr.METAWORLD_TASKS)
    return {**pooled, "all tasks": total}


def pooled_rates(mr, runs: list[dict]) -> dict[str, dict[str, tuple[float, float, float]]]:
    """{variant: {task or "all tasks": (rate, Wilson low, Wilson high)}} over each variant's seeds."""
    by_variant: dict[str, list[dict]] = {}
    for run in mr.views_study(runs):
        by_variant.setdefault(run["views_study"]["variant"], []).append(run)
    return {
        variant: {name: (s / n, *mr.wilson95(s, n)) for name, (s, n) in _cells(mr, members).items()}
        for variant, members in by_variant.items()
    }


def seed_rates(mr, runs: list[dict]) -> dict[str, list[dict[str, float]]]:
    """{variant: [{task or "all tasks": rate} for each seed, in seed order]}: the spread the pooled bars hide."""
    out: dict[str, list[dict[str, float]]] = {}
    for run in mr.views_study(runs):
        rates = {name: s / n for name, (s, n) in _cells(mr, [run]).items()}
        out.setdefault(run["views_study"]["variant"], []).append(rates)
    return out


def plot(rates: dict, out: Path, seeds: dict | None = None) -> None:
    """Bars of ``rates`` (``pooled_rates``) with their intervals; ``seeds`` (``seed_rates``) adds a dot per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = list(next(iter(rates.values())))
    width = 0.8 / len(rates)
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    x = np.arange(len(groups))
    for i, (variant, cells) in enumerate(rates.items()):
        rate = np.array([cells[g][0] for g in groups])
        # the closed-form interval ends can round a hair inside 0 / 1 success
        low = np.maximum(rate - np.array([cells[g][1] for g in groups]), 0.0)
        high = np.maximum(np.array([cells[g][2] for g in groups]) - rate, 0.0)
        centre = x + (i - (len(rates) - 1) / 2) * width
        ax.bar(centre, rate, width, yerr=[low, high], capsize=2, label=variant)
        for seed in (seeds or {}).get(variant, []):
            ax.plot(centre, [seed[g] for g in groups], "o", ms=3, color="black", zorder=3)
    ax.set_xticks(x, groups, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("held-out success")
    ax.set_title(
        "Several cameras and the robot state: 4,000 steps, test seed 0, 50 episodes per task and training seed\n"
        "bars: both seeds pooled (Wilson 95%); dots: each seed",
        fontsize=9,
    )
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT_PATH, help="the PNG to write")
    args = parser.parse_args(argv)
    mr = _make_results()
    runs = mr.load_runs()
    rates = pooled_rates(mr, runs)
    if not rates:
        raise SystemExit("results/runs.jsonl has no several-camera study record (a views_study field)")
    plot(rates, args.out, seeds=seed_rates(mr, runs))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
