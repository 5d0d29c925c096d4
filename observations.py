"""One robot's observation at one step, as every policy front end passes it to the processor.

An observation is a dict (the simulator's, the server's decoded request, a robot loop's):

* ``instruction``: str;
* one camera: ``image`` (H, W, 3) uint8, ``depth_m`` (H, W) float metres (optional; ZoeDepth otherwise),
  ``intrinsic`` (3, 3) K at that image's size (optional: the processor's camera for the dataset key);
* several cameras: ``cameras`` = ``{name: {"image", "depth_m", "intrinsic", "extrinsic"}}`` with the names of
  ``processor.camera_names`` (any order; ``extrinsic`` (4, 4) ``T_robot_from_cam``, camera axes x right,
  y down, z forward, metres; needed by a model with ``config.use_extrinsics``);
* ``state``: (D,) raw robot state (used when the processor has ``state_dim`` > 0).

:func:`processor_inputs` turns B observations into the processor's keyword arguments, so the simulator
policies, :class:`~spatialvla.policy.SpatialVLAPolicy` and the server build model inputs one way.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["camera_views", "processor_inputs"]

_VIEW_FIELDS = ("image", "depth_m", "intrinsic", "extrinsic")


def camera_views(observation: Mapping[str, Any], camera_names: Sequence[str]) -> list[dict[str, Any]]:
    """The observation's views in ``camera_names`` order: one dict per camera with the fields of
    ``_VIEW_FIELDS`` that are present. A one-camera processor also takes the flat ``image`` / ``depth_m`` /
    ``intrinsic`` keys; a missing camera raises ``ValueError`` naming the cameras present and needed."""
    cameras = observation.get("cameras")
    names = list(camera_names)
    if cameras is None:
        if len(names) > 1:
            raise ValueError(
                f"the model takes {len(names)} cameras {names}: the observation needs 'cameras': "
                "{name: {'image', 'depth_m', 'intrinsic', 'extrinsic'}}"
            )
        return [{k: observation[k] for k in _VIEW_FIELDS if observation.get(k) is not None}]
    if not isinstance(cameras, Mapping):
        raise TypeError(f"observation['cameras'] must be a dict {{name: view}}, got {type(cameras).__name__}")
    if len(names) == 1 and names[0] not in cameras and len(cameras) == 1:
        names = list(cameras)  # a one-camera model takes its one view under any name
    missing = [c for c in names if c not in cameras]
    if missing:
        raise ValueError(
            f"the observation lacks camera(s) {missing}; it has {sorted(cameras)}, the model takes {names}"
        )
    return [{k: cameras[c][k] for k in _VIEW_FIELDS if cameras[c].get(k) is not None} for c in names]


def _field(views: list[list[dict]], name: str, where: str) -> list[list] | None:
    """``name`` of every view of every sample (B x V), or None when no view has it; some but not all: an error."""
    have = [[name in v for v in sample] for sample in views]
    flat = [h for sample in have for h in sample]
    if not any(flat):
        return None
    if not all(flat):
        first = next((i, j) for i, sample in enumerate(have) for j, h in enumerate(sample) if not h)
        raise ValueError(f"{where}: observation {first[0]}, view {first[1]} has no {name!r} while others do")
    return [[v[name] for v in sample] for sample in views]


def processor_inputs(
    processor, observations: Sequence[Mapping[str, Any]], use_extrinsics: bool = False
) -> dict[str, Any]:
    """Keyword arguments of ``processor(...)`` (``images``, ``text`` and, where present, ``depth``,
    ``intrinsic``, ``extrinsic``, ``state``) from B observation dicts (module docstring).

    One camera: the released flat forms (B images, B depth maps, (B, 3, 3) K); several: per sample per view.
    An observation may carry more than its model reads (a simulator gives every camera's pose and the robot
    state): ``extrinsic`` is passed only with ``use_extrinsics`` (the model's ``config.use_extrinsics``) and
    ``state`` only to a processor whose model takes one (``state_dim`` > 0); then every view / observation
    must have it."""
    if not observations:
        raise ValueError("processor_inputs needs at least one observation")
    names = list(getattr(processor, "camera_names", ["image"]))
    views = [camera_views(o, names) for o in observations]
    several = len(names) > 1
    kwargs: dict[str, Any] = {"text": [o["instruction"] for o in observations]}
    fields = [("image", "images"), ("depth_m", "depth"), ("intrinsic", "intrinsic")]
    fields += [("extrinsic", "extrinsic")] if use_extrinsics else []
    for field, key in fields:
        values = _field(views, field, "observations")
        if values is None:
            if field in ("image", "extrinsic"):
                what = "an image" if field == "image" else "the cameras' 'extrinsic' (T_robot_from_cam)"
                raise ValueError(f"the observations carry no {what}, which the model needs")
            continue
        if several:
            kwargs[key] = values
        elif field in ("intrinsic", "extrinsic"):
            kwargs[key] = np.stack([np.asarray(v[0], np.float32) for v in values])
        else:
            kwargs[key] = [v[0] for v in values]
    if int(getattr(processor, "state_dim", 0) or 0):
        missing = [i for i, o in enumerate(observations) if o.get("state") is None]
        if missing:
            raise ValueError(
                f"the model takes the robot state ({processor.state_dim}-D): observation(s) {missing} have no 'state'"
            )
        kwargs["state"] = np.stack([np.asarray(o["state"], np.float64).reshape(-1) for o in observations])
    return kwargs
