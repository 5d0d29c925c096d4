"""Inference and training-memory benchmark; prints one JSON object.

* ``predict_action`` latency (greedy, constrained, KV-cached, 12 new tokens) at batch 1 and 8 on the tiny
  config (with its two-head ZoeDepth) and on a mid-size random config (sensor depth, released action-token
  layout of 8194 tokens), median of ``--repeats`` runs after one warm-up;
* peak RSS of the process;
* the logits memory of one training step (forward + backward) at batch 32, sequence length 270, with the
  released vocabulary (265,347) and 13 supervised tokens per sample (12 action tokens + <eos>):
  analytic fp32 bytes of full-sequence logits vs supervised-only logits, the bytes of the logits tensor our
  forward actually materialises (lm_head forward hook), and the measured peak-RSS increase of a training
  step in a fresh subprocess (VmHWM after resetting it via /proc/self/clear_refs, minus VmRSS before). The model is a small-hidden (64) 1-layer Gemma2 with the real vocabulary and
  text-only inputs, so the LM head dominates. The full-logit step is measured at a reduced batch
  (``--full-batch``, default 2) and scaled linearly to 32 (it would need ~30 GB at 32).

Also reported: ``saved_for_backward`` bytes (tensors autograd keeps for the backward pass, counted once
per storage), which does not depend on the allocator.

Usage: ``python bench/bench_inference.py [--repeats 3] [--threads 1,2] [--skip-memory]``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import statistics
import time

import torch

RELEASED_VOCAB = 265347
SEQ_LEN = 270
N_SUPERVISED = 13
BATCH = 32


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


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


def _prompts(config, batch: int, text_len: int = 12, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    words = torch.randint(5, 80, (batch, text_len), generator=g)
    img = torch.full((batch, 256), config.image_token_index)
    bos = torch.full((batch, 1), config.bos_token_id)
    nl = torch.full((batch, 1), 4)
    ids = torch.cat([img, bos, words, nl], dim=1)
    k = torch.tensor([[200.0, 0.0, 112.0], [0.0, 210.0, 111.0], [0.0, 0.0, 1.0]]).expand(batch, 3, 3)
    return {
        "input_ids": ids,
        "attention_mask": torch.ones_like(ids),
        "pixel_values": torch.rand(batch, 3, 224, 224, generator=g),
        "intrinsic": k.clone(),
        "depth": 0.5 + 2.5 * torch.rand(batch, 1, 224, 224, generator=g),
    }


def _mid_config():
    from spatialvla.configuration_spatialvla import SpatialVLAConfig

    return SpatialVLAConfig.tiny(
        use_vision_zoe=False,
        base_vocab_size=16385,
        action_slot_sizes=(4096, 4096, 2),
        text_hidden_size=512,
        text_layers=6,
        vision_hidden_size=256,
        vision_layers=6,
    )


def _latency(model, batch: int, repeats: int, use_depth: bool) -> dict:
    inputs = _prompts(model.config, batch)
    if not use_depth:
        inputs.pop("depth")
    model.predict_action(**inputs)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ids = model.predict_action(**inputs)["action_token_ids"]
        times.append(time.perf_counter() - t0)
    assert ids.shape == (batch, 3 * model.config.action_chunk_size)
    med = statistics.median(times)
    return {
        "median_s": round(med, 4),
        "per_sample_s": round(med / batch, 4),
        "runs_s": [round(t, 4) for t in times],
    }


def bench_latency_threads(repeats: int, threads: list[int]) -> dict:
    """``bench_latency`` for each torch intra-op thread count (on a shared/contended CPU, 2 threads can be
    much slower than 1: every parallel op waits for both threads to be scheduled)."""
    out = {}
    for n in threads:
        torch.set_num_threads(n)
        out[f"threads_{n}"] = bench_latency(repeats)
    return out


def bench_latency(repeats: int) -> dict:
    from spatialvla.configuration_spatialvla import SpatialVLAConfig
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    out = {}
    torch.manual_seed(0)
    cases = {
        "tiny_zoedepth": (SpatialVLAConfig.tiny(use_vision_zoe=True), False),
        "mid_sensor_depth": (_mid_config(), True),
    }
    for name, (cfg, use_depth) in cases.items():
        model = SpatialVLAForConditionalGeneration(cfg).eval()
        n_params = sum(p.numel() for p in model.parameters())
        out[name] = {
            "params": n_params,
            "text_hidden": cfg.text_config.hidden_size,
            "text_layers": cfg.text_config.num_hidden_layers,
            "vocab": cfg.vocab_size,
            "batch_1": _latency(model, 1, repeats, use_depth),
            "batch_8": _latency(model, 8, repeats, use_depth),
        }
        del model
    return out


def _memory_worker(batch: int, full: bool, queue) -> None:
    """One training step in a fresh process; reports the peak-RSS increase and logits bytes."""
    torch.set_num_threads(1)
    from spatialvla.configuration_spatialvla import SpatialVLAConfig
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    cfg = SpatialVLAConfig.tiny(
        use_vision_zoe=False,
        base_vocab_size=RELEASED_VOCAB - 8194,
        action_slot_sizes=(4096, 4096, 2),
        text_hidden_size=64,
        text_layers=1,
        vision_layers=1,
    )
    torch.manual_seed(0)
    model = SpatialVLAForConditionalGeneration(cfg).train()
    ids = torch.randint(5, 1000, (batch, SEQ_LEN))
    ids[:, -N_SUPERVISED:] = torch.randint(cfg.action_token_begin_idx, cfg.vocab_size, (batch, N_SUPERVISED))
    labels = torch.full_like(ids, -100)
    labels[:, -N_SUPERVISED:] = ids[:, -N_SUPERVISED:]
    logits_bytes = []
    hook = model.language_model.lm_head.register_forward_hook(
        lambda m, i, o: logits_bytes.append(o.numel() * o.element_size())
    )
    saved: dict[int, int] = {}

    def pack(t):  # tensors kept for backward, counted once per storage
        saved[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    base = _status_mb("VmRSS")
    if base is None or not _reset_peak_rss():
        base = _peak_rss_mb()  # fallback: high-water mark so far (under-estimates the step)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = model(input_ids=ids, labels=labels, logits_to_keep=0 if full else None)
    out.loss.backward()
    hook.remove()
    peak = _status_mb("VmHWM") or _peak_rss_mb()
    queue.put(
        {
            "peak_rss_increase_mb": round(peak - base, 1),
            "lm_head_output_bytes": sum(logits_bytes),
            "saved_for_backward_bytes": sum(saved.values()),
        }
    )


def _run_worker(batch: int, full: bool) -> dict:
    # large tensors via mmap, so freeing returns memory to the OS and RSS tracks live tensors
    os.environ.setdefault("MALLOC_MMAP_THRESHOLD_", "1048576")
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_memory_worker, args=(batch, full, queue))
    proc.start()
    result = queue.get(timeout=600)
    proc.join()
    return result


def bench_memory(full_batch: int) -> dict:
    full_bytes = BATCH * SEQ_LEN * RELEASED_VOCAB * 4
    sup_bytes = BATCH * N_SUPERVISED * RELEASED_VOCAB * 4
    ours = _run_worker(BATCH, full=False)
    full_small = _run_worker(full_batch, full=True)
    scale = BATCH / full_batch
    return {
        "batch": BATCH,
        "seq_len": SEQ_LEN,
        "vocab": RELEASED_VOCAB,
        "supervised_per_sample": N_SUPERVISED,
        "analytic_full_fp32_logits_gb": round(full_bytes / 1e9, 3),
        "analytic_supervised_fp32_logits_gb": round(sup_bytes / 1e9, 3),
        "ours_lm_head_output_gb": round(ours["lm_head_output_bytes"] / 1e9, 3),
        "ours_saved_for_backward_gb": round(ours["saved_for_backward_bytes"] / 1e9, 3),
        "full_saved_for_backward_gb_scaled_to_32": round(
            full_small["saved_for_backward_bytes"] / 1e9 * scale, 3
        ),
        "ours_train_step_peak_rss_increase_gb": round(ours["peak_rss_increase_mb"] / 1024, 3),
        "full_logits_train_step_peak_rss_increase_gb_at_batch": full_batch,
        "full_logits_train_step_peak_rss_increase_gb_measured": round(
            full_small["peak_rss_increase_mb"] / 1024, 3
        ),
        "full_logits_train_step_peak_rss_increase_gb_scaled_to_32": round(
            full_small["peak_rss_increase_mb"] / 1024 * scale, 3
        ),
        "reduction_factor_logits": round(full_bytes / max(ours["lm_head_output_bytes"], 1), 1),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    parser.add_argument("--full-batch", type=int, default=2)
    parser.add_argument("--skip-memory", action="store_true")
    args = parser.parse_args(argv)
    threads = [int(t) for t in str(args.threads).split(",") if t]
    result = {
        "torch": torch.__version__,
        "device": "cpu",
        "cpu_count": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "predict_action_latency": bench_latency_threads(args.repeats, threads),
    }
    result["peak_rss_mb"] = round(_peak_rss_mb(), 1)
    if not args.skip_memory:
        result["train_logits_memory"] = bench_memory(args.full_batch)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
