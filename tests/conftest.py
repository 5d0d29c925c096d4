"""Shared test fixtures: the authors'-parity fixture and reference data in the repository, and tiny random
SpatialVLA configs/models.

``tests/fixtures/official_a`` is the authors' fixture (their checkpoint layout, inputs and outputs, reduced
as ``tests/fixtures/README.md`` describes); ``assets/reference`` holds the authors' Gaussian action
statistics, bin configuration, intrinsics and pre-training mixture. Both are part of the repository, so
the parity tests never skip for want of them: a checkout without them fails naming the missing path.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

# MuJoCo picks its OpenGL backend when it is first imported (any test importing metaworld first would
# otherwise get GLFW, which needs a display): headless EGL for the whole test run, as the package sets it
os.environ.setdefault("MUJOCO_GL", "egl")


def pytest_configure(config):
    """Under pytest-xdist (``-n N``), give each worker its share of the cores for torch's intra-op threads.

    N workers each running torch on every core would put N x cores spinning OpenMP threads on the cores;
    a single process keeps torch's default.
    """
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // workers))


REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURE_DIR = REPO_ROOT / "tests" / "fixtures" / "official_a"
FIXTURE_CHECKPOINT = FIXTURE_DIR / "checkpoint"
REFERENCE_DIR = REPO_ROOT / "assets" / "reference"


def check_fixture() -> Path:
    """``FIXTURE_DIR``; fails (never skips) naming the missing file when the checkout lacks the fixture."""
    for path in (FIXTURE_CHECKPOINT / "model.safetensors", FIXTURE_DIR / "expected.npz", REFERENCE_DIR):
        if not path.exists():
            pytest.fail(
                f"{path} is missing: the authors' fixture is part of the repository (tests/fixtures/README.md)"
            )
    return FIXTURE_DIR


@pytest.fixture(scope="session")
def fixture_dir() -> Path:
    return check_fixture()


#: marks a test that reads the fixture (fails, never skips, when it is missing)
requires_fixture = pytest.mark.usefixtures("fixture_dir")


def make_tiny_config(**kwargs):
    """A tiny random SpatialVLA config (the fixture's layout: vocab 1369, 130 action tokens 64/64/2).

    ``use_vision_zoe`` defaults to False here (fast); pass ``use_vision_zoe=True`` for the two-head
    ZoeDepth layout.
    """
    from spatialvla.configuration_spatialvla import SpatialVLAConfig

    kwargs.setdefault("use_vision_zoe", False)
    return SpatialVLAConfig.tiny(**kwargs)


def make_tiny_model(seed: int = 0, **kwargs):
    """A tiny random-init SpatialVLA model in eval mode (deterministic for a given ``seed``)."""
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    torch.manual_seed(seed)
    model = SpatialVLAForConditionalGeneration(make_tiny_config(**kwargs)).eval()
    # random weights are tiny by default; widen the LM head so greedy decoding has clear margins
    with torch.no_grad():
        model.lm_head.weight.normal_(0.0, 0.5)
    return model


def make_prompt_batch(config, lengths, seed: int = 0, with_image: bool = True):
    """Left-padded prompts ``[256 x <image>][<bos>][words...][\\n]`` of the given text lengths.

    Returns a dict of ``input_ids``, ``attention_mask`` (B, L), ``pixel_values`` (B,3,224,224) in [0,1],
    ``intrinsic`` (B,3,3) and ``depth`` (B,1,224,224) metres.
    """
    rng = np.random.default_rng(seed)
    n_img = 256 if with_image else 0
    seqs = []
    for n in lengths:
        words = rng.integers(5, min(config.image_token_index, 80), size=n).tolist()
        seqs.append([config.image_token_index] * n_img + [config.bos_token_id] + words + [4])
    width = max(len(s) for s in seqs)
    ids = np.full((len(seqs), width), config.pad_token_id, dtype=np.int64)
    mask = np.zeros_like(ids)
    for i, s in enumerate(seqs):
        ids[i, width - len(s) :] = s
        mask[i, width - len(s) :] = 1
    b = len(lengths)
    k = torch.tensor([[200.0, 0.0, 112.0], [0.0, 210.0, 111.0], [0.0, 0.0, 1.0]]).expand(b, 3, 3).clone()
    return {
        "input_ids": torch.from_numpy(ids),
        "attention_mask": torch.from_numpy(mask),
        "pixel_values": torch.from_numpy(rng.random((b, 3, 224, 224), dtype=np.float32)),
        "intrinsic": k,
        "depth": torch.from_numpy(rng.uniform(0.5, 3.0, size=(b, 1, 224, 224)).astype(np.float32)),
    }


@pytest.fixture
def tiny_config_factory():
    return make_tiny_config


@pytest.fixture
def tiny_model_factory():
    return make_tiny_model


def load_script(name: str):
    """The module ``scripts/<name>.py`` (the scripts folder is not a package)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def script_module():
    """``script_module(name)`` -> the module ``scripts/<name>.py``."""
    return load_script
