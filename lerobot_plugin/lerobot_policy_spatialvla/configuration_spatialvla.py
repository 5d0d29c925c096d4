"""``SpatialVLAConfig``: the LeRobot policy configuration of type ``spatialvla`` (``--policy.*`` options).

What it holds (all optional on the command line):

- **model**: ``pretrained_model`` (a SpatialVLA checkpoint folder in the Hub layout, e.g. the released
  4B model or one saved by this plugin, to start from), else a new model of ``preset`` (``tiny`` /
  ``metaworld``, spatialvla.train.presets) with a (tiny, random) ZoeDepth when ``depth_model``;
- **chunks**: ``chunk_size`` T (steps per predicted chunk, LeRobot's ``action_delta_indices``) and
  ``n_action_steps`` (actions executed per chunk: ``T`` = chunk queue, fewer = receding horizon);
  ``ensemble_decay`` switches to temporal ensembling (``n_action_steps`` must then be 1);
- **grids and statistics**: fitted from the dataset (``grid``, ``min_sigma``; statistics as
  ``spatialvla-stats`` computes them) or given (``grids_file`` from ``spatialvla-grids``,
  ``statistics_file`` from ``spatialvla-stats``); ``dataset_key`` names them inside the processor;
- **inputs**: one camera: ``image_key`` (the camera), ``depth_key`` / ``depth_unit`` (sensor depth; None =
  the dataset's depth feature when it has one, else ZoeDepth), ``intrinsic_key`` (per-frame K, the
  ``observation.intrinsic`` extension of docs/LEROBOT_FORMAT.md) or ``intrinsic`` (one fixed 3x3 K at the
  camera's resolution); or several cameras: ``image_keys`` (camera order) with one feature per camera in
  ``depth_keys`` (default ``observation.depth.<cam>`` when the dataset has them all), ``intrinsic_keys``
  (default ``observation.intrinsic.<cam>``) and ``extrinsic_keys`` (``observation.extrinsic.<cam>``
  T_robot_from_cam; given = a model of robot-frame Ego3D, ``ego3d_center_m`` / ``ego3d_scale_m`` its
  normalisation); ``state_key`` (``observation.state``: the robot state as one more input token; None = none);
- **environment**: ``action_adapter`` ("metaworld": the executed 7-D action becomes MetaWorld's 4-D one).

Normalisation happens inside SpatialVLA's processor (q01/q99 of the statistics saved with the model), so
LeRobot's own normaliser steps are identities for every feature type.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

from spatialvla.conventions import DEPTH_UNITS

__all__ = ["ACTION_ADAPTERS", "POLICY_TYPE", "SpatialVLAConfig"]

POLICY_TYPE = "spatialvla"
#: ``action_adapter`` choices: None (7-D actions as predicted) or an environment's action space
ACTION_ADAPTERS = (None, "metaworld")
#: the action SpatialVLA predicts: [dx, dy, dz, droll, dpitch, dyaw, gripper]
_ACTION_SHAPE = (7,)
#: the environment action shape each adapter produces (the env's ``action`` feature at evaluation)
_ADAPTED_SHAPES = {"metaworld": (4,)}


def _one_of(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"--policy.{name} must be one of {list(choices)}, got {value!r}")


#: per-camera options: each lists one feature per camera of ``image_keys``, in camera order
_PER_CAMERA = ("depth_keys", "intrinsic_keys", "extrinsic_keys")
#: one-camera options that ``image_keys`` replaces (``intrinsic_key`` only when changed from its default)
_ONE_CAMERA = ("image_key", "depth_key", "intrinsic")
_DEFAULT_INTRINSIC_KEY = "observation.intrinsic"


def _check_views(config: SpatialVLAConfig) -> None:
    """The camera and state options (``image_keys`` & co. by ``spatialvla.train.data.check_camera_options``,
    ``state_key``, the Ego3D normalisation). Per-camera intrinsics default to the dataset's
    ``observation.intrinsic.<cam>`` features, so whether several cameras have them is checked with the dataset."""
    from spatialvla.train.data import check_camera_options, feature_list

    for name in ("image_keys", *_PER_CAMERA):
        example = f"--policy.{name}='[observation.images.front,observation.images.wrist]'"
        feature_list(f"--policy.{name}", getattr(config, name), example=example)
    one_camera = {f"--policy.{name}": getattr(config, name) for name in _ONE_CAMERA}
    changed_K = config.intrinsic_key != _DEFAULT_INTRINSIC_KEY
    one_camera["--policy.intrinsic_key"] = config.intrinsic_key if changed_K else None
    check_camera_options(
        "--policy.image_keys",
        config.image_keys,
        per_camera={f"--policy.{name}": getattr(config, name) for name in _PER_CAMERA},
        one_camera=one_camera,
        may_repeat=("--policy.intrinsic_keys",),  # identical cameras may share one K feature
    )
    if config.state_key is not None and (not isinstance(config.state_key, str) or not config.state_key):
        raise ValueError(
            f"--policy.state_key is a feature name (e.g. observation.state) or none, got {config.state_key!r}"
        )
    if (config.ego3d_center_m is not None or config.ego3d_scale_m is not None) and config.pretrained_model:
        raise ValueError(
            "--policy.ego3d_center_m / --policy.ego3d_scale_m set a new model's Ego3D normalisation; a "
            "--policy.pretrained_model keeps its own"
        )


@PreTrainedConfig.register_subclass(POLICY_TYPE)
@dataclass
class SpatialVLAConfig(PreTrainedConfig):
    """LeRobot configuration of the SpatialVLA policy (module docstring)."""

    n_obs_steps: int = 1
    chunk_size: int = 4
    n_action_steps: int = 4

    # SpatialVLA's processor normalises actions with its own statistics: LeRobot's steps pass through
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    # model: a checkpoint folder to start from, or a new model of `preset`
    pretrained_model: str | None = None
    preset: str = "tiny"
    depth_model: bool = True
    attention_mode: str = "causal"
    freeze_text_embeddings: bool = True

    # action grids and statistics
    grid: str = "gaussian"
    grids_file: str | None = None
    refit_grids: bool = False
    min_sigma: float = 0.5
    statistics_file: str | None = None
    dataset_key: str | None = None

    # inputs
    image_key: str | None = None
    depth_key: str | None = None
    use_dataset_depth: bool = True
    depth_unit: str | None = None
    intrinsic_key: str = "observation.intrinsic"
    intrinsic: list[list[float]] | None = None
    default_camera: bool = False
    # several cameras (one entry per camera, in camera order) and the robot state
    image_keys: list[str] | None = None
    depth_keys: list[str] | None = None
    intrinsic_keys: list[str] | None = None
    extrinsic_keys: list[str] | None = None
    state_key: str | None = None
    ego3d_center_m: list[float] | None = None
    ego3d_scale_m: float | None = None

    # closed loop
    ensemble_decay: float | None = None
    sticky_gripper: int = 0
    action_adapter: str | None = None
    metaworld_action_scale_m: float = 0.01

    # training presets
    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 1.0

    # no Hub upload unless asked for (--policy.push_to_hub=true --policy.repo_id=...)
    push_to_hub: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_obs_steps != 1:
            raise ValueError(
                f"SpatialVLA sees one observation step: --policy.n_obs_steps must be 1, got {self.n_obs_steps}"
            )
        if self.chunk_size < 1 or not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(
                f"--policy.n_action_steps must be in [1, chunk_size={self.chunk_size}] (chunk_size >= 1), "
                f"got {self.n_action_steps}"
            )
        if self.ensemble_decay is not None and self.n_action_steps != 1:
            raise ValueError(
                "--policy.ensemble_decay predicts a chunk every step: it needs --policy.n_action_steps=1, "
                f"got {self.n_action_steps}"
            )
        _one_of("action_adapter", self.action_adapter, ACTION_ADAPTERS)
        _one_of("depth_unit", self.depth_unit, (None, *DEPTH_UNITS))  # None: from the dataset feature
        _one_of("attention_mode", self.attention_mode, ("causal", "prefix"))
        if self.intrinsic is not None and (
            len(self.intrinsic) != 3 or any(len(row) != 3 for row in self.intrinsic)
        ):
            raise ValueError(
                f"--policy.intrinsic must be a 3x3 matrix [[fx,0,cx],[0,fy,cy],[0,0,1]], got {self.intrinsic}"
            )
        _check_views(self)
        if self.grids_file is not None and self.pretrained_model is not None and not self.refit_grids:
            raise ValueError(
                "--policy.grids_file gives a new model its grids; a --policy.pretrained_model keeps its own "
                "unless --policy.refit_grids=true (then the grids file replaces them)"
            )

    @property
    def camera_keys(self) -> list[str]:
        """The image features the policy reads, in camera order (``image_keys``, else ``[image_key]``)."""
        if self.image_keys is not None:
            return list(self.image_keys)
        return [] if self.image_key is None else [self.image_key]

    @property
    def execution(self) -> str:
        """``ChunkExecutor`` mode: ``ensemble`` with a decay, ``chunk`` for whole chunks, else ``receding``."""
        if self.ensemble_decay is not None:
            return "ensemble"
        return "chunk" if self.n_action_steps == self.chunk_size else "receding"

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        """At least one camera and a 7-D ``action`` (errors name what the dataset has)."""
        if not self.image_features:
            raise ValueError(
                f"SpatialVLA needs a camera (a video or image feature); the input features are "
                f"{sorted(self.input_features or {})}"
            )
        action = self.action_feature
        shape = None if action is None else tuple(action.shape)
        allowed = {_ACTION_SHAPE, _ADAPTED_SHAPES.get(self.action_adapter, _ACTION_SHAPE)}
        if shape not in allowed:
            hint = (
                " (LeRobot's MetaWorld env takes 4-D actions: add --policy.action_adapter=metaworld)"
                if shape == _ADAPTED_SHAPES["metaworld"] and self.action_adapter is None
                else ""
            )
            raise ValueError(
                "SpatialVLA predicts 7-D end-effector actions (xyz deltas, rpy deltas, gripper 1 = open): the "
                f"'action' feature must have shape {_ACTION_SHAPE}"
                + (
                    f" or {_ADAPTED_SHAPES[self.action_adapter]} with --policy.action_adapter={self.action_adapter}"
                    if self.action_adapter
                    else ""
                )
                + f", got {shape}{hint}"
            )
        option = "image_keys entry" if self.image_keys is not None else "image_key"
        for key in self.camera_keys:
            if key not in self.image_features:
                raise ValueError(
                    f"--policy.{option} {key!r} is not a camera of the dataset; cameras: "
                    f"{sorted(self.image_features)}"
                )
        if self.state_key is not None and self.state_key not in (self.input_features or {}):
            states = sorted(
                k for k, ft in (self.input_features or {}).items() if ft.type is FeatureType.STATE
            )
            raise ValueError(
                f"--policy.state_key {self.state_key!r} is not an input feature of the dataset; state-like "
                f"features: {states}"
            )

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
