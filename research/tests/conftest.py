"""Fixtures of the research tests: the one-off analysis scripts of ``research/`` loaded as modules.

The scripts are not a package (they run as ``python research/<name>.py``), so a test loads one from its file.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

# MuJoCo picks its OpenGL backend on first import: headless EGL unless the caller chose another
os.environ.setdefault("MUJOCO_GL", "egl")

RESEARCH_DIR = Path(__file__).resolve().parents[1]


def load_research_script(name: str):
    """The module ``research/<name>.py``."""
    path = RESEARCH_DIR / f"{name}.py"
    if not path.is_file():
        raise FileNotFoundError(
            f"no research script {path}; valid: {sorted(p.stem for p in RESEARCH_DIR.glob('*.py'))}"
        )
    spec = importlib.util.spec_from_file_location(f"research_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def research_module():
    """``research_module(name)`` -> the module ``research/<name>.py``."""
    return load_research_script
