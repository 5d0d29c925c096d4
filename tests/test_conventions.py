"""The shared conventions have one home (``conventions.py``) and agree with the released checkpoint."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest
from conftest import FIXTURE_CHECKPOINT, requires_fixture

from spatialvla import conventions as C

ROOT = Path(__file__).resolve().parents[1]
#: names whose value must be defined only in conventions.py
ONE_HOME = (
    "ACTION_DIM_NAMES", "GRIPPER_INDEX", "GRIPPER_OPEN_THRESHOLD", "DEFAULT_NORMALIZATION_MASK", "MAX_DEPTH_M",
    "DEPTH_UNITS", "IGNORE_INDEX", "IMAGE_TOKEN", "ACTION_TOKEN_FORMAT", "ACTION_TOKEN_PATTERN", "CROP_BOX_ORDER",
)  # fmt: skip


def _library_files() -> list[Path]:
    """The package's own modules (not tests, not the byte-copies shipped inside the example checkpoint)."""
    skip = {"tests", "examples", ".git", "build", ".venv"}
    return [
        p
        for p in ROOT.rglob("*.py")
        if not skip & set(p.relative_to(ROOT).parts) and p.name != "conventions.py"
    ]


def _assigned_names(path: Path) -> set[str]:
    """Module-level and class-level names assigned in ``path`` (``X = ...`` / ``X: T = ...``)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        targets = (
            node.targets
            if isinstance(node, ast.Assign)
            else [node.target]
            if isinstance(node, ast.AnnAssign)
            else []
        )
        names.update(t.id for t in targets if isinstance(t, ast.Name))
    return names


def test_each_invariant_is_defined_only_in_conventions():
    redefined = {
        str(p.relative_to(ROOT)): sorted(_assigned_names(p) & set(ONE_HOME)) for p in _library_files()
    }
    assert {k: v for k, v in redefined.items() if v} == {}


def test_the_action_dimension_names_are_spelled_out_only_in_conventions():
    spelled = '"x", "y", "z", "roll", "pitch", "yaw", "gripper"'
    assert [str(p.relative_to(ROOT)) for p in _library_files() if spelled in p.read_text()] == []


def test_values():
    assert C.ACTION_DIM_NAMES == ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
    assert C.ACTION_DIM_NAMES[C.GRIPPER_INDEX] == "gripper" and C.GRIPPER_INDEX == C.ACTION_DIM - 1
    assert C.TRANSLATION_NAMES + C.ROTATION_NAMES + ("gripper",) == C.ACTION_DIM_NAMES
    assert C.GRIPPER_OPEN_THRESHOLD == 0.5 and C.IGNORE_INDEX == -100 and C.MAX_DEPTH_M == 1000.0
    assert C.default_action_mask(7) == list(C.DEFAULT_NORMALIZATION_MASK) == [True] * 6 + [False]
    assert C.default_action_mask(3) == [True, True, False]
    assert C.action_token(5) == "<ACTION00005>" and C.action_token(12345) == "<ACTION12345>"
    assert C.DEPTH_UNITS == {"m": 1.0, "mm": 1e-3}
    assert C.CROP_BOX_ORDER == ("top", "left", "height", "width")


def test_action_token_pattern_matches_exactly_the_format():
    import re

    pattern = re.compile(f"^{C.ACTION_TOKEN_PATTERN}$")
    assert all(pattern.match(C.action_token(i)) for i in (0, 7, 8193, 99999))
    assert not any(pattern.match(s) for s in ("<ACTION0001>", "<ACTION000001>", "<action00001>", "<image>"))


def test_the_ignore_index_is_torch_cross_entropy_default():
    import inspect

    import torch.nn.functional as F

    assert inspect.signature(F.cross_entropy).parameters["ignore_index"].default == C.IGNORE_INDEX


@requires_fixture
def test_released_checkpoint_uses_these_conventions():
    proc = json.loads((FIXTURE_CHECKPOINT / "processor_config.json").read_text())
    stats = proc["statistics"]
    stats = stats if isinstance(stats, dict) else ast.literal_eval(stats)
    assert {tuple(s["action"]["mask"]) for s in stats.values()} == {C.DEFAULT_NORMALIZATION_MASK}
    vocab = json.loads((FIXTURE_CHECKPOINT / "tokenizer.json").read_text())
    names = {t["content"] for t in vocab["added_tokens"]} | set(vocab["model"]["vocab"])
    assert {C.IMAGE_TOKEN, C.BOS_TOKEN, C.EOS_TOKEN, C.PAD_TOKEN, C.UNK_TOKEN, C.action_token(0)} <= names
    config = json.loads((FIXTURE_CHECKPOINT / "config.json").read_text())
    assert config.get("ignore_index", C.IGNORE_INDEX) == C.IGNORE_INDEX


@pytest.mark.parametrize("module", ["conventions"])
def test_conventions_imports_nothing(module):
    tree = ast.parse((ROOT / f"{module}.py").read_text())
    assert not [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]
