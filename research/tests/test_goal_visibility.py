"""research/goal_visibility.py: the ray geometry analytically, and the reach goal's Ego3D points against the
goal sphere's radius read from the simulator's model."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[2]


def test_ray_in_box_is_the_chord_length(research_module):
    gv = research_module("goal_visibility")
    box = (np.zeros(3), np.ones(3))
    # along x through the middle: the whole box width; along the diagonal: sqrt(3); missing it: 0
    assert gv._ray_in_box_m(np.array([-2.0, 0.5, 0.5]), np.array([0.5, 0.5, 0.5]), box) == pytest.approx(1.0)
    assert gv._ray_in_box_m(np.array([-1.0, -1.0, -1.0]), np.array([0.5, 0.5, 0.5]), box) == pytest.approx(
        np.sqrt(3)
    )
    assert gv._ray_in_box_m(np.array([-2.0, 3.0, 0.5]), np.array([-1.0, 3.0, 0.5]), box) == 0.0


def test_fine_ego3d_blocks_find_the_reach_goal_sphere(research_module):
    pytest.importorskip("metaworld", reason="the [sim] extra is not installed")
    import mujoco

    from spatialvla.sim.evaluate import camera_for_policy
    from spatialvla.sim.metaworld_env import MetaWorldEnv

    gv = research_module("goal_visibility")
    spec = camera_for_policy(str(ROOT / "examples" / "metaworld_policy"), None, None, None)
    out = gv.measure("reach", spec, episodes=5, seed=1, patch_size=16)["goal"]
    env = MetaWorldEnv("reach", seed=1, split="heldout", camera=spec, num_configurations=1)
    model = env.unwrapped_metaworld.model
    radius_m = float(model.site_size[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")][0])
    env.close()
    near = out["nearest_point_m"]
    # 2-px blocks land on the sphere's surface; 8-px blocks mix it with the wall behind it
    assert radius_m - 0.01 < near["r=8"] < radius_m + 0.01
    assert near["r=2"] > 3 * near["r=8"]
    assert out["pixels_median"] > 4
    assert 0 < out["ray_in_goal_box_m"]["median"] <= np.linalg.norm([0.2, 0.1, 0.25])
