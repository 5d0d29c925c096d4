"""What success can a policy get on MetaWorld reach without finding the goal? A measurement, no model.

    python research/reach_blind_baseline.py [--episodes 50] [--seeds 0 1] [--candidates 20000]

Reach counts an episode as a success once the gripper passes within ``SUCCESS_RADIUS_M`` (5 cm) of the goal
at any step, and the goal is drawn from a box (about 20 x 10 x 25 cm). So a policy that ignores the goal
and sweeps the same path every episode still succeeds on every goal its path passes near. For the goals of
the first ``--episodes`` held-out configurations of each ``--seeds`` (the configurations ``spatialvla-eval``
runs), it prints one JSON object with:

- ``best_point``: the fixed point (of a grid over the goals' bounding box) within 5 cm of most goals, and
  how many: the success of a policy that always goes to one place and stays there;
- ``best_segment``: the best of ``--candidates`` random straight segments inside that box, and how many
  goals lie within 5 cm of it: the success of a policy that always sweeps one straight line.

A reach success rate at or below ``best_segment``'s is no evidence that a policy locates the goal.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

SUCCESS_RADIUS_M = 0.05  # MetaWorld reach-v3: success when the TCP is within 5 cm of the goal


def segment_distances_m(goals_m: np.ndarray, starts_m: np.ndarray, ends_m: np.ndarray) -> np.ndarray:
    """(S, G) distance from each of G goals (G, 3) to each of S segments ``starts_m[s] -> ends_m[s]`` (S, 3);
    a segment of zero length is a point."""
    d = ends_m - starts_m  # (S, 3)
    length2 = np.maximum((d * d).sum(-1, keepdims=True), 1e-18)  # (S, 1)
    rel = goals_m[None] - starts_m[:, None]  # (S, G, 3)
    t = np.clip((rel * d[:, None]).sum(-1) / length2, 0.0, 1.0)  # (S, G) nearest point's fraction
    return np.linalg.norm(rel - t[..., None] * d[:, None], axis=-1)


def best_point(goals_m: np.ndarray, per_axis: int = 25, radius_m: float = SUCCESS_RADIUS_M) -> dict:
    """The point of a ``per_axis``^3 grid over the goals' bounding box within ``radius_m`` of most goals."""
    lo, hi = goals_m.min(0), goals_m.max(0)
    axes = [np.linspace(lo[i], hi[i], per_axis) for i in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    hits = (segment_distances_m(goals_m, points, points) < radius_m).sum(1)
    i = int(hits.argmax())
    return {"point_m": points[i].round(3).tolist(), "goals_hit": int(hits[i])}


def best_segment(
    goals_m: np.ndarray, candidates: int, rng: np.random.Generator, radius_m: float = SUCCESS_RADIUS_M
) -> dict:
    """The best of ``candidates`` uniformly random straight segments with both ends in the goals' bounding
    box: the one within ``radius_m`` of most goals (evaluated in blocks to bound memory)."""
    lo, hi = goals_m.min(0), goals_m.max(0)
    best = {"goals_hit": -1}
    for start in range(0, candidates, 2000):
        n = min(2000, candidates - start)
        a, b = rng.uniform(lo, hi, (n, 3)), rng.uniform(lo, hi, (n, 3))
        hits = (segment_distances_m(goals_m, a, b) < radius_m).sum(1)
        i = int(hits.argmax())
        if hits[i] > best["goals_hit"]:
            best = {
                "from_m": a[i].round(3).tolist(),
                "to_m": b[i].round(3).tolist(),
                "goals_hit": int(hits[i]),
            }
    return best


def heldout_goals_m(seed: int, episodes: int) -> np.ndarray:
    """(episodes, 3) reach goal positions (world frame, metres) of held-out configurations 0.. of ``seed``."""
    from spatialvla.sim.metaworld_env import CameraSpec, MetaWorldEnv

    env = MetaWorldEnv("reach", seed, "heldout", CameraSpec(image_size=16), num_configurations=episodes)
    try:
        goals = []
        for _ in range(episodes):  # each reset takes the next configuration, 0 first
            env.reset()
            goals.append(np.asarray(env.unwrapped_metaworld._target_pos, dtype=np.float64))
        return np.stack(goals)
    finally:
        env.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=50, help="held-out configurations per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="held-out configuration seeds")
    p.add_argument("--candidates", type=int, default=20000, help="random segments tried per seed")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.candidates < 1:
        raise SystemExit("--episodes and --candidates must be >= 1")
    out = {"success_radius_m": SUCCESS_RADIUS_M, "episodes": args.episodes, "seeds": {}}
    for seed in args.seeds:
        goals = heldout_goals_m(seed, args.episodes)
        out["seeds"][str(seed)] = {
            "goal_extent_m": (goals.max(0) - goals.min(0)).round(3).tolist(),
            "best_point": best_point(goals),
            "best_segment": best_segment(goals, args.candidates, np.random.default_rng(seed)),
        }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
