"""Stage ``curve``: every seed's checkpoints (and the average of its last saves) closed loop on the
validation configurations (seed 1), and the choice of the candidate to ship."""

from __future__ import annotations

import json
from pathlib import Path

from spatialvla.atomic import write_json
from spatialvla.train.checkpoints import average_checkpoints, checkpoint_step, list_checkpoints

from .evaluate import cached_eval, write_camera
from .records import CURVE_SEED, TASKS
from .runner import parallel

SELECT_TARGET = 0.8  # the per-task success bar; selection counts the tasks at or above it
SELECT_RULE = (
    f"most tasks at >= {SELECT_TARGET:.0%} success, then the higher mean success, then the later step, "
    "then a plain checkpoint over an average"
)


def select_candidate(points: list[dict], target: float = SELECT_TARGET) -> dict:
    """The validation point to ship: the most tasks at ``>= target`` success, then the higher mean success,
    then the later step, then a plain checkpoint over an average (``points``: ``stage_curve``'s)."""
    if not points:
        raise ValueError("select_candidate: no evaluated candidates (run the curve stage first)")

    def score(p: dict) -> tuple:
        at_target = sum(v >= target for v in p["success"].values())
        return at_target, p["mean_success"], p["step"], p.get("kind") == "checkpoint"

    return max(points, key=score)


def curve_candidates(
    work: Path, train_dir: Path, every: int, average_last: int, prefix: str = ""
) -> list[tuple[str, int, Path]]:
    """``(kind, step, folder)``: the checkpoints at multiples of ``every`` steps and the last one
    (``"checkpoint"``), and the average of the last ``average_last`` saved checkpoints (``"average"``, at
    the last step, in ``work/averaged/<prefix>average-A-B``; none when ``average_last < 2``)."""
    ckpts = list_checkpoints(train_dir)
    if not ckpts:
        raise FileNotFoundError(f"no checkpoint-N folders in {train_dir} (run the train stage first)")
    out = [
        ("checkpoint", checkpoint_step(c), c)
        for c in ckpts
        if checkpoint_step(c) % every == 0 or c == ckpts[-1]
    ]
    if average_last >= 2:
        tail = ckpts[-average_last:]
        name = f"{prefix}average-{checkpoint_step(tail[0])}-{checkpoint_step(tail[-1])}"
        out.append(
            ("average", checkpoint_step(tail[-1]), average_checkpoints(tail, work / "averaged" / name))
        )
    return out


def seed_prefix(seed: int, seeds: list[int]) -> str:
    """Name prefix of a seed's candidates: none for the first seed (the single-seed names), else ``seedS-``."""
    return "" if seed == seeds[0] else f"seed{seed}-"


def candidate_label(prefix: str, folder: Path) -> str:
    """A candidate's name across seeds (its evaluation folder under ``curve/``): ``prefix`` + folder name."""
    return folder.name if folder.name.startswith(prefix) else prefix + folder.name


def stage_curve(
    work: Path, dirs: dict[int, Path], episodes: int, every: int, average_last: int, jobs: int
) -> list[dict]:
    """Every seed's candidates (``curve_candidates``; ``dirs``: {seed: training folder}) on held-out
    configurations of seed 1, ``jobs`` evaluations at a time; writes ``curve/curve.json`` and
    ``curve/selection.json`` (``select_candidate``'s choice among all seeds' candidates)."""
    seeds = list(dirs)
    candidates = [
        (seed, seed_prefix(seed, seeds), *c)
        for seed, d in dirs.items()
        for c in curve_candidates(work, d, every, average_last, seed_prefix(seed, seeds))
    ]
    extra = ("--videos", "0", "--quiet")
    from .views import Views

    views = Views.of_run(work)
    for *_, folder in candidates:
        write_camera(folder, views=views)
    outs = [work / "curve" / candidate_label(pre, folder) for _, pre, _, _, folder in candidates]
    reports = parallel(
        jobs,
        [
            (lambda f=folder, o=out: cached_eval(f, TASKS, episodes, CURVE_SEED, o, *extra))
            for (*_, folder), out in zip(candidates, outs)
        ],
    )
    points = [
        {
            "kind": kind,
            "step": step,
            "seed": seed,
            "folder": str(folder),
            "success": {t: r["success_rate"] for t, r in rep["tasks"].items()},
            "mean_success": rep["mean_success_rate"],
        }
        for (seed, _, kind, step, folder), rep in zip(candidates, reports)
    ]
    write_json(work / "curve" / "curve.json", points)
    chosen = select_candidate(points)
    write_json(work / "curve" / "selection.json", {**chosen, "rule": SELECT_RULE, "target": SELECT_TARGET})
    print(f"curve: chose {chosen['kind']} {Path(chosen['folder']).name} (validation {chosen['success']})")
    return points


def read_selection(work: Path) -> dict | None:
    """``curve/selection.json`` (the candidate ``stage_curve`` chose), or None before the curve stage."""
    selection = work / "curve" / "selection.json"
    return json.loads(selection.read_text()) if selection.exists() else None


def selected_policy(work: Path, train_dir: Path) -> Path:
    """The candidate ``stage_curve`` chose, else the last checkpoint."""
    chosen = read_selection(work)
    if chosen is not None:
        return Path(chosen["folder"])
    print("no curve/selection.json (curve stage not run): using the last checkpoint")
    return list_checkpoints(train_dir)[-1]
