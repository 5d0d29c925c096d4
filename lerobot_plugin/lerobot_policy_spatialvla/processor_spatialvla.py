"""``make_spatialvla_pre_post_processors``: LeRobot's pipelines around the SpatialVLA policy.

The pre-processor is LeRobot's scaffold (rename observations, add the batch dimension, move to the
policy's device, normaliser) and the post-processor its un-normaliser plus the move to the CPU. The
(un)normalisers are identities for every feature type (``SpatialVLAConfig.normalization_mapping``):
SpatialVLA's own processor, saved with the model, tokenises the instruction, resizes the image and depth,
scales K and normalises actions with the statistics of its training data (q01 / q99, docs/DESIGN.md
section 4), so a LeRobot checkpoint and the transformers checkpoint inside it predict the same actions.
Keeping the standard steps keeps LeRobot's overrides working (``--rename_map``, the device, fine-tuning
from a checkpoint).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_spatialvla import SpatialVLAConfig

__all__ = ["make_spatialvla_pre_post_processors"]


def make_spatialvla_pre_post_processors(
    config: SpatialVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """(pre-processor, post-processor) of the ``spatialvla`` policy (module docstring)."""
    return make_default_pre_post_processors(config, dataset_stats)
