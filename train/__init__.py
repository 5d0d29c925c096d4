"""Training: LeRobot v3 data, statistics, pre-training, fine-tuning, merging (the ``[train]`` extra)."""

from ..extras import require_extra

require_extra("train", "spatialvla.train")
