"""Merge a LoRA fine-tuning run into a standalone SpatialVLA checkpoint.

    python -m spatialvla.train.merge_lora --adapter runs/myrobot-lora --out runs/myrobot-merged

The adapter folder is a ``train/finetune.py`` output (peft adapter + processor); its base model path is
read from ``adapter_config.json`` (override with ``--base``; a relative path written by an older run is tried
from the working directory, then next to the adapter folder). The result loads with
``AutoModel.from_pretrained(out, trust_remote_code=True)``, needs no peft, and is the deployable artefact
(the adapter folder itself also loads through ``AutoModel``, with peft installed).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

PROG = "python -m spatialvla.train.merge_lora"


def base_reference(adapter_dir: str | Path) -> str:
    """The base checkpoint of a LoRA folder (``adapter_config.json``'s ``base_model_name_or_path``): as
    written (absolute since ``finetune.py`` resolves it), or, for a relative path of an older run that does
    not exist from here, the same path next to the adapter folder."""
    adapter_dir = Path(adapter_dir)
    base = json.loads((adapter_dir / "adapter_config.json").read_text())["base_model_name_or_path"]
    if base and not Path(base).is_absolute() and not Path(base).exists():
        for candidate in (adapter_dir / base, adapter_dir.parent / base):
            if candidate.is_dir():
                return str(candidate.resolve())
    return base


def load_lora_model(adapter_dir: str | Path, base_dir: str | Path | None = None):
    """(peft model, processor) of a ``finetune.py`` LoRA run, ready for inference or merging.

    When the run re-fitted the grids (its processor's ``bin_policy`` differs from the base's), the base
    action rows are re-gridded first (``SpatialVLAForConditionalGeneration.adopt_adapter_grids``, the same
    code ``AutoModel.from_pretrained(adapter_dir)`` runs), exactly as ``finetune.py`` did before training.
    """
    import torch
    from peft import PeftModel

    from ..modeling_spatialvla import SpatialVLAForConditionalGeneration
    from ..processing_spatialvla import SpatialVLAProcessor

    adapter_dir = Path(adapter_dir)
    base = SpatialVLAForConditionalGeneration.from_pretrained(
        base_dir or base_reference(adapter_dir), dtype=torch.float32
    )
    base.adopt_adapter_grids(adapter_dir)
    processor = SpatialVLAProcessor.from_pretrained(adapter_dir)
    return PeftModel.from_pretrained(base, adapter_dir), processor


def merge(adapter_dir: str | Path, base_dir: str | Path | None = None):
    """(merged model, processor): base weights + LoRA deltas + the adapter's action-token table."""
    peft_model, processor = load_lora_model(adapter_dir, base_dir)
    return peft_model.merge_and_unload(), processor


def build_parser() -> argparse.ArgumentParser:
    """The options of ``python -m spatialvla.train.merge_lora``."""
    from ..cli_errors import DefaultsHelpFormatter

    parser = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=DefaultsHelpFormatter)
    parser.add_argument(
        "--adapter", required=True, help="finetune.py output folder (LoRA adapter + processor)"
    )
    parser.add_argument("--base", default=None, help="base checkpoint (default: from adapter_config.json)")
    parser.add_argument("--out", required=True, help="folder of the standalone checkpoint")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    adapter = Path(args.adapter)
    if not (adapter / "adapter_config.json").is_file():
        raise FileNotFoundError(
            f"--adapter {adapter}: no adapter_config.json there; give a train/finetune.py LoRA output folder"
        )
    from ..hub import save_hub_folder

    model, processor = merge(args.adapter, args.base)
    save_hub_folder(model, processor, args.out, title="SpatialVLA (LoRA merged)")
    print(json.dumps({"merged": str(args.out)}))
    return 0


if __name__ == "__main__":
    from ..cli_errors import run_main

    sys.exit(run_main(main, PROG))
