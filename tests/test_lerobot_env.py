"""The LeRobot suite (``tests_lerobot/``) in its own virtual environment, built by this test.

LeRobot 0.6.1 needs Python >= 3.12, PyAV < 16 and huggingface-hub < 2 (so transformers 5.24), which the
main environment does not hold; this test builds a Python 3.12 environment with ``lerobot[dataset]==0.6.1``,
LeRobot's MetaWorld env (metaworld 3.0.0 on mujoco 3.3.0), this package (``.[train]``, editable) and the
``lerobot_policy_spatialvla`` plugin (``lerobot_plugin/``, editable), then runs
``python -m pytest -q tests_lerobot`` inside it and fails with its output.

The environment is reused while its key holds: the requirement lines below, both ``pyproject.toml`` files,
the interpreter's version and this checkout's path (the editable installs point at it). It lives outside
the checkout (the suite's source scans walk the checkout): ``$SPATIALVLA_LEROBOT_VENV``, else
``~/.cache/spatialvla/lerobot-venv-<key>``; a build there first removes the environments no checkout can
use (an earlier key of this checkout, or a checkout that is gone). Python 3.12 is ``$SPATIALVLA_PYTHON312``, else
``python3.12`` on the PATH, else a pyenv 3.12; without one the test fails saying so (it never skips).

Run ``python tests/test_lerobot_env.py`` to build (or find) the environment and print its path.
"""

from __future__ import annotations

import fcntl
import glob
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PLUGIN = REPO / "lerobot_plugin"
#: what the environment installs besides the two editable projects (one pip resolve)
REQUIREMENTS = (
    "lerobot[dataset]==0.6.1",
    "metaworld==3.0.0",  # LeRobot's MetaWorld env (lerobot[metaworld] pins it)
    "mujoco==3.3.0",  # metaworld 3.0.0's reset_mocap_welds fails on newer mujoco (3.17: eq_data shape)
    "pytest>=8",
)
EDITABLE = (f"{REPO}[train]", str(PLUGIN))
STAMP = ".spatialvla-env.json"
#: where a system Python 3.12 usually lives (after $SPATIALVLA_PYTHON312, the PATH and pyenv)
SYSTEM_PYTHONS = ("/usr/bin/python3.12", "/usr/local/bin/python3.12")
SETUP_TIMEOUT_S = 1800
SUITE_TIMEOUT_S = 900


def find_python312() -> str:
    """A Python 3.12 interpreter (module docstring); ``pytest.fail`` naming what was tried when none runs."""
    pyenv_root = Path(os.environ.get("PYENV_ROOT", Path.home() / ".pyenv"))
    candidates = [os.environ.get("SPATIALVLA_PYTHON312"), shutil.which("python3.12")]
    candidates += sorted(
        glob.glob(str(pyenv_root / "versions" / "3.12*" / "bin" / "python3.12")), reverse=True
    )
    candidates += list(SYSTEM_PYTHONS)
    tried = []
    for exe in dict.fromkeys(c for c in candidates if c):
        tried.append(exe)
        try:
            out = subprocess.run(
                [exe, "-c", "import sys; print(sys.version_info[:2] == (3, 12))"],
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip
        except (OSError, subprocess.TimeoutExpired):
            continue
        if out.returncode == 0 and out.stdout.strip() == "True":
            return exe
    pytest.fail(
        "the LeRobot suite needs a Python 3.12 interpreter (lerobot 0.6.1 requires Python >= 3.12) and none "
        f"runs here; tried: {tried or 'nothing'}. Install one (e.g. `pyenv install 3.12`) or point "
        "SPATIALVLA_PYTHON312 at it"
    )


def env_key(python: str) -> str:
    """What the environment is built from, hashed: requirements, both pyproject files, Python, checkout."""
    version = subprocess.run([python, "-c", "import sys; print(sys.version)"], capture_output=True, text=True)
    parts = [*REQUIREMENTS, *EDITABLE, version.stdout.strip(), str(REPO)]
    parts += [(REPO / "pyproject.toml").read_text(), (PLUGIN / "pyproject.toml").read_text()]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def venv_dir(key: str) -> Path:
    given = os.environ.get("SPATIALVLA_LEROBOT_VENV")
    return Path(given) if given else Path.home() / ".cache" / "spatialvla" / f"lerobot-venv-{key}"


def _stamp(venv: Path) -> dict:
    try:
        return json.loads((venv / STAMP).read_text())
    except (OSError, ValueError):
        return {}


def _remove_stale(venv: Path) -> None:
    """Other environments under the default folder that can never be reused: built for this checkout (their
    key no longer holds) or for a checkout that is gone (their editable installs point at nothing; each fresh
    clone leaves one of about 6 GB). One without a stamp may still be building and stays."""
    if os.environ.get("SPATIALVLA_LEROBOT_VENV"):
        return
    for other in venv.parent.glob("lerobot-venv-*"):
        checkout = _stamp(other).get("checkout")
        if other != venv and checkout and (checkout == str(REPO) or not Path(checkout).is_dir()):
            shutil.rmtree(other, ignore_errors=True)


def ensure_env() -> tuple[Path, dict]:
    """(environment folder, its stamp): reused when its key holds, else built afresh (under a file lock,
    so concurrent runs build it once). The stamp records the key and the set-up time ``setup_s``."""
    python = find_python312()
    key = env_key(python)
    venv = venv_dir(key)
    venv.parent.mkdir(parents=True, exist_ok=True)
    with open(venv.parent / f".{venv.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        stamp = _stamp(venv)
        if stamp.get("key") == key and (venv / "bin" / "python").exists():
            return venv, stamp
        shutil.rmtree(venv, ignore_errors=True)
        _remove_stale(venv)  # before the build, which needs their disk space
        start = time.perf_counter()
        steps = [
            [python, "-m", "venv", str(venv)],
            [str(venv / "bin" / "python"), "-m", "pip", "install", "--disable-pip-version-check", "-q",
             *REQUIREMENTS, *(a for path in EDITABLE for a in ("-e", path))],
        ]  # fmt: skip
        for cmd in steps:
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=SETUP_TIMEOUT_S)
            if run.returncode != 0:
                shutil.rmtree(venv, ignore_errors=True)
                pytest.fail(
                    f"building the LeRobot environment failed: {' '.join(cmd)}\n{run.stdout[-3000:]}\n{run.stderr[-5000:]}"
                )
        stamp = {
            "key": key,
            "checkout": str(REPO),
            "python": python,
            "setup_s": round(time.perf_counter() - start, 1),
        }
        (venv / STAMP).write_text(json.dumps(stamp, indent=1))
        return venv, stamp


def test_no_python312_is_a_failure_naming_what_was_tried(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.setenv("PYENV_ROOT", str(tmp_path))
    monkeypatch.setenv("SPATIALVLA_PYTHON312", sys.executable)  # this interpreter: not 3.12 in the main suite
    monkeypatch.setattr(sys.modules[__name__], "SYSTEM_PYTHONS", (str(tmp_path / "python3.12"),))
    if sys.version_info[:2] == (3, 12):
        pytest.skip("the main suite runs on Python 3.12 itself: its interpreter would be found")
    with pytest.raises(pytest.fail.Exception, match=r"needs a Python 3\.12 interpreter .* tried: \['"):
        find_python312()


def test_stale_environments_are_the_ones_no_checkout_can_use(monkeypatch, tmp_path):
    monkeypatch.delenv("SPATIALVLA_LEROBOT_VENV", raising=False)
    other_checkout = tmp_path / "other-clone"
    other_checkout.mkdir()
    stamps = {
        "lerobot-venv-current": {"checkout": str(REPO)},  # the one being built: never removed
        "lerobot-venv-old-key": {"checkout": str(REPO)},  # this checkout, an earlier key
        "lerobot-venv-gone": {"checkout": str(tmp_path / "deleted-clone")},
        "lerobot-venv-other": {"checkout": str(other_checkout)},  # another live checkout's
        "lerobot-venv-building": None,  # no stamp yet
    }
    for name, stamp in stamps.items():
        (tmp_path / name / "bin").mkdir(parents=True)
        if stamp is not None:
            (tmp_path / name / STAMP).write_text(json.dumps(stamp))
    _remove_stale(tmp_path / "lerobot-venv-current")
    left = sorted(p.name for p in tmp_path.glob("lerobot-venv-*"))
    assert left == ["lerobot-venv-building", "lerobot-venv-current", "lerobot-venv-other"]


def test_the_lerobot_suite_passes_in_its_own_environment():
    venv, stamp = ensure_env()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST_", "PYTHONPATH", "VIRTUAL_ENV"))}
    env.update(
        PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}", VIRTUAL_ENV=str(venv), MUJOCO_GL="egl",
        OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", PYTHONWARNINGS="ignore",
    )  # fmt: skip
    start = time.perf_counter()
    run = subprocess.run(
        [str(venv / "bin" / "python"), "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests_lerobot"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=SUITE_TIMEOUT_S,
    )  # fmt: skip
    took = time.perf_counter() - start
    assert run.returncode == 0, (
        f"tests_lerobot failed in {venv} (set-up {stamp.get('setup_s')} s, suite {took:.0f} s):\n"
        f"{run.stdout[-8000:]}\n{run.stderr[-4000:]}"
    )


if __name__ == "__main__":
    folder, info = ensure_env()
    print(json.dumps({"venv": str(folder), **info}))
    sys.exit(0)
