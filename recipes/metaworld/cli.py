"""The command line of the MetaWorld recipe (``python -m recipes.metaworld``): options and the stage loop."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from spatialvla.atomic import write_json
from spatialvla.train.checkpoints import list_checkpoints

from .collect import stage_collect
from .evaluate import final_reports, stage_final
from .export import stage_export
from .records import (
    COLLECT,
    DEFAULT_EXPORT,
    FINAL_FOLDERS,
    MAX_STEPS,
    SEEDS,
    TASKS,
    recipe_options,
    record_recipe,
    recorded_command,
)
from .report import measured_budget, plot_learning_curve, training_text, write_final_summary
from .select import selected_policy, stage_curve
from .train import TrainRecipe, default_threads, stage_train, train_dirs
from .views import Views

DESCRIPTION = (
    "Reproduce the shipped MetaWorld policy (examples/metaworld_policy) from nothing, on a CPU: collect, "
    "train, curve (validation choice), final (held-out test), export (Hub folder + card)."
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m recipes.metaworld", description=DESCRIPTION)
    p.add_argument("--workdir", default="runs/metaworld", help="data, checkpoints and evaluations go here")
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help="training steps (batch 32)")
    p.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=list(SEEDS),
        help="training seeds, trained at the same time; the curve stage chooses among all their candidates",
    )
    p.add_argument(
        "--threads", type=int, default=None, help="OMP threads per training process (default: 2 cores shared)"
    )
    p.add_argument(
        "--frame-cache",
        default=None,
        help="folder of the decoded training frames, memory-mapped and shared by the seeds (default: "
        "<workdir>/frame-cache; point runs on copies of one collection at one folder to share it)",
    )
    p.add_argument(
        "--action-noise-m",
        type=float,
        default=COLLECT["action_noise_m"],
        help="collect: std (metres/step) of the executed-action noise (the stored expert action stays clean)",
    )
    p.add_argument(
        "--ego3d-reso",
        type=int,
        default=None,
        help="Ego3D sub-patch resolution r of the new model (r x r block-mean depths per 16-px patch; "
        "default: the metaworld preset's)",
    )
    p.add_argument(
        "--no-crop-augment",
        action="store_true",
        help="train with colour jitter only, no random-resized crop (evaluation renders the whole crop-free frame)",
    )
    p.add_argument(
        "--depth-dropout",
        type=float,
        default=0.0,
        help="probability in [0, 1) that a training sample's depth map is replaced by one plane at its median "
        "depth (what --blank-depth evaluates), so the policy must also find targets from colour",
    )
    p.add_argument(
        "--depth-dropout-tasks",
        nargs="+",
        default=[],
        choices=TASKS,
        help="with --depth-dropout: apply it to these tasks' samples only (default: all tasks)",
    )
    p.add_argument(
        "--cameras",
        nargs="+",
        default=[COLLECT["camera"]],
        metavar="CAMERA",
        help="MetaWorld cameras the policy sees, in view order (default: the shipped one, corner4 with the "
        "workspace crop; others are rendered whole); several: per-camera features and robot-frame Ego3D",
    )
    p.add_argument(
        "--state",
        action="store_true",
        help="the policy also takes the robot state (hand position, gripper opening; never object or goal)",
    )
    p.add_argument(
        "--no-extrinsics",
        action="store_true",
        help="with several cameras: keep each view's Ego3D points in its own camera frame (no common frame)",
    )
    p.add_argument("--no-ego3d", action="store_true", help="train without the Ego3D position encoding")
    p.add_argument(
        "--curve-episodes", type=int, default=10, help="validation (seed 1) episodes per task and candidate"
    )
    p.add_argument("--curve-every", type=int, default=2000, help="evaluate checkpoints at multiples of this")
    p.add_argument(
        "--average-last",
        type=int,
        default=4,
        help="also evaluate the weight average of the last N saved checkpoints (< 2: none)",
    )
    p.add_argument("--eval-jobs", type=int, default=2, help="evaluation processes at a time (1 thread each)")
    p.add_argument("--final-episodes", type=int, default=50, help="held-out episodes per task, final model")
    p.add_argument(
        "--compare-episodes", type=int, default=20, help="per task, for the other chunk executions"
    )
    p.add_argument(
        "--final-runs",
        nargs="+",
        default=["main", "last", "blank", "receding"],
        choices=list(FINAL_FOLDERS),
        help="main: the shipped setting; last: the last checkpoint, shipped setting; blank: the vision check; "
        "blank_depth / blank_both: constant depth (image kept) / both constant; "
        "receding / ensemble: chunk-execution comparisons",
    )
    p.add_argument("--export", default=str(DEFAULT_EXPORT), help="Hub folder to write")
    p.add_argument(
        "--card-note",
        default=None,
        help="export: a markdown file whose text the model card carries under its Provenance heading",
    )
    p.add_argument(
        "--card-limitations",
        default=None,
        help="export: a text file, one limitation per line (a leading '- ' is dropped), which the model card "
        "lists before the recipe's standard ones",
    )
    p.add_argument(
        "--stages",
        nargs="+",
        default=list(STAGES),
        choices=list(STAGES),
    )
    return p


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse bad options at parse time, before any stage runs or any folder is made."""
    try:  # the augmentation's own check, now rather than after the collection stage
        from spatialvla.train.data import AugmentConfig

        AugmentConfig(depth_dropout=args.depth_dropout, depth_dropout_tasks=args.depth_dropout_tasks)
    except ValueError as err:
        parser.error(f"--depth-dropout / --depth-dropout-tasks: {err}")
    if args.card_note is not None and not Path(args.card_note).is_file():
        parser.error(
            f"--card-note: {args.card_note} is not a file (a markdown file for the card's Provenance text)"
        )
    if args.card_limitations is not None and not Path(args.card_limitations).is_file():
        parser.error(f"--card-limitations: {args.card_limitations} is not a file (one limitation per line)")


def run_collect(args: argparse.Namespace, parser: argparse.ArgumentParser, work: Path) -> None:
    stage_collect(work, args.action_noise_m, Views.from_options(vars(args)))


def run_train(args: argparse.Namespace, parser: argparse.ArgumentParser, work: Path) -> None:
    threads = args.threads or default_threads(len(args.seeds))
    options = recipe_options(args, parser)
    record_recipe(work, options, threads)
    recipe = TrainRecipe.from_options(options)
    frame_cache = Path(args.frame_cache) if args.frame_cache else work / "frame-cache"
    views = Views.from_options(options)
    stage_train(work, work / "data", args.max_steps, args.seeds, threads, recipe, views, frame_cache)


def run_curve(args: argparse.Namespace, parser: argparse.ArgumentParser, work: Path) -> None:
    dirs = train_dirs(work, args.seeds)
    points = stage_curve(work, dirs, args.curve_episodes, args.curve_every, args.average_last, args.eval_jobs)
    plot_learning_curve(work, dirs, points, work / "learning_curve.png")


def run_final(args: argparse.Namespace, parser: argparse.ArgumentParser, work: Path) -> None:
    first_dir = train_dirs(work, args.seeds)[args.seeds[0]]
    policy, last = selected_policy(work, first_dir), list_checkpoints(first_dir)[-1]
    stage_final(
        work, policy, last, args.final_episodes, args.compare_episodes, args.final_runs, args.eval_jobs
    )
    write_final_summary(work, final_reports(work, policy, last))


def read_limitations(path: str | None) -> list[str]:
    """The limitation bullets of a ``--card-limitations`` file (none without one)."""
    if path is None:
        return []
    lines = (line.strip() for line in Path(path).read_text().splitlines())
    return [line.removeprefix("- ").strip() for line in lines if line]


def run_export(args: argparse.Namespace, parser: argparse.ArgumentParser, work: Path) -> None:
    dirs = train_dirs(work, args.seeds)
    first_dir = dirs[args.seeds[0]]
    policy = selected_policy(work, first_dir)
    final = final_reports(work, policy, list_checkpoints(first_dir)[-1])
    budget = measured_budget(work, dirs)
    options = recipe_options(args, parser)
    command, training = recorded_command(work, options), training_text(work, options)
    note = Path(args.card_note).read_text() if args.card_note else ""
    limitations = read_limitations(args.card_limitations)
    stage_export(work, policy, final, Path(args.export), budget, command, training, note, limitations)


STAGES = {
    "collect": run_collect,
    "train": run_train,
    "curve": run_curve,
    "final": run_final,
    "export": run_export,
}


def main(argv: list[str] | None = None) -> int:
    """Run the chosen ``--stages`` in order; each stage's wall seconds add up in ``timing.json``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    check_args(parser, args)
    work = Path(args.workdir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    timing_path = work / "timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.exists() else {}
    for stage in args.stages:
        t0 = time.perf_counter()
        STAGES[stage](args, parser, work)
        timing[f"{stage}_s"] = round(timing.get(f"{stage}_s", 0) + time.perf_counter() - t0, 1)
        write_json(timing_path, timing)
    return 0
