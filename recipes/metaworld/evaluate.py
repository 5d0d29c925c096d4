"""Closed-loop evaluation with ``spatialvla-eval`` (cached per output folder), and stage ``final``: the
chosen candidate on the held-out test configurations, the vision and depth checks, the chunk-execution
comparison and the last plain checkpoint."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .records import COLLECT, DATASET_KEY, FINAL_FOLDERS, FINAL_SEED, TASKS, VISION_CHECK_TASKS
from .runner import parallel, run_command


def write_camera(
    folder: Path,
    tasks: list[str] | None = None,
    camera: str | None = None,
    crop: tuple[float, float, float, float] | None = None,
    unnorm_key: str = DATASET_KEY,
    action_scale_m: float | None = None,
    views=None,
) -> None:
    """``metaworld.json``: the cameras (and robot step) the policy was trained with (``spatialvla-eval``
    reads it): ``camera`` (the first), ``cameras`` (names in view order), ``camera_specs``; defaults: the
    shipped policy's one camera (``views``: a :class:`~recipes.metaworld.views.Views` of several)."""
    from .views import Views

    c = COLLECT
    if views is None or not views.several:
        name, crop = (camera, crop) if camera else (c["camera"], c["crop"])
        views = Views(cameras=(name,))
        spec = {"name": name, "image_size": c["image_size"], "crop": list(crop) if crop else None}
        cams = {"camera": spec, "cameras": [name], "camera_specs": [spec]}
    else:
        cams = views.metaworld_json()
    meta = {
        "tasks": list(tasks or TASKS),
        **cams,
        "state_dim": 4 if views.state else 0,
        "max_steps": c["max_steps"],
        "unnorm_key": unnorm_key,
    }
    if action_scale_m is not None:
        meta["action_scale_m"] = float(action_scale_m)
    (folder / "metaworld.json").write_text(json.dumps(meta, indent=2))


def eval_argv(policy: Path, tasks: list[str], episodes: int, seed: int, out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "spatialvla.sim.evaluate",
        "--policy",
        str(policy),
        "--tasks",
        *tasks,
        "--episodes",
        str(episodes),
        "--seed",
        str(seed),
        "--out",
        str(out),
        "--num-envs",
        "10",
        *extra,
    ]


def evaluated(report: dict, policy: Path) -> bool:
    """Whether ``report`` (a ``spatialvla-eval`` report.json) evaluated the checkpoint folder ``policy``."""
    return Path(report.get("policy", "")).resolve() == policy.resolve()


def cached_eval(policy: Path, tasks: list[str], episodes: int, seed: int, out: Path, *extra: str) -> dict:
    """``spatialvla-eval`` into ``out`` (1 thread), skipped when ``out/report.json`` already holds the same
    policy, tasks, episode count and seed."""
    report = out / "report.json"
    if report.exists():
        cached = json.loads(report.read_text())
        same = (
            cached.get("seed") == seed
            and evaluated(cached, policy)
            and sorted(cached["tasks"]) == sorted(tasks)
            and all(r["episodes"] == episodes for r in cached["tasks"].values())
        )
        if same:
            return cached
        print(f"eval: {report} was for another policy, seed or episode count; re-running")
    run_command(eval_argv(policy, tasks, episodes, seed, out, *extra), env={"OMP_NUM_THREADS": "1"})
    return json.loads(report.read_text())


def stage_final(
    work: Path,
    policy: Path,
    last: Path,
    episodes: int,
    compare_episodes: int,
    names: list[str],
    jobs: int = 1,
) -> dict:
    """The shipped setting (chunk execution) of ``policy`` on ``episodes`` per task; the vision check
    (``--blank-image``) and the other chunk executions on ``compare_episodes`` per task (the first
    configurations of the same held-out list); ``last`` (the last plain checkpoint) in the shipped setting
    on the same ``episodes`` (skipped when it is ``policy``). ``names``: which of ``FINAL_FOLDERS`` to run
    (cached per run), ``jobs`` at a time. The vision check, and the depth checks (``blank_depth``: a constant
    depth map, image kept; ``blank_both``: both constant), run on the tasks whose goal or object moves in
    the image (reach, push)."""
    from .views import Views

    views = Views.of_run(work)
    write_camera(policy, views=views)
    write_camera(last, views=views)
    final = work / "final"
    runs = {
        "main": (policy, TASKS, episodes, ["--videos", "2"]),
        "blank": (policy, VISION_CHECK_TASKS, compare_episodes, ["--blank-image", "--videos", "1"]),
        "blank_depth": (policy, VISION_CHECK_TASKS, compare_episodes, ["--blank-depth", "--videos", "0"]),
        "blank_both": (
            policy,
            VISION_CHECK_TASKS,
            compare_episodes,
            ["--blank-image", "--blank-depth", "--videos", "0"],
        ),
        "receding": (policy, TASKS, compare_episodes, ["--execution", "receding", "--videos", "0"]),
        "ensemble": (policy, TASKS, compare_episodes, ["--execution", "ensemble", "--videos", "0"]),
        "last": (last, TASKS, episodes, ["--videos", "0"]),
    }
    names = [n for n in names if not (n == "last" and last.resolve() == policy.resolve())]
    calls = [
        (lambda r=runs[n], n=n: cached_eval(r[0], r[1], r[2], FINAL_SEED, final / FINAL_FOLDERS[n], *r[3]))
        for n in names
    ]
    return dict(zip(names, parallel(jobs, calls)))


def final_reports(work: Path, policy: Path, last: Path) -> dict:
    """The ``final`` stage's reports that belong in the card of ``policy``: each run of ``policy``, and
    ``last`` when it evaluated the last checkpoint. A report left from an earlier choice of candidate
    (another ``policy`` in ``report.json``) is skipped with a message, never shown as this policy's."""
    final = {}
    for name, folder in FINAL_FOLDERS.items():
        path = work / "final" / folder / "report.json"
        if not path.exists() or (name == "last" and last.resolve() == policy.resolve()):
            continue
        report = json.loads(path.read_text())
        expected = last if name == "last" else policy
        if not evaluated(report, expected):
            print(f"export: skipping {path}: it evaluated {report.get('policy')}, not {expected} "
                  f"(re-run the final stage with --final-runs {name})")  # fmt: skip
            continue
        final[name] = report
    return final
