"""Command-line arguments of the training scripts: our dataclasses, the Trainer's in their own ``--help``
group, and the settings every SpatialVLA run needs.

    model_args, data_args, training_args = parse_training_cli(
        (ModelArguments, DataArguments, TrainingArguments), argv, prog="spatialvla.train.pretrain"
    )

This module imports no transformers (and so no torch) at import time. ``--help`` of ``pretrain`` and
``finetune`` prints a stored copy of the live ``HfArgumentParser`` help (``train/help_texts.py``) when it
was generated for the installed Python and transformers versions, so it takes well under a second;
otherwise the live parser prints it. Regenerate the copy after changing an option or a help text::

    python -m spatialvla.train.arguments --write-help

(``tests/test_cli_contract.py`` checks that the copy equals the live help.)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import import_module
from pathlib import Path
from typing import TYPE_CHECKING

from ..cli_errors import help_states_default

if TYPE_CHECKING:
    from transformers import TrainingArguments

__all__ = [
    "DEFAULT_LOGGING_STEPS",
    "DataArguments",
    "GroupedTrainingArguments",  # noqa: F822 - module __getattr__ builds it (transformers)
    "ModelArguments",
    "TRAINING_COMMANDS",
    "TrainingHelpFormatter",
    "finalize_training_args",
    "live_help",
    "parse_training_cli",
    "print_stored_help",
    "training_parser",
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
    depth_key: str | None = field(
        default=None,
        metadata={
            "help": "depth feature: a LeRobot depth video (is_depth_map) or a 2-D uint16 mm / float m column"
        },
    )
    allow_implausible_depth: bool = field(
        default=False,
        metadata={
            "help": "accept a --depth_key whose median valid depth is outside 0.01-20 m (refused by default as a "
            "unit mistake: metres stored as millimetres, millimetres as metres)"
        },
    )
    intrinsic_feature: str | None = field(default=None, metadata={"help": "per-frame (3,3) K feature"})
    camera_keys: str | None = field(
        default=None,
        metadata={
            "help": "several cameras instead of --image_key: image features in camera order, comma separated "
            "(K1,K2); a camera's name is the part after `observation.images.`; the new model gets one view each"
        },
    )
    depth_keys: str | None = field(
        default=None,
        metadata={
            "help": "with --camera_keys: one depth feature per camera, comma separated, in camera order"
        },
    )
    intrinsic_features: str | None = field(
        default=None,
        metadata={
            "help": "with --camera_keys: one per-frame K feature ([9] or (3,3)) per camera, comma separated"
        },
    )
    extrinsic_features: str | None = field(
        default=None,
        metadata={
            "help": "with --camera_keys: one per-frame T_robot_from_cam feature ([16] row-major or (4,4)) per "
            "camera, comma separated; the new model then encodes Ego3D points in the robot frame"
        },
    )
    state_key: str | None = field(
        default=None,
        metadata={
            "help": "robot-state feature (e.g. observation.state) the model takes as input, normalised by its "
            "q01/q99 statistics (default: no state input)"
        },
    )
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
    frame_cache_dir: str | None = field(
        default=None,
        metadata={
            "help": "with --preload_frames: keep the decoded frames (and uint16 / float depth columns) as "
            "memory-mapped .npy files in this folder, shared by every process that preloads the same dataset "
            "(seeds side by side hold one copy, not one each); reused while the dataset's files are unchanged"
        },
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
    ego3d_center_m: str | None = field(
        default=None,
        metadata={
            "help": "with --preset / --base_vlm: Ego3D normalisation centre x,y,z in metres (a robot-frame model, "
            "--extrinsic_features: the workspace centre; default: the released 0,0,2, camera frame)"
        },
    )
    ego3d_scale_m: float | None = field(
        default=None,
        metadata={
            "help": "with --preset / --base_vlm: Ego3D normalisation half-extent in metres (default: the released 2)"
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
#: help text of ``--resume_from_checkpoint`` (transformers' own does not know ``last``)
RESUME_HELP = (
    "checkpoint-N folder to resume from, or `last`: the newest complete checkpoint in --output_dir (a "
    "fresh start when there is none yet, so one command line both starts a run and resumes it after a "
    "crash; train/checkpoints.py) (default: no resume)"
)
#: prog -> module of the training commands whose ``--help`` has a stored copy (``train/help_texts.py``)
TRAINING_COMMANDS = {
    "python -m spatialvla.train.pretrain": "spatialvla.train.pretrain",
    "python -m spatialvla.train.finetune": "spatialvla.train.finetune",
}
#: terminal width the stored help is rendered at
HELP_COLUMNS = 110


class TrainingHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``HfArgumentParser``'s formatter with each default shown once: ``(default: X)`` is appended only to
    help that does not already say what its default is; a ``--no_X`` switch (bool fields that default to
    True) says what it turns off instead of repeating ``--X``'s help."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if isinstance(action, argparse._StoreFalseAction) and action.option_strings[0].startswith("--no_"):
            return f"turn off --{action.dest} (on by default)"
        if help_states_default(text):
            return text
        return super()._get_help_string(action)


def _usage(prog: str) -> str:
    return f"{prog} [our options, grouped below] [any transformers.TrainingArguments option]"


def training_parser(dataclass_types: tuple, prog: str, description: str | None = None):
    """The live ``HfArgumentParser`` of (our dataclasses..., TrainingArguments) with our groups first in
    ``--help`` (imports transformers)."""
    from transformers import HfArgumentParser, TrainingArguments

    grouped = grouped_training_arguments()
    types = tuple(grouped if t is TrainingArguments else t for t in dataclass_types)
    return HfArgumentParser(
        types,
        prog=prog,
        usage=_usage(prog),
        description=description,
        formatter_class=TrainingHelpFormatter,
    )


def parse_training_cli(
    dataclass_types: tuple, argv: Sequence[str] | None, prog: str, description: str | None = None
):
    """Parse (our dataclasses..., TrainingArguments) with our groups first in ``--help``.

    Our dataclasses carry ``_argument_group_name``; the Trainer's options follow in their own group. A run
    that does not set ``--logging_steps`` logs every ``DEFAULT_LOGGING_STEPS`` steps (the Trainer's 500
    would print nothing in a short run).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = training_parser(dataclass_types, prog, description)
    parsed = parser.parse_args_into_dataclasses(args=argv)
    training_args = parsed[-1]
    if not any(a == "--logging_steps" or a.startswith("--logging_steps=") for a in argv):
        training_args.logging_steps = DEFAULT_LOGGING_STEPS
    return parsed


@lru_cache(maxsize=1)
def grouped_training_arguments() -> type:
    """``TrainingArguments`` under their own heading in ``--help`` (after ours), ``--resume_from_checkpoint``
    documenting ``last``; nothing else changes (imports transformers)."""
    from transformers import TrainingArguments

    @dataclass
    class GroupedTrainingArguments(TrainingArguments):
        """``TrainingArguments`` under their own heading in ``--help`` (after ours); nothing else changes."""

        _argument_group_name = "Trainer (transformers.TrainingArguments)"
        resume_from_checkpoint: str | None = field(default=None, metadata={"help": RESUME_HELP})

    GroupedTrainingArguments.__module__ = __name__
    GroupedTrainingArguments.__qualname__ = "GroupedTrainingArguments"
    return GroupedTrainingArguments


def __getattr__(name: str):
    if name == "GroupedTrainingArguments":  # built on first use: it imports transformers
        return grouped_training_arguments()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ---------------------------------------------------------------------------------------------- help
def help_versions() -> dict[str, str]:
    """The versions the help text depends on: Python's (argparse's layout) and transformers' (its
    TrainingArguments), read without importing transformers."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        transformers_version = version("transformers")
    except PackageNotFoundError:
        transformers_version = "missing"
    return {"python": f"{sys.version_info[0]}.{sys.version_info[1]}", "transformers": transformers_version}


def live_help(prog: str, columns: int = HELP_COLUMNS) -> str:
    """The ``--help`` text of training command ``prog`` (a :data:`TRAINING_COMMANDS` key) from its live
    parser, rendered ``columns`` wide (imports transformers)."""
    module = import_module(TRAINING_COMMANDS[prog])
    parser = training_parser(module.argument_types(), prog, module.DESCRIPTION)
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(columns)
    try:
        return parser.format_help()
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


def stored_help(prog: str) -> str | None:
    """The stored ``--help`` text of ``prog`` when it was generated for the installed versions, else None."""
    from . import help_texts

    if help_texts.GENERATED_FOR != {**help_versions(), "columns": HELP_COLUMNS}:
        return None
    return help_texts.HELP.get(prog)


def print_stored_help(prog: str, argv: Sequence[str]) -> bool:
    """When ``argv`` asks for ``--help`` and a current stored copy exists: print it and return True (the
    command then exits 0 without importing transformers); else False (the live parser answers)."""
    from ..cli_errors import wants_help

    if not wants_help(argv):
        return False
    text = stored_help(prog)
    if text is None:
        return False
    sys.stdout.write(text)
    sys.stdout.flush()
    return True


def write_help_texts(path: Path | None = None) -> Path:
    """Regenerate ``train/help_texts.py`` from the live parsers (imports transformers)."""
    path = Path(path or Path(__file__).with_name("help_texts.py"))
    lines = [
        '"""Stored ``--help`` of the training commands, generated by ``python -m spatialvla.train.arguments',
        '--write-help`` from their live parsers (do not edit: regenerate; a test compares the two)."""',
        "",
        f"GENERATED_FOR = {json.dumps({**help_versions(), 'columns': HELP_COLUMNS})}",
        "",
        "HELP = {",
    ]
    for prog in TRAINING_COMMANDS:
        lines.append(f"    {json.dumps(prog)}: (")
        lines += [f"        {json.dumps(line)}" for line in live_help(prog).splitlines(keepends=True)]
        lines.append("    ),")
    lines.append("}")
    path.write_text("\n".join(lines) + "\n")
    return path


def finalize_training_args(args: TrainingArguments) -> TrainingArguments:
    """Settings every SpatialVLA run needs: our collator's keys, loss-only evaluation."""
    args.remove_unused_columns = False
    args.prediction_loss_only = True
    if args.label_names is None:
        args.label_names = ["labels"]
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m spatialvla.train.arguments --write-help``: regenerate ``train/help_texts.py``."""
    parser = argparse.ArgumentParser(
        prog="python -m spatialvla.train.arguments",
        description="Regenerate the stored --help of the training commands (train/help_texts.py).",
    )
    parser.add_argument("--write-help", action="store_true", help="write train/help_texts.py")
    args = parser.parse_args(argv)
    if not args.write_help:
        parser.error("nothing to do: pass --write-help")
    print(write_help_texts())
    return 0


if __name__ == "__main__":
    from ..cli_errors import run_main

    sys.exit(run_main(main, "python -m spatialvla.train.arguments"))
