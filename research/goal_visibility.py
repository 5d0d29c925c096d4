"""How well does the Ego3D encoding locate MetaWorld's small targets? A measurement, no training.

    python research/goal_visibility.py [--policy examples/metaworld_policy] [--episodes 20] [--seed 1]

For the first frame of ``--episodes`` held-out configurations of reach and push, rendered with the policy's
camera (``metaworld.json``), it prints one JSON object with, per task and target (reach: the goal sphere;
push: the goal sphere and the puck):

- for reach's goal (a sphere floating in front of the wall), ``pixels_median``: image pixels within 8 px
  of its projection whose sensor depth lies within 3 cm of its centre's (its size in the image; on the
  table this count would include the table, so push's targets have none);
- ``nearest_point_m`` per Ego3D resolution r (``ego3d_patch_reso``, r x r block-mean depths per patch):
  median over configurations of the distance from the target centre to the nearest back-projected
  point of the patch the target projects into. A small value means the position encoding carries the
  target's 3D position; a large one means the block means mixed it with the background behind it;
- for reach, ``ray_in_goal_box_m``: the length of the camera ray through the goal that lies inside
  MetaWorld's goal box (median, 90th percentile over the configurations). From colour alone, every point
  of that segment projects to the same pixel, so this is how far off a depth-blind policy can be.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

HERE = Path(__file__).resolve().parent
RESOS = (1, 2, 4, 8)


def _targets(task: str, mw) -> dict[str, np.ndarray]:
    """World positions (metres) of the small things the policy must find."""
    goal = np.asarray(mw._target_pos, np.float64)
    if task == "reach":
        return {"goal": goal}
    return {"goal": goal, "puck": np.asarray(mw._get_pos_objects(), np.float64)[:3]}


def _ray_in_box_m(cam_pos: np.ndarray, target: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> float:
    """Length (m) of the camera ray through ``target`` inside the axis-aligned ``box`` (slab method)."""
    direction = (target - cam_pos) / np.linalg.norm(target - cam_pos)
    with np.errstate(divide="ignore"):
        t1, t2 = (box[0] - cam_pos) / direction, (box[1] - cam_pos) / direction
    t_near, t_far = np.max(np.minimum(t1, t2)), np.min(np.maximum(t1, t2))
    return float(max(t_far - t_near, 0.0))


def measure(task: str, spec, episodes: int, seed: int, patch_size: int) -> dict:
    import torch

    from spatialvla.ego3d import backproject_patches
    from spatialvla.sim.metaworld_env import MetaWorldEnv

    env = MetaWorldEnv(task, seed=seed, split="heldout", camera=spec, num_configurations=episodes)
    rows: dict[str, dict[str, list]] = {}
    rays = []
    for i in range(episodes):
        obs, _ = env.reset(options={"config_index": i})
        mw = env.unwrapped_metaworld
        T = env.renderer.camera_pose(mw.data)
        K, depth_m = obs["intrinsic"].astype(np.float64), obs["depth_m"]
        depth_t = torch.from_numpy(depth_m.copy())[None, None]
        points = {r: backproject_patches(depth_t, obs["intrinsic"], patch_size, r)[0].numpy() for r in RESOS}
        grid = depth_m.shape[1] // patch_size
        for name, target in _targets(task, mw).items():
            p_cam = T[:3, :3].T @ (target - T[:3, 3])
            u, v = K[0, 0] * p_cam[0] / p_cam[2] + K[0, 2], K[1, 1] * p_cam[1] / p_cam[2] + K[1, 2]
            row = rows.setdefault(name, {"pixels": [], **{f"r{r}": [] for r in RESOS}})
            if task == "reach":
                yy, xx = np.nonzero(np.abs(depth_m - p_cam[2]) < 0.03)
                row["pixels"].append(int(((np.abs(yy - v) < 8) & (np.abs(xx - u) < 8)).sum()))
            patch = int(v // patch_size) * grid + int(u // patch_size)
            for r in RESOS:
                sub = points[r][patch].reshape(-1, 3)
                row[f"r{r}"].append(float(np.min(np.linalg.norm(sub - p_cam, axis=1))))
            if task == "reach" and name == "goal":  # the box MetaWorld samples reach's goals from
                box = (np.asarray(mw.goal_space.low, np.float64), np.asarray(mw.goal_space.high, np.float64))
                rays.append(_ray_in_box_m(T[:3, 3], target, box))
    env.close()
    out = {}
    for name, row in rows.items():
        out[name] = {"nearest_point_m": {f"r={r}": round(float(np.median(row[f"r{r}"])), 4) for r in RESOS}}
        if row["pixels"]:
            out[name]["pixels_median"] = float(np.median(row["pixels"]))
    if rays:
        out["goal"]["ray_in_goal_box_m"] = {
            "median": round(float(np.median(rays)), 4),
            "p90": round(float(np.quantile(rays, 0.9)), 4),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", default=str(HERE.parent / "examples" / "metaworld_policy"))
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1, help="held-out configuration seed")
    args = p.parse_args(argv)
    from spatialvla.sim.evaluate import camera_for_policy

    policy = Path(args.policy)
    if not (policy / "metaworld.json").is_file():
        raise SystemExit(
            f"{policy} has no metaworld.json: not a MetaWorld policy folder (its camera is needed)"
        )
    spec = camera_for_policy(str(policy), None, None, None)  # the folder's own camera (metaworld.json)
    patch = int(json.loads((policy / "config.json").read_text())["vision_config"]["patch_size"])
    result = {
        "camera": {"name": spec.name, "image_size": spec.image_size, "crop": spec.crop},
        "patch_size": patch,
        "tasks": {t: measure(t, spec, args.episodes, args.seed, patch) for t in ("reach", "push")},
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
