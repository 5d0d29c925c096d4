"""SpatialVLA as a LeRobot policy: importing this package registers the policy type ``spatialvla``.

LeRobot (>= 0.6) imports every installed distribution named ``lerobot_policy_*`` at start-up
(``register_third_party_plugins``), then finds ``SpatialVLAPolicy`` in ``modeling_spatialvla`` and
``make_spatialvla_pre_post_processors`` in ``processor_spatialvla`` by its naming convention:

    lerobot-train --policy.type=spatialvla --dataset.repo_id=local/mine --dataset.root=data/mine ...
    lerobot-eval --policy.path=outputs/train/.../checkpoints/last/pretrained_model --env.type=metaworld ...

The policy and its processors are imported on first use (they import torch and transformers).
"""

from .configuration_spatialvla import POLICY_TYPE, SpatialVLAConfig

__all__ = ["POLICY_TYPE", "SpatialVLAConfig", "SpatialVLAPolicy", "make_spatialvla_pre_post_processors"]


def __getattr__(name: str):
    if name == "SpatialVLAPolicy":
        from .modeling_spatialvla import SpatialVLAPolicy

        return SpatialVLAPolicy
    if name == "make_spatialvla_pre_post_processors":
        from .processor_spatialvla import make_spatialvla_pre_post_processors

        return make_spatialvla_pre_post_processors
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
