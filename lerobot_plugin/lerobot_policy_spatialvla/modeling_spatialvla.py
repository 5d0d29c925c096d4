"""``SpatialVLAPolicy``: LeRobot's ``PreTrainedPolicy`` around this package's SpatialVLA model and processor.

A thin layer, no second copy of the model: ``self.model`` is ``spatialvla``'s
``SpatialVLAForConditionalGeneration`` and ``self.processor`` its ``SpatialVLAProcessor`` (tokenizer,
action grids, statistics, cameras). LeRobot batches become processor inputs here:

- the camera ``config.image_key`` (or every camera of ``config.image_keys``, in camera order):
  ``(B, 3, H, W)`` float in [0, 1] (or uint8) -> B ``(H, W, 3)`` uint8;
- ``task``: B instructions;
- depth ``config.depth_key`` (``config.depth_keys``: one per camera) when the batch has it: ``(B, H, W)`` or
  ``(B, 1, H, W)`` in ``config.depth_unit`` (LeRobot's depth videos decode to millimetres by default, integer
  2-D features are millimetres, float 2-D features metres) -> metres; without it the model's ZoeDepth
  estimates depth;
- intrinsics ``config.intrinsic_key`` when the batch has it (``config.intrinsic_keys``: one per camera,
  required): ``(B, 3, 3)`` or ``(B, 9)`` row-major in the camera's pixels; else ``config.intrinsic`` (3x3);
  else the camera saved with the model for ``config.dataset_key``;
- extrinsics ``config.extrinsic_keys`` (a model with ``use_extrinsics``): ``(B, 4, 4)`` or ``(B, 16)``
  row-major T_robot_from_cam (metres, OpenCV camera axes) per camera;
- the robot state ``config.state_key`` (a model with ``state_dim`` > 0): ``(B, D)`` raw;
- training: ``action`` ``(B, T, 7)`` raw and ``action_is_pad`` ``(B, T)``: normalised with the model's
  statistics, tokenised, padded steps masked out of the loss.

Each sample becomes an observation dict of ``spatialvla.observations`` (``cameras`` by the processor's
``camera_names``, ``state``) and ``observations.processor_inputs`` builds the processor's arguments, as for
every other front end.

A new policy (``lerobot-train --policy.type=spatialvla``) is built from the dataset: statistics as
``spatialvla-stats`` computes them (or ``statistics_file``), grids fitted on the normalised actions (or
``grids_file``), a tokenizer knowing the tasks' words, the camera from the intrinsics feature; with
``image_keys`` one view per camera (``num_views``), ``use_extrinsics`` when ``extrinsic_keys`` are given, and
with ``state_key`` the state's dimension (``state_dim``) and statistics (``statistics["state"]``). Checkpoints:
``pretrained_model/config.json`` is LeRobot's policy config and ``pretrained_model/spatialvla/`` the
transformers checkpoint (``save_hub_folder``: weights, processor, Hub files, card), which also loads with
``AutoModel.from_pretrained(<pretrained_model>/spatialvla, trust_remote_code=True)``.

``select_action`` executes chunks with ``spatialvla.executor.ChunkExecutor`` (``n_action_steps`` per chunk,
or temporal ensembling), one model call for every episode of the batch that needs a chunk.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import DEFAULT_DEPTH_UNIT, PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION

from spatialvla.conventions import DEPTH_UNITS
from spatialvla.executor import ChunkExecutor
from spatialvla.hub import save_hub_folder
from spatialvla.observations import processor_inputs

from .configuration_spatialvla import POLICY_TYPE, SpatialVLAConfig

__all__ = ["HF_FOLDER", "SpatialVLAPolicy", "build_model_and_processor"]

#: sub-folder of a LeRobot ``pretrained_model/`` holding the transformers checkpoint (Auto classes)
HF_FOLDER = "spatialvla"
_TASK = "task"
_PAD = f"{ACTION}_is_pad"
_INTEGER_DTYPES = ("uint8", "uint16", "int16", "int32", "int64")


# ---------------------------------------------------------------------------------------------- building
def _feature_keys(meta) -> tuple[list[str], list[str]]:
    """(cameras that are not depth, depth features) of a LeRobot dataset: LeRobot's depth videos first,
    then 2-D numeric features named ``*depth*`` (this package's uint16 millimetre column)."""
    depth = list(meta.depth_keys)
    for key, ft in meta.features.items():
        if key not in depth and ft["dtype"] not in ("video", "image", "string") and len(ft["shape"]) == 2:
            if "depth" in key.lower():
                depth.append(key)
    cameras = [k for k in meta.camera_keys if k not in depth]
    return cameras, depth


def _depth_unit_of(meta, key: str) -> str:
    """The unit a depth feature decodes to: LeRobot's depth videos ``DEFAULT_DEPTH_UNIT``, integer maps
    millimetres, float maps metres."""
    if key in meta.depth_keys:
        return DEFAULT_DEPTH_UNIT
    return "mm" if meta.features[key]["dtype"] in _INTEGER_DTYPES else "m"


def _resolve_inputs(config: SpatialVLAConfig, meta) -> None:
    """Fill the input keys of ``config`` (one camera: ``image_key``, ``depth_key``; several: ``depth_keys``,
    ``intrinsic_keys``), ``depth_unit`` and ``dataset_key`` from the dataset (saved with the checkpoint, so
    evaluation reads the same keys); check ``state_key``."""
    cameras, depths = _feature_keys(meta)
    if config.image_keys is None:
        _resolve_one_camera(config, meta, cameras, depths)
    else:
        _resolve_cameras(config, meta, cameras, depths)
    if config.state_key is not None and config.state_key not in meta.features:
        vectors = [k for k, ft in meta.features.items() if len(ft["shape"]) == 1 and ft["dtype"] != "string"]
        raise ValueError(
            f"--policy.state_key {config.state_key!r} is not a dataset feature; 1-D features: {vectors}"
        )
    if config.dataset_key is None:
        config.dataset_key = str(meta.repo_id)


def _resolve_one_camera(config: SpatialVLAConfig, meta, cameras: list[str], depths: list[str]) -> None:
    """``image_key`` (default: the first RGB camera), ``depth_key`` (default: the first depth feature)."""
    if config.image_key is None:
        if not cameras:
            raise ValueError(f"the dataset has no RGB camera; its features: {sorted(meta.features)}")
        config.image_key = cameras[0]
    elif config.image_key not in meta.camera_keys:
        raise ValueError(f"--policy.image_key {config.image_key!r} is not a camera of the dataset: {cameras}")
    if config.depth_key is not None and config.depth_key not in meta.features:
        raise ValueError(
            f"--policy.depth_key {config.depth_key!r} is not a dataset feature; depth features: {depths}"
        )
    if not config.use_dataset_depth:
        config.depth_key = None
    elif config.depth_key is None and depths:
        config.depth_key = depths[0]
    if config.depth_key is not None and config.depth_unit is None:
        config.depth_unit = _depth_unit_of(meta, config.depth_key)


def _per_camera_features(meta, image_keys: list[str], group: str) -> tuple[list[str], list[str]]:
    """(``observation.<group>.<cam>`` of every camera, those the dataset lacks)."""
    from spatialvla.train.data import camera_name

    keys = [f"observation.{group}.{camera_name(k)}" for k in image_keys]
    return keys, [k for k in keys if k not in meta.features]


def _resolve_cameras(config: SpatialVLAConfig, meta, cameras: list[str], depths: list[str]) -> None:
    """``image_keys`` are RGB cameras; ``depth_keys`` / ``intrinsic_keys`` default to the per-camera
    features ``observation.depth.<cam>`` / ``observation.intrinsic.<cam>``; every listed feature exists."""
    for key in config.image_keys:
        if key not in cameras:
            raise ValueError(
                f"--policy.image_keys entry {key!r} is not an RGB camera of the dataset: {cameras}"
            )
    if not config.use_dataset_depth:
        config.depth_keys = None
    elif config.depth_keys is None:
        keys, missing = _per_camera_features(meta, config.image_keys, "depth")
        if missing and len(missing) < len(keys):
            raise ValueError(
                f"the dataset has depth for some cameras but not {missing}: give --policy.depth_keys (one per "
                f"camera) or --policy.use_dataset_depth=false (ZoeDepth); depth features: {depths}"
            )
        config.depth_keys = None if missing else keys
    for key in config.depth_keys or []:
        if key not in depths:
            raise ValueError(
                f"--policy.depth_keys entry {key!r} is not a depth feature of the dataset: {depths}"
            )
    if config.intrinsic_keys is None:
        keys, missing = _per_camera_features(meta, config.image_keys, "intrinsic")
        if missing and not (len(keys) == 1 and config.default_camera):
            raise ValueError(
                f"the cameras {config.image_keys} need per-frame intrinsics for Ego3D: the dataset lacks {missing}; "
                "give --policy.intrinsic_keys='[K_FEATURE,...]' (one [9] row-major K per camera, in camera order)"
                + (" or, for one camera, --policy.default_camera=true" if len(keys) == 1 else "")
            )
        config.intrinsic_keys = None if missing else keys
    for option in ("intrinsic_keys", "extrinsic_keys"):
        absent = [k for k in getattr(config, option) or [] if k not in meta.features]
        if absent:
            raise ValueError(
                f"--policy.{option} entries {absent} are not dataset features: {sorted(meta.features)}"
            )
    if config.depth_keys and config.depth_unit is None:
        units = {k: _depth_unit_of(meta, k) for k in config.depth_keys}
        if len(set(units.values())) > 1:
            raise ValueError(
                f"the depth features decode to different units {units}; one --policy.depth_unit applies to every "
                "camera: store the cameras' depth alike"
            )
        config.depth_unit = next(iter(units.values()))


def _camera_matrix(config: SpatialVLAConfig, reader) -> np.ndarray | None:
    """The dataset's K (3, 3) in its camera's pixels: ``config.intrinsic``, else the first frame of the
    ``intrinsic_key`` feature; None only with ``default_camera`` (an error otherwise)."""
    if config.intrinsic is not None:
        return np.asarray(config.intrinsic, np.float32)
    if config.intrinsic_key in reader.features:
        k = np.asarray(reader.column(config.intrinsic_key)[0], np.float32)
        if k.size != 9:
            raise ValueError(
                f"feature {config.intrinsic_key!r} holds {k.size} values per frame; K is 9 (a 3x3 matrix, row-major)"
            )
        return k.reshape(3, 3)
    if config.default_camera:
        return None
    raise ValueError(
        f"the dataset has no camera intrinsics for Ego3D: it has no {config.intrinsic_key!r} feature "
        f"(features: {sorted(reader.features)}); give --policy.intrinsic='[[fx,0,cx],[0,fy,cy],[0,0,1]]' "
        "(pixels of the camera), --policy.intrinsic_key=FEATURE, or --policy.default_camera=true to accept "
        "the processor's default camera (a guess)"
    )


def _depth_features(config: SpatialVLAConfig) -> list[str]:
    """The depth features of ``config``, one per camera (none: ZoeDepth)."""
    if config.image_keys is not None:
        return list(config.depth_keys or [])
    return [] if config.depth_key is None else [config.depth_key]


def _frame_views(config: SpatialVLAConfig, reader) -> dict[str, Any]:
    """The camera arguments of ``SpatialVLAFrameDataset``: one camera and its fixed / first-frame K, or the
    cameras with their K and extrinsic features."""
    if config.image_keys is None:
        return {"image_key": config.image_key, "intrinsic": _camera_matrix(config, reader)}
    return {
        "camera_keys": list(config.image_keys),
        "intrinsic_features": config.intrinsic_keys,
        "extrinsic_features": config.extrinsic_keys,
    }


def _with_state_statistics(statistics: dict, reader, state_key: str | None) -> dict:
    """``statistics`` with a ``"state"`` entry for ``state_key`` (computed over the dataset as
    ``spatialvla-stats --state_key`` does when the statistics file has none)."""
    if state_key is None or "state" in statistics:
        return statistics
    from spatialvla.train.stats import array_statistics, state_column

    return {**statistics, "state": array_statistics(state_column(reader, state_key))}


def build_model_and_processor(config: SpatialVLAConfig, meta):
    """(model, processor) of a new policy trained on the dataset of LeRobot metadata ``meta`` (module
    docstring); fills the input keys of ``config``."""
    from spatialvla.lerobot_io import LeRobotDataset as DatasetReader
    from spatialvla.train.builders import (
        build_action_grids,
        check_model_views,
        load_grids_file,
        load_model_and_processor,
        load_statistics_file,
        register_datasets,
        tiny_model_and_processor,
    )
    from spatialvla.train.data import SpatialVLAFrameDataset
    from spatialvla.train.presets import get_preset

    _resolve_inputs(config, meta)
    key = config.dataset_key
    reader = DatasetReader(meta.root)
    statistics = None
    if config.statistics_file is not None:
        table = load_statistics_file(config.statistics_file)
        if key not in table:
            raise ValueError(
                f"--policy.statistics_file {config.statistics_file} has no entry {key!r} (it has {sorted(table)}); "
                "set --policy.dataset_key to one of them"
            )
        statistics = _with_state_statistics(table[key], reader, config.state_key)
    frames = SpatialVLAFrameDataset(
        reader,
        statistics=statistics,
        dataset_key=key,
        horizon=config.chunk_size,
        state_key=config.state_key,
        **_frame_views(config, reader),
    )
    datasets = {key: frames}
    if config.pretrained_model is not None:
        model, processor = load_model_and_processor(config.pretrained_model)
        if int(processor.action_chunk_size) != config.chunk_size:
            raise ValueError(
                f"--policy.pretrained_model {config.pretrained_model} predicts chunks of "
                f"{processor.action_chunk_size} steps: set --policy.chunk_size={processor.action_chunk_size}"
            )
        if config.refit_grids:
            from spatialvla.train.finetune import adapt_action_grids

            new = load_grids_file(config.grids_file) if config.grids_file else None
            adapt_action_grids(model, processor, frames.actions_norm, config.min_sigma, new=new)
        check_model_views(model, processor, datasets)
        register_datasets(processor, datasets)
    else:
        if not _depth_features(config) and not config.depth_model:
            option = "depth_keys" if config.image_keys is not None else "depth_key"
            raise ValueError(
                f"the dataset has no depth feature and --policy.depth_model=false: give --policy.{option} or "
                "keep the depth model (ZoeDepth)"
            )
        if config.grids_file is not None:
            grids = load_grids_file(config.grids_file)
        else:
            grids = build_action_grids(
                config.grid, frames.actions_norm, get_preset(config.preset).num_bins, config.min_sigma
            )
        model, processor = tiny_model_and_processor(
            datasets,
            grids,
            use_vision_zoe=config.depth_model,
            attention_mode=config.attention_mode,
            chunk=config.chunk_size,
            preset=config.preset,
            ego3d_center_m=config.ego3d_center_m,
            ego3d_scale_m=config.ego3d_scale_m,
        )
    model.freeze_text_embeddings(config.freeze_text_embeddings)
    model.freeze_depth_model()
    return model, processor


def _load_folder(folder: Path):
    """(model, processor) of a transformers SpatialVLA checkpoint folder."""
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration
    from spatialvla.processing_spatialvla import SpatialVLAProcessor

    model = SpatialVLAForConditionalGeneration.from_pretrained(folder, dtype=torch.float32)
    return model, SpatialVLAProcessor.from_pretrained(folder)


def _check_layout(config: SpatialVLAConfig, model, processor) -> None:
    """The config's cameras, extrinsics and state are the ones the model takes."""
    names = list(getattr(processor, "camera_names", ["image"]))
    keys = config.camera_keys
    option = "image_keys" if config.image_keys is not None else "image_key"
    if len(keys) != len(names):
        raise ValueError(
            f"the model takes {len(names)} camera(s) {names}, the config's --policy.{option} gives {len(keys)}: "
            f"{keys}; list one image feature per camera, in the model's camera order"
        )
    if bool(getattr(model.config, "use_extrinsics", False)) != bool(config.extrinsic_keys):
        needs = "needs" if getattr(model.config, "use_extrinsics", False) else "takes no"
        raise ValueError(
            f"the model {needs} camera extrinsics (use_extrinsics) but --policy.extrinsic_keys is "
            f"{config.extrinsic_keys}"
        )
    state_dim = int(getattr(processor, "state_dim", 0) or 0)
    if bool(state_dim) != (config.state_key is not None):
        raise ValueError(
            f"the model takes a {state_dim}-D robot state (0 = none) but --policy.state_key is {config.state_key!r}"
        )


# ---------------------------------------------------------------------------------------------- the policy
class SpatialVLAPolicy(PreTrainedPolicy):
    """SpatialVLA for ``lerobot-train`` / ``lerobot-eval`` (module docstring).

    Args:
        config: the ``spatialvla`` policy config.
        dataset_stats: LeRobot's statistics (unused: SpatialVLA normalises with its own, saved with it).
        dataset_meta: LeRobot dataset metadata; a new policy is built from that dataset.
        model, processor: an existing SpatialVLA model and processor (``from_pretrained``).
    """

    config_class = SpatialVLAConfig
    name = POLICY_TYPE

    def __init__(
        self,
        config: SpatialVLAConfig,
        dataset_stats: dict | None = None,
        dataset_meta=None,
        *,
        model=None,
        processor=None,
        **kwargs: Any,
    ) -> None:
        super().__init__(config)
        config.validate_features()
        if model is None:
            if dataset_meta is None:
                raise ValueError(
                    "a new SpatialVLA policy is built from its training dataset (statistics, grids, tasks): "
                    "train it with lerobot-train --dataset.repo_id=..., or load a trained one with --policy.path"
                )
            model, processor = build_model_and_processor(config, dataset_meta)
        if int(processor.action_chunk_size) != config.chunk_size:
            raise ValueError(
                f"the processor predicts chunks of {processor.action_chunk_size} steps, the config "
                f"chunk_size is {config.chunk_size}"
            )
        _check_layout(config, model, processor)
        self.model = model
        self.processor = processor
        self.executor = ChunkExecutor(
            self._predict_chunks,
            config.chunk_size,
            execution=config.execution,
            replan_every=config.n_action_steps if config.execution == "receding" else None,
            ensemble_decay=0.8 if config.ensemble_decay is None else config.ensemble_decay,
            sticky_gripper=config.sticky_gripper,
        )
        self._num_envs: int | None = None

    # ------------------------------------------------------------------ saving and loading
    def _save_pretrained(self, save_directory: Path, state_dict: dict | None = None) -> None:
        """LeRobot's ``config.json`` here, the transformers checkpoint in ``HF_FOLDER``."""
        if state_dict is not None:
            raise NotImplementedError(
                "SpatialVLAPolicy saves through transformers' save_pretrained; FSDP-gathered state dicts "
                "are not supported (train with one process or DDP)"
            )
        self.config._save_pretrained(save_directory)
        save_hub_folder(
            self.model,
            self.processor,
            Path(save_directory) / HF_FOLDER,
            title="SpatialVLA (LeRobot policy)",
            summary="Trained with `lerobot-train --policy.type=spatialvla` (the `lerobot_policy_spatialvla` plugin).",
        )

    @classmethod
    def from_pretrained(
        cls,
        pretrained_name_or_path: str | Path,
        *,
        config: PreTrainedConfig | None = None,
        force_download: bool = False,
        resume_download: bool | None = None,
        proxies: dict | None = None,
        token: str | bool | None = None,
        cache_dir: str | Path | None = None,
        local_files_only: bool = False,
        revision: str | None = None,
        strict: bool = False,
        **kwargs: Any,
    ) -> SpatialVLAPolicy:
        """A policy saved by ``save_pretrained`` (a local ``pretrained_model`` folder or a Hub repository)."""
        folder = Path(pretrained_name_or_path)
        if not folder.is_dir():
            from huggingface_hub import snapshot_download

            folder = Path(
                snapshot_download(
                    str(pretrained_name_or_path),
                    revision=revision,
                    cache_dir=cache_dir,
                    force_download=force_download,
                    proxies=proxies,
                    token=token,
                    local_files_only=local_files_only,
                )
            )
        if not (folder / HF_FOLDER / "config.json").is_file():
            raise FileNotFoundError(
                f"{folder} holds no SpatialVLA checkpoint ({HF_FOLDER}/config.json): give the pretrained_model "
                "folder of a lerobot-train checkpoint (e.g. outputs/train/.../checkpoints/last/pretrained_model)"
            )
        if config is None:
            config = PreTrainedConfig.from_pretrained(folder, **kwargs)
        model, processor = _load_folder(folder / HF_FOLDER)
        policy = cls(config, model=model, processor=processor)
        policy.to(config.device)
        policy.eval()
        return policy

    # ------------------------------------------------------------------ training
    def get_optim_params(self) -> list[torch.nn.Parameter]:
        """The trainable parameters (text embeddings and depth model frozen as configured)."""
        return [p for p in self.parameters() if p.requires_grad]

    def forward(
        self, batch: dict[str, Any], reduction: str = "mean"
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Cross-entropy of the action tokens (the mean over the batch's supervised tokens);
        ``action_accuracy`` and ``action_l1`` (normalised) as in ``spatialvla.train.trainer``."""
        from spatialvla.train.trainer import action_token_metrics

        if reduction != "mean":
            raise NotImplementedError(
                f"SpatialVLAPolicy.forward computes the mean token loss only (reduction='mean'), got "
                f"reduction={reduction!r}: LeRobot's --sample_weighting is not supported"
            )

        inputs = self._model_inputs(batch, with_actions=True)
        out = self.model(**inputs)
        with torch.no_grad():
            sums = action_token_metrics(out.logits.detach(), inputs["labels"], self.processor)
        metrics = {"action_accuracy": float(sums[0] / sums[1].clamp(min=1))}
        if float(sums[3]) > 0:
            metrics["action_l1"] = float(sums[2] / sums[3])
        return out.loss, metrics

    # ------------------------------------------------------------------ inference
    def reset(self) -> None:
        """Forget queued actions (a new episode in every environment of the batch)."""
        self._num_envs = None

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], **kwargs: Any) -> torch.Tensor:
        """``(B, T, 7)`` float32 un-normalised actions, one model call."""
        inputs = self._model_inputs(batch, with_actions=False)
        out = self.model.predict_action(
            **inputs, processor=self.processor, unnorm_key=self.config.dataset_key
        )
        return out.actions.float()

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> torch.Tensor:
        """The ``(B, 7)`` actions to execute now (``(B, 4)`` with ``action_adapter="metaworld"``)."""
        n = _batch_size(batch, self.config.camera_keys[0])
        if self._num_envs != n:
            self.executor.reset(n)
            self._num_envs = n
        actions = self.executor.act([_sample(batch, i) for i in range(n)])
        return torch.as_tensor(self._adapt(actions), device=self.config.device)

    def _predict_chunks(self, observations: list[dict[str, Any]]) -> np.ndarray:
        """``ChunkExecutor``'s predictor: (B', T, 7) float64 for B' single-sample batches."""
        return self.predict_action_chunk(_merge(observations)).cpu().numpy().astype(np.float64)

    def _adapt(self, actions: np.ndarray) -> np.ndarray:
        """(B, 7) actions -> the environment's action space (``config.action_adapter``)."""
        if self.config.action_adapter == "metaworld":
            from spatialvla.sim.actions import to_metaworld_action

            return to_metaworld_action(actions, self.config.metaworld_action_scale_m)
        return actions.astype(np.float32)

    # ------------------------------------------------------------------ batch -> processor inputs
    def _model_inputs(self, batch: dict[str, Any], with_actions: bool) -> dict[str, torch.Tensor]:
        """The processor's model inputs for a LeRobot batch (module docstring), on the model's device."""
        cfg = self.config
        use_extrinsics = bool(getattr(self.model.config, "use_extrinsics", False))
        kwargs = processor_inputs(self.processor, self._observations(batch), use_extrinsics=use_extrinsics)
        kwargs["unnorm_key"] = cfg.dataset_key
        if with_actions:
            actions = _numpy(_require(batch, ACTION, "the training batch"), np.float32)
            kwargs["suffix_actions"] = self.processor.normalize_actions(actions, cfg.dataset_key)
            pad = batch.get(_PAD)
            mask = np.ones(actions.shape[:2], bool) if pad is None else ~_numpy(pad, bool)
            kwargs.update(action_mask=mask, padding_side="right")
        inputs = self.processor(**kwargs)
        device = next(self.model.parameters()).device
        return {k: v.to(device) for k, v in inputs.items()}

    def _observations(self, batch: dict[str, Any]) -> list[dict[str, Any]]:
        """B observation dicts of ``spatialvla.observations``: ``instruction``, ``cameras`` (by the
        processor's camera names: ``image``, ``depth_m``, ``intrinsic``, ``extrinsic``) and ``state``."""
        keys = self.config.camera_keys
        images = [_images(batch, k, keys) for k in keys]  # V x (B, H, W, 3) uint8
        n = len(images[0])
        per_view = {
            "image": images,
            "depth_m": self._depths_m(batch),
            "intrinsic": self._intrinsics(batch, n),
            "extrinsic": self._extrinsics(batch),
        }
        per_view = {f: v for f, v in per_view.items() if v is not None}
        for field, values in per_view.items():
            sizes = [len(v) for v in values]
            if sizes != [n] * len(keys):
                raise ValueError(
                    f"the batch's {field} per camera {keys} hold {sizes} samples; the batch has {n}"
                )
        names = list(getattr(self.processor, "camera_names", ["image"]))
        texts = _instructions(batch, n)
        state = self._state(batch, n)
        observations = []
        for i in range(n):
            cameras = {
                name: {f: values[v][i] for f, values in per_view.items()} for v, name in enumerate(names)
            }
            observations.append({"instruction": texts[i], "cameras": cameras})
            if state is not None:
                observations[-1]["state"] = state[i]
        return observations

    def _depths_m(self, batch: dict[str, Any]) -> list[np.ndarray] | None:
        """V (B, H, W) float32 depth maps in metres, or None (the batch has no depth: ZoeDepth); depth for
        some cameras but not all is an error."""
        keys = _depth_features(self.config)
        missing = [k for k in keys if k not in batch]
        if keys and not missing:
            return [_depth_m(batch[k], k, self.config.depth_unit) for k in keys]
        if missing and len(missing) < len(keys):
            raise KeyError(
                f"the batch has no depth {missing} for some of the policy's cameras (depth features {keys}); "
                f"its keys: {sorted(batch)}"
            )
        if self.model.config.use_vision_zoe:
            return None
        shown = keys[0] if len(keys) == 1 else (keys or None)
        raise KeyError(
            f"the model has no depth model and the batch has no depth {shown!r} (batch keys: {sorted(batch)}); "
            "map the environment's depth onto it with --rename_map"
        )

    def _intrinsics(self, batch: dict[str, Any], n: int) -> list[np.ndarray] | None:
        """V (B, 3, 3) float32 K in the cameras' pixels, or None (the camera saved with the model)."""
        cfg = self.config
        if cfg.image_keys is not None:
            if cfg.intrinsic_keys is None:
                return None
            return [_matrices(_input(batch, k, "intrinsic_keys"), k, 3) for k in cfg.intrinsic_keys]
        key = cfg.intrinsic_key
        if key in batch:
            return [_matrices(batch[key], key, 3)]
        if cfg.intrinsic is not None:
            return [np.broadcast_to(np.asarray(cfg.intrinsic, np.float32), (n, 3, 3)).copy()]
        return None

    def _extrinsics(self, batch: dict[str, Any]) -> list[np.ndarray] | None:
        """V (B, 4, 4) float32 T_robot_from_cam, or None (the model takes none)."""
        keys = self.config.extrinsic_keys
        if not keys:
            return None
        return [_matrices(_input(batch, k, "extrinsic_keys"), k, 4) for k in keys]

    def _state(self, batch: dict[str, Any], n: int) -> np.ndarray | None:
        """(B, D) float32 raw robot state of ``config.state_key``, or None (the model takes none)."""
        key = self.config.state_key
        if key is None:
            return None
        state = _numpy(_input(batch, key, "state_key"), np.float32)
        if state.ndim != 2 or len(state) != n:
            raise ValueError(f"state {key!r} must be (B={n}, D), got shape {state.shape}")
        return state


# ---------------------------------------------------------------------------------------------- batch helpers
def _require(batch: dict[str, Any], key: str, what: str):
    if key not in batch:
        raise KeyError(f"{what} has no {key!r}; its keys: {sorted(batch)}")
    return batch[key]


def _numpy(value, dtype) -> np.ndarray:
    """A tensor / array as numpy of ``dtype`` (on the host)."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        value = value.to(torch.float32).numpy() if dtype is np.float32 else value.numpy()
    return np.asarray(value, dtype=dtype)


def _input(batch: dict[str, Any], key: str, option: str):
    """``batch[key]``; a KeyError naming the policy's option and the batch's keys when it is missing."""
    if key not in batch:
        raise KeyError(
            f"the batch has no {key!r} (the policy's --policy.{option}); its keys: {sorted(batch)}. Map the "
            f"environment's feature onto it with --rename_map"
        )
    return batch[key]


def _matrices(value, key: str, size: int) -> np.ndarray:
    """(B, size, size) float32 matrices of a (B, size, size) or row-major (B, size * size) feature."""
    m = _numpy(value, np.float32)
    if m.ndim < 2 or m.shape[1:] not in ((size, size), (size * size,)):
        raise ValueError(
            f"feature {key!r} must be (B, {size}, {size}) or (B, {size * size}) per batch, got shape {m.shape}"
        )
    return m.reshape(-1, size, size)


def _depth_m(value, key: str, unit: str | None) -> np.ndarray:
    """(B, H, W) float32 metres of a (B, H, W) or (B, 1, H, W) depth feature in ``unit``."""
    if unit not in DEPTH_UNITS:
        raise ValueError(
            f"--policy.depth_unit must be one of {list(DEPTH_UNITS)} for depth {key!r}, got {unit!r}"
        )
    depth = _numpy(value, np.float32)
    if depth.ndim == 4 and depth.shape[1] == 1:
        depth = depth[:, 0]
    if depth.ndim != 3:
        raise ValueError(f"depth {key!r} must be (B, H, W) or (B, 1, H, W), got shape {depth.shape}")
    if DEPTH_UNITS[unit] != 1.0:
        depth = depth * np.float32(DEPTH_UNITS[unit])  # the processor's own conversion
    return depth


def _images(batch: dict[str, Any], key: str, policy_cameras: Sequence[str] = ()) -> np.ndarray:
    """(B, H, W, 3) uint8 images of camera ``key``: (B, 3, H, W) float in [0, 1] or uint8. A missing camera's
    error suggests a rename from a batch camera that is not one of ``policy_cameras``."""
    if key not in batch:
        cameras = [
            k for k, v in batch.items() if isinstance(v, torch.Tensor) and v.ndim == 4 and v.shape[1] == 3
        ]
        others = [k for k in cameras if k not in policy_cameras]
        source = others[0] if others else "observation.image"
        rename = json.dumps({source: key})
        raise KeyError(
            f"the batch has no camera {key!r} (the policy's camera); its image keys: {cameras}. Map the "
            f"environment's camera onto it, e.g. lerobot-eval --rename_map='{rename}'"
        )
    x = batch[key]
    if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != 3:
        raise ValueError(f"camera {key!r} must be a (B, 3, H, W) tensor, got {getattr(x, 'shape', type(x))}")
    if x.dtype.is_floating_point:
        x = (x.detach().clamp(0, 1) * 255).round().to(torch.uint8)
    return x.permute(0, 2, 3, 1).cpu().numpy()


def _instructions(batch: dict[str, Any], n: int) -> list[str]:
    """B instructions from ``batch["task"]`` (a list of strings, or one string for the batch)."""
    tasks = _require(batch, _TASK, "the batch")
    tasks = [tasks] * n if isinstance(tasks, str) else list(tasks)
    bad = [t for t in tasks if not isinstance(t, str)]
    if bad or len(tasks) != n:
        raise TypeError(
            f"batch['task'] must hold {n} instruction strings, got {tasks[:4]!r}: a dataset whose "
            "meta/tasks.parquet is not in LeRobot's layout yields task indices instead of instructions"
        )
    return tasks


def _batch_size(batch: dict[str, Any], key: str) -> int:
    """B: the length of the camera (or of the task list when the camera is missing: the error comes later)."""
    value = batch[key] if key in batch else _require(batch, _TASK, "the batch")
    return len(value)


def _sample(batch: dict[str, Any], i: int) -> dict[str, Any]:
    """Sample ``i`` of a batch as a batch of one (tensors sliced, lists indexed)."""
    out = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor) and value.ndim:
            out[key] = value[i : i + 1]
        elif isinstance(value, (list, tuple)):
            out[key] = [value[i]]
        else:
            out[key] = value
    return out


def _merge(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Single-sample batches back into one batch (the keys of the first)."""
    out = {}
    for key, value in samples[0].items():
        if isinstance(value, torch.Tensor) and value.ndim:
            out[key] = torch.cat([s[key] for s in samples])
        elif isinstance(value, list):
            out[key] = [v for s in samples for v in s[key]]
        else:
            out[key] = value
    return out
