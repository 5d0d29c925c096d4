"""Tests of the ``spatialvla-grids`` console script (cli.grids_main)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from spatialvla.action_tokenizer import SpatialActionTokenizer
from spatialvla.cli import grids_main
from spatialvla.train.grids import gaussian_grids

TINY = '{"translation": {"theta_bins": 4, "phi_bins": 8, "r_bins": 2}, "rotation": {"roll_bins": 4, "pitch_bins": 4, "yaw_bins": 4}, "gripper": 2}'
GS = {n: {"mu": 0.1, "sigma": 0.4} for n in ("x", "y", "z", "theta", "phi", "r", "roll", "pitch", "yaw")}


def test_grids_from_gs_json(tmp_path, capsys):
    stats = tmp_path / "gs.json"
    stats.write_text(json.dumps(GS))
    assert (
        grids_main([str(stats), "--out", str(tmp_path / "out"), "--num-bins", TINY, "--min-sigma", "0.5"])
        == 0
    )
    record = json.loads((tmp_path / "out" / "bin_policy.json").read_text())
    tok = SpatialActionTokenizer.from_bin_policy(record["bin_policy"], record["num_bins"])
    assert tok == gaussian_grids(GS, json.loads(TINY), min_sigma=0.5)
    assert (tmp_path / "out" / "grids.png").stat().st_size > 10_000
    assert json.loads(capsys.readouterr().out)["vocab_size"] == 130


@pytest.mark.parametrize("quantile", [False, True])
def test_grids_from_npy(tmp_path, quantile):
    rng = np.random.default_rng(0)
    actions = np.clip(rng.normal(0, 0.3, (2000, 7)), -1, 1)
    np.save(tmp_path / "a.npy", actions)
    argv = [str(tmp_path / "a.npy"), "--out", str(tmp_path / "o"), "--num-bins", TINY, "--no-plot"]
    assert grids_main(argv + (["--quantile"] if quantile else [])) == 0
    assert (tmp_path / "o" / "bin_policy.json").exists()
    assert (tmp_path / "o" / "gaussians.json").exists() is (not quantile)
    assert not (tmp_path / "o" / "grids.png").exists()


def test_grids_help(capsys):
    with pytest.raises(SystemExit) as info:
        grids_main(["--help"])
    assert info.value.code == 0
    assert "bin_policy.json" in capsys.readouterr().out
