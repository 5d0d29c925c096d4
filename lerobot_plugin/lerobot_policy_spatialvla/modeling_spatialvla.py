"""``SpatialVLAPolicy``: LeRobot's ``PreTrainedPolicy`` around this package's SpatialVLA model and processor.

A thin layer, no second copy of the model: ``self.model`` is ``spatialvla``'s
``SpatialVLAForConditionalGeneration`` and ``self.processor`` its ``SpatialVLAProcessor`` (tokenizer,
action grids, statistics, cameras). LeRobot batches become processor inputs here:

- the camera ``config.image_key``: ``(B, 3, H, W)`` float in [0, 1] (or uint8) -> B ``(H, W, 3)`` uint8;
- ``task``: B instructions;
- depth ``config.depth_key`` when the batch has it: ``(B, H, W)`` or ``(B, 1, H, W)`` in ``config.depth_unit``
  (LeRobot's depth videos decode to millimetres by default, integer 2-D features are millimetres, float
  2-D features metres); without it the model's ZoeDepth estimates depth;
- intrinsics ``config.intrinsic_key`` when the batch has it: ``(B, 3, 3)`` or ``(B, 9)`` in the camera's
  pixels; else ``config.intrinsic`` (3x3); else the camera saved with the model for ``config.dataset_key``;
- training: ``action`` ``(B, T, 7)`` raw and ``action_is_pad`` ``(B, T)``: normalised with the model's
  statistics, tokenised, padded steps masked out of the loss.

A new policy (``lerobot-train --policy.type=spatialvla``) is built from the dataset: statistics as
``spatialvla-stats`` computes them (or ``statistics_file``), grids fitted on the normalised actions (or
``grids_file``), a tokenizer knowing the tasks' words, the camera from the intrinsics feature. Checkpoints:
``pretrained_model/config.json`` is LeRobot's policy config and ``pretrained_model/spatialvla/`` the
transformers checkpoint (``save_hub_folder``: weights, processor, Hub files, card), which also loads with
``AutoModel.from_pretrained(<pretrained_model>/spatialvla, trust_remote_code=True)``.

``select_action`` executes chunks with ``spatialvla.executor.ChunkExecutor`` (``n_action_steps`` per chunk,
or temporal ensembling), one model call for every episode of the batch that needs a chunk.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import DEFAULT_DEPTH_UNIT, PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION

from spatialvla.executor import ChunkExecutor
from spatialvla.hub import save_hub_folder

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


def _resolve_inputs(config: SpatialVLAConfig, meta) -> None:
    """Fill ``image_key``, ``depth_key``, ``depth_unit`` and ``dataset_key`` of ``config`` from the dataset
    (saved with the checkpoint, so evaluation reads the same keys)."""
    cameras, depths = _feature_keys(meta)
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
        dtype = meta.features[config.depth_key]["dtype"]
        native = config.depth_key in meta.depth_keys
        config.depth_unit = DEFAULT_DEPTH_UNIT if native else ("mm" if dtype in _INTEGER_DTYPES else "m")
    if config.dataset_key is None:
        config.dataset_key = str(meta.repo_id)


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


def build_model_and_processor(config: SpatialVLAConfig, meta):
    """(model, processor) of a new policy trained on the dataset of LeRobot metadata ``meta`` (module
    docstring); fills the input keys of ``config``."""
    from spatialvla.lerobot_io import LeRobotDataset as DatasetReader
    from spatialvla.train.builders import (
        build_action_grids,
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
        statistics = table[key]
    frames = SpatialVLAFrameDataset(
        reader,
        statistics=statistics,
        dataset_key=key,
        image_key=config.image_key,
        intrinsic=_camera_matrix(config, reader),
        horizon=config.chunk_size,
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
        register_datasets(processor, datasets)
    else:
        if config.depth_key is None and not config.depth_model:
            raise ValueError(
                "the dataset has no depth feature and --policy.depth_model=false: give --policy.depth_key or "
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
        n = _batch_size(batch, self.config.image_key)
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
        images = _images(batch, cfg.image_key)
        n = len(images)
        kwargs: dict[str, Any] = {"unnorm_key": cfg.dataset_key}
        depth = self._depth(batch)
        if depth is not None:
            kwargs.update(depth=list(depth), depth_unit=cfg.depth_unit)
        intrinsic = self._intrinsics(batch, n)
        if intrinsic is not None:
            kwargs["intrinsic"] = intrinsic
        if with_actions:
            actions = _numpy(_require(batch, ACTION, "the training batch"), np.float32)
            kwargs["suffix_actions"] = self.processor.normalize_actions(actions, cfg.dataset_key)
            pad = batch.get(_PAD)
            mask = np.ones(actions.shape[:2], bool) if pad is None else ~_numpy(pad, bool)
            kwargs.update(action_mask=mask, padding_side="right")
        inputs = self.processor(images=images, text=_instructions(batch, n), **kwargs)
        device = next(self.model.parameters()).device
        return {k: v.to(device) for k, v in inputs.items()}

    def _depth(self, batch: dict[str, Any]) -> np.ndarray | None:
        """(B, H, W) float32 depth in ``config.depth_unit``, or None (the batch has no depth: ZoeDepth)."""
        key = self.config.depth_key
        if key is None or key not in batch:
            if self.model.config.use_vision_zoe:
                return None
            raise KeyError(
                f"the model has no depth model and the batch has no depth {key!r} (batch keys: {sorted(batch)}); "
                "map the environment's depth onto it with --rename_map"
            )
        depth = _numpy(batch[key], np.float32)
        if depth.ndim == 4 and depth.shape[1] == 1:
            depth = depth[:, 0]
        if depth.ndim != 3:
            raise ValueError(f"depth {key!r} must be (B, H, W) or (B, 1, H, W), got shape {depth.shape}")
        return depth

    def _intrinsics(self, batch: dict[str, Any], n: int) -> np.ndarray | None:
        """(B, 3, 3) float32 K in the camera's pixels, or None (the camera saved with the model)."""
        key = self.config.intrinsic_key
        if key in batch:
            k = _numpy(batch[key], np.float32)
            if k.shape[1:] not in ((3, 3), (9,)):
                raise ValueError(
                    f"intrinsics {key!r} must be (B, 3, 3) or (B, 9) per batch, got shape {k.shape}"
                )
            return k.reshape(-1, 3, 3)
        if self.config.intrinsic is not None:
            return np.broadcast_to(np.asarray(self.config.intrinsic, np.float32), (n, 3, 3)).copy()
        return None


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


def _images(batch: dict[str, Any], key: str) -> list[np.ndarray]:
    """B (H, W, 3) uint8 images of camera ``key``: (B, 3, H, W) float in [0, 1] or uint8."""
    if key not in batch:
        cameras = [k for k, v in batch.items() if isinstance(v, torch.Tensor) and v.ndim == 4]
        source = cameras[0] if cameras else "observation.image"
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
    return list(x.permute(0, 2, 3, 1).cpu().numpy())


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
