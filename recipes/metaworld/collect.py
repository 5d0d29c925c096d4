"""Stage ``collect``: scripted-expert demos with ``spatialvla-collect`` (train configurations of seed 0)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .records import COLLECT, TASKS
from .runner import run_command
from .views import Views


def collect_dataset(
    out: Path,
    tasks: list[str],
    episodes: list[str],
    camera: str,
    crop: tuple[float, float, float, float] | None,
    action_scale_m: float | None = None,
    action_noise_m: float | None = None,
    views: Views | None = None,
) -> Path:
    """``spatialvla-collect`` into ``out`` with the shipped recipe's workers, seed, image size and episode
    limit (skipped when ``out`` already holds a dataset). ``action_scale_m``: the robot's largest step
    (None: MetaWorld's); ``action_noise_m``: executed-action noise (None: the recipe's); ``views``: several
    cameras (their ``--cameras`` / ``--crop`` replace ``camera`` / ``crop``)."""
    if (out / "meta" / "info.json").exists():
        check_collected_views(out, views)
        print(f"collect: {out} exists, skipped")
        return out
    c = COLLECT
    noise_m = c["action_noise_m"] if action_noise_m is None else action_noise_m
    argv = [
        sys.executable, "-m", "spatialvla.sim.collect", "--tasks", *tasks, "--episodes", *episodes,
        "--action-noise-m", str(noise_m), "--workers", str(c["workers"]), "--seed", str(c["seed"]),
        "--image-size", str(c["image_size"]), "--max-steps", str(c["max_steps"]),
        "--depth-storage", c["depth_storage"], "--out", str(out), "--overwrite",
    ]  # fmt: skip
    if views is not None and views.several:
        argv += views.collect_flags()
    else:
        argv += ["--camera", camera]
        if crop is not None:
            argv += ["--crop", ",".join(str(v) for v in crop)]
    if action_scale_m is not None:
        argv += ["--action-scale-m", str(action_scale_m)]
    run_command(argv)
    return out


def stage_collect(work: Path, action_noise_m: float | None = None, views: Views | None = None) -> Path:
    return collect_dataset(
        work / "data",
        TASKS,
        COLLECT["episodes"],
        COLLECT["camera"],
        COLLECT["crop"],
        action_noise_m=action_noise_m,
        views=views,
    )


def check_collected_views(data: Path, views: Views | None) -> None:
    """A dataset kept from an earlier collection must hold the features these views train on."""
    if views is None or not views.several:
        return
    features = json.loads((data / "meta" / "info.json").read_text()).get("features", {})
    missing = [f"observation.images.{c}" for c in views.cameras if f"observation.images.{c}" not in features]
    if missing:
        raise ValueError(
            f"{data} was collected without {missing} (its cameras: "
            f"{sorted(k for k in features if k.startswith('observation.images.'))}); use another --workdir"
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
