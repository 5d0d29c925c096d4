"""Training benchmark: data loading samples/s (decode + augment, and through the collator) and the
tiny-config train step time (forward + backward + AdamW step).

Creates a synthetic 224x224 LeRobot v3 dataset in a temp dir and prints one JSON object:
``loader_samples_per_s`` for 0 and 2 DataLoader workers (shuffled, augmentation on), without and with
``SpatialVLACollator`` (processor: resize, tokenise, labels, intrinsics, depth), and
``train_step_ms`` (median / mean over ``--steps`` after ``--warmup``, per intra-op thread count), and
``bf16_autocast``: fp32 vs bf16-autocast step medians measured back to back (their ratio).

    python -m spatialvla.bench.bench_train [--episodes 4 --length 32 --batch-size 8 --steps 20]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time

import torch

from spatialvla.lerobot_io import LeRobotDataset, write_synthetic_dataset
from spatialvla.train.builders import fit_grids, pooled_actions_norm, tiny_model_and_processor
from spatialvla.train.collator import SpatialVLACollator
from spatialvla.train.data import SpatialVLAFrameDataset
from spatialvla.train.presets import TINY_NUM_BINS


def _frames(root, train: bool) -> SpatialVLAFrameDataset:
    return SpatialVLAFrameDataset(
        LeRobotDataset(root),
        dataset_key="bench",
        depth_key="observation.depth",
        intrinsic_feature="observation.intrinsic",
        horizon=4,
        train=train,
        seed=0,
    )


def _loader_rate(ds, workers: int, batch_size: int, collate_fn=None) -> float:
    """Samples/s of one full shuffled pass (worker start-up included)."""
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=batch_size,
        shuffle=True,
        generator=torch.Generator().manual_seed(0),
        num_workers=workers,
        collate_fn=collate_fn,
        multiprocessing_context="fork" if workers else None,
        timeout=120 if workers else 0,
    )
    t0 = time.perf_counter()
    n = 0
    for batch in loader:
        n += len(batch["input_ids"] if "input_ids" in batch else batch["actions"])
    return n / (time.perf_counter() - t0)


def _step_times(model, batch, steps: int, warmup: int, bf16: bool = False) -> list[float]:
    """Milliseconds per AdamW step; ``bf16``: the forward under CPU bf16 autocast (``--bf16 --use_cpu``)."""
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    model.train()
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = model(**batch).loss
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return times


def _cpu_flag(name: str) -> bool | None:
    """Whether /proc/cpuinfo lists the CPU flag ``name`` (None where there is no /proc/cpuinfo)."""
    cpuinfo = "/proc/cpuinfo"
    if not os.path.exists(cpuinfo):
        return None
    with open(cpuinfo) as fh:
        return any(line.startswith("flags") and name in line.split() for line in fh)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--length", type=int, default=32)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    args = p.parse_args(argv)
    threads_default = torch.get_num_threads()
    torch.set_num_threads(1)
    result: dict = {"benchmark": "train", "batch_size": args.batch_size}
    with tempfile.TemporaryDirectory() as tmp:
        root = write_synthetic_dataset(
            os.path.join(tmp, "bench"), lengths=[args.length] * args.episodes, height=224, width=224
        )
        frames = _frames(root, train=True)
        grids = fit_grids(pooled_actions_norm({"bench": frames}), TINY_NUM_BINS, 0.5)
        torch.manual_seed(0)
        model, processor = tiny_model_and_processor({"bench": frames}, grids)
        model.freeze_text_embeddings()
        model.freeze_depth_model()
        collator = SpatialVLACollator(processor)
        result["dataset"] = {
            "frames": len(frames),
            "image_hw": [224, 224],
            "depth": "uint16 mm",
            "augment": True,
        }
        rates = {}
        for workers in (0, 2):
            rates[f"decode+augment/workers={workers}"] = round(
                _loader_rate(_frames(root, True), workers, args.batch_size), 1
            )
            rates[f"decode+augment+collator/workers={workers}"] = round(
                _loader_rate(_frames(root, True), workers, args.batch_size, collator), 1
            )
        result["loader_samples_per_s"] = rates

        batch = collator([frames[i] for i in range(args.batch_size)])
        result["batch_shapes"] = {k: "x".join(map(str, v.shape)) for k, v in batch.items()}
        summary = model.trainable_parameter_summary()["all"]
        result["model"] = {"config": "SpatialVLAConfig.tiny (no ZoeDepth, sensor depth)", **summary}
        step = {}
        for threads in sorted({1, threads_default}):
            torch.set_num_threads(threads)
            times = _step_times(model, batch, args.steps, args.warmup)
            step[f"threads={threads}"] = {
                "median": round(statistics.median(times), 1),
                "mean": round(statistics.fmean(times), 1),
                "min": round(min(times), 1),
            }
        result["train_step_ms"] = step
        # the same steps with the forward under bf16 autocast, at the default thread count (same run, so
        # the ratio compares like with like; what it does to a policy's closed-loop success is not measured)
        torch.set_num_threads(threads_default)
        times_fp32 = _step_times(model, batch, args.steps, args.warmup)
        times_bf16 = _step_times(model, batch, args.steps, args.warmup, bf16=True)
        result["bf16_autocast"] = {
            "threads": threads_default,
            "fp32_median_ms": round(statistics.median(times_fp32), 1),
            "bf16_median_ms": round(statistics.median(times_bf16), 1),
            "fp32_over_bf16": round(statistics.median(times_fp32) / statistics.median(times_bf16), 2),
            "cpu_has_avx512_bf16": _cpu_flag("avx512_bf16"),
        }
    result.update(
        cpu_count=os.cpu_count(),
        load_avg_1m=round(os.getloadavg()[0], 2),
        python=platform.python_version(),
        torch=torch.__version__,
    )
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
