"""Statistics (released format), normalisation, grid Gaussians and the spatialvla-stats CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from spatialvla.lerobot_io import LeRobotDataset, write_synthetic_dataset
from spatialvla.train.stats import compute_statistics, fit_grid_gaussians, main, normalize_actions


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_synthetic_dataset(
        tmp_path_factory.mktemp("stats") / "syn", lengths=(12, 15, 20), height=32, width=32, depth=False
    )


def test_statistics_equal_numpy(root):
    ds = LeRobotDataset(root)
    st = compute_statistics(ds)
    a = ds.column("action").astype(np.float64)
    assert set(st) == {"action", "proprio", "num_transitions", "num_trajectories"}
    assert st["num_transitions"] == 47 and st["num_trajectories"] == 3
    for name, fn in {
        "mean": lambda x: x.mean(0),
        "std": lambda x: x.std(0),
        "min": lambda x: x.min(0),
        "max": lambda x: x.max(0),
        "q01": lambda x: np.percentile(x, 1, axis=0),
        "q99": lambda x: np.percentile(x, 99, axis=0),
    }.items():
        np.testing.assert_allclose(st["action"][name], fn(a), rtol=1e-10, atol=1e-12, err_msg=name)
        assert len(st["action"][name]) == 7
    np.testing.assert_allclose(
        st["proprio"]["mean"], ds.column("observation.state").astype(np.float64).mean(0)
    )
    assert st["action"]["mask"] == [True, True, True, True, True, True, False]
    json.dumps(st)  # JSON-serialisable as written


def test_normalize_formula_mask_and_gripper():
    stats = {"q01": [-1.0, 0.0, 2.0], "q99": [1.0, 4.0, 2.0], "mask": [True, True, False]}
    a = np.array([[0.0, 1.0, 0.49], [5.0, -3.0, 0.5], [-0.5, 4.0, 3.0]])
    n = normalize_actions(a, stats)
    np.testing.assert_allclose(n[:, 0], [0.0, 1.0, -0.5])
    np.testing.assert_allclose(n[:, 1], [-0.5, -1.0, 1.0])
    np.testing.assert_array_equal(n[:, 2], [0.0, 1.0, 1.0])  # not normalised, binarised at 0.5
    assert n.dtype == np.float32
    # A masked dim with a zero range maps to 0 instead of dividing by zero.
    z = normalize_actions(np.ones((2, 2)), {"q01": [1.0, 0.0], "q99": [1.0, 1.0], "mask": [True, False]})
    np.testing.assert_array_equal(z[:, 0], [0.0, 0.0])


def test_fit_grid_gaussians_uses_tokenizer(root):
    from spatialvla.action_tokenizer import xyz_to_polar
    from spatialvla.train.grids import fit_gaussians

    ds = LeRobotDataset(root)
    st = compute_statistics(ds)
    gs = fit_grid_gaussians(ds.column("action"), st)
    assert set(gs) == {"x", "y", "z", "theta", "phi", "r", "roll", "pitch", "yaw"}
    norm = normalize_actions(ds.column("action"), st["action"])
    ref = fit_gaussians(norm)
    for k, v in ref.items():
        assert gs[k] == pytest.approx(v), k
    theta, _, r = xyz_to_polar(norm[:, :3].astype(np.float64))
    assert gs["theta"]["mu"] == pytest.approx(theta.mean(), abs=1e-5)
    assert gs["r"]["sigma"] == pytest.approx(r.std(), abs=1e-5)
    assert gs["x"]["mu"] == pytest.approx(norm[:, 0].mean(), abs=1e-6)


def test_cli_writes_three_files(root, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(root), "--out", str(out), "--key", "syn/0.1.0"]) == 0
    stats = json.loads((out / "statistics.json").read_text())
    assert list(stats) == ["syn/0.1.0"] and stats["syn/0.1.0"]["num_trajectories"] == 3
    gs = json.loads((out / "gaussians.json").read_text())
    assert set(gs["theta"]) == {"mu", "sigma"}
    png = (out / "action_distributions.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert "syn/0.1.0" in capsys.readouterr().out
