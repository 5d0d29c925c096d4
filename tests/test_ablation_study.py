"""``python -m recipes.ablation`` end to end at toy scale: real collection, real pre-training / LoRA runs,
real closed-loop evaluation, the cached resume and the report."""

from __future__ import annotations

import json
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before metaworld imports mujoco (see conftest.py)
pytest.importorskip("metaworld")
pytest.importorskip("matplotlib")

from recipes.ablation.cli import main  # noqa: E402
from recipes.ablation.study import NEW_SETUP, PRETRAIN_SETUP, Setup, Study  # noqa: E402

TOY = Study(
    tasks=("reach", "drawer-close"),
    pretrain=Setup("corner4", PRETRAIN_SETUP.crop, 0.01, ("2",)),
    new=Setup("corner3", NEW_SETUP.crop, 0.015, ("2",)),
)


def test_study_runs_resumes_and_reports(tmp_path):
    argv = ["--workdir", str(tmp_path), "--steps", "2", "--adapt-steps", "2", "--episodes", "1", "--episode-steps", "40",
            "--threads", "1", "--variants", "gaussian", "no_ego3d", "--adaptations", "lora_adapt", "scratch"]  # fmt: skip
    assert main(argv, study=TOY) == 0
    rows = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert [(r["group"], r["run"]) for r in rows] == [
        ("grid", "gaussian"), ("grid", "no_ego3d"), ("adapt", "lora_adapt"), ("adapt", "scratch"),
    ]  # fmt: skip
    for r in rows:
        assert set(r["tasks"]) == {"reach", "drawer-close"} and all(
            t["episodes"] == 1 for t in r["tasks"].values()
        )
    # the saved runs record what was varied, and the new setup's camera and robot step reach the evaluation
    assert json.loads((tmp_path / "runs/no_ego3d-s0/config.json").read_text())["use_ego3d"] is False
    adapt_eval = json.loads((tmp_path / "eval/lora_adapt-s0/reach/report.json").read_text())
    assert adapt_eval["camera"]["name"] == "corner3" and adapt_eval["action_scale_m"] == 0.015
    collect = json.loads((tmp_path / "data_new/meta/collect.json").read_text())
    assert collect["action_scale_m"] == 0.015 and collect["camera"] == "corner3"
    text = (tmp_path / "results.md").read_text()
    assert "1 held-out configurations per task" in text and "episode limit 40 steps" in text
    assert "no Ego3D" in text and "Ego3D position encoding helps: Gaussian grids (paper)" in text
    assert "beat linear 256-bin tokens: not measured yet" in text
    assert (tmp_path / "results.png").stat().st_size > 10_000
    # four runs on two collections (the pre-training demos, the new setup's): each collection's frames and
    # depth were decoded once into the shared frame cache, then mapped by the other runs
    cached = sorted(p.name.rsplit("-", 1)[0] for p in (tmp_path / "frame-cache").glob("*.npy"))
    assert cached == ["observation.depth"] * 2 + ["observation.images.image"] * 2, cached
    # re-running continues from the cache: nothing is trained or evaluated again, no row is duplicated
    stamp = (tmp_path / "runs/gaussian-s0/train_results.json").stat().st_mtime_ns
    assert main(argv, study=TOY) == 0
    assert (tmp_path / "runs/gaussian-s0/train_results.json").stat().st_mtime_ns == stamp
    assert len((tmp_path / "results.jsonl").read_text().splitlines()) == 4
