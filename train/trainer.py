"""``SpatialVLATrainer``: the HF ``Trainer`` plus action-token metrics accumulated on the device.

Accuracy and L1 are summed into device tensors every step and read back (one host sync, reduced across
processes) only when the Trainer logs, so the training loop never waits on ``.item()``.

A NaN or inf training loss stops the run (``NonFiniteLossError`` naming the step and the last checkpoint)
before the optimizer applies that step, so the weights and every saved checkpoint stay good. (The HF
Trainer's own ``logging_nan_inf_filter`` would silently replace the loss in the logs and train on.)

A resumed run retraces the uninterrupted one bit for bit, augmentation included: ``DatasetEpochCallback``
sets the training dataset's augmentation epoch at every epoch start. (On resume in one process the
Trainer iterates a batch-skipping dataloader whose ``set_epoch`` reaches the sampler but not the dataset,
so without it the rest of the interrupted epoch would be augmented with epoch 0's draws.)

``make_trainer`` builds it the way every training script does (our collator, the processor saved into
every checkpoint) and ``train_and_save`` runs it, resuming per ``--resume_from_checkpoint``
(``train/checkpoints.py``), and writes the final model + processor folder.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from transformers import PreTrainedModel, Trainer, TrainerCallback, TrainingArguments
from transformers.trainer_utils import get_last_checkpoint

from ..conventions import IGNORE_INDEX
from .arguments import finalize_training_args
from .checkpoints import resolve_resume
from .collator import SpatialVLACollator

__all__ = [
    "DatasetEpochCallback",
    "NonFiniteLossError",
    "RunArgumentsCallback",
    "SpatialVLATrainer",
    "action_token_metrics",
    "check_epoch_reaches_workers",
    "end_processes",
    "make_trainer",
    "train_and_save",
]


class NonFiniteLossError(FloatingPointError):
    """The training loss was NaN or inf: training stopped before that optimizer step."""


def action_token_metrics(logits_sup: torch.Tensor, labels: torch.Tensor, processor) -> torch.Tensor:
    """Sums for the action-token metrics of one batch, on the logits' device.

    Args:
        logits_sup: (N, V) logits at the supervised positions (batch-major, as the model returns them
            with ``labels``), i.e. rows predicting ``labels[:, 1:][labels[:, 1:] != -100]``.
        labels: (B, L) int64 with -100 off the supervised positions.
        processor: the ``SpatialVLAProcessor``: its ``action_token_layout`` (which ids each target's slot
            may emit, tokens per step k), ``action_tokenizer`` (torch ``decode``) and
            ``action_token_begin_idx``.

    Returns:
        (4,) float32 ``[correct_tokens, action_tokens, l1_sum, l1_count]``: greedy prediction within each
        target's slot (as constrained decoding picks it: first maximum among the slot's ids), and the L1
        distance in normalised action space between the decoded predicted and target steps (all 7 dims).
    """
    layout = processor.action_token_layout
    targets = labels[:, 1:][labels[:, 1:] != IGNORE_INDEX].to(logits_sup.device)
    lo, hi = layout.target_bounds(targets)  # (N,) slot range of every target, -1 off the action tokens
    is_action = lo >= 0
    span_lo, span_hi = layout.id_span
    cols = torch.arange(span_lo, span_hi, device=targets.device)
    in_slot = (cols >= lo[is_action, None]) & (cols < hi[is_action, None])
    action_logits = logits_sup[is_action, span_lo:span_hi].float()
    pred = action_logits.masked_fill(~in_slot, float("-inf")).argmax(dim=-1) + span_lo
    target = targets[is_action]
    n_tok, per_step = target.numel(), layout.tokens_per_step
    sums = torch.zeros(4, device=logits_sup.device)
    sums[0], sums[1] = (pred == target).sum().float(), float(n_tok)
    if n_tok and n_tok % per_step == 0:
        begin = processor.action_token_begin_idx
        decode = processor.action_tokenizer.decode
        diff = (decode((pred - begin).view(-1, per_step)) - decode((target - begin).view(-1, per_step))).abs()
        sums[2], sums[3] = diff.sum(), float(diff.numel())
    return sums


class DatasetEpochCallback(TrainerCallback):
    """Sets ``dataset.set_epoch(e)`` at the start of every epoch ``e``, a resumed partial epoch included.

    ``e`` is the Trainer's epoch index, ``floor(state.epoch)``: exact at an epoch start (the previous
    epoch ends at ``e - 1 + steps / steps``) and inside a resumed epoch (the checkpoint's fractional
    epoch). Datasets without ``set_epoch`` (the mixture: its sampler carries the epoch) are left alone.
    """

    def __init__(self, dataset) -> None:
        self.dataset = dataset

    def on_epoch_begin(self, args, state, control, **kwargs):
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(math.floor(state.epoch or 0))


def check_epoch_reaches_workers(dataset, args) -> None:
    """Refuse persistent DataLoader workers for an augmenting frame dataset.

    Its augmentation is seeded by ``(seed, epoch, frame)``, and persistent workers keep the dataset copy
    they forked at epoch 0, so every epoch would repeat epoch 0's draws without a word. (A mixture is
    fine: its epoch lives in the sampler, in the main process.)
    """
    augmenting = hasattr(dataset, "set_epoch") and getattr(dataset, "train", False)
    if augmenting and args.dataloader_persistent_workers and args.dataloader_num_workers > 0:
        raise ValueError(
            "--dataloader_persistent_workers True with an augmenting dataset: persistent workers keep "
            "epoch 0's copy of the dataset, so every epoch would repeat epoch 0's augmentation draws. "
            "Drop --dataloader_persistent_workers, or train with --augment False"
        )


class SpatialVLATrainer(Trainer):
    """Trainer that reports ``action_accuracy`` and ``action_l1`` (train and eval).

    ``processing_class`` must be a ``SpatialVLAProcessor`` (it holds the grid tokenizer). A collator key
    ``sample_index`` is removed before the forward pass (``record_sample_index`` keeps the list seen,
    in order, for data-order checks).
    """

    def __init__(
        self, *args, record_sample_index: bool = False, stop_on_nonfinite_loss: bool = True, **kwargs
    ) -> None:
        super().__init__(*args, **kwargs)
        self.stop_on_nonfinite_loss = stop_on_nonfinite_loss
        self.record_sample_index = record_sample_index
        self.seen_sample_index: list[int] = []
        self._metric_sums = {"train": None, "eval": None}
        if self.train_dataset is not None:
            check_epoch_reaches_workers(self.train_dataset, self.args)
            self.add_callback(DatasetEpochCallback(self.train_dataset))

    def _get_train_sampler(self, train_dataset=None):
        """A ``MixtureDataset`` is read in stream order: epoch ``e`` yields positions ``e*len .. (e+1)*len``.

        Mixture positions are already i.i.d. weighted draws, so no shuffle is needed, and offsetting by the
        epoch gives every epoch fresh draws and fresh augmentation (the Trainer's ``RandomSampler`` would
        replay positions ``0..len`` every epoch). The sampler's resumable state is *not* used: on resume the
        Trainer skips the already-trained batches of the epoch itself (``set_epoch`` restarts the
        sampler at the epoch start), and under DDP accelerate shards the batches across ranks.
        """
        from .data import MixtureDataset, MixtureSampler

        dataset = self.train_dataset if train_dataset is None else train_dataset
        if isinstance(dataset, MixtureDataset):
            return MixtureSampler(dataset, rank=0, world_size=1)
        return super()._get_train_sampler(dataset)

    def _load_from_checkpoint(self, resume_from_checkpoint: str, model=None) -> None:
        """Resume the weights of a full checkpoint through ``from_pretrained``, every tensor checked.

        A checkpoint folder carries the released weight names (docs/DESIGN.md section 8), which
        ``from_pretrained`` renames to the module tree; the Trainer's own resume reads the file with a
        plain non-strict ``load_state_dict``, which would load none of them and train on from the new
        run's initial weights without an error. A LoRA checkpoint (adapter files only) resumes as the
        Trainer does."""
        target = self.model if model is None else model
        folder = Path(resume_from_checkpoint)
        full = (folder / "model.safetensors").is_file() or (folder / "model.safetensors.index.json").is_file()
        if not full or not isinstance(target, PreTrainedModel):
            return super()._load_from_checkpoint(resume_from_checkpoint, model)
        dtype = next(target.parameters()).dtype
        saved = type(target).from_pretrained(folder, config=target.config, dtype=dtype)
        target.load_state_dict(saved.state_dict(), strict=True)  # a missing or extra tensor raises

    def training_step(self, model, inputs, num_items_in_batch=None):
        """``Trainer.training_step``, then stop on a NaN / inf loss (before the optimizer step)."""
        loss = super().training_step(model, inputs, num_items_in_batch)
        if self.stop_on_nonfinite_loss and not bool(torch.isfinite(loss.detach()).all()):
            out = Path(self.args.output_dir) if self.args.output_dir else None
            last = get_last_checkpoint(str(out)) if out is not None and out.is_dir() else None
            raise NonFiniteLossError(
                f"training loss is {float(loss.detach().float().sum())} at step {self.state.global_step + 1} "
                f"(epoch {self.state.epoch or 0:.2f}): training stopped before that optimizer step; last good "
                f"checkpoint: {last or 'none saved yet'}. Check the data and statistics for NaN "
                "(spatialvla-stats refuses them), lower the learning rate, or use bf16 instead of fp16"
            )
        return loss

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        sample_index = inputs.pop("sample_index", None)
        if self.record_sample_index and sample_index is not None and model.training:
            self.seen_sample_index.extend(sample_index.tolist())
        loss, outputs = super().compute_loss(
            model, inputs, return_outputs=True, num_items_in_batch=num_items_in_batch
        )
        labels = inputs.get("labels")
        if labels is not None and outputs.get("logits") is not None:
            with torch.no_grad():
                sums = action_token_metrics(outputs["logits"].detach(), labels, self.processing_class)
            phase = "train" if model.training else "eval"
            acc = self._metric_sums[phase]
            self._metric_sums[phase] = sums if acc is None else acc + sums
        return (loss, outputs) if return_outputs else loss

    def log(self, logs: dict[str, float], start_time: float | None = None) -> None:
        phase = "eval" if any(k.startswith("eval_") for k in logs) else "train"
        sums = self._metric_sums[phase]
        if sums is not None and ("loss" in logs or phase == "eval"):
            total = self.accelerator.reduce(sums, reduction="sum").tolist()
            prefix = "eval_" if phase == "eval" else ""
            if total[1] > 0:
                logs[f"{prefix}action_accuracy"] = total[0] / total[1]
            if total[3] > 0:
                logs[f"{prefix}action_l1"] = total[2] / total[3]
            self._metric_sums[phase] = None
        super().log(logs, start_time)


class RunArgumentsCallback(TrainerCallback):
    """Resuming restores the checkpoint's logging / eval / save intervals into the Trainer's state; this
    re-applies the command line's, so a resumed run logs and saves as it is told."""

    def on_train_begin(self, args, state, control, **kwargs):
        state.compute_steps(args, state.max_steps)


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
