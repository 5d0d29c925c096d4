"""Command-line arguments of the training scripts: our dataclasses, the Trainer's in their own ``--help``
group, and the settings every SpatialVLA run needs.

    model_args, data_args, training_args = parse_training_cli(
        (ModelArguments, DataArguments, TrainingArguments), argv, prog="spatialvla.train.pretrain"
    )
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from transformers import HfArgumentParser, TrainingArguments

__all__ = [
    "DEFAULT_LOGGING_STEPS",
    "DataArguments",
    "GroupedTrainingArguments",
    "ModelArguments",
    "finalize_training_args",
    "parse_training_cli",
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


def finalize_training_args(args: TrainingArguments) -> TrainingArguments:
    """Settings every SpatialVLA run needs: our collator's keys, loss-only evaluation."""
    args.remove_unused_columns = False
    args.prediction_loss_only = True
    if args.label_names is None:
        args.label_names = ["labels"]
    return args
