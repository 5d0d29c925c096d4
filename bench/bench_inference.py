"""Inference benchmark: the fast constrained decoder (``predict_action``) vs the plain HF ``generate`` path.

For every config x dtype x depth source x batch it runs both paths on the same random prompts (256 image
tokens + ``<bos>`` + 12 words + ``"\\n"``); a config with a ZoeDepth model is measured twice, with the depth
from its ZoeDepth (``depth_source="zoedepth"``) and with a sensor depth map, the depth model not run
(``"sensor"``, what a deployment with a depth camera runs):

* ``path="fast"``: ``model.predict_action(**inputs)``: prefill once into a static KV cache, then ``T*k``
  greedy steps whose logits cover only the current slot's rows of the output head;
* ``path="generate"``: ``model.generate(**inputs, max_new_tokens=T*k, do_sample=False,
  logits_processor=[ActionSlotLogitsProcessor(...)])``: dynamic cache, full-vocabulary head every step,
  the same slot constraint as a logits processor (what a plain HF user gets; the tokens reference);

and prints, with ``--json``, one JSON list of records: ``config``, ``batch``, ``dtype``, ``path``,
``depth_source``, ``p50_ms`` / ``p99_ms`` (one chunk, end to end), ``chunks_per_s``, ``actions_per_s``,
``prefill_ms`` (time to the first token: depth, vision, embeddings, decoder over the prompt, first head),
``decode_step_ms`` (each later token), ``head_ms`` (the output-head work of one step measured alone on the
real hidden shape: full ``lm_head`` + softcap for ``generate``, the slot rows for ``fast``), ``head_share``
(= head_ms / decode_step_ms), ``decode_bytes`` / ``hbm_bound_ms`` (bytes read per decode step: decoder
weights + head rows + KV cache, and that divided by ``--hbm-gbps`` when given or known for the GPU),
``peak_rss_mb`` (process high-water mark during the record, CPU), ``tokens_identical`` (fast tokens ==
generate tokens), ``speedup_vs_generate`` and ``prefill_vs_generate`` (fast records). Fast records on the
CPU also get ``stages_ms`` (:func:`stage_seconds`; ``--no-stages`` skips them): ``processor``, ``depth``
(ZoeDepth, None with a sensor map), ``vision`` (SigLIP + Ego3D + projector), ``prefill``,
``decode_step`` and ``decode_to_actions`` (ids -> un-normalised actions). ``--compile`` adds
``path="fast_compiled"`` (the decode step under ``torch.compile``, ``--compile-mode``).

Configs: ``tiny`` (tests' sizes, with its two-head ZoeDepth; ``tiny_sensor_depth`` without it), ``mid``
(:func:`mid_config`: SigLIP 6 layers x 384, Gemma2 6 layers x 512, the released 8194 action tokens and
265,347-token vocabulary, the tiny ZoeDepth, 311M parameters; ``mid_sensor_depth`` without the depth
model; ``bench/ab_authors.py`` runs this size against the authors' code), ``released_width`` (released
hidden sizes and the full 265,347 vocabulary, 2 text + 2 vision layers so it fits a CPU), ``released`` (the
full released 4B layout without ZoeDepth: GPU). The processor of the stage times is built locally
(:func:`make_processor`: ``tiny_tokenizer`` padded to the config's vocabulary; no Hub).

``--quick``: ``tiny`` and ``mid`` at batch 1, float32, 2 timed rounds, 1 call per stage, and OpenMP's idle
threads sleeping (``OMP_WAIT_POLICY=PASSIVE``, set before torch starts when run as a script) so that a
run beside other CPU-bound processes is not stalled by its own spinning threads.

Usage: ``python bench/bench_inference.py --json [--quick] [--configs tiny,mid,released_width]
[--batches 1,8,32] [--dtypes float32,bfloat16] [--repeats 5] [--threads 2] [--device cpu]``;
``--train-memory`` instead prints the training-logits memory comparison (full vs supervised-only logits).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import sys
import time
from collections.abc import Callable
from functools import partial

import numpy as np

if __name__ == "__main__" and "--quick" in sys.argv:
    # before torch starts OpenMP: idle threads sleep instead of spinning, so a quick run on cores that other
    # processes keep busy is not stalled by its own spinning threads (oversubscription)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import torch  # noqa: E402

RELEASED_VOCAB = 265347
SEQ_LEN = 270
N_SUPERVISED = 13
BATCH = 32
CONFIG_NAMES = ("tiny", "tiny_sensor_depth", "mid", "mid_sensor_depth", "released_width", "released")
#: the ``mid`` sizes (bench/ab_authors.py runs the same checkpoint on the authors' code): SigLIP 6 layers x 384,
#: Gemma2 6 layers x 512 (MLPs 4 x hidden), the released 8194 action tokens and 265,347-token vocabulary
MID_SIZES = dict(
    base_vocab_size=RELEASED_VOCAB - 8194, action_slot_sizes=(4096, 4096, 2),
    text_hidden_size=512, text_layers=6, vision_hidden_size=384, vision_layers=6,
)  # fmt: skip
MID_INTERMEDIATE = {"text": 2048, "vision": 1536}
BENCH_STATISTICS = {
    "bench": {
        "action": {
            "q01": [-0.03, -0.04, -0.03, -0.13, -0.13, -0.17, 0.0],
            "q99": [0.03, 0.04, 0.04, 0.13, 0.13, 0.17, 1.0],
            "mask": [True, True, True, True, True, True, False],
        }
    }
}
#: peak HBM bandwidth (GB/s) of known GPUs, for the memory-bound floor of a decode step
HBM_GBPS = {"H100": 3350.0, "H200": 4800.0, "A100": 2039.0}


# ----------------------------------------------------------------------------------------------------
# configs and inputs
# ----------------------------------------------------------------------------------------------------
def build_config(name: str):
    """``(SpatialVLAConfig, sensor_depth)`` of a benchmark config (see the module docstring)."""
    from spatialvla.configuration_spatialvla import SpatialVLAConfig

    if name == "tiny":
        return SpatialVLAConfig.tiny(use_vision_zoe=True), False
    if name == "tiny_sensor_depth":
        return SpatialVLAConfig.tiny(use_vision_zoe=False), True
    if name in ("mid", "mid_sensor_depth"):
        return mid_config(use_vision_zoe=name == "mid"), name == "mid_sensor_depth"
    if name in ("released_width", "released"):
        cfg = SpatialVLAConfig.released_4b(use_vision_zoe=False, vision_zoe_config=None)
        if name == "released_width":
            _truncate_layers(cfg, text_layers=2, vision_layers=2)
        return cfg, True
    raise ValueError(f"unknown config {name!r}; choose from {list(CONFIG_NAMES)}")


def mid_config(use_vision_zoe: bool = True):
    """The ``mid`` config (:data:`MID_SIZES`, 311M parameters with the tiny two-head ZoeDepth)."""
    from spatialvla.configuration_spatialvla import SpatialVLAConfig

    cfg = SpatialVLAConfig.tiny(use_vision_zoe=use_vision_zoe, **MID_SIZES)
    cfg.text_config.intermediate_size = MID_INTERMEDIATE["text"]
    cfg.vision_config.intermediate_size = MID_INTERMEDIATE["vision"]
    return cfg


def _truncate_layers(cfg, text_layers: int, vision_layers: int) -> None:
    """Keep the first layers of the text and vision towers (widths and vocabulary unchanged)."""
    cfg.text_config.num_hidden_layers = text_layers
    cfg.text_config.layer_types = list(cfg.text_config.layer_types[:text_layers])
    cfg.vision_config.num_hidden_layers = vision_layers


def make_model(config, dtype: torch.dtype, device: str):
    """Random-init model in eval mode; the head is widened so greedy choices vary (timing only)."""
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    torch.manual_seed(0)
    with torch.device(device):
        model = SpatialVLAForConditionalGeneration(config)
    with torch.no_grad():
        model.lm_head.weight.normal_(0.0, 0.5)
    return model.to(dtype).eval()


def make_inputs(config, batch: int, sensor_depth: bool, device: str, seed: int = 0) -> dict:
    """Prompts ``(B, 270)``: 256 ``<image>``, ``<bos>``, 12 words, ``"\\n"``; images, intrinsics, depth."""
    g = torch.Generator().manual_seed(seed)
    n_img = (config.vision_config.image_size // config.vision_config.patch_size) ** 2
    words = torch.randint(5, 80, (batch, 12), generator=g)
    ids = torch.cat(
        [
            torch.full((batch, n_img), config.image_token_index),
            torch.full((batch, 1), config.bos_token_id),
            words,
            torch.full((batch, 1), 4),
        ],
        dim=1,
    )
    k = torch.tensor([[200.0, 0.0, 112.0], [0.0, 210.0, 111.0], [0.0, 0.0, 1.0]]).expand(batch, 3, 3)
    inputs = {
        "input_ids": ids,
        "attention_mask": torch.ones_like(ids),
        "pixel_values": torch.rand(batch, 3, 224, 224, generator=g),
        "intrinsic": k.clone(),
    }
    if sensor_depth:
        inputs["depth"] = 0.5 + 2.5 * torch.rand(batch, 1, 224, 224, generator=g)
    return {k: v.to(device) for k, v in inputs.items()}


def _grids_for(config):
    """Gaussian grids (the released bridge Gaussians) with the config's slot sizes: the released 16/32/8 +
    16/16/16 + 2 for 8194 action tokens, the fixture's 4/8/2 + 4/4/4 + 2 for 130."""
    from pathlib import Path

    from spatialvla.train.grids import gaussian_grids

    sizes = tuple(config.get_action_token_layout(fallback="none").slot_sizes)
    gaussians = json.loads(
        (Path(__file__).resolve().parents[1] / "assets/reference/gs_bridge.json").read_text()
    )
    small = {"translation": {"theta_bins": 4, "phi_bins": 8, "r_bins": 2},
             "rotation": {"roll_bins": 4, "pitch_bins": 4, "yaw_bins": 4}, "gripper": 2}  # fmt: skip
    return gaussian_grids(gaussians, num_bins=None if sizes == (4096, 4096, 2) else small)


def make_processor(config):
    """A processor for the config (no Hub): ``tiny_tokenizer`` with the fixture's words, then synthetic
    words up to the config's base vocabulary (``<image>`` = its last id), the grids of :func:`_grids_for`
    and :data:`BENCH_STATISTICS` (key ``"bench"``)."""
    from spatialvla.tiny_tokenizer import DEFAULT_WORDS, build_tiny_processor

    n_fixed = 4 + 1 + 1024 + 128 + 1  # specials, "\n", <loc>, <seg>, <image>
    n_words = config.image_token_index + 1 - n_fixed
    words = list(DEFAULT_WORDS) + [f"w{i}" for i in range(n_words - len(DEFAULT_WORDS))]
    return build_tiny_processor(_grids_for(config), BENCH_STATISTICS, words=words)


def _min_s(fn: Callable[[], object], repeats: int) -> float:
    """Fastest of ``repeats`` calls (after one warm-up), seconds."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


@torch.no_grad()
def stage_seconds(model, processor, inputs: dict, ids: torch.Tensor, repeats: int) -> dict:
    """Seconds of each stage of the fast path, each timed alone (fastest of ``repeats``): ``processor``
    (B 224 x 224 uint8 images + instructions -> tensors, with the sensor depth maps where the case has
    them), ``depth`` (ZoeDepth; None where the case has a sensor depth map), ``vision`` (SigLIP + Ego3D + projector on a
    given depth) and ``decode_to_actions`` (the chunk's ids -> un-normalised actions)."""
    from spatialvla.decoding_spatialvla import decode_with_processor

    batch = ids.shape[0]
    images = [
        (255 * inputs["pixel_values"][i].permute(1, 2, 0)).to(torch.uint8).numpy() for i in range(batch)
    ]
    call = {"images": images, "text": ["pick up the cube"] * batch, "intrinsic": inputs["intrinsic"].numpy()}
    if "depth" in inputs:
        call["depth"] = [inputs["depth"][i, 0].numpy() for i in range(batch)]
    depth = inputs.get("depth")
    out = {"processor": _min_s(lambda: processor(**call), repeats), "depth": None}
    if depth is None:  # the case's depth comes from the model's ZoeDepth
        out["depth"] = _min_s(lambda: model.estimate_depth(inputs["pixel_values"]), repeats)
        depth = model.estimate_depth(inputs["pixel_values"])
    enc = model.model.encode_images
    out["vision"] = _min_s(lambda: enc(inputs["pixel_values"], inputs["intrinsic"], depth), repeats)
    keys = ["bench"] * batch
    out["decode_to_actions"] = _min_s(lambda: decode_with_processor(processor, ids, keys), repeats)
    return out


# ----------------------------------------------------------------------------------------------------
# the two paths
# ----------------------------------------------------------------------------------------------------
def run_fast(model, inputs: dict) -> torch.Tensor:
    return model.predict_action(**inputs).action_token_ids


def run_generate(model, inputs: dict) -> torch.Tensor:
    from transformers import LogitsProcessorList

    from spatialvla.modeling_spatialvla import ActionSlotLogitsProcessor

    layout = model.action_token_layout
    prompt_len = inputs["input_ids"].shape[1]
    n_new = layout.tokens_per_step * model.config.action_chunk_size
    out = model.generate(
        **inputs,
        max_new_tokens=n_new,
        do_sample=False,
        logits_processor=LogitsProcessorList([ActionSlotLogitsProcessor(layout, prompt_len)]),
    )
    return out[:, prompt_len:]


def run_fast_compiled(model, inputs: dict, mode: str | None = None) -> torch.Tensor:
    """The fast path with its decode step under ``torch.compile`` (``mode``, e.g. ``"reduce-overhead"``:
    CUDA graphs on a GPU)."""
    return model.predict_action(**inputs, compile={"mode": mode} if mode else True).action_token_ids


PATHS: dict[str, Callable] = {"fast": run_fast, "generate": run_generate, "fast_compiled": run_fast_compiled}


# ----------------------------------------------------------------------------------------------------
# measurements
# ----------------------------------------------------------------------------------------------------
def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


class PhaseTimer:
    """Start times of the Gemma2 decoder calls (forward pre-hook): the first call is the prefill, the
    second starts when the first token has been chosen, each later one is a decode step. On CUDA the hook
    synchronises, so it is attached only for a separate run there."""

    def __init__(self, model, device: str):
        self.model, self.device, self.starts = model, device, []

    def _mark(self, module, args, kwargs):
        _sync(self.device)
        self.starts.append(time.perf_counter())

    def run(self, fn: Callable[[], torch.Tensor]) -> tuple[float, float, float, torch.Tensor]:
        """``(total_s, prefill_s, decode_step_s, output)`` of one call."""
        self.starts = []
        handle = self.model.model.language_model.register_forward_pre_hook(self._mark, with_kwargs=True)
        try:
            _sync(self.device)
            t0 = time.perf_counter()
            out = fn()
            _sync(self.device)
            t_end = time.perf_counter()
        finally:
            handle.remove()
        n_steps = max(len(self.starts) - 1, 1)
        return t_end - t0, self.starts[1] - t0, (t_end - self.starts[1]) / n_steps, out


def measure_interleaved(model, fns: dict[str, Callable[[], torch.Tensor]], args) -> dict[str, dict]:
    """Warm-up every path once, then timed rounds that run every path once each, alternating the order
    (so a shared, busy CPU slows all paths alike): ``repeats`` rounds (fewer when calls are slow: about
    ``--max-record-s`` per path, at least 2). Per path: call times, median prefill and decode-step times
    and the last output."""
    timer = PhaseTimer(model, args.device)
    t_first = max(timer.run(fn)[0] for fn in fns.values())  # warm-up
    repeats = int(np.clip(args.max_record_s // max(t_first, 1e-9), 2, args.repeats))
    res = {name: {"times": [], "prefill": [], "step": [], "out": None} for name in fns}
    names = list(fns)
    for r in range(repeats):
        for name in names if r % 2 == 0 else names[::-1]:
            if args.device == "cpu":  # the phase hook costs nothing here
                total, pre, step, out = timer.run(fns[name])
                res[name]["prefill"].append(pre)
                res[name]["step"].append(step)
            else:
                _sync(args.device)
                t0 = time.perf_counter()
                out = fns[name]()
                _sync(args.device)
                total = time.perf_counter() - t0
            res[name]["times"].append(total)
            res[name]["out"] = out
    for name, fn in fns.items():
        if not res[name]["prefill"]:  # CUDA: one separate run with the synchronising hook
            _, pre, step, _ = timer.run(fn)
            res[name]["prefill"], res[name]["step"] = [pre], [step]
        res[name]["prefill"] = float(np.median(res[name]["prefill"]))
        res[name]["step"] = float(np.median(res[name]["step"]))
    return res


@torch.no_grad()
def head_seconds(model, batch: int, path: str, repeats: int, device: str) -> float:
    """Seconds of the output-head work of one decode step, alone, on a ``(B, hidden)`` input: the full
    ``lm_head`` + softcap + fp32 copy (``generate``) or the slot rows of every slot in turn (``fast``)."""
    from spatialvla.modeling_spatialvla import SlotHead

    weight = model.lm_head.weight
    hidden = torch.randn(batch, weight.shape[1], device=weight.device).to(weight.dtype)
    layout = model.action_token_layout
    if path == "fast":
        head = SlotHead(model.lm_head, layout, model.config.text_config.final_logit_softcapping)

        def step(j):
            return head(hidden, j)

    else:

        def step(j):
            return model.lm_logits(hidden[:, None]).float().argmax(-1)

    k = layout.tokens_per_step
    for j in range(k):
        step(j)
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        for j in range(k):
            step(j)
    _sync(device)
    return (time.perf_counter() - t0) / (repeats * k)


def decode_bytes(model, batch: int, seq_len: int, path: str) -> int:
    """Bytes read per decode step: every decoder-layer weight + the final norm, the head rows the path
    reads (all V rows for ``generate``, the mean slot size for ``fast``), and the KV cache of ``seq_len``
    tokens."""
    lm = model.model.language_model
    layer_bytes = sum(p.numel() * p.element_size() for p in lm.layers.parameters())
    layer_bytes += sum(p.numel() * p.element_size() for p in lm.norm.parameters())
    weight = model.lm_head.weight
    row_bytes = weight.shape[1] * weight.element_size()
    sizes = model.action_token_layout.slot_sizes
    head_rows = weight.shape[0] if path == "generate" else sum(sizes) / len(sizes)
    tc = model.config.text_config
    kv = (
        2
        * tc.num_hidden_layers
        * batch
        * tc.num_key_value_heads
        * tc.head_dim
        * seq_len
        * weight.element_size()
    )
    return int(layer_bytes + head_rows * row_bytes + kv)


def _status_mb(field: str) -> float | None:
    """``VmRSS`` / ``VmHWM`` of this process in MiB from /proc (None where unavailable)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) so a later read measures only what follows."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    return _status_mb("VmHWM") or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _hbm_gbps(device: str, override: float | None) -> float | None:
    if override:
        return override
    if device.startswith("cuda"):
        name = torch.cuda.get_device_name()
        return next((v for k, v in HBM_GBPS.items() if k in name), None)
    return None


def _record(model, config_name: str, batch: int, dtype_name: str, path: str, m: dict, n_prompt: int, args):
    """One record from the measurements ``m`` of one path (see the module docstring)."""
    head_path = "generate" if path == "generate" else "fast"
    head_s = head_seconds(model, batch, head_path, max(3, args.repeats), args.device)
    layout = model.action_token_layout
    n_new = layout.tokens_per_step * model.config.action_chunk_size
    nbytes = decode_bytes(model, batch, n_prompt + n_new // 2, head_path)
    gbps = _hbm_gbps(args.device, args.hbm_gbps)
    p50 = float(np.percentile(m["times"], 50))
    config = model.config
    return {
        "config": config_name,
        "batch": batch,
        "dtype": dtype_name,
        "path": path,
        "device": args.device_name,
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
        "p50_ms": round(1e3 * p50, 2),
        "p99_ms": round(1e3 * float(np.percentile(m["times"], 99)), 2),
        "repeats": len(m["times"]),
        "chunks_per_s": round(batch / p50, 3),
        "actions_per_s": round(batch * config.action_chunk_size / p50, 2),
        "prefill_ms": round(1e3 * m["prefill"], 2),
        "decode_step_ms": round(1e3 * m["step"], 3),
        "head_ms": round(1e3 * head_s, 3),
        "head_share": float(f"{head_s / m['step']:.3g}"),  # 3 significant digits: tiny heads stay > 0
        "new_tokens": n_new,
        "decode_bytes": nbytes,
        "hbm_bound_ms": None if gbps is None else round(1e3 * nbytes / (gbps * 1e9), 4),
        "peak_rss_mb": round(_peak_rss_mb(), 1) if args.device == "cpu" else None,
        "params": sum(p.numel() for p in model.parameters()),
        "vocab": config.text_config.vocab_size,
        "text_hidden": config.text_config.hidden_size,
        "text_layers": config.text_config.num_hidden_layers,
    }


def bench_case(model, config_name: str, batch: int, dtype_name: str, args, sensor_depth: bool,
               processor=None) -> list[dict]:  # fmt: skip
    """Records of every path on the same prompts, measured interleaved; ``sensor_depth``: the prompts
    carry a depth map (the depth model, if any, is not run), else the model's ZoeDepth makes it. The
    fast record gets the per-stage times (``stages_ms``) when a ``processor`` is given."""
    inputs = make_inputs(model.config, batch, sensor_depth, args.device)
    paths = ["generate", "fast"] + (["fast_compiled"] if args.compile else [])
    fns = {}
    for path in paths:
        fn = partial(run_fast_compiled, mode=args.compile_mode) if path == "fast_compiled" else PATHS[path]
        fns[path] = partial(fn, model, inputs)
    if args.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    _reset_peak_rss()
    measured = measure_interleaved(model, fns, args)
    n_prompt = inputs["input_ids"].shape[1]
    records = {
        p: _record(model, config_name, batch, dtype_name, p, measured[p], n_prompt, args) for p in paths
    }
    for rec in records.values():
        rec["depth_source"] = "sensor" if sensor_depth else "zoedepth"
    reference = measured["generate"]["out"].cpu()
    gen = records["generate"]
    for path in paths[1:]:
        rec = records[path]
        rec["tokens_identical"] = bool(torch.equal(measured[path]["out"].cpu(), reference))
        rec["speedup_vs_generate"] = round(gen["p50_ms"] / rec["p50_ms"], 3)
        rec["prefill_vs_generate"] = round(rec["prefill_ms"] / gen["prefill_ms"], 3)
    gen["tokens_identical"] = all(records[p]["tokens_identical"] for p in paths[1:])
    if processor is not None and args.device == "cpu":
        fast = records["fast"]
        stages = stage_seconds(model, processor, inputs, measured["fast"]["out"], args.stage_repeats)
        fast["stages_ms"] = {
            "processor": round(1e3 * stages["processor"], 2),
            "depth": None if stages["depth"] is None else round(1e3 * stages["depth"], 2),
            "vision": round(1e3 * stages["vision"], 2),
            "prefill": fast["prefill_ms"],
            "decode_step": fast["decode_step_ms"],
            "decode_to_actions": round(1e3 * stages["decode_to_actions"], 3),
        }
    if args.device.startswith("cuda"):
        for rec in records.values():
            rec["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    return list(records.values())


def bench_config(name: str, args) -> list[dict]:
    """Records of one config for every dtype, batch and depth source (the first dtype's weights, then
    cast): a config with a depth model is measured with its ZoeDepth and with a sensor depth map."""
    config, sensor_only = build_config(name)
    processor = make_processor(config) if args.stages and not name.startswith("released") else None
    depth_cases = [True] if sensor_only else [False, True]
    records = []
    model = None
    for dtype_name in args.dtypes:
        dtype = getattr(torch, dtype_name)
        model = make_model(config, dtype, args.device) if model is None else model.to(dtype)
        for sensor_depth in depth_cases:
            for batch in args.batches:
                for rec in bench_case(model, name, batch, dtype_name, args, sensor_depth, processor):
                    records.append(rec)
                    if args.progress:
                        print(json.dumps(rec), file=sys.stderr, flush=True)
    del model
    return records


# ----------------------------------------------------------------------------------------------------
# training-logits memory (``--train-memory``)
# ----------------------------------------------------------------------------------------------------
def _memory_worker(batch: int, full: bool, queue) -> None:
    """One training step in a fresh process; reports the peak-RSS increase and logits bytes."""
    torch.set_num_threads(1)
    from spatialvla.configuration_spatialvla import SpatialVLAConfig
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    cfg = SpatialVLAConfig.tiny(
        use_vision_zoe=False, base_vocab_size=RELEASED_VOCAB - 8194, action_slot_sizes=(4096, 4096, 2),
        text_hidden_size=64, text_layers=1, vision_layers=1,
    )  # fmt: skip
    torch.manual_seed(0)
    model = SpatialVLAForConditionalGeneration(cfg).train()
    ids = torch.randint(5, 1000, (batch, SEQ_LEN))
    ids[:, -N_SUPERVISED:] = torch.randint(cfg.action_token_begin_idx, cfg.vocab_size, (batch, N_SUPERVISED))
    labels = torch.full_like(ids, -100)
    labels[:, -N_SUPERVISED:] = ids[:, -N_SUPERVISED:]
    logits_bytes = []
    hook = model.lm_head.register_forward_hook(
        lambda m, i, o: logits_bytes.append(o.numel() * o.element_size())
    )
    base = _status_mb("VmRSS")
    if base is None or not _reset_peak_rss():
        base = _peak_rss_mb()
    out = model(input_ids=ids, labels=labels, logits_to_keep=0 if full else None)
    out.loss.backward()
    hook.remove()
    queue.put(
        {"peak_rss_increase_mb": round(_peak_rss_mb() - base, 1), "lm_head_output_bytes": sum(logits_bytes)}
    )


def _run_worker(batch: int, full: bool) -> dict:
    os.environ.setdefault("MALLOC_MMAP_THRESHOLD_", "1048576")
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_memory_worker, args=(batch, full, queue))
    proc.start()
    result = queue.get(timeout=600)
    proc.join()
    return result


def bench_train_memory(full_batch: int) -> dict:
    """Logits memory of one training step at batch 32, released vocabulary, 13 supervised tokens each."""
    full_bytes = BATCH * SEQ_LEN * RELEASED_VOCAB * 4
    ours = _run_worker(BATCH, full=False)
    full_small = _run_worker(full_batch, full=True)
    scale = BATCH / full_batch
    return {
        "batch": BATCH,
        "seq_len": SEQ_LEN,
        "vocab": RELEASED_VOCAB,
        "analytic_full_fp32_logits_gb": round(full_bytes / 1e9, 3),
        "analytic_supervised_fp32_logits_gb": round(BATCH * N_SUPERVISED * RELEASED_VOCAB * 4 / 1e9, 3),
        "ours_lm_head_output_gb": round(ours["lm_head_output_bytes"] / 1e9, 3),
        "ours_train_step_peak_rss_increase_gb": round(ours["peak_rss_increase_mb"] / 1024, 3),
        "full_logits_train_step_peak_rss_increase_gb_scaled_to_32": round(
            full_small["peak_rss_increase_mb"] / 1024 * scale, 3
        ),
    }


# ----------------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------------
def _csv(text: str) -> list[str]:
    return [t for t in str(text).split(",") if t]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="print the JSON list of records (only)")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="tiny + mid at batch 1, float32, 2 timed rounds (under 2 minutes on 2 busy cores)",
    )
    parser.add_argument("--configs", default="tiny,mid,released_width")
    parser.add_argument("--batches", default="1,8,32")
    parser.add_argument("--dtypes", default="float32,bfloat16")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per record (at most)")
    parser.add_argument("--max-record-s", type=float, default=40.0, help="fewer repeats when calls are slow")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--hbm-gbps", type=float, default=None, help="peak memory bandwidth for hbm_bound_ms")
    parser.add_argument("--progress", action="store_true", help="also print each record to stderr")
    parser.add_argument("--compile", action="store_true", help="also time the fast path under torch.compile")
    parser.add_argument("--compile-mode", default=None, help="torch.compile mode, e.g. reduce-overhead")
    parser.add_argument("--train-memory", action="store_true", help="print the training-logits memory JSON")
    parser.add_argument("--full-batch", type=int, default=2)
    parser.add_argument("--no-stages", dest="stages", action="store_false", help="skip the per-stage times")
    parser.add_argument("--stage-repeats", type=int, default=3, help="timed calls per stage (fastest kept)")
    args = parser.parse_args(argv)
    if args.quick:
        args.configs, args.batches, args.dtypes = "tiny,mid", "1", "float32"
        args.repeats, args.max_record_s, args.stage_repeats = 2, 0.0, 1
    args.configs, args.dtypes = _csv(args.configs), _csv(args.dtypes)
    args.batches = [int(b) for b in _csv(args.batches)]
    for name in args.dtypes:
        if not isinstance(getattr(torch, name, None), torch.dtype):
            parser.error(f"--dtypes: {name!r} is not a torch dtype (e.g. float32, bfloat16, float16)")
    return args


def main(argv=None) -> list[dict] | dict:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.train_memory:
        result = bench_train_memory(args.full_batch)
        print(json.dumps(result, indent=2))
        return result
    args.device_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    records = [r for name in args.configs for r in bench_config(name, args)]
    print(json.dumps(records, indent=None if args.json else 2))
    return records


if __name__ == "__main__":
    main()
