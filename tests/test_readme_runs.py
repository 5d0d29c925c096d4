"""The README's numbers agree with the result files they summarise.

* the ``<!-- shipped-results -->`` table: every task of the shipped policy's held-out evaluation
  (``examples/metaworld_policy/results.json``), its counts, rate, Wilson 95% interval (recomputed here from
  the counts) and the constant-image vision check;
* the sentence on the vision check: the shipped run's raw record (``results/raw/<run-id>/results.json``);
* the ablation line: the pooled Wilson intervals of the ablation study's raw rows
  (``results/raw/ablation/results.jsonl``);
* the several-camera line: each training seed's mean of the study's records (``results/runs.jsonl``);
* the serving latency: the table of ``docs/SERVING.md``;
* the parity line: the largest logit difference it names bounds the model's logits against the authors'
  outputs in ``tests/fixtures/official_a`` (both attention masks, every call of the fixture).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SHIPPED_RESULTS = ROOT / "examples" / "metaworld_policy" / "results.json"
SHIPPED_RUN = ROOT / "results" / "raw" / "depth-dropout-reach-push" / "results.json"
ABLATION_ROWS = ROOT / "results" / "raw" / "ablation" / "results.jsonl"
RUNS = ROOT / "results" / "runs.jsonl"
SERVING = ROOT / "docs" / "SERVING.md"
FIXTURE = ROOT / "tests" / "fixtures" / "official_a"
Z95 = 1.959963984540054  # two-sided 95% normal quantile


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of ``successes`` out of ``n`` (written out here, not imported from the code)."""
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def readme_text() -> str:
    return README.read_text()


def shipped_rows() -> dict[str, list[str]]:
    """``{task: [cells after the task]}`` of the README's shipped-results table."""
    found = re.search(r"<!-- shipped-results -->\n(.*?)<!-- /shipped-results -->", readme_text(), re.S)
    assert found, "README has no <!-- shipped-results --> ... <!-- /shipped-results --> table"
    lines = [ln for ln in found[1].splitlines() if ln.startswith("|")][2:]  # drop header and rule
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    return {row[0]: row[1:] for row in cells}


def shipped_results() -> dict:
    return json.loads(SHIPPED_RESULTS.read_text())


def test_table_lists_every_evaluated_task_once():
    assert list(shipped_rows()) == list(shipped_results()["main"]["tasks"])


@pytest.mark.parametrize("task", list(json.loads(SHIPPED_RESULTS.read_text())["main"]["tasks"]))
def test_table_row_equals_the_shipped_results(task):
    success, interval, blank = shipped_rows()[task]
    r = shipped_results()["main"]["tasks"][task]
    m = re.fullmatch(r"(\d+)/(\d+) = (\d\.\d\d)", success)
    assert m, success
    assert (int(m[1]), int(m[2])) == (r["successes"], r["episodes"])
    assert float(m[3]) == pytest.approx(r["successes"] / r["episodes"], abs=0.005 + 1e-9)
    lo, hi = (float(v) for v in re.fullmatch(r"\[(\d\.\d\d), (\d\.\d\d)\]", interval).groups())
    assert (lo, hi) == pytest.approx(wilson(r["successes"], r["episodes"]), abs=0.005 + 1e-9)
    assert (lo, hi) == pytest.approx(tuple(r["ci95"]), abs=0.005 + 1e-9)
    checked = shipped_results()["blank"]["tasks"].get(task)
    assert shipped_results()["blank"]["blank_image"] is True
    assert blank == ("-" if checked is None else f"{checked['successes']}/{checked['episodes']}")


def test_vision_check_sentence_equals_the_shipped_run_record():
    record = json.loads(SHIPPED_RUN.read_text())
    # the raw record is the shipped policy's: same held-out counts as the shipped folder's results.json
    (held_out,) = record["heldout_seed0_50ep"].values()
    main = shipped_results()["main"]["tasks"]
    assert {t: r["successes"] for t, r in held_out.items()} == {t: r["successes"] for t, r in main.items()}
    text = " ".join(readme_text().split())
    first20 = re.search(r"the same 20 episodes succeed (\d+) and (\d+) times", text)
    assert first20, "README lost the sentence on the real-image successes of the vision-check episodes"
    assert [int(v) for v in first20.groups()] == [
        record["first_20_episodes"]["real"][t] for t in ("reach", "push")
    ]
    over50 = re.search(r"reach falls from (\d+) to (\d+) successes and push from (\d+) to (\d+)", text)
    assert over50, "README lost the sentence on the 50-episode vision check"
    check = next(iter(v for k, v in record["vision_check_50ep"].items() if k != "what"))
    expected = [
        check["reach"]["real"],
        check["reach"]["blank_image"],
        check["push"]["real"],
        check["push"]["blank_image"],
    ]
    assert [int(v) for v in over50.groups()] == expected
    assert (
        check["reach"]["real"] == main["reach"]["successes"]
        and check["push"]["real"] == main["push"]["successes"]
    )


def pooled(run: str) -> tuple[float, float, float]:
    """Success rate and Wilson interval of ``run`` pooled over its tasks and seeds in the ablation rows."""
    rows = [json.loads(ln) for ln in ABLATION_ROWS.read_text().splitlines() if ln.strip()]
    mine = [r for r in rows if r["run"] == run]
    assert mine, f"no ablation rows for {run}"
    k = sum(t["successes"] for r in mine for t in r["tasks"].values())
    n = sum(t["episodes"] for r in mine for t in r["tasks"].values())
    return (k / n, *wilson(k, n))


@pytest.mark.parametrize(
    "words, run",
    [("Gaussian grids", "gaussian"), ("uniform grids", "uniform"), ("linear 256 bins", "linear256")],
)
def test_ablation_line_equals_the_pooled_raw_rows(words, run):
    text = " ".join(readme_text().split())
    found = re.search(rf"{words} (\d\.\d\d) \[(\d\.\d\d), (\d\.\d\d)\]", text)
    assert found, f"README's ablation line lost {words!r} with its interval"
    assert [float(v) for v in found.groups()] == pytest.approx(pooled(run), abs=0.005 + 1e-9)


def study_seed_means(variant: str) -> list[float]:
    """Each training seed's success rate over all tasks of one several-camera study variant, in seed order."""
    runs = [json.loads(ln) for ln in RUNS.read_text().splitlines() if ln.strip()]
    mine = sorted(
        (r for r in runs if r.get("views_study", {}).get("variant") == variant),
        key=lambda r: r["views_study"]["seed"],
    )
    assert mine, f"no several-camera study record of {variant!r}"
    tasks = [r["candidates"][0]["tasks"].values() for r in mine]
    return [sum(t["successes"] for t in ts) / sum(t["episodes"] for t in ts) for ts in tasks]


def test_several_camera_line_equals_the_study_seeds():
    text = " ".join(readme_text().split())
    found = re.search(
        r"Two cameras beat one at both training seeds \((\d\.\d\d)-(\d\.\d\d) against (\d\.\d\d)-(\d\.\d\d)\); "
        r"with two, Ego3D is unresolved \((\d\.\d\d), (\d\.\d\d) without; (\d\.\d\d), (\d\.\d\d) with\)",
        text,
    )
    assert found, "README lost the several-camera sentence"
    values = [float(v) for v in found.groups()]
    two_views = [
        m
        for v in ("two views + state", "two views, no state", "two views + state, no Ego3D")
        for m in study_seed_means(v)
    ]
    one_view = study_seed_means("one view + state")
    assert len(one_view) == 2 and len(two_views) == 6  # "both training seeds"
    # "beat one at both seeds": every one-view seed below every two-view seed
    assert max(one_view) < min(two_views)
    expected = [
        min(two_views),
        max(two_views),
        min(one_view),
        max(one_view),
        *study_seed_means("two views + state, no Ego3D"),
        *study_seed_means("two views + state"),
    ]
    assert values == pytest.approx(expected, abs=0.005 + 1e-9)


def test_serving_latency_equals_the_serving_table():
    found = re.search(
        r"serves a chunk in (\d+) ms \(p50\) to (\d+) batched robots", " ".join(readme_text().split())
    )
    assert found, "README lost the serving-latency line"
    rows = [ln for ln in SERVING.read_text().splitlines() if ln.startswith("| `examples/metaworld_policy`")]
    assert len(rows) == 1 and "batched" in rows[0], rows
    p50 = rows[0].strip("|").split("|")[2].strip()
    assert found[1] == p50
    assert f"{found[2]} clients" in SERVING.read_text()


@pytest.mark.slow
def test_parity_line_bounds_the_fixture_logits():
    import numpy as np
    import torch

    from spatialvla import SpatialVLAForConditionalGeneration

    found = re.search(
        r"the logits match theirs to (\d(?:\.\d+)?e-\d) \(logits up to (\d+)\)",
        " ".join(readme_text().split()),
    )
    assert found, "README lost the parity line"
    bound, largest = float(found[1]), float(found[2])
    model = SpatialVLAForConditionalGeneration.from_pretrained(
        FIXTURE / "checkpoint", dtype=torch.float32
    ).eval()
    ours = {"prefix": np.load(FIXTURE / "expected.npz"), "causal": np.load(FIXTURE / "expected_causal.npz")}
    worst, peak = 0.0, 0.0
    calls = sorted({int(k.split("/")[0][4:]) for k in ours["prefix"].files if k.startswith("call")})
    assert calls, "the fixture holds no calls"
    for k in calls:
        p = f"call{k}/proc_infer/"
        inputs = {
            name: torch.from_numpy(ours["prefix"][p + name])
            for name in ("input_ids", "attention_mask", "pixel_values")
        }
        inputs["intrinsic"] = torch.from_numpy(ours["prefix"][p + "intrinsic"])[None]
        depth = model.estimate_depth(inputs["pixel_values"])
        for mode, prefix in (("prefix", f"call{k}/infer/"), ("causal", f"call{k}/causal/infer/")):
            model.config.attention_mode = mode
            with torch.no_grad():
                logits = model(**inputs, depth=depth, logits_to_keep=0).logits
            positions = torch.from_numpy(ours[mode][prefix + "logits_positions"])
            expected = torch.from_numpy(ours[mode][prefix + "logits_rows"])
            worst = max(worst, (logits[:, positions] - expected).abs().max().item())
            peak = max(peak, expected.abs().max().item())
    assert worst <= bound, f"largest logit difference {worst:.2e} exceeds the README's {bound:.1e}"
    assert worst > bound / 100, (
        f"largest logit difference {worst:.2e}: the README's {bound:.1e} overstates it"
    )
    assert round(peak) == largest, f"the fixture's logits reach {peak:.1f}, the README says {largest:g}"
