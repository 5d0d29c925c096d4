"""Interleaved A/B of this package against the authors' SpatialVLA implementation on the same checkpoint.

Each side runs in its own process with its own Python (ours: this interpreter; the authors': a venv with
their pinned ``transformers==4.47.0``, which is not a dependency of this package) and loads the same
random-weight checkpoint in the released layout. Both get the same inputs; the driver asks them in turn,
alternating the order every round (``A B``, ``B A``, ...), so a busy, shared CPU slows both alike, and
prints the ratios ours / authors per record, from the minimum and the median over the rounds and per round.

What is timed (one call, fp32, ``--threads`` torch intra-op threads on both sides):

* ``chunk_s``: one action chunk end to end: ours ``predict_action`` (12 constrained tokens: static cache,
  slot head), theirs ``generate(max_new_tokens=12, do_sample=False)`` (what their ``predict_action`` runs);
* ``prefill_s``: from the call to the start of the second decoder call (vision tower, depth, Ego3D,
  embeddings, decoder over the prompt, first output head): the time to the first token;
* ``step_s``: each later token (mean).

Cases (``--cases``): ``mid`` (``bench_inference.mid_config``: SigLIP 6 layers x 384, Gemma2 6 layers x 512,
the released 265,347-token vocabulary, the tiny two-head ZoeDepth; depth from ZoeDepth on both sides) and ``mid_sensor`` (ours with a
sensor depth map and no depth model run; theirs on its only path, ZoeDepth, since their code takes no
depth input). The ``mid`` record also says whether ours, unconstrained, picks the authors' greedy tokens.

Usage::

    python bench/ab_authors.py --authors-root /tmp/authors --authors-python /tmp/authors-venv/bin/python \\
        [--checkpoint DIR] [--workdir /tmp/spatialvla_ab] [--cases mid,mid_sensor] [--batches 1,4] \\
        [--threads 1,2] [--rounds 5] [--json]

``--authors-root``: a checkout of github.com/SpatialVLA/SpatialVLA (its ``model/`` package is imported);
without ``--checkpoint`` a mid checkpoint is written into ``--workdir`` (our ``save_pretrained``, in the
released names). Their ``modeling_spatialvla``
imports ``torchvision.transforms.functional`` for ``normalize`` only; where the venv has no working
torchvision the worker provides that one function with torchvision's arithmetic (``(x - mean) / std`` per
channel, on a copy). Prints one JSON object: ``records`` (one per threads x case x batch) and
``summary`` (the worst ratios).

The worker half of this file (``--worker``) imports only the standard library and torch, so it runs
under the authors' environment too.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

CASES = ("mid", "mid_sensor")
N_NEW = 12


# ----------------------------------------------------------------------------------------------------
# worker (runs under either side's Python: standard library + torch only at module level)
# ----------------------------------------------------------------------------------------------------
def _install_torchvision_normalize() -> None:
    """``torchvision.transforms.functional.normalize`` for a venv without a working torchvision (the only
    torchvision function the authors' modeling uses): torchvision's tensor arithmetic, on a copy."""
    try:
        import torchvision.transforms.functional  # noqa: F401

        return
    except Exception:  # missing, or built against another torch
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
    import types

    def normalize(tensor, mean, std, inplace=False):
        out = tensor if inplace else tensor.clone()
        mean_t = torch.as_tensor(mean, dtype=out.dtype, device=out.device).view(-1, 1, 1)
        std_t = torch.as_tensor(std, dtype=out.dtype, device=out.device).view(-1, 1, 1)
        return out.sub_(mean_t).div_(std_t)

    tv, tr, fn = (
        types.ModuleType(n)
        for n in ("torchvision", "torchvision.transforms", "torchvision.transforms.functional")
    )
    fn.normalize, tr.functional, tv.transforms = normalize, fn, tr
    sys.modules.update(
        {"torchvision": tv, "torchvision.transforms": tr, "torchvision.transforms.functional": fn}
    )


class _Side:
    """One side's model and its chunk call, with the decoder-call times of the last call."""

    def __init__(self, side: str, checkpoint: str, authors_root: str | None):
        self.side, self.starts = side, []
        if side == "authors":
            import transformers  # noqa: F401  (before the torchvision stand-in: the library probes the real one)
            import transformers.models.zoedepth.modeling_zoedepth  # noqa: F401

            _install_torchvision_normalize()
            sys.path.insert(0, str(authors_root))
            from model import SpatialVLAForConditionalGeneration

            self.model = SpatialVLAForConditionalGeneration.from_pretrained(
                checkpoint, torch_dtype=torch.float32
            )
            self.model.generation_config.eos_token_id = None  # always 12 new tokens
            decoder = self.model.language_model.model
        else:
            from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

            self.model = SpatialVLAForConditionalGeneration.from_pretrained(checkpoint, dtype=torch.float32)
            decoder = self.model.model.language_model
        self.model.eval()
        decoder.register_forward_pre_hook(lambda *a, **k: self.starts.append(time.perf_counter()))

    @torch.no_grad()
    def chunk(self, inputs: dict, sensor_depth: bool, unconstrained: bool = False) -> torch.Tensor:
        """The new token ids ``(B, 12)`` of one action chunk."""
        base = {k: inputs[k] for k in ("input_ids", "attention_mask", "pixel_values", "intrinsic")}
        if self.side == "authors":
            out = self.model.generate(**base, max_new_tokens=N_NEW, do_sample=False)
            return out[:, base["input_ids"].shape[1] :]
        if sensor_depth:
            base["depth"] = inputs["depth"]
        kwargs = {"unconstrained": True, "max_new_tokens": N_NEW} if unconstrained else {}
        return self.model.predict_action(**base, **kwargs).action_token_ids

    def timed(self, inputs: dict, sensor_depth: bool) -> dict:
        self.starts = []
        t0 = time.perf_counter()
        tokens = self.chunk(inputs, sensor_depth)
        t_end = time.perf_counter()
        return {
            "chunk_s": t_end - t0,
            "prefill_s": self.starts[1] - t0,
            "step_s": (t_end - self.starts[1]) / max(len(self.starts) - 1, 1),
            "tokens": tokens.tolist(),
        }


def worker_main(args) -> None:
    """Answer one JSON request per stdin line with one JSON line on stdout (``{"ready": ...}`` first)."""
    side = _Side(args.worker, args.checkpoint, args.authors_root)
    reply = sys.stdout
    sys.stdout = sys.stderr  # library chatter never mixes into the replies
    reply.write(json.dumps({"ready": args.worker, "torch": torch.__version__}) + "\n")
    reply.flush()
    inputs_cache: dict[str, dict] = {}
    for line in sys.stdin:
        req = json.loads(line)
        torch.set_num_threads(int(req["threads"]))
        if req["inputs"] not in inputs_cache:
            inputs_cache[req["inputs"]] = torch.load(req["inputs"], weights_only=True)
        inputs = inputs_cache[req["inputs"]]
        if req.get("unconstrained"):
            out = {"tokens": side.chunk(inputs, False, unconstrained=True).tolist()}
        else:
            out = side.timed(inputs, bool(req["sensor_depth"]))
        reply.write(json.dumps(out) + "\n")
        reply.flush()


# ----------------------------------------------------------------------------------------------------
# driver (ours: imports the package)
# ----------------------------------------------------------------------------------------------------
def write_mid_checkpoint(folder: Path) -> Path:
    """A random-weight mid checkpoint in the released layout (seed 0, output head widened to N(0, 0.5)
    so greedy choices vary), written by our ``save_pretrained`` in the released names both sides load."""
    from spatialvla.bench.bench_inference import mid_config
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    if (folder / "model.safetensors").is_file():
        return folder
    torch.manual_seed(0)
    model = SpatialVLAForConditionalGeneration(mid_config()).eval()
    with torch.no_grad():
        model.lm_head.weight.normal_(0.0, 0.5)
    model.save_pretrained(folder)  # the released names, SigLIP under vision_tower.vision_model.*
    return folder


def write_inputs(config, batch: int, path: Path, seed: int = 0) -> Path:
    """The benchmark prompts (``bench_inference.make_inputs``: 256 ``<image>`` + ``<bos>`` + 12 words +
    ``"\\n"``), images, intrinsics and a sensor depth map, saved for both sides."""
    from spatialvla.bench.bench_inference import make_inputs

    torch.save(make_inputs(config, batch, True, "cpu", seed=seed), path)
    return path


class _Worker:
    def __init__(self, python: str, side: str, checkpoint: Path, authors_root: str | None, log: Path):
        cmd = [python, os.path.abspath(__file__), "--worker", side, "--checkpoint", str(checkpoint)]
        if authors_root:
            cmd += ["--authors-root", str(authors_root)]
        env = dict(os.environ, TOKENIZERS_PARALLELISM="false", HF_HUB_OFFLINE="1")
        self.log = open(log, "w")
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, text=True, env=env
        )
        ready = self.proc.stdout.readline()
        if not ready:
            raise RuntimeError(f"the {side} worker exited before it was ready; see {log}")

    def ask(self, **request) -> dict:
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"a worker exited; see {self.log.name}")
        return json.loads(line)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)
        self.log.close()


def _ratios(ours: list[float], theirs: list[float]) -> dict:
    return {
        "ours_min_s": round(min(ours), 4),
        "ours_median_s": round(statistics.median(ours), 4),
        "authors_min_s": round(min(theirs), 4),
        "authors_median_s": round(statistics.median(theirs), 4),
        "ratio_min": round(min(ours) / min(theirs), 3),
        "ratio_median": round(statistics.median(ours) / statistics.median(theirs), 3),
        "ratio_per_round": [round(a / b, 3) for a, b in zip(ours, theirs)],
    }


def ab_record(workers: dict, case: str, batch: int, threads: int, inputs: Path, rounds: int) -> dict:
    """One interleaved A/B record (a warm-up call each, then ``rounds`` rounds in alternating order)."""
    request = {"inputs": str(inputs), "threads": threads, "sensor_depth": case == "mid_sensor"}
    order = ["ours", "authors"]
    warm = {side: workers[side].ask(**request) for side in order}
    runs: dict[str, list[dict]] = {side: [] for side in order}
    for r in range(rounds):
        for side in order if r % 2 == 0 else order[::-1]:
            runs[side].append(workers[side].ask(**request))
    rec = {"case": case, "batch": batch, "threads": threads, "rounds": rounds, "dtype": "float32"}
    for key in ("chunk_s", "prefill_s", "step_s"):
        rec[key.removesuffix("_s")] = _ratios(
            [m[key] for m in runs["ours"]], [m[key] for m in runs["authors"]]
        )
    rec["ours_tokens_stable"] = all(m["tokens"] == warm["ours"]["tokens"] for m in runs["ours"])
    if case == "mid":
        free = workers["ours"].ask(**request, unconstrained=True)["tokens"]
        rec["unconstrained_tokens_equal_authors"] = free == warm["authors"]["tokens"]
    return rec


def _csv(text: str) -> list[str]:
    return [t for t in str(text).split(",") if t]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--authors-root", default=None, help="checkout of SpatialVLA/SpatialVLA (has model/)")
    parser.add_argument("--authors-python", default=None, help="python of a venv with transformers==4.47.0")
    parser.add_argument(
        "--checkpoint", default=None, help="released-layout checkpoint folder (default: write one)"
    )
    parser.add_argument("--workdir", default="/tmp/spatialvla_ab")
    parser.add_argument("--cases", default="mid,mid_sensor")
    parser.add_argument("--batches", default="1,4")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="compact JSON")
    parser.add_argument("--worker", choices=("ours", "authors"), default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is None:
        if not args.authors_root or not args.authors_python:
            parser.error("--authors-root and --authors-python are required")
        if not (Path(args.authors_root) / "model" / "modeling_spatialvla.py").is_file():
            parser.error(f"--authors-root {args.authors_root}: no model/modeling_spatialvla.py there")
        args.cases = _csv(args.cases)
        bad = sorted(set(args.cases) - set(CASES))
        if bad:
            parser.error(f"--cases: unknown {bad}; choose from {list(CASES)}")
        args.batches = [int(b) for b in _csv(args.batches)]
        args.threads = [int(t) for t in _csv(args.threads)]
        if args.rounds < 1:
            parser.error("--rounds must be >= 1")
    return args


def _summary(records: list[dict]) -> dict:
    """The worst (largest) ratio of each kind over the records."""
    out = {}
    for key in ("chunk", "prefill"):
        for stat in ("ratio_min", "ratio_median"):
            out[f"{key}_{stat}_max"] = max(r[key][stat] for r in records)
    return out


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.worker:
        worker_main(args)
        return {}
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    checkpoint = Path(args.checkpoint) if args.checkpoint else write_mid_checkpoint(work / "mid_checkpoint")
    from spatialvla.bench.bench_inference import mid_config

    config = mid_config()
    inputs = {b: write_inputs(config, b, work / f"inputs_b{b}.pt") for b in args.batches}
    workers = {
        "ours": _Worker(sys.executable, "ours", checkpoint, None, work / "ours.log"),
        "authors": _Worker(
            args.authors_python, "authors", checkpoint, args.authors_root, work / "authors.log"
        ),
    }
    records = []
    try:
        for threads in args.threads:
            for case in args.cases:
                for batch in args.batches:
                    rec = ab_record(workers, case, batch, threads, inputs[batch], args.rounds)
                    records.append(rec)
                    print(json.dumps(rec), file=sys.stderr, flush=True)
    finally:
        for w in workers.values():
            w.close()
    result = {"checkpoint": str(checkpoint), "records": records, "summary": _summary(records)}
    print(json.dumps(result, indent=None if args.json else 2))
    return result


if __name__ == "__main__":
    main()
