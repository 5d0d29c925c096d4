"""Checkpoint folders of a training run: listing them, resuming from the newest good one, and averaging
the weights of several (the last saves of a run are often a better policy than any one of them).

A ``checkpoint-N`` folder is what the Trainer saves at step N: ``model.safetensors`` (or a LoRA
``adapter_model.safetensors``), ``config.json``, the processor files and ``trainer_state.json``.
"""

from __future__ import annotations

import json
import re
import shutil
import warnings
from pathlib import Path

from transformers import TrainingArguments
from transformers.trainer_utils import get_last_checkpoint

from ..atomic import write_json

__all__ = [
    "average_checkpoints",
    "checkpoint_problem",
    "checkpoint_step",
    "last_good_checkpoint",
    "list_checkpoints",
    "resolve_resume",
]

_CHECKPOINT_NAME = re.compile(r"^checkpoint-(\d+)$")


def checkpoint_step(folder: Path) -> int:
    """N of a ``checkpoint-N`` folder (a ValueError naming the folder for any other name)."""
    match = _CHECKPOINT_NAME.match(Path(folder).name)
    if match is None:
        raise ValueError(f"{folder} is not a checkpoint-N folder")
    return int(match.group(1))


def list_checkpoints(train_dir: Path) -> list[Path]:
    """The ``checkpoint-N`` folders of ``train_dir``, by increasing step (``checkpoint-N-tmp`` and other
    names are left out; none when ``train_dir`` does not exist)."""
    train_dir = Path(train_dir)
    if not train_dir.is_dir():
        return []
    found = [p for p in train_dir.iterdir() if p.is_dir() and _CHECKPOINT_NAME.match(p.name)]
    return sorted(found, key=checkpoint_step)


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
    for folder in reversed(list_checkpoints(out)):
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


_NOT_AVERAGED = {"model.safetensors", "optimizer.pt", "scheduler.pt", "rng_state.pth", "trainer_state.json"}


def average_checkpoints(ckpts: list[Path], out: Path) -> Path:
    """A Hub folder at ``out`` whose weights are the uniform average of ``ckpts``' ``model.safetensors``.

    Floating-point tensors are averaged in float32 and cast back to their dtype; other tensors (none in
    this model) come from the last checkpoint, as do config, processor and remote-code files (the
    optimizer, scheduler, RNG and trainer state are left out). Every checkpoint must hold the same tensor
    names and shapes. Skipped when ``out`` already averages the same checkpoints (``out/averaged_from.json``
    lists their folder names)."""
    import torch
    from safetensors.torch import load_file, save_file

    if not ckpts:
        raise ValueError("average_checkpoints: no checkpoints given")
    names = [c.name for c in ckpts]
    record = out / "averaged_from.json"
    if record.exists() and json.loads(record.read_text()) == names:
        return out
    states = [load_file(str(c / "model.safetensors")) for c in ckpts]
    keys = set(states[-1])
    for c, st in zip(ckpts, states):
        if set(st) != keys or any(st[k].shape != states[-1][k].shape for k in keys):
            raise ValueError(f"average_checkpoints: {c} holds other tensors than {ckpts[-1]}")
    averaged = {}
    for key, last in states[-1].items():
        if last.is_floating_point():
            mean = torch.stack([st[key].to(torch.float32) for st in states]).mean(0)
            averaged[key] = mean.to(last.dtype).contiguous()
        else:
            averaged[key] = last
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(ckpts[-1], out, ignore=lambda _dir, files: [f for f in files if f in _NOT_AVERAGED])
    save_file(averaged, str(out / "model.safetensors"), metadata={"format": "pt"})
    write_json(record, names, indent=None)
    return out
