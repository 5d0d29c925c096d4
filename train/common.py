"""Shared pieces of the training scripts: arguments, datasets, processor/model construction, Trainer."""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from transformers import HfArgumentParser, TrainerCallback, TrainingArguments
from transformers.trainer_utils import get_last_checkpoint

from ..action_tokenizer import LinearActionTokenizer, SpatialActionTokenizer
from ..configuration_spatialvla import SpatialVLAConfig
from ..modeling_spatialvla import SpatialVLAForConditionalGeneration
from ..processing_spatialvla import SpatialVLAProcessor
from ..tiny_tokenizer import build_tiny_processor
from .collator import SpatialVLACollator
from .data import AugmentConfig, MixtureDataset, SpatialVLAFrameDataset, load_mixture_weights
from .lerobot_dataset import LeRobotDataset
from .presets import TINY_NUM_BINS, get_preset  # noqa: F401  (TINY_NUM_BINS re-exported)
from .trainer import SpatialVLATrainer

__all__ = [
    "DataArguments",
    "ModelArguments",
    "build_frame_datasets",
    "dataset_camera",
    "register_datasets",
    "build_train_dataset",
    "fit_grids",
    "build_action_grids",
    "tiny_model_and_processor",
    "make_trainer",
    "finalize_training_args",
    "resolve_resume",
    "train_and_save",
]


@dataclass
class DataArguments:
    """Where the training data is and how samples are made."""

    _argument_group_name = "data (spatialvla)"

    dataset: list[str] = field(
        default_factory=list,
        metadata={
            "help": "LeRobot v3 dataset roots after one --dataset, space separated, each optionally `KEY=ROOT` "
            "(KEY names its statistics); two or more make a weighted mixture (--mixture, else uniform)"
        },
    )
    mixture: str | None = field(
        default=None,
        metadata={
            "help": "JSON of weights: {KEY: w} or pretrain_mixture.json layout {NAME: [[KEY, w], ...]}."
        },
    )
    mixture_name: str | None = field(default=None, metadata={"help": "entry of a multi-mixture JSON"})
    image_key: str | None = field(default=None, metadata={"help": "camera feature (default: first video)"})
    depth_key: str | None = field(default=None, metadata={"help": "2-D depth feature (uint16 mm or metres)"})
    intrinsic_feature: str | None = field(default=None, metadata={"help": "per-frame (3,3) K feature"})
    intrinsics_json: str | None = field(
        default=None,
        metadata={"help": "intrinsics.json ({KEY: {intrinsic, height, width}}) for fixed cameras"},
    )
    statistics: str | None = field(
        default=None,
        metadata={
            "help": "statistics.json written by spatialvla-stats ({KEY: statistics}); every --dataset KEY must "
            "be in it (default: computed from each dataset)"
        },
    )
    default_camera: bool = field(
        default=False,
        metadata={
            "help": "allow a dataset without intrinsics (no --intrinsic_feature / --intrinsics_json entry): Ego3D then "
            "uses the processor's default camera, a guess"
        },
    )
    action_key: str = field(default="action", metadata={"help": "the 7-D action feature"})
    augment: bool = field(default=True, metadata={"help": "random-resized crop + colour jitter"})
    augment_crop: bool = field(
        default=True,
        metadata={
            "help": "with --augment: the random-resized crop (90%% area). False keeps colour jitter only: for a "
            "fixed camera whose evaluation sees the whole frame (a crop-trained policy never sees one)"
        },
    )
    depth_dropout: float = field(
        default=0.0,
        metadata={
            "help": "with --augment: probability in [0, 1) that a sample's depth map becomes one plane at its median "
            "depth (the evaluation's --blank-depth), so targets must also be found from colour"
        },
    )
    depth_dropout_tasks: list[str] = field(
        default_factory=list,
        metadata={
            "help": "with --depth_dropout: the instructions (dataset task strings) whose samples it applies to "
            "(default: all samples)"
        },
    )
    preload_frames: bool = field(
        default=False, metadata={"help": "decode all video frames into memory once (small datasets: faster)"}
    )
    samples_per_epoch: int | None = field(
        default=None,
        metadata={
            "help": "samples per epoch, drawn i.i.d. by the mixture weights (default: the datasets' total "
            "frames); with one dataset it makes a one-dataset mixture instead of the shuffled frames"
        },
    )


@dataclass
class ModelArguments:
    """Which model to start from."""

    _argument_group_name = "model (spatialvla)"

    model: str | None = field(
        default=None, metadata={"help": "SpatialVLA checkpoint folder to start from (omit with --tiny)"}
    )
    base_vlm: str | None = field(
        default=None,
        metadata={
            "help": "local PaliGemma2 folder (transformers 5 PaliGemmaForConditionalGeneration + tokenizer) to "
            "start pre-training from: SigLIP, projector and Gemma2 copied, action tokens appended (train/base_vlm.py)"
        },
    )
    depth_model: str | None = field(
        default=None,
        metadata={"help": "with --base_vlm: local ZoeDepthForDepthEstimation folder (zoedepth-nyu-kitti)"},
    )
    tiny: bool = field(default=False, metadata={"help": "start from a tiny random config (= --preset tiny)"})
    preset: str | None = field(
        default=None,
        metadata={"help": "start from a small random config: tiny | metaworld (train/presets.py)"},
    )
    tiny_depth_model: bool = field(default=False, metadata={"help": "tiny config with the ZoeDepth part"})
    ego3d_patch_reso: int | None = field(
        default=None,
        metadata={
            "help": "with --preset: Ego3D sub-patch resolution r (r x r block-mean depths per patch; "
            "patch_size must be a multiple of r; default: the preset's)"
        },
    )
    min_sigma: float = field(default=0.5, metadata={"help": "Gaussian sigma floor of the fitted grids"})
    refit_grids: bool = field(
        default=False,
        metadata={
            "help": "with --model: re-fit the grids on the data and re-grid both action-token tables "
            "(default: keep the checkpoint's bin_policy; its action tokens are trained on those grids)"
        },
    )
    attention_mode: str = field(default="causal", metadata={"help": "causal | prefix"})
    grid: str = field(
        default="gaussian",
        metadata={
            "help": "action tokenizer of a new model: gaussian (adaptive grids fitted on the data, the paper's) | "
            "uniform | quantile (equal-mass bins of the data) | linear256 (256 bins per dimension, 7 tokens/step)"
        },
    )
    grids: str | None = field(
        default=None,
        metadata={
            "help": "bin_policy.json written by spatialvla-grids: use these grids instead of fitting (--grid)"
        },
    )
    no_ego3d: bool = field(
        default=False,
        metadata={
            "help": "a new model without the Ego3D position encoding (the ablation; depth and intrinsics are "
            "then unused, and no depth model is built)"
        },
    )


def parse_dataset_spec(spec: str) -> tuple[str, Path]:
    """`KEY=ROOT` or `ROOT` -> (key, root); the key defaults to the folder name."""
    key, sep, root = spec.partition("=")
    if not sep:
        key, root = Path(spec).name, spec
    return key, Path(root)


def build_frame_datasets(args: DataArguments, horizon: int, seed: int, train: bool = True):
    """{key: SpatialVLAFrameDataset} for every ``--dataset`` (statistics computed per dataset)."""
    if not args.dataset:
        raise ValueError("give at least one --dataset ROOT (or KEY=ROOT)")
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
    if args.depth_dropout and args.depth_key is None:
        raise ValueError(f"--depth_dropout {args.depth_dropout} needs a depth map: give --depth_key")
    augment = AugmentConfig(
        crop=args.augment_crop, depth_dropout=args.depth_dropout, depth_dropout_tasks=args.depth_dropout_tasks
    )
    statistics = load_statistics_file(args.statistics) if args.statistics else None
    out = {}
    for spec in args.dataset:
        key, root = parse_dataset_spec(spec)
        dataset = LeRobotDataset(root)
        if args.intrinsic_feature is None and key not in cameras and "default" not in cameras:
            _require_camera(key, dataset, args.default_camera)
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
        )
    _check_dropout_tasks(augment.depth_dropout_tasks, out)
    return out


def _check_dropout_tasks(tasks: Sequence[str], datasets: Mapping[str, Any]) -> None:
    """Every ``--depth_dropout_tasks`` instruction must be a task of some dataset (a typo would silently
    train without dropout)."""
    known = sorted({t for d in datasets.values() for t in d.ds.tasks if t})
    unknown = [t for t in tasks if t not in known]
    if unknown:
        raise ValueError(
            f"--depth_dropout_tasks {unknown} are not tasks of the given datasets; their tasks: {known}"
        )


def _require_camera(key: str, dataset: LeRobotDataset, allow_default: bool) -> None:
    """Ego3D needs the camera: no K for ``key`` is an error naming the features that could hold it."""
    if allow_default:
        return
    features = dataset.features
    k_like = [n for n, f in features.items() if list(f.get("shape", [])) == [3, 3]]
    hint = f"its (3, 3) features: {k_like}" if k_like else "it has no (3, 3) feature"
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
    gaussians = SpatialActionTokenizer.fit_gaussians(actions_norm)
    return SpatialActionTokenizer.from_gaussians(gaussians, num_bins=num_bins, min_sigma=min_sigma)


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
        return SpatialActionTokenizer.from_quantiles(actions_norm, num_bins)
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
    dataset has neither (the processor then keeps its own entry / "default").
    """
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
):
    """A small random SpatialVLA (sizes of ``train/presets.py``'s ``preset``) + processor whose tokenizer
    knows the datasets' words. ``ego3d_patch_reso``: None keeps the preset's."""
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


def finalize_training_args(args: TrainingArguments) -> TrainingArguments:
    """Settings every SpatialVLA run needs: our collator's keys, loss-only evaluation."""
    args.remove_unused_columns = False
    args.prediction_loss_only = True
    if args.label_names is None:
        args.label_names = ["labels"]
    return args


class RunArgumentsCallback(TrainerCallback):
    """Resuming restores the checkpoint's logging / eval / save intervals into the Trainer's state; this
    re-applies the command line's, so a resumed run logs and saves as it is told."""

    def on_train_begin(self, args, state, control, **kwargs):
        state.compute_steps(args, state.max_steps)


DEFAULT_LOGGING_STEPS = 10


def parse_training_cli(
    dataclass_types: tuple, argv: Sequence[str] | None, prog: str, description: str | None = None
):
    """Parse (our dataclasses..., TrainingArguments) with our groups first in ``--help``.

    Our dataclasses carry ``_argument_group_name``; the Trainer's options follow in their own group. A run
    that does not set ``--logging_steps`` logs every ``DEFAULT_LOGGING_STEPS`` steps (the Trainer's 500
    would print nothing in a short run).
    """
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    types = tuple(t if t is not TrainingArguments else GroupedTrainingArguments for t in dataclass_types)
    parser = HfArgumentParser(
        types,
        prog=prog,
        usage=f"{prog} [our options, grouped below] [any transformers.TrainingArguments option]",
        description=description,
    )
    parsed = parser.parse_args_into_dataclasses(args=argv)
    training_args = parsed[-1]
    if not any(a == "--logging_steps" or a.startswith("--logging_steps=") for a in argv):
        training_args.logging_steps = DEFAULT_LOGGING_STEPS
    return parsed


@dataclass
class GroupedTrainingArguments(TrainingArguments):
    """``TrainingArguments`` under their own heading in ``--help`` (after ours); nothing else changes."""

    _argument_group_name = "Trainer (transformers.TrainingArguments)"


def make_trainer(
    model, processor, train_dataset, training_args: TrainingArguments, **kwargs
) -> SpatialVLATrainer:
    """``SpatialVLATrainer`` with our collator; the processor is saved into every checkpoint."""
    record = bool(kwargs.pop("record_sample_index", False))
    return SpatialVLATrainer(
        model=model,
        args=finalize_training_args(training_args),
        data_collator=SpatialVLACollator(processor, keep_index=True),
        train_dataset=train_dataset,
        processing_class=processor,
        record_sample_index=record,
        callbacks=[RunArgumentsCallback(), *kwargs.pop("callbacks", [])],
        **kwargs,
    )


def resolve_resume(training_args: TrainingArguments) -> str | None:
    """``--resume_from_checkpoint last`` -> the newest ``checkpoint-N`` in the output dir (None if none yet).

    So one command line both starts a run and, re-run after a crash or SIGKILL, resumes it.
    """
    resume = training_args.resume_from_checkpoint
    if resume in ("last", "latest", "True", "true"):
        out = Path(training_args.output_dir)
        return last_good_checkpoint(out) if out.is_dir() else None
    if resume:
        problem = checkpoint_problem(Path(resume))
        if problem:
            raise ValueError(f"--resume_from_checkpoint {resume}: {problem}")
    return resume


def checkpoint_problem(folder: Path) -> str | None:
    """Why a ``checkpoint-N`` folder cannot be resumed from (missing / corrupt files), or None.

    Cheap: JSON files parse and the safetensors headers match the file sizes (nothing is unpickled)."""
    from ..validation import check_safetensors_file, check_weights_folder

    if not folder.is_dir():
        return f"{folder} does not exist"
    state = folder / "trainer_state.json"
    if not state.is_file():
        return f"{folder} has no trainer_state.json"
    try:
        json.loads(state.read_text())
        for name in ("config.json", "adapter_config.json"):
            if (folder / name).is_file():
                json.loads((folder / name).read_text())
        adapter = folder / "adapter_model.safetensors"  # a LoRA run saves the adapter only
        if adapter.is_file():
            check_safetensors_file(adapter)
        else:
            check_weights_folder(folder)
    except (OSError, ValueError) as err:
        return str(err)
    return None


def last_good_checkpoint(out: Path) -> str | None:
    """The newest ``checkpoint-N`` of ``out`` that :func:`checkpoint_problem` accepts; each newer corrupt one
    (e.g. a save interrupted by a kill) is skipped with a warning naming the problem."""
    newest = get_last_checkpoint(str(out))
    if newest is None:
        return None
    pattern = re.compile(r"^checkpoint-(\d+)$")
    folders = sorted(
        (p for p in out.iterdir() if p.is_dir() and pattern.match(p.name)),
        key=lambda p: int(pattern.match(p.name).group(1)),
        reverse=True,
    )
    for folder in folders:
        problem = checkpoint_problem(folder)
        if problem is None:
            return str(folder)
        warnings.warn(
            f"skipping the corrupt checkpoint {folder} ({problem}); resuming from an earlier one",
            UserWarning,
            stacklevel=3,
        )
    raise ValueError(
        f"every checkpoint in {out} is corrupt (see the warnings); move them away to start afresh, or pass "
        "--resume_from_checkpoint with a good one"
    )


def train_and_save(trainer, processor, training_args: TrainingArguments) -> None:
    """Train (resuming per ``--resume_from_checkpoint``), then write the final model + processor folder."""
    result = trainer.train(resume_from_checkpoint=resolve_resume(training_args))
    trainer.save_model(training_args.output_dir)
    trainer.save_metrics("train", result.metrics)  # train_results.json: runtime, samples/s, final loss
    if trainer.is_world_process_zero():
        processor.save_pretrained(training_args.output_dir)
    end_processes(trainer)


def end_processes(trainer) -> None:
    """Wait for every rank, then tear the process group down (accelerate's ``end_training``).

    A gloo group left to interpreter exit can abort a rank that has finished its work ("terminate called
    without an active exception", SIGABRT), which the launcher reports as a failed run. A single-process
    run has no group and this only finishes the (absent) trackers.
    """
    trainer.accelerator.wait_for_everyone()
    trainer.accelerator.end_training()
