"""Does a reach policy steer toward the goal? A measurement that does not depend on the 5 cm success test.

    python research/reach_goal_tracking.py --policy examples/metaworld_policy [--episodes 50] [--seed 0]
        [--steps 100] [--at 40 60 80 100] [--num-envs 10] [--conditions real blank_image blank_depth blank_both]
        [--out tracking.json]

Reach's success rate cannot tell a policy that finds the goal from one that sweeps a fixed path
(``research/reach_blind_baseline.py``). This script runs the first ``--episodes`` held-out reach
configurations of ``--seed`` for exactly ``--steps`` steps each (no stop at success, so every episode is
observed at every step), once per ``--conditions``: the real inputs, a constant image (``--blank-image``'s
check), a constant depth map (``--blank-depth``'s) or both (``--policy expert`` runs MetaWorld's scripted
expert once, as the reference).
At each step of ``--at`` it regresses the hand position (world frame, metres) on the goal position across
episodes (least squares with an intercept) and reports, per condition:

- ``r2``: the fraction of the hand positions' variance (summed over x, y, z) that the goal explains. A
  policy that ignores the goal scores about 0 (a little above, by chance, with few episodes); one whose
  hand ends exactly on the goal scores 1;
- ``median_dist_m``: the median hand-goal distance, and ``median_along_ray_m`` / ``median_across_ray_m``
  its parts along the camera ray through the goal (a miss in depth) and across it (a miss the image shows);
- ``r2_chance``: the same ``r2`` with the goals shuffled across episodes (the mean of 200 shuffles): the
  level that 50 episodes give a policy with no goal dependence.

With a constant depth map among the conditions it also reports ``blank_depth_leak``: the constant is the
frame's median depth, and the goal sphere moves that median by a few millimetres, so the goal explains
part of the constant's variance across episodes (``r2`` against ``r2_chance``).

It prints one JSON object (and writes it to ``--out`` when given).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


# condition -> (constant image, constant depth map), as spatialvla-eval's --blank-image / --blank-depth
CONDITIONS = {
    "real": (False, False),
    "blank_image": (True, False),
    "blank_depth": (False, True),
    "blank_both": (True, True),
}


def goal_r2(values: np.ndarray, goal_m: np.ndarray) -> float:
    """Fraction of the variance of ``values`` (N, k) or (N,) (e.g. hand positions, (N, 3) metres) explained
    by an affine function of ``goal_m`` (N, 3), summed over the k columns; 0 when the values do not vary."""
    values, goal_m = np.asarray(values, np.float64), np.asarray(goal_m, np.float64)
    values = values[:, None] if values.ndim == 1 else values
    if values.ndim != 2 or goal_m.shape != (len(values), 3):
        raise ValueError(
            f"values must be (N,) or (N, k) and goal_m (N, 3); got {values.shape} and {goal_m.shape}"
        )
    if np.all(values == values[0]):  # no variance to explain (its float sum would be rounding noise)
        return 0.0
    design = np.concatenate([goal_m, np.ones((len(goal_m), 1))], axis=1)  # (N, 4)
    coef, *_ = np.linalg.lstsq(design, values, rcond=None)
    residual = values - design @ coef
    total = ((values - values.mean(0)) ** 2).sum()
    return float(1.0 - (residual**2).sum() / total)


def chance_r2(values: np.ndarray, goal_m: np.ndarray, shuffles: int = 200, seed: int = 0) -> float:
    """Mean :func:`goal_r2` with the goals permuted across episodes: what no goal dependence scores."""
    rng = np.random.default_rng(seed)
    return float(np.mean([goal_r2(values, goal_m[rng.permutation(len(goal_m))]) for _ in range(shuffles)]))


def blank_depth_leak(policy_dir: str, episodes: int, seed: int) -> dict:
    """How much of the goal reaches a policy through ``--blank-depth``'s plane: the plane's depth is the
    frame's median valid depth, and the goal sphere is part of the frame. Resets configurations 0..N-1 of
    ``seed`` (no policy runs) and regresses the first frame's median depth (metres) on the goal position."""
    from spatialvla.sim.evaluate import action_scale_for_policy, camera_for_policy
    from spatialvla.sim.metaworld_env import make_envs
    from spatialvla.sim.policies import blank_depth

    camera = camera_for_policy(policy_dir, None, None, None)
    env = make_envs(
        "reach", 1, seed, "heldout", camera, 2, episodes, action_scale_for_policy(policy_dir, None)
    )[0]
    median_m, goal_m = np.zeros(episodes), np.zeros((episodes, 3))
    try:
        for e in range(episodes):
            obs = env.reset(options={"config_index": e})[0]
            median_m[e] = blank_depth(obs["depth_m"]).flat[0]
            goal_m[e] = env.unwrapped_metaworld._target_pos
    finally:
        env.close()
    return {
        "what": "first frame's median depth (the --blank-depth plane) regressed on the goal position",
        "r2": round(goal_r2(median_m, goal_m), 3),
        "r2_chance": round(chance_r2(median_m, goal_m), 3),
        "median_depth_m_range": [round(float(median_m.min()), 5), round(float(median_m.max()), 5)],
    }


def ray_split_m(
    hand_m: np.ndarray, goal_m: np.ndarray, cam_pos_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The hand-goal error of each of N episodes split along / across the camera ray through the goal:
    (N,) ``|e . u|`` and (N,) ``|e - (e . u) u|`` for ``e = hand - goal``, ``u`` the unit ray camera -> goal
    (all world frame, metres). A miss in depth alone is all "along"; one the image shows is "across"."""
    ray = goal_m - cam_pos_m
    u = ray / np.linalg.norm(ray, axis=1, keepdims=True)
    e = hand_m - goal_m
    along = (e * u).sum(1)
    return np.abs(along), np.linalg.norm(e - along[:, None] * u, axis=1)


def summarise(
    hand_m: np.ndarray, goal_m: np.ndarray, at_steps: list[int], cam_pos_m: np.ndarray | None = None
) -> dict:
    """``hand_m`` (N, T + 1, 3) hand positions from the reset (index 0) to step T; ``goal_m`` (N, 3);
    with ``cam_pos_m`` (3,) (world, metres) also the median error along / across the camera ray."""
    out = {}
    for t in at_steps:
        if not 0 <= t < hand_m.shape[1]:
            raise ValueError(f"--at step {t} is outside the recorded steps 0..{hand_m.shape[1] - 1}")
        h = hand_m[:, t]
        out[str(t)] = {
            "r2": round(goal_r2(h, goal_m), 3),
            "r2_chance": round(chance_r2(h, goal_m), 3),
            "median_dist_m": round(float(np.median(np.linalg.norm(h - goal_m, axis=1))), 4),
        }
        if cam_pos_m is not None:
            along, across = ray_split_m(h, goal_m, cam_pos_m)
            out[str(t)]["median_along_ray_m"] = round(float(np.median(along)), 4)
            out[str(t)]["median_across_ray_m"] = round(float(np.median(across)), 4)
    return out


def run_episodes(
    policy_dir: str,
    episodes: int,
    seed: int,
    steps: int,
    num_envs: int,
    blank_image: bool,
    blank_depth: bool = False,
):
    """(hand_m (N, steps + 1, 3), goal_m (N, 3), cam_pos_m (3,)) for held-out reach configurations 0..N-1
    of ``seed``; ``cam_pos_m`` is the (fixed) camera's position, world frame."""
    from spatialvla.sim.evaluate import action_scale_for_policy, camera_for_policy, load_model_policy
    from spatialvla.sim.metaworld_env import ACTION_SCALE_M, CameraSpec, make_envs
    from spatialvla.sim.policies import ExpertPolicy, PerEnvPolicy

    if policy_dir == "expert":  # the reference: MetaWorld's scripted expert reads the goal from the state
        camera, scale_m = CameraSpec(image_size=16), ACTION_SCALE_M
        policy = PerEnvPolicy(lambda e: ExpertPolicy("reach", action_scale_m=scale_m))
    else:
        camera = camera_for_policy(policy_dir, None, None, None)
        scale_m = action_scale_for_policy(policy_dir, None)
        policy = load_model_policy(policy_dir, blank_images=blank_image, blank_depths=blank_depth)
    n_envs = max(1, min(num_envs, episodes))
    envs = make_envs(
        "reach", n_envs, seed, "heldout", camera, steps + 1, episodes, scale_m, terminate_on_success=False
    )
    first = envs[0]
    cam_pos_m = None
    hand = np.zeros((episodes, steps + 1, 3))
    goal = np.zeros((episodes, 3))
    try:
        for start in range(0, episodes, n_envs):
            ids = list(range(start, min(start + n_envs, episodes)))
            group = envs[: len(ids)]
            obs = [env.reset(options={"config_index": e})[0] for env, e in zip(group, ids)]
            if cam_pos_m is None:  # read after a reset, when MuJoCo has computed the camera's pose
                cam_pos_m = first.renderer.camera_pose(first.unwrapped_metaworld.data)[:3, 3].copy()
            for env, e, o in zip(group, ids, obs):
                goal[e] = env.unwrapped_metaworld._target_pos
                hand[e, 0] = o["state"][:3]
            policy.reset(len(ids), ids)
            for t in range(1, steps + 1):
                actions = policy.act(obs)
                for j, (env, e) in enumerate(zip(group, ids)):
                    obs[j] = env.step(actions[j])[0]
                    hand[e, t] = obs[j]["state"][:3]
    finally:
        for env in envs:
            env.close()
    return hand, goal, cam_pos_m


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--policy",
        required=True,
        help="checkpoint folder (with its metaworld.json camera), or 'expert' (the scripted expert: the "
        "reference, real condition only, since it reads the goal from the state)",
    )
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="held-out configuration seed (0: the test seed)")
    p.add_argument("--steps", type=int, default=100, help="steps per episode, no stop at success")
    p.add_argument("--at", type=int, nargs="+", default=[40, 60, 80, 100], help="steps to measure at")
    p.add_argument("--num-envs", type=int, default=10, help="episodes run side by side (batched policy)")
    p.add_argument(
        "--conditions",
        nargs="+",
        choices=sorted(CONDITIONS),
        default=["real", "blank_image"],
        help="inputs to run: real, blank_image (constant image), blank_depth (constant depth map at the "
        "frame's median depth), blank_both",
    )
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    if args.episodes < 5 or args.steps < 1:
        raise SystemExit("--episodes must be >= 5 (a regression on 3 goal axes) and --steps >= 1")
    if args.policy != "expert" and not Path(args.policy).is_dir():
        raise SystemExit(f"--policy must be 'expert' or a checkpoint folder; {args.policy!r} is neither")
    result = {"policy": args.policy, "seed": args.seed, "episodes": args.episodes, "steps": args.steps}
    conditions = ["real"] if args.policy == "expert" else args.conditions
    for name in conditions:
        blank_image, blank_depth = CONDITIONS[name]
        hand, goal, cam_pos_m = run_episodes(
            args.policy, args.episodes, args.seed, args.steps, args.num_envs, blank_image, blank_depth
        )
        result[name] = summarise(hand, goal, args.at, cam_pos_m)
    if any(CONDITIONS[name][1] for name in conditions):  # a constant depth map ran: how much goal it carries
        result["blank_depth_leak"] = blank_depth_leak(args.policy, args.episodes, args.seed)
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
