"""Wall time of ``--help`` for every console script and ``python -m spatialvla.train.*`` module.

    python bench/bench_cli_help.py [--repeats 3]

Each command runs in a fresh interpreter the way it runs for a user: a console script as pip's generated
script does (``sys.exit(function())`` with the ``pyproject.toml`` target), a module as ``python -m``.
Prints JSON: per command the median wall seconds over ``--repeats`` runs (interpreter start included),
the median CPU seconds of the process (user + system: close to the wall time on an idle core, so a
shared, busy machine still gives a fair number), whether torch / transformers were imported, and the
bare interpreter's start for reference.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]
TRAIN_MODULES = (
    "spatialvla.train.pretrain",
    "spatialvla.train.finetune",
    "spatialvla.train.merge_lora",
    "spatialvla.train.stats",
    "spatialvla.train.dataset_cli",
)
_REPORT = "print(json.dumps({m: m in sys.modules for m in ('torch', 'transformers')}))"


def command_code(command: str, scripts: dict[str, str]) -> str:
    """Python source that runs ``command --help`` as a user would, then prints the module report."""
    if command in scripts:
        module, function = scripts[command].split(":")
        return (
            f"import json, sys\nfrom {module} import {function}\nsys.argv[0] = {command!r}\n"
            f"status = {function}()\nsys.stdout.flush()\n{_REPORT}"
        )
    return (
        "import json, runpy, sys\ntry:\n"
        f"    runpy.run_module({command!r}, run_name='__main__', alter_sys=True)\n"
        f"except SystemExit:\n    pass\nsys.stdout.flush()\n{_REPORT}"
    )


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def time_command(code: str, args: list[str], repeats: int) -> tuple[float, float, dict]:
    """(median wall s, median CPU s, the module report) of ``python -c code *args``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    times, cpu, loaded = [], [], {}
    for _ in range(repeats):
        c0, t0 = _children_cpu_s(), time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, cwd=ROOT.parent
        )
        times.append(time.perf_counter() - t0)
        cpu.append(_children_cpu_s() - c0)
        if proc.returncode != 0:
            raise RuntimeError(f"{code!r} failed: {proc.stderr[-2000:]}")
        loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    return statistics.median(times), statistics.median(cpu), loaded


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per command (the median is reported)")
    args = parser.parse_args()
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    bare, bare_cpu, _ = time_command("import json, sys\n" + _REPORT, [], args.repeats)
    rows = {}
    for command in [*scripts, *TRAIN_MODULES]:
        seconds, cpu_s, loaded = time_command(command_code(command, scripts), ["--help"], args.repeats)
        name = command if command in scripts else f"python -m {command}"
        rows[name] = {
            "seconds": round(seconds, 3),
            "cpu_s": round(cpu_s, 3),
            "torch": loaded["torch"],
            "transformers": loaded["transformers"],
        }
    start = {"seconds": round(bare, 3), "cpu_s": round(bare_cpu, 3)}
    print(json.dumps({"python_start": start, "repeats": args.repeats, "help": rows}, indent=2))


if __name__ == "__main__":
    main()
