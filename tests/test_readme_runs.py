"""The README's table of every MetaWorld training run agrees with the runs' raw result files.

Each row of the ``<!-- runs-summary -->`` table is checked against the evaluation counts stored in
``examples/`` (the shipped folder's ``results.json`` and the runs' ``metaworld_*_results.json``), so the
table cannot drift from the data it summarises. A new row needs a new entry in ``SOURCES``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TASKS = ["reach", "push", "button-press-topdown", "drawer-close", "window-open"]

# one entry per table row, in the table's order: (file under the repo root, keys down to {task: counts})
SOURCES = [
    ("examples/metaworld_policy/results.json", ["main", "tasks"]),
    (
        "examples/metaworld_shipped_rerun_results.json",
        ["heldout_seed0_50ep", "rerun_chosen_checkpoint-12000"],
    ),
    ("examples/metaworld_session11_results.json", ["main", "tasks"]),
    ("examples/metaworld_nocrop_rerun_results.json", ["heldout_seed0_50ep", "rerun_chosen_checkpoint-12000"]),
    ("examples/metaworld_session4_results.json", ["main", "tasks"]),
    ("examples/metaworld_rerun_results.json", ["heldout_seed0_50ep", "rerun_last_checkpoint-12000"]),
    ("examples/metaworld_rerun_results.json", ["heldout_seed0_50ep", "rerun_chosen_checkpoint-4000"]),
    ("examples/metaworld_nocrop_noise5_results.json", ["heldout_seed0_50ep", "chosen_average-9000-12000"]),
    ("examples/metaworld_nocrop_noise5_results.json", ["heldout_seed0_50ep", "checkpoint-12000"]),
    ("examples/metaworld_depth_dropout_results.json", ["heldout_seed0_50ep", "chosen_checkpoint-12000"]),
    (
        "examples/metaworld_reach_depth_dropout_results.json",
        ["heldout_seed0_50ep", "chosen_checkpoint-12000"],
    ),
    ("examples/metaworld_reach_depth_dropout_results.json", ["heldout_seed0_50ep", "average-9000-12000"]),
    ("examples/metaworld_noise5_results.json", ["heldout_seed0", "chosen_chunk_50ep"]),
    ("examples/metaworld_depth_checks.json", ["ego3d_r8_run", "test_seed0", "chosen_average_chunk", "tasks"]),
    (
        "examples/metaworld_depth_checks.json",
        ["ego3d_r8_run", "test_seed0", "last_checkpoint_chunk", "tasks"],
    ),
    ("examples/metaworld_seed1_results.json", ["heldout_seed0_50ep", "chosen_average-9000-12000"]),
    ("examples/metaworld_seed1_results.json", ["heldout_seed0_50ep", "checkpoint-12000"]),
]


def summary_rows() -> list[list[str]]:
    text = (ROOT / "README.md").read_text()
    found = re.search(r"<!-- runs-summary -->\n(.*?)<!-- /runs-summary -->", text, re.S)
    assert found, "README has no <!-- runs-summary --> ... <!-- /runs-summary --> table"
    lines = [ln for ln in found[1].splitlines() if ln.startswith("|")][2:]  # drop header and rule
    return [[cell.strip() for cell in ln.strip("|").split("|")] for ln in lines]


def source_rates(path: str, keys: list[str]) -> dict[str, float]:
    node = json.loads((ROOT / path).read_text())
    for key in keys:
        node = node[key]
    return {t: node[t]["successes"] / node[t]["episodes"] for t in TASKS}


def test_every_row_has_a_source():
    assert len(summary_rows()) == len(SOURCES)


@pytest.mark.parametrize("index", range(len(SOURCES)))
def test_row_equals_its_raw_results(index):
    row = summary_rows()[index]
    rates = source_rates(*SOURCES[index])
    shown = [float(v) for v in row[2:7]]  # reach, push, button, drawer, window
    assert shown == pytest.approx([rates[t] for t in TASKS], abs=0.005 + 1e-9), row[:2]
    assert float(row[7]) == pytest.approx(sum(rates.values()) / len(TASKS), abs=0.005 + 1e-9), row[:2]
    assert int(row[8]) == sum(r >= 0.8 for r in rates.values()), row[:2]
