"""What a training run is built from its arguments: the frame datasets and their mixture, the action
grids (fitted, uniform, quantile, linear or read from ``spatialvla-grids``), and the model + processor
(a new small preset, or a checkpoint folder).

Shapes: ``actions_norm`` is (N, 7), each dataset normalised with its own statistics; the grids tokenise
those normalised actions (both in docs/DESIGN.md section 4).
"""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..action_tokenizer import LinearActionTokenizer, SpatialActionTokenizer
from ..configuration_spatialvla import SpatialVLAConfig
from ..lerobot_io import LeRobotDataset
from ..modeling_spatialvla import SpatialVLAForConditionalGeneration
from ..processing_spatialvla import SpatialVLAProcessor
from ..tiny_tokenizer import build_tiny_processor
from .arguments import DataArguments
from .data import (
    AugmentConfig,
    MixtureDataset,
    SpatialVLAFrameDataset,
    check_camera_options,
    load_mixture_weights,
)
from .grids import fit_gaussians, gaussian_grids, quantile_grids
from .presets import get_preset

__all__ = [
    "GRID_KINDS",
    "build_action_grids",
    "build_frame_datasets",
    "build_train_dataset",
    "check_model_views",
    "dataset_camera",
    "fit_grids",
    "instruction_words",
    "load_grids_file",
    "load_model_and_processor",
    "load_statistics_file",
    "model_view_fields",
    "parse_center_m",
    "parse_dataset_spec",
    "parse_feature_list",
    "pooled_actions_norm",
    "register_datasets",
    "processor_view_fields",
    "run_action_tokenizer",
    "set_processor_grids",
    "set_processor_views",
    "tiny_model_and_processor",
    "view_layout",
]


def parse_dataset_spec(spec: str) -> tuple[str, Path]:
    """`KEY=ROOT` or `ROOT` -> (key, root); the key defaults to the folder name."""
    key, sep, root = spec.partition("=")
    if not sep:
        key, root = Path(spec).name, spec
    return key, Path(root)


def parse_feature_list(value: str | Sequence[str] | None, option: str) -> list[str] | None:
    """``"K1,K2"`` (a command-line list; a sequence passes through) -> ["K1", "K2"]; None stays None. Empty
    entries raise naming the option."""
    if value is None:
        return None
    items = [v.strip() for v in (value.split(",") if isinstance(value, str) else value)]
    if not items or any(not v for v in items):
        raise ValueError(f"{option} is a comma-separated list of feature names (K1,K2), got {value!r}")
    return items


def parse_center_m(value: str | Sequence[float] | None) -> list[float] | None:
    """``--ego3d_center_m "x,y,z"`` -> three finite floats (metres); None stays None."""
    if value is None:
        return None
    items = value.split(",") if isinstance(value, str) else list(value)
    try:
        center = [float(v) for v in items]
    except (TypeError, ValueError):
        center = []
    if len(center) != 3 or not all(np.isfinite(center)):
        raise ValueError(
            f"--ego3d_center_m is three finite numbers x,y,z in metres (0,0.6,0.15), got {value!r}"
        )
    return center


def _view_options(args: DataArguments) -> dict[str, list[str] | None]:
    """The several-camera options of ``args`` as lists, checked against the one-camera options
    (``data.check_camera_options``)."""
    names = ("camera_keys", "depth_keys", "intrinsic_features", "extrinsic_features")
    views = {name: parse_feature_list(getattr(args, name, None), f"--{name}") for name in names}
    check_camera_options(
        "--camera_keys",
        views["camera_keys"],
        per_camera={f"--{name}": views[name] for name in names[1:]},
        one_camera={
            "--image_key": args.image_key,
            "--depth_key": args.depth_key,
            "--intrinsic_feature": args.intrinsic_feature,
            "--intrinsics_json": args.intrinsics_json,
        },
        several_cameras_need={
            "--intrinsic_features": "one per-frame K feature per camera, in camera order; there is no default "
            "camera for several views"
        },
        may_repeat=("--intrinsic_features",),  # identical cameras may share one K feature
    )
    return views


def build_frame_datasets(args: DataArguments, horizon: int, seed: int, train: bool = True):
    """{key: SpatialVLAFrameDataset} for every ``--dataset`` (statistics computed per dataset)."""
    if not args.dataset:
        raise ValueError("give at least one --dataset ROOT (or KEY=ROOT)")
    views = _view_options(args)
    cameras = _read_json(args.intrinsics_json, "--intrinsics_json") if args.intrinsics_json else {}
    keys = [parse_dataset_spec(spec)[0] for spec in args.dataset]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise ValueError(
            f"--dataset keys {repeated} are given more than once (a key defaults to the folder name): name "
            "each dataset KEY=ROOT with a distinct KEY"
        )
    if args.depth_dropout and not args.augment:
        raise ValueError(
            f"--depth_dropout {args.depth_dropout} is an augmentation: it needs --augment True (given False)"
        )
    if args.depth_dropout and args.depth_key is None and views["depth_keys"] is None:
        raise ValueError(
            f"--depth_dropout {args.depth_dropout} needs a depth map: give --depth_key (--depth_keys with "
            "--camera_keys)"
        )
    augment = AugmentConfig(
        crop=args.augment_crop, depth_dropout=args.depth_dropout, depth_dropout_tasks=args.depth_dropout_tasks
    )
    statistics = load_statistics_file(args.statistics) if args.statistics else None
    out = {}
    for spec in args.dataset:
        key, root = parse_dataset_spec(spec)
        dataset = LeRobotDataset(root)
        one_camera_without_K = views["camera_keys"] is None and args.intrinsic_feature is None
        if one_camera_without_K and key not in cameras and "default" not in cameras:
            _require_camera(key, dataset, args.default_camera)
        elif views["camera_keys"] is not None and views["intrinsic_features"] is None:
            _require_camera(key, dataset, args.default_camera, option="--intrinsic_features")
        if statistics is not None and key not in statistics:
            raise ValueError(
                f"--statistics {args.statistics} has no entry for dataset key {key!r} (it has {sorted(statistics)}); "
                "name the dataset KEY=ROOT with one of those keys or run spatialvla-stats --key KEY"
            )
        out[key] = SpatialVLAFrameDataset(
            dataset,
            dataset_key=key,
            image_key=args.image_key,
            depth_key=args.depth_key,
            intrinsic_feature=args.intrinsic_feature,
            intrinsic=cameras.get(key, cameras.get("default")),
            action_key=args.action_key,
            statistics=None if statistics is None else statistics[key],
            horizon=horizon,
            train=train and args.augment,
            augment=augment,
            seed=seed,
            preload_frames=args.preload_frames,
            frame_cache_dir=getattr(args, "frame_cache_dir", None),
            allow_implausible_depth=args.allow_implausible_depth,
            state_key=getattr(args, "state_key", None),
            **views,
        )
    _check_dropout_tasks(augment.depth_dropout_tasks, out)
    view_layout(out)  # every dataset gives the model the same cameras and state
    return out


def view_layout(frames: Mapping[str, SpatialVLAFrameDataset]) -> dict[str, Any]:
    """What the datasets give the model: {"camera_names": [V names] (None: the one-camera layout),
    "use_extrinsics": bool, "state_dim": D (0 = no state)}; ValueError when datasets differ."""
    layouts = {
        key: {
            "camera_names": getattr(d, "camera_names", None),
            "use_extrinsics": bool(getattr(d, "extrinsic_features", None)),
            "state_dim": int(getattr(d, "state_dim", 0)),
        }
        for key, d in frames.items()
    }
    first_key, first = next(iter(layouts.items()))
    for key, layout in layouts.items():
        if layout != first:
            raise ValueError(
                f"datasets {first_key!r} and {key!r} give the model different inputs ({first} vs {layout}): "
                "every dataset of a run needs the same cameras and the same state dimension"
            )
    return first


def model_view_fields(frames: Mapping[str, SpatialVLAFrameDataset], ego3d_center_m=None, ego3d_scale_m=None):
    """``SpatialVLAConfig`` fields of a new model for ``frames``: num_views, use_extrinsics, state_dim, and the
    Ego3D normalisation (``ego3d_center_m`` "x,y,z" / 3 metres, ``ego3d_scale_m`` metres) when given."""
    layout = view_layout(frames)
    fields = {
        "num_views": 1 if layout["camera_names"] is None else len(layout["camera_names"]),
        "use_extrinsics": layout["use_extrinsics"],
        "state_dim": layout["state_dim"],
    }
    center = parse_center_m(ego3d_center_m)
    if center is not None:
        fields["ego3d_center_m"] = center
    if ego3d_scale_m is not None:
        scale = float(ego3d_scale_m)
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"--ego3d_scale_m must be a positive number of metres, got {ego3d_scale_m!r}")
        fields["ego3d_scale_m"] = scale
    return fields


def processor_view_fields(frames: Mapping[str, SpatialVLAFrameDataset]) -> dict[str, Any]:
    """``SpatialVLAProcessor`` arguments for ``frames``: camera_names (the one-camera layout keeps the
    processor's default) and state_dim."""
    layout = view_layout(frames)
    fields: dict[str, Any] = {"state_dim": layout["state_dim"]}
    if layout["camera_names"] is not None:
        fields["camera_names"] = list(layout["camera_names"])
    return fields


def set_processor_views(processor, frames: Mapping[str, SpatialVLAFrameDataset]) -> None:
    """Give a new ``processor`` the datasets' camera names and state dimension (saved with it)."""
    fields = processor_view_fields(frames)
    processor.camera_names = list(fields.get("camera_names", processor.camera_names))
    processor.state_dim = int(fields["state_dim"])


def check_model_views(model, processor, frames: Mapping[str, SpatialVLAFrameDataset]) -> None:
    """A checkpoint trained on ``frames`` must take their cameras (names, in order), extrinsics and state."""
    layout = view_layout(frames)
    config = model.config
    names = layout["camera_names"]
    have = {
        "cameras": list(getattr(processor, "camera_names", ["image"])),
        "use_extrinsics": bool(getattr(config, "use_extrinsics", False)),
        "state_dim": int(getattr(config, "state_dim", 0)),
    }
    want = {
        "cameras": have["cameras"] if names is None and int(getattr(config, "num_views", 1)) == 1 else names,
        "use_extrinsics": layout["use_extrinsics"],
        "state_dim": layout["state_dim"],
    }
    wrong = {k: (have[k], want[k]) for k in have if have[k] != want[k]}
    if wrong:
        detail = "; ".join(f"{k}: the checkpoint has {h}, the data gives {w}" for k, (h, w) in wrong.items())
        raise ValueError(
            f"the checkpoint's inputs do not match the data ({detail}): give --camera_keys (in the checkpoint's "
            "camera order), --extrinsic_features and --state_key as the checkpoint was trained with"
        )


def _check_dropout_tasks(tasks: Sequence[str], datasets: Mapping[str, Any]) -> None:
    """Every ``--depth_dropout_tasks`` instruction must be a task of some dataset (a typo would silently
    train without dropout)."""
    known = sorted({t for d in datasets.values() for t in d.ds.tasks if t})
    unknown = [t for t in tasks if t not in known]
    if unknown:
        raise ValueError(
            f"--depth_dropout_tasks {unknown} are not tasks of the given datasets; their tasks: {known}"
        )


def _require_camera(
    key: str, dataset: LeRobotDataset, allow_default: bool, option: str = "--intrinsic_feature"
) -> None:
    """Ego3D needs the camera: no K for ``key`` is an error naming the features that could hold it."""
    if allow_default:
        return
    if option != "--intrinsic_feature":
        k_like = [n for n, f in dataset.features.items() if list(f.get("shape", [])) in ([3, 3], [9])]
        raise ValueError(
            f"dataset {key!r} has no camera intrinsics for Ego3D: give {option} (one per camera; its (3, 3) / [9] "
            f"features: {k_like}), or --default_camera to accept the processor's default camera (a guess)"
        )
    features = dataset.features
    # a K is stored as (3, 3) or flat [9] (row-major, the LeRobot-compatible default of lerobot_io)
    k_like = [n for n, f in features.items() if list(f.get("shape", [])) in ([3, 3], [9])]
    hint = f"its (3, 3) / [9] features: {k_like}" if k_like else "it has no (3, 3) or [9] feature"
    raise ValueError(
        f"dataset {key!r} has no camera intrinsics for Ego3D: give --intrinsic_feature NAME ({hint}; all features: "
        f"{sorted(features)}), or --intrinsics_json FILE with a {key!r} or 'default' entry, or --default_camera to "
        "accept the processor's default camera (a guess)"
    )


def _read_json(path: str | os.PathLike, option: str) -> Any:
    """A JSON file given on the command line; errors name the option and the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{option}: {path} does not exist")
    try:
        return json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"{option} {path} is not valid JSON: {err}") from None


def build_train_dataset(frames: dict[str, SpatialVLAFrameDataset], args: DataArguments, seed: int):
    """The one dataset, or the weighted mixture (weights from ``--mixture``, else uniform).

    One dataset with ``--samples_per_epoch`` is read as a one-dataset mixture (epochs of that many i.i.d.
    draws), so the option acts instead of being ignored."""
    if len(frames) == 1 and args.mixture is None and args.samples_per_epoch is None:
        return next(iter(frames.values()))
    if args.mixture:
        weights = load_mixture_weights(_read_json(args.mixture, "--mixture"), args.mixture_name)
        unweighted = sorted(set(frames) - set(weights))
        if unweighted:
            raise ValueError(
                f"--mixture {args.mixture} gives no weight to the --dataset key(s) {unweighted} (it names "
                f"{sorted(weights)}): add them to the mixture or drop those datasets"
            )
        extra = sorted(set(weights) - set(frames))
        if extra:
            warnings.warn(
                f"--mixture {args.mixture}: {len(extra)} key(s) name no --dataset and are left out: {extra}",
                UserWarning,
                stacklevel=2,
            )
        weights = {k: w for k, w in weights.items() if k in frames}
    else:
        weights = dict.fromkeys(frames, 1.0)
    return MixtureDataset(frames, weights, seed=seed, samples_per_epoch=args.samples_per_epoch)


def pooled_actions_norm(frames: dict[str, SpatialVLAFrameDataset]) -> np.ndarray:
    """(N, 7) normalised actions of all datasets (each with its own statistics)."""
    return np.concatenate([d.actions_norm for d in frames.values()], axis=0)


def fit_grids(actions_norm: np.ndarray, num_bins: dict | None, min_sigma: float) -> SpatialActionTokenizer:
    """Adaptive grids from Gaussians fitted on the normalised (polar-converted inside) actions."""
    gaussians = fit_gaussians(actions_norm)
    return gaussian_grids(gaussians, num_bins=num_bins, min_sigma=min_sigma)


GRID_KINDS = ("gaussian", "uniform", "quantile", "linear", "linear256")


def build_action_grids(
    grid: str, actions_norm: np.ndarray, num_bins: dict | None, min_sigma: float, linear_bins: int = 256
):
    """The action tokenizer of a run: ``"gaussian"`` (adaptive grids fitted on ``actions_norm (N, 7)``,
    3 tokens per step), ``"uniform"`` grids, or the ``"linear"`` baseline (``linear_bins`` per dimension,
    7 tokens per step). ``num_bins`` is the grids' ``action_config["num_bins"]`` dict (None = released)."""
    if grid == "gaussian":
        return fit_grids(actions_norm, num_bins, min_sigma)
    if grid == "uniform":
        return SpatialActionTokenizer.uniform(num_bins)
    if grid == "quantile":
        return quantile_grids(actions_norm, num_bins)
    if grid in ("linear", "linear256"):
        return LinearActionTokenizer(256 if grid == "linear256" else linear_bins)
    raise ValueError(f"grid must be one of {list(GRID_KINDS)}, got {grid!r}")


def load_statistics_file(path: str | os.PathLike) -> dict[str, Any]:
    """``statistics.json`` of ``spatialvla-stats`` -> {key: statistics}; clear errors for other files."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--statistics: {path} does not exist")
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or not data or "action" in data:
        raise ValueError(
            f"--statistics {path}: expected {{KEY: {{'action': ...}}}} as written by spatialvla-stats "
            "(statistics.json, not gaussians.json or a single statistics dict)"
        )
    for key, st in data.items():
        if not isinstance(st, dict) or "action" not in st or not {"q01", "q99"} <= set(st["action"]):
            raise ValueError(
                f"--statistics {path}: entry {key!r} lacks action q01/q99 statistics; expected statistics.json "
                "as written by spatialvla-stats"
            )
    return data


def load_grids_file(path: str | os.PathLike) -> SpatialActionTokenizer:
    """``bin_policy.json`` of ``spatialvla-grids`` -> its ``SpatialActionTokenizer``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--grids: {path} does not exist")
    record = json.loads(path.read_text())
    if not isinstance(record, dict) or "bin_policy" not in record:
        raise ValueError(
            f"--grids {path}: expected bin_policy.json as written by spatialvla-grids (a 'bin_policy' entry)"
        )
    return SpatialActionTokenizer.from_bin_policy(
        record["bin_policy"], use_spherical=bool(record.get("use_spherical", True))
    )


def run_action_tokenizer(model_args, actions_norm: np.ndarray, num_bins: dict | None):
    """The action tokenizer of a new model: ``--grids FILE`` if given, else ``--grid`` built on the data."""
    if model_args.grids:
        return load_grids_file(model_args.grids)
    return build_action_grids(model_args.grid, actions_norm, num_bins, model_args.min_sigma)


def set_processor_grids(processor, action_tokenizer: SpatialActionTokenizer, min_sigma: float) -> None:
    """Give ``processor`` new action grids: its tokenizer, saved ``bin_policy``, ``num_bins``, ``min_sigma``.

    The number of action tokens must stay the same (the tokenizer's action tokens are fixed).
    """
    old = processor.action_tokenizer
    if old is not None and old.vocab_size != action_tokenizer.vocab_size:
        raise ValueError(
            f"new grids have {action_tokenizer.vocab_size} action tokens, the processor's tokenizer "
            f"{old.vocab_size}: re-gridding keeps the vocabulary, change num_bins only with a new tokenizer"
        )
    processor.action_tokenizer = action_tokenizer
    processor.bin_policy = action_tokenizer.bin_policy
    processor.action_config = {**processor.action_config, **action_tokenizer.action_config}
    processor.min_sigma = float(min_sigma)


def dataset_camera(frames: SpatialVLAFrameDataset) -> dict | None:
    """The camera of a dataset as a processor ``intrinsic_config`` entry ({intrinsic, height, width}).

    From the fixed K (``--intrinsics_json``), else the first frame's per-frame K feature; None when the
    dataset has neither (the processor then keeps its own entry / "default"), and for several cameras (their
    samples always carry per-camera K, which the processor requires there).
    """
    if getattr(frames, "camera_keys", None) is not None:  # several cameras: each sample carries its K
        return None
    h, w = (int(v) for v in frames.ds.features[frames.image_key]["shape"][:2])
    if frames.fixed_K is not None:
        k = np.asarray(frames.fixed_K, np.float64)
    elif frames.intrinsic_feature is not None:
        k = np.asarray(frames.ds.column(frames.intrinsic_feature)[0], np.float64).reshape(3, 3)
    else:
        return None
    return {"intrinsic": k.tolist(), "height": h, "width": w}


def register_datasets(processor, frames: dict[str, SpatialVLAFrameDataset]) -> None:
    """Add every dataset's statistics and camera to ``processor`` under its key (saved in checkpoints)."""
    for key, d in frames.items():
        processor.add_statistics(key, d.statistics, intrinsic=dataset_camera(d))


def instruction_words(frames: dict[str, SpatialVLAFrameDataset]) -> list[str]:
    """Sorted lower-case words of every task string (the tiny tokenizer's vocabulary)."""
    words: set[str] = set()
    for d in frames.values():
        for task in d.ds.tasks:
            words.update(re.findall(r"\S+", str(task).lower()))
    return sorted(words)


def tiny_model_and_processor(
    frames: dict[str, SpatialVLAFrameDataset],
    action_tokenizer: SpatialActionTokenizer,
    use_vision_zoe: bool = False,
    attention_mode: str = "causal",
    chunk: int = 4,
    preset: str = "tiny",
    use_ego3d: bool = True,
    ego3d_patch_reso: int | None = None,
    ego3d_center_m: str | Sequence[float] | None = None,
    ego3d_scale_m: float | None = None,
):
    """A small random SpatialVLA (sizes of ``train/presets.py``'s ``preset``) + processor whose tokenizer
    knows the datasets' words. ``ego3d_patch_reso``: None keeps the preset's. The model takes the datasets'
    cameras (num_views, use_extrinsics), state (state_dim) and the Ego3D normalisation ``ego3d_center_m``
    ("x,y,z" or 3 metres) / ``ego3d_scale_m`` (metres; None: the released values); the processor their
    camera names and state dimension."""
    sizes = get_preset(preset)
    reso = sizes.ego3d_patch_reso if ego3d_patch_reso is None else int(ego3d_patch_reso)
    if reso < 1 or sizes.patch_size % reso:
        divisors = [r for r in range(1, sizes.patch_size + 1) if sizes.patch_size % r == 0]
        raise ValueError(
            f"ego3d_patch_reso {ego3d_patch_reso!r} must divide preset {preset!r}'s patch_size "
            f"{sizes.patch_size}; valid: {divisors}"
        )
    statistics = {k: d.statistics for k, d in frames.items()}
    processor = build_tiny_processor(
        action_tokenizer,
        statistics,
        words=instruction_words(frames),
        action_chunk_size=chunk,
        image_size=sizes.image_size,
        patch_size=sizes.patch_size,
        **processor_view_fields(frames),
    )
    n_action = action_tokenizer.vocab_size
    config = SpatialVLAConfig.tiny(
        use_vision_zoe=use_vision_zoe,
        base_vocab_size=len(processor.tokenizer) - n_action,
        action_tokenizer=action_tokenizer,  # its ActionTokenLayout (grids: 3 slots, linear: 7)
        attention_mode=attention_mode,
        action_chunk_size=chunk,
        text_hidden_size=sizes.text_hidden_size,
        text_layers=sizes.text_layers,
        vision_hidden_size=sizes.vision_hidden_size,
        vision_layers=sizes.vision_layers,
        use_ego3d=use_ego3d,
        ego3d_patch_reso=reso,
        **model_view_fields(frames, ego3d_center_m, ego3d_scale_m),
    )
    config.vision_config.image_size = sizes.image_size
    config.vision_config.patch_size = sizes.patch_size
    config.text_config.num_image_tokens = sizes.num_image_tokens
    register_datasets(processor, frames)
    model = SpatialVLAForConditionalGeneration(config)
    return model, processor


def load_model_and_processor(path: str | os.PathLike, dtype: torch.dtype | None = None):
    """A SpatialVLA checkpoint folder (ours or the released layout) -> (model, processor)."""
    model = SpatialVLAForConditionalGeneration.from_pretrained(path, dtype=dtype or torch.float32)
    processor = SpatialVLAProcessor.from_pretrained(path)
    return model, processor
