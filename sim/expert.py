"""MetaWorld's scripted expert as a 7-D policy (labels for ``spatialvla-collect``, the ``expert`` baseline).

It reads the MetaWorld state vector only, so it needs no environment object: the environment
(``MetaWorldEnv.expert_action``) and the batch policies both import it, it imports neither.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from .actions import ACTION_SCALE_M, from_metaworld_action
from .tasks import metaworld_env_name

__all__ = ["ExpertPolicy"]


class ExpertPolicy:
    """MetaWorld's scripted expert for ``task`` on our observation's ``state`` vector, as a 7-D action
    (metres per step for an environment moving ``action_scale_m`` metres per unit MetaWorld action)."""

    def __init__(self, task: str, action_scale_m: float | None = None) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        self.expert = ENV_POLICY_MAP[metaworld_env_name(task)]()
        self.action_scale_m = ACTION_SCALE_M if action_scale_m is None else float(action_scale_m)

    def reset(self) -> None:
        pass

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """(7,) float32 action for ``obs["state"]`` (the (39,) MetaWorld observation vector)."""
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Constant")  # gains beyond the box: clipped
            mw_action = self.expert.get_action(np.asarray(obs["state"], np.float64))
            return from_metaworld_action(mw_action, self.action_scale_m)
