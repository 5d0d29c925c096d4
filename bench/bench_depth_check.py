"""Benchmark the depth plausibility check (``inputs_spatialvla.check_depth_plausible``) against the processor.

Run ``python bench/bench_depth_check.py``; prints one JSON object: the check's median time on one map
(224 x 224 float32 metres, 480 x 640 float32 metres, 480 x 640 uint16 millimetres), on an episode stack
(200 x 480 x 640 uint16) and a whole processor call on one 480 x 640 image with and without its depth map, so
the check's share of the call is visible. Single-threaded numpy (``OMP_NUM_THREADS=1`` is set before the imports).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def _median_ms(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(statistics.median(times) * 1e3, 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per case")
    args = parser.parse_args()

    from spatialvla.action_tokenizer import SpatialActionTokenizer
    from spatialvla.inputs_spatialvla import DEPTH_MEDIAN_SAMPLES, check_depth_plausible
    from spatialvla.tiny_tokenizer import build_tiny_processor

    rng = np.random.default_rng(0)
    maps = {
        "224x224_float32_m": rng.uniform(0.3, 3.0, (224, 224)).astype(np.float32),
        "480x640_float32_m": rng.uniform(0.3, 3.0, (480, 640)).astype(np.float32),
        "480x640_uint16_mm": rng.integers(300, 3000, (480, 640)).astype(np.uint16),
        "200x480x640_uint16_mm": rng.integers(300, 3000, (200, 480, 640)).astype(np.uint16),
    }
    check_ms = {
        name: _median_ms(
            lambda d=d, unit=("mm" if d.dtype.kind == "u" else "m"): check_depth_plausible(
                d, declared_unit=unit
            ),
            args.repeats,
        )
        for name, d in maps.items()
    }
    bins = {
        "translation": {"theta_bins": 4, "phi_bins": 8, "r_bins": 2},
        "rotation": {"roll_bins": 4, "pitch_bins": 4, "yaw_bins": 4},
        "gripper": 2,
    }  # fmt: skip
    stats = {"robot": {"action": {"q01": [-1.0] * 7, "q99": [1.0] * 7, "mask": [True] * 6 + [False]}}}
    processor = build_tiny_processor(SpatialActionTokenizer.uniform(bins), stats)
    image = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    depth = maps["480x640_float32_m"]

    def call(with_depth: bool):
        return processor(images=[image], text=["put the cube"], **({"depth": [depth]} if with_depth else {}))

    result = {
        "benchmark": "depth_plausibility_check",
        "platform": platform.platform(),
        "numpy": np.__version__,
        "max_samples": DEPTH_MEDIAN_SAMPLES,
        "check_ms": check_ms,
        "processor_call_ms": {
            "with_depth": _median_ms(lambda: call(True), args.repeats),
            "without_depth": _median_ms(lambda: call(False), args.repeats),
        },
        "processor_image_size": processor.image_size,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
