"""MetaWorld closed loop: RGB-D environment, collection, evaluation (the ``[sim]`` extra)."""

from ..extras import require_extra

require_extra("sim", "spatialvla.sim")
require_extra("train", "spatialvla.sim (datasets and videos)")
