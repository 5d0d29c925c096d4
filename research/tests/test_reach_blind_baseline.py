"""research/reach_blind_baseline.py: segment distances analytically, and the searches on goal sets whose best
point / segment is known."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


def test_segment_distance_is_perpendicular_inside_and_to_the_end_outside(research_module):
    rb = research_module("reach_blind_baseline")
    goals = np.array([[0.5, 0.3, 0.0], [2.0, 0.0, 0.4], [-3.0, 4.0, 0.0]])
    d = rb.segment_distances_m(goals, np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(d[0], [0.3, np.hypot(1.0, 0.4), 5.0])
    point = rb.segment_distances_m(goals, np.zeros((1, 3)), np.zeros((1, 3)))  # a point: plain distance
    np.testing.assert_allclose(point[0], np.linalg.norm(goals, axis=1))


def test_goals_on_a_line_are_all_swept_and_a_cluster_is_one_point(research_module):
    rb = research_module("reach_blind_baseline")
    rng = np.random.default_rng(0)
    on_line = np.stack([np.linspace(0, 0.3, 40), np.full(40, 0.8), np.linspace(0.05, 0.3, 40)], 1)
    on_line += rng.normal(0, 0.003, on_line.shape)
    assert rb.best_segment(on_line, 20000, rng)["goals_hit"] >= 36  # the box diagonal is the line
    cluster = np.concatenate([rng.normal([0.0, 0.8, 0.2], 0.005, (30, 3)), rng.uniform(-1, 1, (10, 3)) + 3])
    found = rb.best_point(cluster, per_axis=41)
    assert found["goals_hit"] >= 30 and np.linalg.norm(np.subtract(found["point_m"], [0.0, 0.8, 0.2])) < 0.06


def test_heldout_goals_lie_in_metaworlds_goal_box_and_differ_per_episode(research_module):
    pytest.importorskip("metaworld", reason="the [sim] extra is not installed")
    rb = research_module("reach_blind_baseline")
    goals = rb.heldout_goals_m(0, 6)
    assert len({tuple(g.round(4)) for g in goals}) == 6
    lo, hi = np.array([-0.1, 0.8, 0.05]), np.array([0.1, 0.9, 0.3])  # reach-v3's goal_low / goal_high
    assert (goals >= lo - 1e-9).all() and (goals <= hi + 1e-9).all()
