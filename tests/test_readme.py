"""The README's snippets run as written: the tiny data -> stats/grids -> pretrain -> finetune -> merge
pipeline from an empty directory, then loading the merged checkpoint and predicting (python snippets).

Every fenced bash / python block in the README carries a ``<!-- readme-test: NAME -->`` marker; ``skip``
and ``ci`` markers say why a block is not run here (GPU-only, minutes long, or what CI itself runs), and the
CI block is the line ``.ci/run`` runs. The README stays within 250 lines, and every ``docs/DESIGN.md
section N`` that a docstring cites exists."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCK = re.compile(
    r"(?:<!-- readme-test: (?P<marker>[^\n]*?) -->\n)?```(?P<lang>bash|python)\n(?P<body>.*?)```", re.S
)


def readme_blocks() -> list[tuple[str | None, str, str]]:
    """(marker, language, body) of every fenced bash / python block, in order."""
    return [(m["marker"], m["lang"], m["body"]) for m in BLOCK.finditer(README.read_text())]


def block(name: str) -> str:
    found = [body for marker, _, body in readme_blocks() if marker == name]
    assert len(found) == 1, f"README must have exactly one '<!-- readme-test: {name} -->' block"
    return found[0]


def test_every_readme_block_is_marked():
    unmarked = [body.splitlines()[0] for marker, _, body in readme_blocks() if marker is None]
    assert not unmarked, f"README blocks without a readme-test marker: {unmarked}"
    reasons = [m for m, _, _ in readme_blocks() if m.split(" ")[0] in ("skip", "ci")]
    assert all("(" in r and r.endswith(")") for r in reasons), reasons  # skip / ci blocks give a reason


def test_readme_fits_on_a_few_screens():
    lines = README.read_text().splitlines()
    assert len(lines) <= 250, f"README has {len(lines)} lines; the limit is 250 (details belong in docs/)"


def test_readme_links_point_at_files():
    targets = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", README.read_text())
    local = [t for t in targets if not t.startswith(("http://", "https://"))]
    assert "docs/media/rollout.gif" in local
    missing = [t for t in local if not (README.parent / t).exists()]
    assert not missing, f"README links to missing files: {missing}"


def test_the_ci_block_is_what_ci_runs():
    ci_line = [ln for ln in (README.parent / ".ci" / "run").read_text().splitlines() if "pytest" in ln]
    marked = [body.strip() for marker, _, body in readme_blocks() if (marker or "").startswith("ci (.ci/run")]
    assert marked == ci_line, (marked, ci_line)


def test_every_design_section_cited_in_the_code_exists():
    design = (README.parent / "docs" / "DESIGN.md").read_text()
    sections = [int(n) for n in re.findall(r"^## (\d+)\. ", design, re.M)]
    assert sections == list(range(1, 13)), sections
    cited: dict[int, list[str]] = {}
    skip = {".git", "build", "dist", "metaworld_policy"}
    for path in README.parent.rglob("*.py"):
        if skip & set(path.relative_to(README.parent).parts):
            continue
        for m in re.finditer(r"DESIGN\.md,? sections? (\d+(?:(?:, | and | / )\d+)*)", path.read_text()):
            for n in re.findall(r"\d+", m[1]):
                cited.setdefault(int(n), []).append(path.name)
    assert cited, "no docstring cites docs/DESIGN.md"
    missing = {n: files for n, files in cited.items() if n not in sections}
    assert not missing, f"docstrings cite DESIGN.md sections that do not exist: {missing}"


@pytest.mark.slow
def test_readme_pipeline_then_python_snippets(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    run = subprocess.run(["bash", "-euo", "pipefail", "-c", block("pipeline")], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=900)  # fmt: skip
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "--depth_key observation.depth" in run.stdout  # spatialvla-dataset info's advice
    for path in ("stats/statistics.json", "grids/bin_policy.json", "runs/tiny/checkpoint-20", "runs/merged"):
        assert (tmp_path / path).exists(), path
    code = (
        block("predict")
        + "\n"
        + block("policy")
        + "\nprint('ACTION', action.shape, bool(np.isfinite(action).all()))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "torch.Size([1, 4, 7])" in run.stdout and "ACTION (7,) True" in run.stdout, run.stdout
