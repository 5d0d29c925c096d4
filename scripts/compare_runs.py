"""Do two runs of the MetaWorld recipe (``python -m recipes.metaworld``) agree, stage by stage? A
measurement, no training.

    python scripts/compare_runs.py RUN_A RUN_B [--out compare.json]

``RUN_A`` / ``RUN_B`` are two ``--workdir`` folders. It prints one JSON object, one key per stage:

- ``data``: every file under ``data/`` compared byte for byte; a JSON file that differs lists the key
  paths that differ (a collection's ``meta/collect.json`` differs in its timing only when the frames agree);
- ``checkpoints``: every ``model.safetensors`` under ``train/`` and ``averaged/`` present in both, tensor
  by tensor: how many are bit-identical and the largest absolute difference;
- ``curve``: per validation candidate, whether the per-task success agrees, and the two selections;
- ``final``: per final-stage run (``chunk``, ``blank``, ...) and task, both success counts and whether the
  per-episode outcomes, lengths and returns agree.

Two runs of the same command on the same kind of machine agree everywhere when the pipeline is
deterministic; where they part, the first stage that differs says where to look.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def json_differences(a, b, prefix: str = "") -> list[str]:
    """Dotted key paths at which two parsed JSON values differ (a list differs as a whole)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b), key=str):
            path = f"{prefix}.{key}" if prefix else str(key)
            if key not in a or key not in b:
                out.append(path)
            else:
                out.extend(json_differences(a[key], b[key], path))
        return out
    return [] if a == b else [prefix or "(top level)"]


def compare_data(a: Path, b: Path) -> dict:
    files_a = {p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file()}
    files_b = {p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file()}
    differing = {}
    for rel in sorted(files_a & files_b):
        if _sha256(a / rel) == _sha256(b / rel):
            continue
        if rel.endswith(".json"):
            differing[rel] = json_differences(
                json.loads((a / rel).read_text()), json.loads((b / rel).read_text())
            )
        else:
            differing[rel] = "bytes differ"
    return {
        "files_compared": len(files_a & files_b),
        "identical": len(files_a & files_b) - len(differing),
        "differing": differing,
        "only_in_a": sorted(files_a - files_b),
        "only_in_b": sorted(files_b - files_a),
    }


def compare_weights(path_a: Path, path_b: Path) -> dict:
    from safetensors.numpy import load_file

    wa, wb = load_file(str(path_a)), load_file(str(path_b))
    shared = sorted(set(wa) & set(wb))
    diffs = [
        float(np.abs(wa[k].astype(np.float64) - wb[k].astype(np.float64)).max())
        if wa[k].shape == wb[k].shape
        else float("inf")  # fmt: skip
        for k in shared
    ]
    return {
        "tensors": len(shared),
        "identical": int(sum(d == 0.0 for d in diffs)),
        "max_abs_diff": max(diffs, default=0.0),
        "only_in_one": sorted(set(wa) ^ set(wb)),
    }


def compare_checkpoints(a: Path, b: Path) -> dict:
    """Every ``model.safetensors`` under ``train/`` and ``averaged/`` of both runs, keyed by its folder."""

    def found(run: Path) -> set[str]:
        return {
            p.parent.relative_to(run).as_posix()
            for sub in ("train", "averaged")
            if (run / sub).is_dir()
            for p in (run / sub).rglob("model.safetensors")
        }

    shared = sorted(found(a) & found(b), key=lambda n: (len(n), n))  # checkpoint-2000 before -10000
    return {
        name: compare_weights(a / name / "model.safetensors", b / name / "model.safetensors")
        for name in shared
    }


def compare_curve(a: Path, b: Path) -> dict:
    def by_candidate(run: Path) -> dict:
        return {Path(p["folder"]).name: p["success"] for p in json.loads((run / "curve.json").read_text())}

    ca, cb = by_candidate(a), by_candidate(b)
    chosen = [Path(json.loads((r / "selection.json").read_text())["folder"]).name for r in (a, b)]
    return {
        "candidates_agree": {name: ca[name] == cb[name] for name in ca if name in cb},
        "chosen_a": chosen[0],
        "chosen_b": chosen[1],
    }


def compare_final(a: Path, b: Path) -> dict:
    out = {}
    for report_a in sorted(a.glob("*/report.json")):
        report_b = b / report_a.parent.name / "report.json"
        if not report_b.exists():
            continue
        ta, tb = (json.loads(p.read_text())["tasks"] for p in (report_a, report_b))
        out[report_a.parent.name] = {
            task: {
                "successes_a": ta[task]["successes"],
                "successes_b": tb[task]["successes"],
                "episodes": [ta[task]["episodes"], tb[task]["episodes"]],
                "episodes_agree": all(
                    ta[task][key] == tb[task][key]
                    for key in ("episode_success", "episode_steps", "episode_returns")
                ),
            }
            for task in ta
            if task in tb
        }
    return out


def compare_runs(a: Path, b: Path) -> dict:
    """Every stage both runs have, compared (see the module docstring); a stage missing in either is left out."""
    stages = {
        "data": (compare_data, "data"),
        "checkpoints": (compare_checkpoints, "."),
        "curve": (compare_curve, "curve"),
        "final": (compare_final, "final"),
    }
    return {
        name: fn(a / sub, b / sub)
        for name, (fn, sub) in stages.items()
        if (a / sub).is_dir() and (b / sub).is_dir()
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_a", type=Path, help="a recipes.metaworld --workdir")
    p.add_argument("run_b", type=Path, help="another one")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    args = p.parse_args(argv)
    for run in (args.run_a, args.run_b):
        if not run.is_dir():
            p.error(f"{run} is not a folder (a recipes.metaworld --workdir)")
    text = json.dumps(compare_runs(args.run_a, args.run_b), indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
