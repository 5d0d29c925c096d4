"""What the policy sees: its cameras (in view order, each with its crop), the robot state, the frame of the
Ego3D points. The default is the shipped single-camera policy (``corner4``, the workspace crop, no state);
``--cameras`` / ``--state`` / ``--no-extrinsics`` / ``--no-ego3d`` change it, and the stages read the
choice back from the run's ``recipe.json`` so collection, training, evaluation and export agree."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .records import COLLECT, read_recipe

#: the workspace of the MetaWorld Sawyer tasks in its world frame (metres): the Ego3D encoding of a
#: robot-frame model sees (p - centre) / half-extent
WORKSPACE_CENTRE_M = (0.0, 0.65, 0.15)
WORKSPACE_HALF_EXTENT_M = 0.5
#: the crop of each camera: the shipped workspace crop for corner4, the whole frame otherwise
CAMERA_CROPS = {COLLECT["camera"]: COLLECT["crop"]}
#: the robot state ``spatialvla-collect`` stores (hand position in metres, the gripper opening)
STATE_KEY = "observation.state"


@dataclass(frozen=True)
class Views:
    cameras: tuple[str, ...] = (COLLECT["camera"],)
    state: bool = False
    extrinsics: bool = True
    ego3d: bool = True

    @classmethod
    def from_options(cls, options: dict) -> Views:
        """The views of a run's non-default recipe options (``recipe_options`` or ``recipe.json``)."""
        return cls(
            cameras=tuple(options.get("cameras") or (COLLECT["camera"],)),
            state=bool(options.get("state", False)),
            extrinsics=not options.get("no_extrinsics", False),
            ego3d=not options.get("no_ego3d", False),
        )

    @classmethod
    def of_run(cls, work: Path) -> Views:
        """The views recorded in ``work/recipe.json`` (the shipped single camera for a run without one)."""
        record = read_recipe(work)
        return cls.from_options(record["options"] if record else {})

    @property
    def several(self) -> bool:
        return len(self.cameras) > 1

    def crops(self) -> list[tuple[float, float, float, float] | None]:
        return [CAMERA_CROPS.get(c) for c in self.cameras]

    def collect_flags(self) -> list[str]:
        """``spatialvla-collect`` options: the single camera as shipped, or ``--cameras`` with one crop each."""
        if not self.several:
            crop = self.crops()[0]
            return ["--camera", self.cameras[0], *(["--crop", _crop_text(crop)] if crop else [])]
        return ["--cameras", *self.cameras, "--crop", *[_crop_text(c) for c in self.crops()]]

    def pretrain_flags(self) -> list[str]:
        """``spatialvla.train.pretrain`` options for these views' features (collect's feature names)."""
        if not self.several:
            flags = ["--depth_key", "observation.depth", "--intrinsic_feature", "observation.intrinsic"]
        else:
            per = {
                role: ",".join(f"observation.{role}.{c}" for c in self.cameras)
                for role in ("images", "depth", "intrinsic", "extrinsic")
            }
            flags = ["--camera_keys", per["images"], "--depth_keys", per["depth"]]
            flags += ["--intrinsic_features", per["intrinsic"]]
            if self.extrinsics and self.ego3d:
                flags += ["--extrinsic_features", per["extrinsic"]]
                flags += ["--ego3d_center_m", ",".join(f"{v:g}" for v in WORKSPACE_CENTRE_M)]
                flags += ["--ego3d_scale_m", f"{WORKSPACE_HALF_EXTENT_M:g}"]
        flags += ["--state_key", STATE_KEY] if self.state else []
        flags += [] if self.ego3d else ["--no_ego3d", "True"]
        return flags

    def metaworld_json(self) -> dict:
        """The camera fields of ``metaworld.json``: ``camera`` (the first, as a one-camera policy has it),
        ``cameras`` (names in view order) and ``camera_specs`` (each with its size and crop)."""
        specs = [
            {"name": c, "image_size": COLLECT["image_size"], "crop": list(crop) if crop else None}
            for c, crop in zip(self.cameras, self.crops())
        ]
        return {"camera": specs[0], "cameras": list(self.cameras), "camera_specs": specs}


def _crop_text(crop) -> str:
    return "none" if crop is None else ",".join(f"{v:g}" for v in crop)


#: the shipped policy's views: corner4 with the workspace crop, no state
SHIPPED_VIEWS = Views()
