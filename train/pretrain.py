"""Pre-training (or training from scratch) with the HF Trainer on LeRobot v3 datasets.

    python -m spatialvla.train.pretrain --tiny --dataset bridge=/data/bridge_lerobot \
        --output_dir runs/tiny --max_steps 300 --per_device_train_batch_size 8 --learning_rate 1e-3

Recipe (docs/DESIGN.md section 9 / paper): frozen text embeddings and depth model, grids from Gaussians fitted on the
normalised data with ``min_sigma`` 0.5, the dataset mixture, AdamW, linear schedule. Every checkpoint
folder holds the model *and* the processor (statistics, bin policy, intrinsics), loads through
``AutoModel`` / ``AutoProcessor`` with ``trust_remote_code=True`` and resumes with
``--resume_from_checkpoint`` (``last`` = the newest in ``--output_dir``). Scale out with ``torchrun`` or
``accelerate launch`` (see ``train/configs``).

The paper's start: ``--base_vlm paligemma2-3b-pt-224/ --depth_model zoedepth-nyu-kitti/`` (local folders)
builds SpatialVLA from PaliGemma2 + ZoeDepth with the 8194 action tokens appended (``train/base_vlm.py``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from .arguments import DataArguments, ModelArguments, parse_training_cli, print_stored_help

if TYPE_CHECKING:
    from transformers import TrainingArguments

PROG = "python -m spatialvla.train.pretrain"
DESCRIPTION = __doc__.split("\n\n")[0]


def argument_types() -> tuple:
    """The dataclasses of this command's options (imports transformers)."""
    from transformers import TrainingArguments

    return (ModelArguments, DataArguments, TrainingArguments)


def build(model_args: ModelArguments, data_args: DataArguments, training_args: TrainingArguments):
    """(trainer, processor) for a pre-training run."""
    from transformers import set_seed

    from .builders import (
        build_frame_datasets,
        build_train_dataset,
        check_model_views,
        load_grids_file,
        load_model_and_processor,
        model_view_fields,
        pooled_actions_norm,
        register_datasets,
        run_action_tokenizer,
        set_processor_views,
        tiny_model_and_processor,
    )
    from .presets import get_preset
    from .trainer import make_trainer

    chunk = 4
    if model_args.tiny and model_args.preset not in (None, "tiny"):
        raise ValueError(f"give one of --tiny and --preset {model_args.preset}")
    preset = "tiny" if model_args.tiny else model_args.preset
    sensor_depth = data_args.depth_key is not None or data_args.depth_keys is not None
    if preset and not (model_args.tiny_depth_model or model_args.no_ego3d) and not sensor_depth:
        raise ValueError(
            f"--preset {preset} has no depth model: give --depth_key (sensor depth; --depth_keys with "
            "--camera_keys) or add --tiny_depth_model (tiny ZoeDepth)"
        )
    if model_args.model and model_args.grid != "gaussian":
        raise ValueError(
            f"--grid {model_args.grid} picks the tokenizer of a new model (--preset / --tiny / --base_vlm); "
            "a --model checkpoint keeps its grids (change them with --refit_grids or --grids FILE)"
        )
    if model_args.ego3d_patch_reso is not None and not preset:
        raise ValueError("--ego3d_patch_reso sizes a new --preset / --tiny model; a --model or --base_vlm "
                         "start keeps its checkpoint's Ego3D resolution")  # fmt: skip
    ego3d_norm = {"--ego3d_center_m": model_args.ego3d_center_m, "--ego3d_scale_m": model_args.ego3d_scale_m}
    given_norm = [name for name, v in ego3d_norm.items() if v is not None]
    if given_norm and model_args.model:
        raise ValueError(f"{' / '.join(given_norm)} set the Ego3D normalisation of a new model (--preset / --tiny / "
                         "--base_vlm); a --model checkpoint keeps its own")  # fmt: skip
    if given_norm and model_args.no_ego3d:
        raise ValueError(f"{' / '.join(given_norm)} normalise Ego3D's points: drop them with --no_ego3d")
    if data_args.extrinsic_features is not None and model_args.no_ego3d:
        raise ValueError(
            "--extrinsic_features place Ego3D's points in the robot frame: drop them with --no_ego3d"
        )
    if model_args.no_ego3d and model_args.model:
        raise ValueError("--no_ego3d builds a new model (--preset / --tiny / --base_vlm); a --model checkpoint "
                         "keeps its structure")  # fmt: skip
    if model_args.no_ego3d and (model_args.tiny_depth_model or model_args.depth_model):
        raise ValueError("--no_ego3d uses no depth: drop --tiny_depth_model / --depth_model")
    set_seed(training_args.seed)  # the tiny model's random init is part of the run's seed
    frames = build_frame_datasets(data_args, horizon=chunk, seed=training_args.seed)
    actions_norm = pooled_actions_norm(frames)
    if preset:
        grids = run_action_tokenizer(model_args, actions_norm, get_preset(preset).num_bins)
        model, processor = tiny_model_and_processor(
            frames,
            grids,
            model_args.tiny_depth_model,
            model_args.attention_mode,
            chunk,
            preset=preset,
            use_ego3d=not model_args.no_ego3d,
            ego3d_patch_reso=model_args.ego3d_patch_reso,
            ego3d_center_m=model_args.ego3d_center_m,
            ego3d_scale_m=model_args.ego3d_scale_m,
        )
    elif model_args.base_vlm:
        from .base_vlm import spatialvla_from_paligemma

        if model_args.model:
            raise ValueError("give one of --model CHECKPOINT_DIR and --base_vlm PALIGEMMA_DIR")
        if model_args.depth_model is None and not sensor_depth:
            raise ValueError(
                "--base_vlm without --depth_model (ZoeDepth folder) needs --depth_key (sensor depth; --depth_keys "
                "with --camera_keys)"
            )
        grids = run_action_tokenizer(model_args, actions_norm, None)  # the released 8194-token layout
        model, processor = spatialvla_from_paligemma(
            model_args.base_vlm,
            grids,
            zoedepth_dir=model_args.depth_model,
            action_chunk_size=chunk,
            attention_mode=model_args.attention_mode,
            min_sigma=model_args.min_sigma,
            seed=training_args.seed,
            use_ego3d=not model_args.no_ego3d,
            **model_view_fields(frames, model_args.ego3d_center_m, model_args.ego3d_scale_m),
        )
        set_processor_views(processor, frames)
        register_datasets(processor, frames)
    elif model_args.model:
        model, processor = load_model_and_processor(model_args.model)
        check_model_views(model, processor, frames)
        # new grids: re-grid the trained rows too (docs/DESIGN.md section 5)
        if model_args.refit_grids or model_args.grids:
            from .finetune import adapt_action_grids

            new = load_grids_file(model_args.grids) if model_args.grids else None
            adapt_action_grids(model, processor, actions_norm, model_args.min_sigma, new=new)
        register_datasets(processor, frames)
    else:
        raise ValueError("give --model CHECKPOINT_DIR, --base_vlm PALIGEMMA_DIR, --preset NAME or --tiny")
    model.freeze_text_embeddings()
    model.freeze_depth_model()
    trainer = make_trainer(
        model, processor, build_train_dataset(frames, data_args, training_args.seed), training_args
    )
    return trainer, processor


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if print_stored_help(PROG, argv):  # --help without importing transformers / torch
        return 0
    from .trainer import train_and_save

    model_args, data_args, training_args = parse_training_cli(argument_types(), argv, PROG, DESCRIPTION)
    trainer, processor = build(model_args, data_args, training_args)
    print(trainer.model.trainable_parameter_summary(), flush=True)
    train_and_save(trainer, processor, training_args)
    return 0


if __name__ == "__main__":
    from ..cli_errors import run_main

    sys.exit(run_main(main, PROG))
