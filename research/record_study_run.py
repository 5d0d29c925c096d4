"""Append one several-camera study run to the research record (``results/runs.jsonl``) from its run folder.

    python research/record_study_run.py --run-id two-views-4k-seed1 --workdir runs/abl-views2-s1 \\
        --reports runs/abl-views2-s1-final-a/report.json runs/abl-views2-s1-final-b/report.json \\
        --variant "two views, no state" --seed 1 --commit 0eb9410 --title "..." --diff "..." --finding "..."

Reads the run folder the MetaWorld recipe wrote (``recipe.json``: the command and every training invocation's
wall seconds; ``timing.json``: the collection's seconds; ``data/meta/collect.json``: the frame count;
``train/checkpoint-<steps>/trainer_state.json``: the training log) and the held-out evaluation reports of
``spatialvla-eval`` (one per process when the tasks were split). Copies them into ``results/raw/<run-id>/``
(``chunk_report.json`` holds the tasks of every report), appends the record with ``views_study`` set, and
refuses a run id already in the record or a report set that is not the study's five tasks.
``python research/make_results.py`` then renders the study table from it.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAIN_LOG_KEYS = ("step", "loss", "action_accuracy", "action_l1", "learning_rate", "grad_norm")


def _make_results():
    """``research/make_results.py`` (the renderer: the one list of the study's tasks and rows)."""
    spec = importlib.util.spec_from_file_location("make_results", Path(__file__).with_name("make_results.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_RENDERER = _make_results()
STUDY_TASKS = _RENDERER.METAWORLD_TASKS
STUDY_VARIANTS = _RENDERER.VIEWS_VARIANTS


def merged_tasks(reports: list[Path]) -> dict:
    """``{task: report entry}`` of every report; a task in two reports, or not the study's five, raises."""
    tasks: dict = {}
    for path in reports:
        for task, result in json.loads(path.read_text())["tasks"].items():
            if task in tasks:
                raise ValueError(f"task {task!r} is in two reports ({path} and an earlier one)")
            tasks[task] = result
    if sorted(tasks) != sorted(STUDY_TASKS):
        raise ValueError(f"the reports hold the tasks {sorted(tasks)}; the study needs {list(STUDY_TASKS)}")
    return {t: tasks[t] for t in STUDY_TASKS}


def train_log(trainer_state: Path) -> dict:
    """The training-batch metrics of a Trainer state (one row per logging step)."""
    history = json.loads(trainer_state.read_text())["log_history"]
    rows = [{k: row[k] for k in TRAIN_LOG_KEYS if k in row} for row in history if "loss" in row]
    return {"source": "trainer_state.json log_history (training-batch metrics, teacher-forced)", "log": rows}


def study_command(recipe: dict, work: str, policy: str) -> str:
    """The recipe's training command for ``work`` and the evaluation that produced the reports."""
    train = recipe["command"].replace("runs/metaworld", work)
    tasks = " ".join(STUDY_TASKS)
    return (
        f"{train} --stages train; then spatialvla-eval --policy {policy} --tasks {tasks} --episodes 50 "
        "--seed 0 --num-envs 10 (metaworld.json written as the final stage writes it)"
    )


def build_record(args: argparse.Namespace, root: Path = ROOT) -> tuple[dict, dict[str, object]]:
    """The record of one study run and ``{raw file name: JSON content}`` to write beside it."""
    work = Path(args.workdir)
    work_abs = work if work.is_absolute() else root / work
    recipe = json.loads((work_abs / "recipe.json").read_text())
    timing = json.loads((work_abs / "timing.json").read_text())
    collect = json.loads((work_abs / "data/meta/collect.json").read_text())
    steps = int(recipe["options"]["max_steps"])
    checkpoint = work_abs / "train" / f"checkpoint-{steps}"
    policy = f"{args.workdir.rstrip('/')}/train/checkpoint-{steps}"
    tasks_report = merged_tasks([Path(p) for p in args.reports])
    tasks = {
        t: {
            "successes": r["successes"],
            "episodes": r["episodes"],
            "wilson95": [round(v, 4) for v in r["ci95"]],
        }
        for t, r in tasks_report.items()
    }
    invocations = recipe["train_invocations"]
    raw_dir = f"results/raw/{args.run_id}"
    raw = {
        "chunk_report.json": {
            "tasks": tasks_report,
            "policy": policy,
            "seed": 0,
            "note": "spatialvla-eval, 50 held-out configurations per task, seed 0, 10 environments in lockstep",
        },
        "recipe.json": recipe,
        "timing.json": timing,
        "collect.json": collect,
        "train_log.json": train_log(checkpoint / "trainer_state.json"),
    }
    mean = sum(t["successes"] for t in tasks.values()) / sum(t["episodes"] for t in tasks.values())
    record = {
        "kind": "metaworld-run",
        "run_id": args.run_id,
        "title": args.title,
        "date": args.date,
        "commit": args.commit,
        "commit_role": args.commit_role,
        "recipe_diff": list(args.diff),
        "command": study_command(recipe, args.workdir.rstrip("/"), policy),
        "budget": {
            "collect_s": timing.get("collect_s"),
            "train_s": round(sum(i["seconds"] for i in invocations), 1),
            "frames": collect["frames"],
            "steps": steps,
            "threads": invocations[-1]["threads"],
            "cpu_kernels": invocations[-1]["machine"]["cpu_capability"],
            "note": args.note,
        },
        "evaluation": "test: seed 0, the same 50 held-out configurations per task, chunk execution, 200-step limit",
        "candidates": [
            {
                "name": f"step {steps:,} (last)",
                "chosen": True,
                "tasks": tasks,
                "source": {"file": f"{raw_dir}/chunk_report.json", "keys": ["tasks"]},
            }
        ],
        "checks": {},
        "vision_check": "not measured (a study run)",
        "shipped": False,
        "status": "several-camera study, not shipped",
        "outcome": f"mean {mean:.2f} over the five tasks; "
        + ", ".join(f"{t} {v['successes']}/{v['episodes']}" for t, v in tasks.items()),
        "findings": list(args.finding),
        "raw": [f"{raw_dir}/chunk_report.json", f"{raw_dir}/train_log.json"],
        "curve": None,
        "failures": None,
        "views_study": {"variant": args.variant, "seed": args.seed},
    }
    return record, raw


def append_record(record: dict, raw: dict[str, object], root: Path = ROOT) -> Path:
    """Write the raw files and append ``record`` to ``results/runs.jsonl`` under ``root``."""
    runs_path = root / "results" / "runs.jsonl"
    known = [json.loads(line)["run_id"] for line in runs_path.read_text().splitlines() if line.strip()]
    if record["run_id"] in known:
        raise ValueError(f"run id {record['run_id']!r} is already in {runs_path}: choose another --run-id")
    raw_dir = root / "results" / "raw" / record["run_id"]
    if raw_dir.exists():
        shutil.rmtree(raw_dir)
    raw_dir.mkdir(parents=True)
    for name, content in raw.items():
        (raw_dir / name).write_text(json.dumps(content, indent=None if name == "train_log.json" else 1))
    with open(runs_path, "a") as fh:
        fh.write(json.dumps(record) + "\n")
    return runs_path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run-id", required=True, help="the record's id (also its raw folder's name)")
    p.add_argument("--workdir", required=True, help="the run folder, relative to the repository root")
    p.add_argument("--reports", nargs="+", required=True, help="spatialvla-eval report.json files")
    p.add_argument("--variant", required=True, choices=STUDY_VARIANTS, help="the study row")
    p.add_argument("--seed", type=int, required=True, help="the training seed")
    p.add_argument("--title", required=True)
    p.add_argument("--commit", required=True, help="the commit the run trained with")
    p.add_argument("--commit-role", default="the code the run trained and was evaluated with")
    p.add_argument("--note", default="", help="how the budget was spent (pauses, resumes, shared cores)")
    p.add_argument("--diff", action="append", default=[], help="one difference from the shipped recipe")
    p.add_argument("--finding", action="append", default=[], help="one finding (repeat)")
    p.add_argument("--date", default=datetime.date.today().isoformat())
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    record, raw = build_record(args)
    path = append_record(record, raw)
    print(f"appended {record['run_id']} to {path}: {record['outcome']}")
    print("then: python research/make_results.py && python research/plot_views_study.py")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
