"""Subprocess entry point of ``tests/test_train.py``: a real ``pretrain`` / ``finetune`` run plus probes.

    python tests/train_worker.py pretrain|finetune [--record FILE] [--digest_dir DIR]
        [--saved_marker FILE] [--slow_after_save SECONDS] -- SCRIPT ARGS...

The script arguments go unchanged to ``spatialvla.train.pretrain`` / ``finetune`` (their ``build``), so
the run is exactly what the command line would do; the worker only adds callbacks:

- ``--record FILE``: one JSON line per optimizer step, ``{"step": global_step, "index": [...]}``, the
  sample positions of that step (collator ``keep_index`` + trainer ``record_sample_index``); with
  several processes each rank writes ``FILE.rankR``.
- ``--saved_marker FILE``: written (with the step) after each checkpoint is complete.
- ``--slow_after_save S``: sleep S seconds after every step once a checkpoint exists (gives the test
  time to SIGKILL the process mid-run).
- ``--digest_dir DIR``: after training each rank writes ``DIR/rankR.json`` with the SHA-256 of its
  parameters (names, shapes, float32 bytes) and its ``global_step``.
Also writes ``log_history.json`` (the Trainer's logs) and ``parameters.json`` into the output dir.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import torch
from transformers import HfArgumentParser, TrainerCallback, TrainingArguments


class ProbeCallback(TrainerCallback):
    def __init__(self, trainer, record: str | None, marker: str | None, slow: float) -> None:
        self.trainer, self.marker, self.slow = trainer, marker, slow
        self.record = None
        if record:
            rank, world = trainer.args.process_index, trainer.args.world_size
            self.record = Path(f"{record}.rank{rank}" if world > 1 else record)
        self.written = 0
        self.saved = False

    def on_step_end(self, args, state, control, **kwargs):
        if self.record is not None:
            seen = self.trainer.seen_sample_index
            with self.record.open("a") as f:
                f.write(json.dumps({"step": state.global_step, "index": seen[self.written :]}) + "\n")
                f.flush()
            self.written = len(seen)
        if self.saved and self.slow > 0:
            time.sleep(self.slow)

    def on_save(self, args, state, control, **kwargs):
        self.saved = True
        if self.marker and state.is_world_process_zero:
            Path(self.marker).write_text(json.dumps({"step": state.global_step}))


def parameter_digest(model) -> str:
    h = hashlib.sha256()
    for name, p in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(p.shape)).encode())
        h.update(p.detach().to(torch.float32).contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


def main(argv: list[str]) -> int:
    if "--" in argv:
        cut = argv.index("--")
        own, script = argv[:cut], argv[cut + 1 :]
    else:
        own, script = argv, []
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["pretrain", "finetune"])
    ap.add_argument("--record", default=None)
    ap.add_argument("--saved_marker", default=None)
    ap.add_argument("--slow_after_save", type=float, default=0.0)
    ap.add_argument("--digest_dir", default=None)
    opts = ap.parse_args(own)

    from spatialvla.train.arguments import DataArguments, ModelArguments
    from spatialvla.train.checkpoints import resolve_resume
    from spatialvla.train.trainer import end_processes

    if opts.mode == "pretrain":
        from spatialvla.train import pretrain as script_mod

        parser = HfArgumentParser((ModelArguments, DataArguments, TrainingArguments))
    else:
        from spatialvla.train import finetune as script_mod

        parser = HfArgumentParser((script_mod.FinetuneArguments, DataArguments, TrainingArguments))
    first, data_args, training_args = parser.parse_args_into_dataclasses(args=script)
    trainer, processor = script_mod.build(first, data_args, training_args)
    trainer.record_sample_index = opts.record is not None
    trainer.add_callback(ProbeCallback(trainer, opts.record, opts.saved_marker, opts.slow_after_save))

    out = Path(training_args.output_dir)
    from spatialvla.train.finetune import count_parameters

    params = count_parameters(trainer.model)
    params["trainable_names"] = sorted(n for n, p in trainer.model.named_parameters() if p.requires_grad)
    trainer.train(resume_from_checkpoint=resolve_resume(training_args))
    trainer.save_model(str(out))
    rank = trainer.args.process_index
    if trainer.is_world_process_zero():
        (out / "log_history.json").write_text(json.dumps(trainer.state.log_history))
        (out / "parameters.json").write_text(json.dumps(params))
    if opts.digest_dir:
        Path(opts.digest_dir).mkdir(parents=True, exist_ok=True)
        model = trainer.accelerator.unwrap_model(trainer.model)
        digest = {"sha256": parameter_digest(model), "global_step": trainer.state.global_step, "rank": rank}
        (Path(opts.digest_dir) / f"rank{rank}.json").write_text(json.dumps(digest))
    end_processes(trainer)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
