"""Check that the core install (``pip install .``, no extras) is enough for a Hub user of the remote code.

    python scripts/check_core_install.py [--venv /tmp/spatialvla-core] [--checkpoint examples/metaworld_policy]

Creates a fresh virtual environment (no system site-packages), installs torch (the local CPU wheel when
``--torch`` names one, e.g. ``torch==2.13.0``) and this repository without extras, then in that
environment loads ``--checkpoint`` with ``AutoModel`` / ``AutoProcessor`` (``trust_remote_code=True``) and
runs ``predict_action`` on a synthetic RGB-D frame; checks that no extra's module got installed; prints one
JSON object (installed packages, the action chunk's shape, seconds).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXTRA_MODULES = ["datasets", "peft", "accelerate", "pyarrow", "av", "matplotlib", "metaworld", "mujoco",
                 "gymnasium", "websockets", "msgpack"]  # fmt: skip

PROBE = r"""
import importlib.util, json, sys
import numpy as np, torch
from PIL import Image
from transformers import AutoModel, AutoProcessor
path = sys.argv[1]
processor = AutoProcessor.from_pretrained(path, trust_remote_code=True)
model = AutoModel.from_pretrained(path, trust_remote_code=True).eval()
side = processor.image_processor.size["height"]
image = Image.fromarray(np.full((side, side, 3), 120, np.uint8))
depth = np.full((side, side), 1.2, np.float32)
K = np.array([[side, 0, side / 2], [0, side, side / 2], [0, 0, 1]], np.float32)
prompt = "Reach a goal position"
inputs = processor(images=[image], text=[prompt], depth=[depth], intrinsic=[K])
with torch.no_grad():
    out = model.predict_action(**inputs, processor=processor)
extras = json.loads(sys.argv[2])
print(json.dumps({"actions_shape": list(out.actions.shape), "finite": bool(torch.isfinite(out.actions).all()),
                  "extra_modules_present": [m for m in extras if importlib.util.find_spec(m) is not None]}))
"""


def run(cmd: list[str]) -> str:
    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--venv", default="/tmp/spatialvla-core")
    p.add_argument("--torch", default="torch==2.13.0", help="torch requirement installed first")
    p.add_argument("--checkpoint", default=str(ROOT / "examples" / "metaworld_policy"))
    p.add_argument("--reuse", action="store_true", help="reuse an existing --venv (skip creating/installing)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    py = Path(args.venv) / "bin" / "python"
    if not (args.reuse and py.exists()):
        run([sys.executable, "-m", "venv", "--clear", args.venv])
        run([str(py), "-m", "pip", "install", "-q", args.torch])
        run([str(py), "-m", "pip", "install", "-q", str(ROOT)])
    installed = sorted(run([str(py), "-m", "pip", "list", "--format=freeze"]).split())
    probe = json.loads(
        run([str(py), "-c", PROBE, args.checkpoint, json.dumps(EXTRA_MODULES)]).splitlines()[-1]
    )
    result = {
        "venv": args.venv,
        "installed": installed,
        **probe,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(result, indent=1))
    ok = probe["finite"] and not probe["extra_modules_present"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
