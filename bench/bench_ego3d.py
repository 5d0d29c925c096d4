"""Benchmark Ego3D: back-projection + frequency encoding + MLP, and ZoeDepth per image (tiny config).

Run ``python bench/bench_ego3d.py``; prints one JSON object (``zoedepth_metric_head``: the depth head's
domain classifier once vs the earlier classifier-twice implementation, same run). ZoeDepth uses the fixture's
``vision_zoe_config`` when ``tests/fixtures/official_a`` exists, else the tiny two-head preset
``zoedepth_config_dict("tiny")`` (random weights: timing only).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from spatialvla.depth_zoe import estimate_depth
from spatialvla.ego3d import Ego3DPositionEncoding, backproject_patches


def _zoe_model() -> tuple[torch.nn.Module, str]:
    """A frozen ``ZoeDepthForDepthEstimation`` built the model's way (``SpatialVLAConfig.vision_zoe_config``)
    from the fixture's config, else the tiny preset (``zoedepth_config_dict("tiny")``); random weights."""
    from transformers import ZoeDepthForDepthEstimation

    from spatialvla.configuration_spatialvla import SpatialVLAConfig

    folder = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "official_a" / "checkpoint"
    if (folder / "config.json").exists():
        config, source = SpatialVLAConfig.from_pretrained(folder), "fixture official_a vision_zoe_config"
    else:
        config, source = SpatialVLAConfig.tiny(), "tiny preset zoedepth_config_dict('tiny')"
    torch.manual_seed(0)
    model = ZoeDepthForDepthEstimation(config.vision_zoe_config).eval().requires_grad_(False)
    return model, source


def _time(fn, repeats: int, warmup: int = 1) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def bench_encoding(batch: int, hidden: int, repeats: int, dtype: torch.dtype) -> dict:
    gen = torch.Generator().manual_seed(0)
    depth_m = torch.rand(batch, 1, 224, 224, generator=gen) * 3 + 0.3
    K_224 = torch.tensor([[218.26, 0.0, 111.83], [0.0, 291.01, 111.79], [0.0, 0.0, 1.0]])
    module = Ego3DPositionEncoding(reso=2, hidden_size=hidden, n_freqs=8).to(dtype)

    def backproject():
        return backproject_patches(depth_m, K_224)

    points_cam = backproject()

    def encode():
        return module.frequency_encoding(points_cam)

    feats = encode()

    def mlp():
        return module.position_embedding_head(feats.to(dtype))

    def total():
        return module(backproject_patches(depth_m, K_224))

    with torch.no_grad():
        parts = {
            name: statistics.median(_time(fn, repeats))
            for name, fn in [
                ("backproject", backproject),
                ("encoding", encode),
                ("mlp", mlp),
                ("total", total),
            ]
        }
    return {
        "batch": batch,
        "image_hw": [224, 224],
        "hidden_size": hidden,
        "mlp_in_features": module.in_features,
        "dtype": str(dtype).replace("torch.", ""),
        "median_ms": {k: round(v * 1e3, 3) for k, v in parts.items()},
        "total_ms_per_image": round(parts["total"] * 1e3 / batch, 4),
    }


def bench_zoedepth(batch: int, repeats: int) -> dict:
    model, source = _zoe_model()
    pixels = torch.rand(batch, 3, 224, 224, generator=torch.Generator().manual_seed(1))
    out = {"config": source, "params": sum(p.numel() for p in model.parameters())}
    for b in sorted({1, batch}):
        times = _time(lambda b=b: estimate_depth(model, pixels[:b]), repeats)
        out[f"batch_{b}_ms_per_image"] = round(statistics.median(times) * 1e3 / b, 2)
    # batched neck/heads (not bit-exact across batch sizes): the throughput the exact default gives up
    times = _time(lambda: estimate_depth(model, pixels, batch_invariant=False), repeats)
    out[f"batch_{batch}_batched_heads_ms_per_image"] = round(statistics.median(times) * 1e3 / batch, 2)
    return out


def bench_metric_head(repeats: int) -> dict:
    """The metric-head stage of one image (the default per-image path), inputs precomputed:

    ``single_pass``: what ``estimate_depth`` runs (the library's head, whose classifier gives the logits);
    ``two_pass``: the earlier implementation (the domain classifier run first, then the library's head,
    which runs it again). Interleaved, same inputs; ``ratio`` = single / two.
    """
    from spatialvla.depth_zoe import (
        _metric_depth_grouped,
        _zoedepth_feature_maps,
        _zoedepth_head_inputs,
        zoedepth_domain_logits,
        zoedepth_preprocess,
    )

    model, source = _zoe_model()
    x = zoedepth_preprocess(torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(1)))
    with torch.no_grad():
        inputs = _zoedepth_head_inputs(model, _zoedepth_feature_maps(model, x), tuple(x.shape[-2:]))

        def single_pass():
            return _metric_depth_grouped(model, inputs)

        def two_pass():
            zoedepth_domain_logits(model, inputs)
            return model.metric_head(**inputs)

        assert torch.equal(single_pass()[0], two_pass()[0])
        times: dict[str, list[float]] = {"single_pass": [], "two_pass": []}
        for _ in range(repeats):  # interleaved so load drifts hit both
            for name, fn in (("single_pass", single_pass), ("two_pass", two_pass)):
                times[name] += _time(fn, 1, warmup=0)
        full = statistics.median(_time(lambda: estimate_depth(model, torch.rand(1, 3, 224, 224)), repeats))
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "config": source,
        "median_ms": {k: round(v * 1e3, 3) for k, v in med.items()},
        "ratio_single_over_two_pass": round(med["single_pass"] / med["two_pass"], 3),
        "saved_share_of_estimate_depth": round((med["two_pass"] - med["single_pass"]) / full, 4),
        "estimate_depth_ms": round(full * 1e3, 2),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--hidden", type=int, default=1152, help="released Ego3D MLP width")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--zoe-batch", type=int, default=4)
    parser.add_argument("--zoe-repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    result = {
        "bench": "ego3d",
        "device": "cpu",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "load_average_1min_at_start": round(os.getloadavg()[0], 2),
        "ego3d_float32": bench_encoding(args.batch, args.hidden, args.repeats, torch.float32),
        "ego3d_bfloat16_mlp": bench_encoding(args.batch, args.hidden, args.repeats, torch.bfloat16),
        "zoedepth_tiny": bench_zoedepth(args.zoe_batch, args.zoe_repeats),
        "zoedepth_metric_head": bench_metric_head(max(args.zoe_repeats, 15)),
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
