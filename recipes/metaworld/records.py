"""The MetaWorld recipe's fixed settings and its run record (``recipe.json``).

The settings are the shipped policy's: tasks, collection (camera, crop, demos per task), the validation
and test seeds, the training seeds. ``recipe.json`` in a run folder holds the reproduction command, the
recipe options that differ from their defaults and, per training invocation (a resume adds one), the
machine and threads it ran on and its wall seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from pathlib import Path

from spatialvla.atomic import write_json

#: the clone's root (recipes/ is not installed: it runs from a clone)
REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_EXPORT = REPO_ROOT / "examples" / "metaworld_policy"

TASKS = ["reach", "push", "button-press-topdown", "drawer-close", "window-open"]
COLLECT = {
    # more configurations for the tasks whose targets move most (a run with 80 each memorised
    # configurations: reach 10%, push 0%) and for window-open (100 demos gave 0.76, 200 gave 0.96)
    "episodes": ["140", "reach=220", "push=220", "window-open=200"],
    "action_noise_m": 0.002,
    "workers": 2,
    "seed": 0,
    "image_size": 128,
    "camera": "corner4",
    "crop": (0.14, 0.28, 0.68, 0.68),
    "max_steps": 200,
    # the shipped weights were trained on lossless uint16 millimetres; LeRobot's depth video (the collect
    # default) is within 1.4 mm but not bit-equal, so the reproduction keeps the old storage
    "depth_storage": "uint16",
}
VISION_CHECK_TASKS = ["reach", "push"]
#: held-out configurations: seed 1 chooses the shipped candidate (validation), seed 0 measures it (test)
CURVE_SEED, FINAL_SEED = 1, 0
FINAL_FOLDERS = {
    "main": "chunk",
    "blank": "blank",
    "blank_depth": "blank_depth",
    "blank_both": "blank_both",
    "receding": "receding",
    "ensemble": "ensemble",
    "last": "last_checkpoint",
}
DATASET_KEY = "metaworld"
# training seeds of the shipped recipe; several (--seeds 0 1) train side by side, the 2 cores shared
SEEDS = (0,)
CORES = 2  # the development machine's; seeds training side by side share them

# the options that shape the trained and the chosen policy; a card's reproduction command lists those
# that differ from their defaults (the rest only change where files go and how much is evaluated)
RECIPE_OPTIONS = (
    "seeds", "max_steps", "threads", "action_noise_m", "ego3d_reso", "no_crop_augment", "depth_dropout",
    "depth_dropout_tasks", "cameras", "state", "no_extrinsics", "no_ego3d",
    "curve_episodes", "curve_every", "average_last",
)  # fmt: skip
COMMAND = "python -m recipes.metaworld --workdir runs/metaworld"
MAX_STEPS = 12000


def recipe_options(args: argparse.Namespace, parser: argparse.ArgumentParser) -> dict:
    """{dest: value} of the ``RECIPE_OPTIONS`` given with a value other than the parser's default."""
    return {k: getattr(args, k) for k in RECIPE_OPTIONS if getattr(args, k) != parser.get_default(k)}


def reproduction_command(options: dict) -> str:
    """The command line that trains and chooses the same policy as a run with these non-default options."""
    parts = [COMMAND]
    for dest, value in options.items():
        flag = "--" + dest.replace("_", "-")
        if isinstance(value, bool):  # a store_true switch (recipe_options lists it only when set)
            parts.append(flag)
            continue
        values = value if isinstance(value, (list, tuple)) else [value]
        parts.append(" ".join([flag, *(str(v) for v in values)]))
    return " ".join(parts)


def machine_info() -> dict:
    """What a training run's float rounding depends on: CPU model, logical cores, torch, its BLAS and the
    vector kernels ATen dispatches to on this CPU (``cpu_capability``: e.g. AVX2, AVX512)."""
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = re.findall(r"^model name\s*:\s*(.+)$", cpuinfo.read_text(), flags=re.M)
        cpu = names[0].strip() if names else cpu
    return {
        "cpu": cpu,
        "logical_cores": os.cpu_count(),
        "torch": torch.__version__,
        "mkl": bool(torch.backends.mkl.is_available()),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "python": platform.python_version(),
    }


def kernel_suffix(machine: dict) -> str:
    """``", AVX512 kernels"``; empty for a record from before ``cpu_capability`` was kept."""
    capability = machine.get("cpu_capability")
    return f", {capability} kernels" if capability else ""


def read_recipe(work: Path) -> dict | None:
    """The run's ``recipe.json`` (written by the train stage), or None for a run from before it."""
    path = work / "recipe.json"
    return json.loads(path.read_text()) if path.exists() else None


def _fixed_options(options: dict) -> dict:
    """The recipe options a resume must repeat: all but ``threads``."""
    return {k: v for k, v in options.items() if k != "threads"}


def record_recipe(work: Path, options: dict, threads: int) -> dict:
    """``recipe.json``: the run's reproduction command, its non-default recipe options and, per training
    invocation (a resume adds one), the machine and threads it ran on. A resume with other recipe options
    (``threads`` aside) is refused: its checkpoints would mix two recipes under one card."""
    record = read_recipe(work)
    if record is None:
        record = {"command": reproduction_command(options), "options": options, "train_invocations": []}
    elif (before := _fixed_options(record["options"])) != (now := _fixed_options(options)):
        raise ValueError(
            f"{work} was trained with the recipe options {before or 'all defaults'}, this command gives "
            f"{now or 'all defaults'}; re-run with the same options ({record['command']}) or use "
            "another --workdir"
        )
    record["train_invocations"].append(
        {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "threads": threads, "machine": machine_info()}
    )
    write_json(work / "recipe.json", record)
    return record


def recorded_command(work: Path, options: dict) -> str:
    """The reproduction command of ``recipe.json``, else the one these options give (runs before it)."""
    record = read_recipe(work)
    return record["command"] if record is not None else reproduction_command(options)


def record_training_seconds(work: Path, seconds: float) -> None:
    """Set the wall seconds of the newest ``train_invocations`` entry of ``recipe.json`` (if recorded)."""
    record = read_recipe(work)
    if record is None or not record["train_invocations"]:
        return
    record["train_invocations"][-1]["seconds"] = round(seconds, 1)
    write_json(work / "recipe.json", record)
