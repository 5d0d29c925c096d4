"""MetaWorld's scripted expert as a 7-D policy (labels for ``spatialvla-collect``, the ``expert`` baseline).

It reads MetaWorld's (39,) observation vector only (``obs["metaworld_obs"]`` of a ``MetaWorldEnv``
observation: hand, objects, goal), so it needs no environment object: the environment
(``MetaWorldEnv.expert_action``) and the batch policies both import it, it imports neither.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from .actions import ACTION_SCALE_M, from_metaworld_action
from .tasks import metaworld_env_name

__all__ = ["ExpertPolicy", "METAWORLD_OBS_DIM"]

METAWORLD_OBS_DIM = 39


class ExpertPolicy:
    """MetaWorld's scripted expert for ``task`` on our observation's ``metaworld_obs`` vector, as a 7-D action
    (metres per step for an environment moving ``action_scale_m`` metres per unit MetaWorld action)."""

    def __init__(self, task: str, action_scale_m: float | None = None) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        self.expert = ENV_POLICY_MAP[metaworld_env_name(task)]()
        self.action_scale_m = ACTION_SCALE_M if action_scale_m is None else float(action_scale_m)

    def reset(self) -> None:
        pass

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """(7,) float32 action for ``obs["metaworld_obs"]`` (the (39,) MetaWorld observation vector)."""
        if "metaworld_obs" not in obs:
            raise KeyError(
                "the scripted expert reads obs['metaworld_obs'], MetaWorld's (39,) observation vector (a "
                f"MetaWorldEnv observation holds it; obs['state'] is the robot's 4-d state); got keys {sorted(obs)}"
            )
        vector = np.asarray(obs["metaworld_obs"], np.float64)
        if vector.shape != (METAWORLD_OBS_DIM,):
            raise ValueError(
                f"obs['metaworld_obs'] must be MetaWorld's ({METAWORLD_OBS_DIM},) observation vector, got "
                f"shape {vector.shape}"
            )
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Constant")  # gains beyond the box: clipped
            mw_action = self.expert.get_action(vector)
            return from_metaworld_action(mw_action, self.action_scale_m)
