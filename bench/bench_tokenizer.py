"""Benchmark of the action tokenizer; prints one JSON object.

Run as ``python -m spatialvla.bench.bench_tokenizer`` or ``python bench/bench_tokenizer.py``.
Measures encode / decode throughput (actions per second) on 1M normalised actions with numpy and
torch (CPU), and the time to adapt an 8194 x 2304 float32 embedding table to new grids.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: use the installed package (`pip install -e .`)
    from spatialvla.train.grids import gaussian_grids
else:
    from ..train.grids import gaussian_grids

# bridge-like statistics, so the benchmark needs no shared/ folder
BENCH_GAUSSIANS = {
    "x": {"mu": 0.016, "sigma": 0.326},
    "y": {"mu": 0.013, "sigma": 0.323},
    "z": {"mu": -0.217, "sigma": 0.373},
    "theta": {"mu": 2.181, "sigma": 0.785},
    "phi": {"mu": 0.141, "sigma": 1.790},
    "r": {"mu": 0.554, "sigma": 0.300},
    "roll": {"mu": -0.008, "sigma": 0.313},
    "pitch": {"mu": 0.083, "sigma": 0.331},
    "yaw": {"mu": 0.009, "sigma": 0.298},
}
NEW_GAUSSIANS = {
    k: {"mu": 0.8 * v["mu"] + 0.02, "sigma": 1.1 * v["sigma"]} for k, v in BENCH_GAUSSIANS.items()
}


def best_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Best wall time of ``repeats`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def run(num_actions: int = 1_000_000, repeats: int = 5, embed_dim: int = 2304) -> dict:
    rng = np.random.default_rng(0)
    actions_norm = np.clip(rng.normal(0.0, 0.4, size=(num_actions, 7)), -1.2, 1.2).astype(np.float32)
    actions_norm[:, 6] = rng.random(num_actions) > 0.5
    tok = gaussian_grids(BENCH_GAUSSIANS)
    offsets = tok.encode(actions_norm)
    actions_t, offsets_t = torch.from_numpy(actions_norm), torch.from_numpy(offsets)
    assert torch.equal(tok.encode(actions_t), offsets_t), "torch and numpy encode disagree"

    timings = {
        "encode_numpy": best_seconds(lambda: tok.encode(actions_norm), repeats),
        "decode_numpy": best_seconds(lambda: tok.decode(offsets), repeats),
        "encode_torch": best_seconds(lambda: tok.encode(actions_t), repeats),
        "decode_torch": best_seconds(lambda: tok.decode(offsets_t), repeats),
        "decode_torch_float32": best_seconds(lambda: tok.decode(offsets_t, dtype=torch.float32), repeats),
    }
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # single-thread torch numbers: robust on a busy machine
    try:
        timings["encode_torch_1thread"] = best_seconds(lambda: tok.encode(actions_t), repeats)
        timings["decode_torch_1thread"] = best_seconds(lambda: tok.decode(offsets_t), repeats)
    finally:
        torch.set_num_threads(threads)
    new_tok = gaussian_grids(NEW_GAUSSIANS)
    table = torch.randn(tok.vocab_size, embed_dim, generator=torch.Generator().manual_seed(0))
    adapt_s = best_seconds(lambda: tok.adapt_embeddings(new_tok, table), max(1, repeats // 2))
    result = {
        "num_actions": num_actions,
        "tokenizer": repr(tok),
        "actions_per_s": {k: round(num_actions / v) for k, v in timings.items()},
        "seconds": {k: round(v, 5) for k, v in timings.items()},
        "adapt_embeddings_s": round(adapt_s, 4),
        "adapt_table_shape": [tok.vocab_size, embed_dim],
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "machine": platform.machine(),
    }
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--num-actions", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--embed-dim", type=int, default=2304)
    args = parser.parse_args(argv)
    print(json.dumps(run(args.num_actions, args.repeats, args.embed_dim), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
