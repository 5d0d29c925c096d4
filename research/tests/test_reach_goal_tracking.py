"""research/reach_goal_tracking.py: the goal-dependence score on analytic cases, and its episode loop on the
real simulator with the shipped policy."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[2]


def test_r2_is_one_for_an_affine_function_of_the_goal_and_near_zero_without_one(research_module):
    rt = research_module("reach_goal_tracking")
    rng = np.random.default_rng(3)
    goal_m = rng.uniform(-0.1, 0.1, (400, 3))
    mix = rng.normal(size=(3, 3))
    assert rt.goal_r2(goal_m @ mix + [0.1, 0.6, 0.2], goal_m) == pytest.approx(1.0, abs=1e-9)
    independent = rng.normal(size=(400, 3))
    assert 0.0 <= rt.goal_r2(independent, goal_m) < 0.03
    # half the variance from the goal, half from noise of the same size
    half = goal_m + rng.normal(scale=goal_m.std(0), size=goal_m.shape)
    assert rt.goal_r2(half, goal_m) == pytest.approx(0.5, abs=0.08)
    assert rt.goal_r2(np.full((10, 3), 0.3), goal_m[:10]) == 0.0  # a hand that never moves
    # one value per episode (e.g. a depth): the plain single-output R2
    scalar = goal_m[:, 0] + rng.normal(scale=goal_m[:, 0].std(), size=400)
    assert rt.goal_r2(scalar, goal_m) == pytest.approx(0.5, abs=0.08)
    # shuffling the goals destroys an exact dependence: chance sits near (3 regressors) / (N - 1)
    assert rt.chance_r2(goal_m[:50] @ mix, goal_m[:50]) == pytest.approx(3 / 49, abs=0.05)


def test_bad_shapes_and_steps_are_errors(research_module):
    rt = research_module("reach_goal_tracking")
    with pytest.raises(ValueError, match=r"goal_m \(N, 3\)"):
        rt.goal_r2(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"goal_m \(N, 3\)"):
        rt.goal_r2(np.zeros(5), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="outside the recorded steps 0..4"):
        rt.summarise(np.zeros((6, 5, 3)), np.zeros((6, 3)), [5])


def test_episode_loop_records_every_step_of_every_configuration(research_module):
    pytest.importorskip("metaworld", reason="the [sim] extra is not installed")
    rt = research_module("reach_goal_tracking")
    policy = ROOT / "examples" / "metaworld_policy"
    hand_m, goal_m, cam_pos_m = rt.run_episodes(
        str(policy), episodes=3, seed=0, steps=4, num_envs=2, blank_image=False
    )
    assert hand_m.shape == (3, 5, 3) and goal_m.shape == (3, 3)
    assert np.allclose(hand_m[:, 0], hand_m[0, 0])  # every reach episode starts from the same hand pose
    assert len({tuple(g) for g in goal_m.round(6)}) == 3  # three different held-out goals
    assert np.all(np.linalg.norm(hand_m[:, -1] - hand_m[:, 0], axis=1) > 1e-3)  # the policy moved the hand
    # the second batch (configuration 2) ran on a reused env: its first step starts again from the reset pose
    assert np.linalg.norm(hand_m[2, 1] - hand_m[2, 0]) <= 0.011 * np.sqrt(3)


def test_the_scripted_expert_tracks_the_goal(research_module):
    pytest.importorskip("metaworld", reason="the [sim] extra is not installed")
    rt = research_module("reach_goal_tracking")
    hand_m, goal_m, cam_pos_m = rt.run_episodes(
        "expert", episodes=6, seed=0, steps=80, num_envs=6, blank_image=False
    )
    out = rt.summarise(hand_m, goal_m, [0, 80], cam_pos_m)
    assert out["0"]["r2"] == 0.0  # all episodes start from one pose
    assert out["80"]["r2"] > 0.95 and out["80"]["median_dist_m"] < 0.02, out
    assert (
        max(out["80"]["median_along_ray_m"], out["80"]["median_across_ray_m"])
        <= out["80"]["median_dist_m"] + 1e-4
    )


def test_ray_split_is_depth_error_along_the_ray_and_image_error_across_it(research_module):
    rt = research_module("reach_goal_tracking")
    cam = np.array([0.0, 0.0, 0.0])
    goal = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    # episode 0: 3 cm too far along its ray (z); episode 1: 4 cm off across its ray (z, ray along x)
    hand = goal + np.array([[0.0, 0.0, 0.03], [0.0, 0.0, 0.04]])
    along, across = rt.ray_split_m(hand, goal, cam)
    assert along == pytest.approx([0.03, 0.0], abs=1e-12) and across == pytest.approx([0.0, 0.04], abs=1e-12)
    rng = np.random.default_rng(0)
    hand, goal, cam = rng.normal(size=(20, 3)), rng.normal(size=(20, 3)) + 5, rng.normal(size=3)
    along, across = rt.ray_split_m(hand, goal, cam)
    assert np.allclose(along**2 + across**2, ((hand - goal) ** 2).sum(1))  # Pythagoras


def test_the_blank_depth_plane_carries_part_of_the_goal(research_module):
    """The constant depth map is the frame's median depth, which the goal sphere moves: measured on 30 real
    held-out reach configurations (seed 0), the goal explains more than twice what shuffled goals do."""
    pytest.importorskip("metaworld", reason="the [sim] extra is not installed")
    rt = research_module("reach_goal_tracking")
    leak = rt.blank_depth_leak(str(ROOT / "examples" / "metaworld_policy"), episodes=30, seed=0)
    low, high = leak["median_depth_m_range"]
    assert 0.5 < low < high < 2.0  # metres, and not one value for every configuration
    assert leak["r2"] > 2 * leak["r2_chance"], leak
