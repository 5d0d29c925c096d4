#!/usr/bin/env bash
# Released-layout inference benchmark on one GPU, in one short run (< 8 minutes with set-up).
#
#   bash bench/gpu.sh [OUT_DIR]        # from anywhere; OUT_DIR defaults to $OUT or /tmp/spatialvla_gpu
#
# Needs torch (CUDA) and transformers 5 already installed (no network); builds the full released 4B layout
# (SigLIP So400m, Gemma2-2B, 265,347-token vocabulary; sensor depth, so no ZoeDepth) with random bf16
# weights on the GPU and prints / writes one JSON list of records (bench/bench_inference.py): fast vs
# plain generate at batch 1 / 8 / 32, p50/p99, tokens identical, bytes read per decode step and the HBM
# bandwidth bound (`hbm_bound_ms` vs measured `decode_step_ms`). A second, optional step adds the fast
# path with its decode step compiled (`--compile-mode reduce-overhead`: CUDA graphs) if time allows.
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT_DIR="${1:-${OUT:-/tmp/spatialvla_gpu}}"
mkdir -p "$OUT_DIR"
# the repository root is the `spatialvla` package: expose it under that name without installing it
PKG_DIR="$(mktemp -d)"
ln -s "$REPO" "$PKG_DIR/spatialvla"
export PYTHONPATH="$PKG_DIR${PYTHONPATH:+:$PYTHONPATH}"
export TOKENIZERS_PARALLELISM=false HF_HUB_OFFLINE=1

python - <<'PY' | tee "$OUT_DIR/env.json"
import json, torch, transformers
assert torch.cuda.is_available(), "no CUDA device visible"
print(json.dumps({"torch": torch.__version__, "transformers": transformers.__version__,
                  "gpu": torch.cuda.get_device_name(), "cuda": torch.version.cuda}))
PY

# main step: ~3-4 minutes on an H100 (model build + 3 batches x 2 paths)
timeout 330 python -m spatialvla.bench.bench_inference --json --device cuda --configs released \
    --dtypes bfloat16 --batches 1,8,32 --repeats 20 --max-record-s 20 --progress \
    > "$OUT_DIR/bench_gpu.json"
cat "$OUT_DIR/bench_gpu.json"

# optional step: compiled decode step (CUDA graphs); skipped quietly if it does not finish in time
timeout 150 python -m spatialvla.bench.bench_inference --json --device cuda --configs released \
    --dtypes bfloat16 --batches 1 --repeats 20 --max-record-s 15 --compile --compile-mode reduce-overhead \
    > "$OUT_DIR/bench_gpu_compiled.json" && cat "$OUT_DIR/bench_gpu_compiled.json" \
    || echo '{"compiled_step": "skipped (timeout or error)"}'
