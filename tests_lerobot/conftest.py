"""Shared set-up of the LeRobot suite: it runs inside a Python 3.12 environment holding ``lerobot[dataset]``
0.6.1, LeRobot's MetaWorld env (metaworld 3.0.0), this package (``[train]``) and the
``lerobot_policy_spatialvla`` plugin; ``tests/test_lerobot_env.py`` builds that environment and runs this
folder in it (``python -m pytest -q tests_lerobot``).

Offline (no Hub downloads), headless MuJoCo (EGL), one intra-op thread per process (the suite shares the
machine with the main suite).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

#: the environment's console scripts (lerobot-train, lerobot-eval, spatialvla-dataset)
BIN = Path(sys.executable).parent


def run_cli(args: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run a command of this environment; a non-zero exit fails the test with the end of its output."""
    run = subprocess.run(
        args, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=os.environ.copy()
    )
    if run.returncode != 0:
        pytest.fail(
            f"{' '.join(map(str, args))} exited {run.returncode}:\n{run.stdout[-4000:]}\n{run.stderr[-6000:]}"
        )
    return run


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> Path:
    """A small dataset written by ``spatialvla-dataset synthetic`` (3 episodes of 8 frames at 64 x 64: RGB
    video, LeRobot depth video, 7-D actions, state, the ``observation.intrinsic`` K, three tasks)."""
    out = tmp_path_factory.mktemp("synthetic") / "syn"
    run_cli(
        [str(BIN / "spatialvla-dataset"), "synthetic", str(out), "--episodes", "3", "--length", "8"],
        out.parent,
    )
    return out
