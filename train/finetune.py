"""Post-training on a new robot: LoRA (default) or full fine-tuning, with spatial embedding adaptation.

    python -m spatialvla.train.finetune --model runs/tiny --dataset myrobot=/data/myrobot \
        --adapt_grids --output_dir runs/myrobot-lora --max_steps 200 --learning_rate 5e-4

LoRA (peft, r=32, alpha=32 by default) goes on every ``nn.Linear`` of the SigLIP tower, the projector,
the Gemma2 decoder and the Ego3D MLP, never on the frozen depth model nor the output head; the
action-token table ``spatial_embed_tokens`` is trained in full (``modules_to_save``). ``--adapt_grids``
re-fits the grids on the new data (``min_sigma`` 0 by default) and re-initialises the input *and* output
action-token rows by trilinear interpolation from the old grids (docs/DESIGN.md section 5); the new statistics are added
to the processor under the dataset key.

A LoRA output folder is self-describing: ``adapter_config.json`` names the base checkpoint by its absolute
path (a Hub id stays as given), ``processor_config.json`` holds the re-fitted grids, the adapter holds the
trained input table. ``AutoModel.from_pretrained(lora_dir, trust_remote_code=True)`` loads the base, redoes the
deterministic output-head re-gridding (``SpatialVLAForConditionalGeneration.load_adapter``) and loads the
adapter, so the adapter stays small; ``train/merge_lora.py`` writes the standalone (deployable) checkpoint.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from .arguments import DataArguments, parse_training_cli, print_stored_help

if TYPE_CHECKING:
    from transformers import TrainingArguments

PROG = "python -m spatialvla.train.finetune"
DESCRIPTION = __doc__.split("\n\n")[0]

# Regex over module names: every Linear of these parts (peft matches it against the full name).
LORA_TARGET_REGEX = (
    r"^model\.(vision_tower\..*\.(q_proj|k_proj|v_proj|out_proj|fc1|fc2)"
    r"|multi_modal_projector\.linear"
    r"|language_model\..*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)"
    r"|position_embedding_3d\.position_embedding_head\.(0|3))$"
)


@dataclass
class FinetuneArguments:
    """Which checkpoint to fine-tune and how (LoRA + spatial embedding adaptation, or full)."""

    _argument_group_name = "fine-tuning (spatialvla)"
    model: str = field(metadata={"help": "SpatialVLA checkpoint folder to fine-tune"})
    full: bool = field(default=False, metadata={"help": "full fine-tuning instead of LoRA"})
    lora_r: int = field(
        default=32, metadata={"help": "LoRA rank of the SigLIP / projector / Gemma2 linear layers"}
    )
    lora_alpha: int = field(default=32, metadata={"help": "LoRA scaling alpha (update scale alpha / r)"})
    lora_dropout: float = field(default=0.0, metadata={"help": "dropout on the LoRA branch"})
    adapt_grids: bool = field(
        default=False, metadata={"help": "spatial embedding adaptation (docs/DESIGN.md section 5)"}
    )
    min_sigma: float = field(default=0.0, metadata={"help": "sigma floor of the re-fitted grids"})
    grids: str | None = field(
        default=None,
        metadata={
            "help": "with --adapt_grids: adapt to this spatialvla-grids bin_policy.json instead of re-fitting"
        },
    )


def regrid_action_rows(model, old, new, action_token_begin_idx: int) -> None:
    """Re-initialise both action-token tables of ``model`` (in place) from grids ``old`` to ``new``: the one
    implementation is :meth:`SpatialVLAForConditionalGeneration.regrid_action_tokens` (also used when a LoRA
    folder is loaded); ``action_token_begin_idx`` must be the model's."""
    if int(action_token_begin_idx) != int(model.config.action_token_begin_idx):
        raise ValueError(
            f"action_token_begin_idx {action_token_begin_idx} is not the model's "
            f"({model.config.action_token_begin_idx}): processor and model do not belong together"
        )
    model.regrid_action_tokens(old, new)


def resolvable_base_reference(model, path: str) -> None:
    """Make ``model`` name its checkpoint by a reference that resolves from anywhere (in place): the absolute
    path of a local folder (a Hub id stays as given). peft writes it into ``adapter_config.json`` as
    ``base_model_name_or_path``, so a LoRA folder loads from any working directory."""
    folder = Path(path).expanduser()
    if folder.is_dir():
        reference = str(folder.resolve())
        model.name_or_path = reference
        model.config.name_or_path = reference


def adapt_action_grids(model, processor, actions_norm, min_sigma: float = 0.0, new=None):
    """Re-fit the grids on ``actions_norm`` (N,7) (or take ``new``, e.g. a ``spatialvla-grids`` file's),
    re-grid both action-token tables, update the processor.

    Returns the new tokenizer.
    """
    from .builders import fit_grids, set_processor_grids

    old = processor.action_tokenizer
    if new is None:
        new = fit_grids(actions_norm, old.num_bins, min_sigma)
    regrid_action_rows(model, old, new, processor.action_token_begin_idx)
    set_processor_grids(processor, new, min_sigma)
    return new


def apply_lora(model, args: FinetuneArguments):
    """Wrap ``model`` in a peft LoRA model (see module docstring for the targets)."""
    from peft import LoraConfig, get_peft_model

    config = LoraConfig(
        r=args.lora_r,
        lora_alpha=args.lora_alpha,
        lora_dropout=args.lora_dropout,
        target_modules=LORA_TARGET_REGEX,
        modules_to_save=["spatial_embed_tokens"],
        bias="none",
    )
    return get_peft_model(model, config)


def count_parameters(model) -> dict[str, int]:
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    total = sum(p.numel() for p in model.parameters())
    return {"trainable": int(trainable), "total": int(total)}


def argument_types() -> tuple:
    """The dataclasses of this command's options (imports transformers)."""
    from transformers import TrainingArguments

    return (FinetuneArguments, DataArguments, TrainingArguments)


def build(ft_args: FinetuneArguments, data_args: DataArguments, training_args: TrainingArguments):
    """(trainer, processor) for a fine-tuning run."""
    from transformers import set_seed

    from .builders import (
        build_frame_datasets,
        build_train_dataset,
        check_model_views,
        load_grids_file,
        load_model_and_processor,
        pooled_actions_norm,
        register_datasets,
    )
    from .trainer import make_trainer

    model, processor = load_model_and_processor(ft_args.model)
    resolvable_base_reference(model, ft_args.model)  # before peft copies it into adapter_config.json
    chunk = processor.action_chunk_size
    frames = build_frame_datasets(data_args, horizon=chunk, seed=training_args.seed)
    check_model_views(model, processor, frames)
    register_datasets(processor, frames)
    if ft_args.grids and not ft_args.adapt_grids:
        raise ValueError("--grids FILE needs --adapt_grids (spatial embedding adaptation onto those grids)")
    if ft_args.adapt_grids:
        new = load_grids_file(ft_args.grids) if ft_args.grids else None
        adapt_action_grids(model, processor, pooled_actions_norm(frames), ft_args.min_sigma, new=new)
    model.freeze_text_embeddings()
    model.freeze_depth_model()
    if not ft_args.full:
        set_seed(training_args.seed)  # LoRA A matrices are random-initialised
        model = apply_lora(model, ft_args)
    trainer = make_trainer(
        model, processor, build_train_dataset(frames, data_args, training_args.seed), training_args
    )
    return trainer, processor


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if print_stored_help(PROG, argv):  # --help without importing transformers / torch
        return 0
    from .trainer import train_and_save

    ft_args, data_args, training_args = parse_training_cli(argument_types(), argv, PROG, DESCRIPTION)
    trainer, processor = build(ft_args, data_args, training_args)
    print({"parameters": count_parameters(trainer.model)}, flush=True)
    train_and_save(trainer, processor, training_args)
    return 0


if __name__ == "__main__":
    from ..cli_errors import run_main

    sys.exit(run_main(main, PROG))
