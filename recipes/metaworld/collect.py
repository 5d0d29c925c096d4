"""Stage ``collect``: scripted-expert demos with ``spatialvla-collect`` (train configurations of seed 0)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .records import COLLECT, TASKS
from .runner import run_command


def collect_dataset(
    out: Path,
    tasks: list[str],
    episodes: list[str],
    camera: str,
    crop: tuple[float, float, float, float] | None,
    action_scale_m: float | None = None,
    action_noise_m: float | None = None,
) -> Path:
    """``spatialvla-collect`` into ``out`` with the shipped recipe's workers, seed, image size and episode
    limit (skipped when ``out`` already holds a dataset). ``action_scale_m``: the robot's largest step
    (None: MetaWorld's); ``action_noise_m``: executed-action noise (None: the recipe's)."""
    if (out / "meta" / "info.json").exists():
        print(f"collect: {out} exists, skipped")
        return out
    c = COLLECT
    noise_m = c["action_noise_m"] if action_noise_m is None else action_noise_m
    argv = [
        sys.executable, "-m", "spatialvla.sim.collect", "--tasks", *tasks, "--episodes", *episodes,
        "--action-noise-m", str(noise_m), "--workers", str(c["workers"]), "--seed", str(c["seed"]),
        "--image-size", str(c["image_size"]), "--camera", camera, "--max-steps", str(c["max_steps"]),
        "--depth-storage", c["depth_storage"], "--out", str(out), "--overwrite",
    ]  # fmt: skip
    if crop is not None:
        argv += ["--crop", ",".join(str(v) for v in crop)]
    if action_scale_m is not None:
        argv += ["--action-scale-m", str(action_scale_m)]
    run_command(argv)
    return out


def stage_collect(work: Path, action_noise_m: float | None = None) -> Path:
    return collect_dataset(
        work / "data",
        TASKS,
        COLLECT["episodes"],
        COLLECT["camera"],
        COLLECT["crop"],
        action_noise_m=action_noise_m,
    )


def demo_counts() -> dict[str, int]:
    """{task: successful demos} the collect stage asks for."""
    from spatialvla.sim.collect import parse_episodes

    return parse_episodes(COLLECT["episodes"], TASKS)


def collected_noise_m(work: Path) -> float:
    """The executed-action noise (metres/step) the run's data was collected with (``meta/collect.json``)."""
    summary = work / "data" / "meta" / "collect.json"
    if not summary.exists():
        raise FileNotFoundError(f"{summary} is missing: run the collect stage first")
    return float(json.loads(summary.read_text())["action_noise_m"])
