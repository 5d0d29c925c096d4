"""Our 7-D action <-> MetaWorld's 4-D action (docs/DESIGN.md section 4 convention).

- translation in metres per step: MetaWorld moves its mocap target by ``ACTION_SCALE_M * a`` metres for an
  action ``a`` in [-1, 1] (values outside saturate inside MetaWorld), so ``a_xyz = d_xyz_m / scale_m``;
- rotation deltas have no MetaWorld counterpart (the Sawyer's orientation is fixed) and are dropped;
  the inverse writes 0;
- gripper in [0, 1] with 1 = open (SpatialVLA / Bridge convention); MetaWorld's effort is +1 close,
  -1 open: ``effort = 1 - 2 * gripper`` and its inverse ``gripper = (1 - effort) / 2``.

Plain numpy: the environment, the scripted expert and the policies import this module, it imports none of them.
"""

from __future__ import annotations

import numpy as np

from ..conventions import ACTION_DIM, GRIPPER_INDEX

__all__ = ["ACTION_SCALE_M", "to_metaworld_action", "from_metaworld_action"]

#: Metres the mocap target moves per unit MetaWorld action (``SawyerXYZEnv.action_scale``).
ACTION_SCALE_M = 0.01


def to_metaworld_action(action_7d: np.ndarray, scale_m: float = ACTION_SCALE_M) -> np.ndarray:
    """Our 7-D action(s) ``(..., 7)`` -> MetaWorld's ``(..., 4)`` float32 (see module docstring);
    ``scale_m``: metres per unit MetaWorld action of the environment (``MetaWorldEnv.action_scale_m``)."""
    a = np.asarray(action_7d, dtype=np.float64)
    if a.shape[-1] != ACTION_DIM:
        raise ValueError(
            f"expected 7-D actions [dx, dy, dz, droll, dpitch, dyaw, gripper], got shape {a.shape}"
        )
    if not np.isfinite(a).all():
        raise ValueError(f"action has non-finite values: {a.tolist()}")
    xyz = a[..., :3] / scale_m
    effort = 1.0 - 2.0 * a[..., GRIPPER_INDEX : GRIPPER_INDEX + 1]
    return np.concatenate([xyz, effort], axis=-1).astype(np.float32)


def from_metaworld_action(action_4d: np.ndarray, scale_m: float = ACTION_SCALE_M) -> np.ndarray:
    """MetaWorld action(s) ``(..., 4)`` -> our 7-D float32; clipped to MetaWorld's box [-1, 1] first
    (what the simulator executes: scripted experts can exceed it)."""
    a = np.clip(np.asarray(action_4d, dtype=np.float64), -1.0, 1.0)
    if a.shape[-1] != 4:
        raise ValueError(f"expected MetaWorld 4-D actions [dx, dy, dz, effort], got shape {a.shape}")
    out = np.zeros((*a.shape[:-1], ACTION_DIM), dtype=np.float64)
    out[..., :3] = a[..., :3] * scale_m
    out[..., GRIPPER_INDEX] = (1.0 - a[..., 3]) / 2.0
    return out.astype(np.float32)
