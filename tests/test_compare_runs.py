"""scripts/compare_runs.py: two run folders that agree in some places and differ in known others; the report
must find exactly those differences, stage by stage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from safetensors.numpy import save_file


def _write_run(
    root: Path, *, seconds: float, video: bytes, weight_delta: float, returns: list[float]
) -> Path:
    (root / "data" / "meta").mkdir(parents=True)
    (root / "data" / "videos").mkdir()
    collect = {"tasks": {"reach": {"episodes": 3}}, "seconds": seconds}
    (root / "data" / "meta" / "collect.json").write_text(json.dumps(collect))
    (root / "data" / "videos" / "ep0.mp4").write_bytes(video)
    rng = np.random.default_rng(0)  # the same draws in both runs
    weights = {"a": rng.normal(size=(4, 3)).astype(np.float32), "b": rng.normal(size=5).astype(np.float32)}
    for step in (1000, 2000):
        ckpt = root / "train" / f"checkpoint-{step}"
        ckpt.mkdir(parents=True)
        shifted = dict(weights, b=weights["b"] + np.float32(weight_delta * (step == 2000)))
        save_file(shifted, str(ckpt / "model.safetensors"))
    (root / "curve").mkdir()
    points = [{"folder": f"/x/checkpoint-{s}", "success": {"reach": 0.1 * (s // 1000)}} for s in (1000, 2000)]
    (root / "curve" / "curve.json").write_text(json.dumps(points))
    (root / "curve" / "selection.json").write_text(json.dumps({"folder": "/x/checkpoint-2000"}))
    (root / "final" / "chunk").mkdir(parents=True)
    task = {"successes": 1, "episodes": 2, "episode_success": [True, False], "episode_steps": [40, 200]}
    report = {"tasks": {"reach": {**task, "episode_returns": returns}}}
    (root / "final" / "chunk" / "report.json").write_text(json.dumps(report))
    return root


def test_the_report_finds_exactly_the_planted_differences(tmp_path, script_module):
    cr = script_module("compare_runs")
    a = _write_run(tmp_path / "a", seconds=600.0, video=b"frames", weight_delta=0.0, returns=[5.0, 1.0])
    b = _write_run(tmp_path / "b", seconds=900.0, video=b"frames", weight_delta=0.25, returns=[5.0, 1.5])
    report = cr.compare_runs(a, b)
    assert report["data"]["files_compared"] == 2 and report["data"]["identical"] == 1
    assert report["data"]["differing"] == {"meta/collect.json": ["seconds"]}  # timing only
    same, moved = (
        report["checkpoints"]["train/checkpoint-1000"],
        report["checkpoints"]["train/checkpoint-2000"],
    )
    assert (same["identical"], same["max_abs_diff"]) == (2, 0.0)
    assert moved["identical"] == 1 and np.isclose(moved["max_abs_diff"], 0.25)
    assert report["curve"] == {
        "candidates_agree": {"checkpoint-1000": True, "checkpoint-2000": True},
        "chosen_a": "checkpoint-2000",
        "chosen_b": "checkpoint-2000",
    }
    reach = report["final"]["chunk"]["reach"]
    assert (reach["successes_a"], reach["successes_b"], reach["episodes_agree"]) == (1, 1, False)  # returns


def test_a_run_compared_with_itself_agrees_everywhere(tmp_path, script_module):
    cr = script_module("compare_runs")
    a = _write_run(tmp_path / "a", seconds=1.0, video=b"v", weight_delta=0.5, returns=[1.0, 2.0])
    report = cr.compare_runs(a, a)
    assert report["data"]["differing"] == {}
    assert all(c["max_abs_diff"] == 0.0 for c in report["checkpoints"].values())
    assert report["final"]["chunk"]["reach"]["episodes_agree"]


def test_json_differences_names_nested_and_missing_keys(script_module):
    cr = script_module("compare_runs")
    got = cr.json_differences({"x": {"y": 1, "z": [1, 2]}, "w": 0}, {"x": {"y": 2, "z": [1, 2]}, "v": 0})
    assert got == ["v", "w", "x.y"]
