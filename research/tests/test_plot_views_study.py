"""The study picture pools like the study table: each variant's rate is its seeds' summed counts."""

from __future__ import annotations

import pytest


def _record(run_id, variant, seed, successes, tasks):
    return {
        "kind": "metaworld-run",
        "run_id": run_id,
        "views_study": {"variant": variant, "seed": seed},
        "candidates": [{"tasks": {t: {"successes": s, "episodes": 50} for t, s in zip(tasks, successes)}}],
    }


def test_pooled_rates_sum_the_seeds_and_the_plot_is_written(research_module, tmp_path):
    mr, pv = research_module("make_results"), research_module("plot_views_study")
    tasks = mr.METAWORLD_TASKS
    runs = [
        _record("a0", "two views + state", 0, (10, 0, 25, 40, 50), tasks),
        _record("b1", "one view + state", 1, (20, 5, 30, 45, 48), tasks),
        _record("b0", "one view + state", 0, (30, 9, 20, 35, 50), tasks),
    ]
    rates = pv.pooled_rates(mr, runs)
    assert list(rates) == ["two views + state", "one view + state"]  # the study's order, not the file's
    assert rates["one view + state"]["reach"][0] == pytest.approx(50 / 100)
    total = sum((20, 5, 30, 45, 48)) + sum((30, 9, 20, 35, 50))
    assert rates["one view + state"]["all tasks"] == pytest.approx((total / 500, *mr.wilson95(total, 500)))
    seeds = pv.seed_rates(mr, runs)
    assert [s["reach"] for s in seeds["one view + state"]] == [30 / 50, 20 / 50]  # seed order
    assert seeds["one view + state"][1]["all tasks"] == pytest.approx(sum((20, 5, 30, 45, 48)) / 250)
    pooled = rates["one view + state"]["all tasks"][0]
    # at equal episodes the pooled bar is the seeds' mean
    assert pooled == pytest.approx(sum(s["all tasks"] for s in seeds["one view + state"]) / 2)
    out = tmp_path / "study.png"
    pv.plot(rates, out, seeds=seeds)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
