"""The research record: docs/RESULTS.md is a fresh rendering of results/runs.jsonl, the record's counts are the
raw files' counts, its Wilson intervals match scipy's, and every file it links exists."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from scipy.stats import binomtest

ROOT = Path(__file__).resolve().parents[2]
RESULTS_MD = ROOT / "docs" / "RESULTS.md"
RUNS = ROOT / "results" / "runs.jsonl"
LINK = re.compile(r"\]\(([^)\s]+)\)")


@pytest.fixture(scope="module")
def mr(research_module):
    return research_module("make_results")


@pytest.fixture(scope="module")
def runs():
    return [json.loads(line) for line in RUNS.read_text().splitlines() if line.strip()]


def candidate_tasks(runs):
    """(run_id, candidate name, task, counts) for every task of every candidate of every record."""
    return [
        (r["run_id"], c["name"], task, t)
        for r in runs
        for c in r["candidates"]
        for task, t in c["tasks"].items()
    ]


def test_results_md_is_a_fresh_rendering(mr):
    assert RESULTS_MD.read_text() == mr.render(ROOT), (
        "stale docs/RESULTS.md: run python research/make_results.py"
    )


def test_every_stored_wilson_interval_matches_scipy(runs):
    checked = 0
    for run_id, name, task, t in candidate_tasks(runs):
        ci = binomtest(t["successes"], t["episodes"]).proportion_ci(confidence_level=0.95, method="wilson")
        assert t["wilson95"] == pytest.approx([ci.low, ci.high], abs=5e-5 + 1e-12), (run_id, name, task)
        checked += 1
    assert checked >= 100  # 14 MetaWorld runs x 5 tasks and 11 ablation runs x 3, at the least


def test_the_renderers_wilson_interval_matches_scipy_for_pooled_counts(mr):
    for successes, episodes in [(0, 50), (26, 100), (57, 100), (95, 100), (177, 300), (300, 300), (1, 20)]:
        ci = binomtest(successes, episodes).proportion_ci(confidence_level=0.95, method="wilson")
        assert mr.wilson95(successes, episodes) == pytest.approx((ci.low, ci.high), abs=1e-12)
    with pytest.raises(ValueError, match="successes <= episodes"):
        mr.wilson95(51, 50)


def test_every_candidate_count_equals_its_raw_file(runs):
    for r in runs:
        for c in r["candidates"]:
            src = c["source"]
            text = (ROOT / src["file"]).read_text()
            node = json.loads(text.splitlines()[src["line"] - 1]) if "line" in src else json.loads(text)
            for key in src["keys"]:
                node = node[key]
            for task, t in c["tasks"].items():
                got = (node[task]["successes"], node[task]["episodes"])
                assert (t["successes"], t["episodes"]) == got, (r["run_id"], c["name"], task)
            assert src["file"] in r["raw"], (r["run_id"], "a candidate's source must be listed in raw")


def test_the_shipped_record_is_the_shipped_folders_results(runs):
    shipped = [r for r in runs if r["shipped"]]
    assert [r["run_id"] for r in shipped] == ["depth-dropout-reach-push"]
    folder = json.loads((ROOT / "examples" / "metaworld_policy" / "results.json").read_text())["main"][
        "tasks"
    ]
    chosen = shipped[0]["candidates"][0]
    assert chosen["chosen"] and {t: v["successes"] for t, v in chosen["tasks"].items()} == {
        t: v["successes"] for t, v in folder.items()
    }


def test_every_link_of_the_page_and_every_path_of_the_record_exists(runs):
    links = [
        t for t in LINK.findall(RESULTS_MD.read_text()) if not t.startswith(("http://", "https://", "#"))
    ]
    assert len(links) > 40
    missing = [t for t in links if not (RESULTS_MD.parent / t).exists()]
    assert not missing, missing
    for r in runs:
        paths = list(r["raw"]) + ([r["curve"]] if r.get("curve") else [])
        if r.get("failures"):
            paths += [r["failures"]["contact_sheet"], *r["failures"]["videos"]]
        assert [p for p in paths if not (ROOT / p).is_file()] == [], r["run_id"]


def test_every_section_anchor_the_page_links_is_a_heading():
    text = RESULTS_MD.read_text()
    headings = {
        re.sub(r"[^a-z0-9 _-]", "", h.strip().lower()).replace(" ", "-")
        for h in re.findall(r"^#+ (.+)$", text, re.M)
    }
    anchors = {t[1:] for t in LINK.findall(text) if t.startswith("#")}
    assert anchors and anchors <= headings, anchors - headings


def test_media_are_only_what_the_page_links_and_within_the_budget(mr):
    text = RESULTS_MD.read_text()
    linked = {(RESULTS_MD.parent / t).resolve() for t in LINK.findall(text) if not t.startswith("#")}
    files = mr.media_files(ROOT)
    assert files and [p for p in files if p.resolve() not in linked] == []
    assert sum(p.stat().st_size for p in files) <= mr.MEDIA_BUDGET_BYTES


def test_run_ids_are_unique_and_dates_and_commits_are_well_formed(runs):
    ids = [r["run_id"] for r in runs]
    assert len(ids) == len(set(ids))
    assert {r["kind"] for r in runs} == {"metaworld-run", "ablation"}
    for r in runs:
        assert re.fullmatch(r"[a-z0-9]+(-[a-z0-9]+)*", r["run_id"]), r["run_id"]
        assert re.fullmatch(r"\d{4}-\d\d-\d\d", r["date"]) and re.fullmatch(r"[0-9a-f]{7}", r["commit"]), r[
            "run_id"
        ]
        assert sum(c["chosen"] for c in r["candidates"]) == 1, r["run_id"]


def test_the_record_names_runs_by_what_they_are():
    texts = [RESULTS_MD, RUNS, *sorted((ROOT / "results" / "raw").rglob("*.json*"))]
    offenders = [str(p.relative_to(ROOT)) for p in texts if re.search(r"\bsession", p.read_text(), re.I)]
    assert offenders == []


def test_a_bad_record_is_an_error_naming_the_problem(mr, tmp_path):
    good = json.loads(RUNS.read_text().splitlines()[0])
    path = tmp_path / "runs.jsonl"
    path.write_text(json.dumps({k: v for k, v in good.items() if k != "budget"}) + "\n")
    with pytest.raises(ValueError, match=r"lacks \['budget'\]"):
        mr.load_runs(path)
    path.write_text(json.dumps({**good, "kind": "sweep"}) + "\n")
    with pytest.raises(ValueError, match="kind 'sweep' is not one of"):
        mr.load_runs(path)
    path.write_text((json.dumps(good) + "\n") * 2)
    with pytest.raises(ValueError, match="run_id used twice"):
        mr.load_runs(path)


def _study_record(run_id: str, variant: str, seed: int, successes: dict) -> dict:
    tasks = {t: {"successes": s, "episodes": 50, "wilson95": [0.0, 1.0]} for t, s in successes.items()}
    return {
        "kind": "metaworld-run",
        "run_id": run_id,
        "views_study": {"variant": variant, "seed": seed},
        "budget": {"steps": 4000},
        "candidates": [{"name": "last", "chosen": True, "tasks": tasks}],
    }


def test_the_views_study_table_sums_each_variants_seeds(mr):
    """Counts of one variant's seeds add up (Wilson of the sum), every variant gets its comparison, and a
    variant with no run is listed as not measured."""
    tasks = mr.METAWORLD_TASKS
    runs = [
        _study_record("ref-s0", "two views + state", 0, dict(zip(tasks, (10, 2, 30, 40, 50)))),
        _study_record("nostate-s1", "two views, no state", 1, dict(zip(tasks, (20, 5, 25, 45, 49)))),
        _study_record("nostate-s0", "two views, no state", 0, dict(zip(tasks, (30, 7, 35, 40, 50)))),
    ]
    rows = [line for line in mr.views_study_table(runs).splitlines() if line.startswith("| two views")]
    assert [r.split(" | ")[1] for r in rows] == ["reference", "state vs none"]
    no_state = rows[1].split(" | ")
    # seeds in order, each with its own mean over the five tasks
    assert no_state[2] == f"[0](#nostate-s0): {162 / 250:.2f}, [1](#nostate-s1): {144 / 250:.2f}"
    assert no_state[3] == mr.rate_cell(50, 100, mr.wilson95(50, 100))  # reach: 30 + 20 of 100
    total = sum((20, 5, 25, 45, 49)) + sum((30, 7, 35, 40, 50))
    assert no_state[8] == mr.rate_cell(total, 500, mr.wilson95(total, 500))
    text = mr.views_study_table(runs)
    assert "Not yet measured: one view + state; two views + state, no Ego3D." in text
    with pytest.raises(ValueError, match="variant 'three views' is not one of"):
        mr.views_study([_study_record("x", "three views", 0, dict.fromkeys(tasks, 1))])
