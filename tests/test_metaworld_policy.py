"""The shipped MetaWorld policy end to end: loads through the Auto classes and solves held-out episodes."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("metaworld", reason="the [sim] extra is not installed")

POLICY = Path(__file__).resolve().parents[1] / "examples" / "metaworld_policy"
pytestmark = pytest.mark.skipif(
    not (POLICY / "config.json").exists(), reason="no shipped policy in this checkout"
)


def _results() -> dict:
    return json.loads((POLICY / "results.json").read_text())


def test_shipped_policy_folder_is_hub_layout_and_small():
    files = {p.name for p in POLICY.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "processor_config.json",
        "README.md",
        "metaworld.json",
    } <= files
    assert {"modeling_spatialvla.py", "configuration_spatialvla.py", "processing_spatialvla.py"} <= files
    size_mb = sum(p.stat().st_size for p in POLICY.rglob("*") if p.is_file()) / 1e6
    assert size_mb <= 25, size_mb
    card = (POLICY / "README.md").read_text()
    meta = json.loads((POLICY / "metaworld.json").read_text())
    for task in meta["tasks"]:
        assert task in card
    assert 'path = "examples/metaworld_policy"' in card  # the usage snippet runs from a clone's root


def test_shipped_policy_remote_code_is_the_repositorys():
    """trust_remote_code runs the folder's copies: they must be the package's modules byte for byte, so
    a fix here reaches users of the shipped checkpoint (when this fails, copy the named files from the repository root into the folder)."""
    from spatialvla.hub import HUB_FILES

    root = POLICY.parents[1]
    stale = [name for name in HUB_FILES if (POLICY / name).read_bytes() != (root / name).read_bytes()]
    assert not stale, f"examples/metaworld_policy has stale copies of {stale}"


def test_shipped_policy_solves_most_held_out_episodes_of_its_best_task(tmp_path):
    from spatialvla.sim.evaluate import build_parser, evaluate

    main = _results()["main"]["tasks"]
    best = max(main, key=lambda t: main[t]["success_rate"])
    args = build_parser().parse_args(
        [
            "--policy",
            str(POLICY),
            "--tasks",
            best,
            "--episodes",
            "4",
            "--seed",
            "7",
            "--num-envs",
            "4",
            "--videos",
            "0",
            "--out",
            str(tmp_path / "ev"),
            "--quiet",
        ]
    )
    first = evaluate(args)["tasks"][best]
    assert first["successes"] >= 3, (best, first)
    again = evaluate(args)["tasks"][best]  # greedy decoding + deterministic MuJoCo: the same episodes
    assert again["episode_returns"] == first["episode_returns"]
