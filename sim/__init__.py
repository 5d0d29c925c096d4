"""MetaWorld closed loop: RGB-D environment, collection, evaluation (the ``[sim]`` extra)."""

from ..extras import require_extra

require_extra("sim", "spatialvla.sim")  # [sim] includes [data] (datasets and videos)
