"""Stage ``train``: ``spatialvla.train.pretrain --preset metaworld`` from scratch, one run per training
seed, side by side, each resumable (``--resume_from_checkpoint last``)."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .records import CORES, DATASET_KEY, record_training_seconds
from .views import SHIPPED_VIEWS, Views


def default_threads(num_seeds: int) -> int:
    """OMP threads per training process when ``num_seeds`` train at once on the ``CORES`` cores."""
    return max(1, CORES // num_seeds)


@dataclass(frozen=True)
class TrainRecipe:
    """What the training stage changes from the ``metaworld`` preset's pre-training defaults.

    ``ego3d_reso``: Ego3D sub-patch resolution (None keeps the preset's); ``crop_augment`` False: colour
    jitter only, no random-resized crop; ``depth_dropout`` > 0: that share of samples trains on a constant
    depth plane, of the ``depth_dropout_tasks`` (MetaWorld names; empty: all tasks) only.
    """

    ego3d_reso: int | None = None
    crop_augment: bool = True
    depth_dropout: float = 0.0
    depth_dropout_tasks: tuple[str, ...] = ()

    @classmethod
    def from_options(cls, options: dict) -> TrainRecipe:
        """The recipe of a run's non-default ``RECIPE_OPTIONS`` (``recipe_options`` or a recorded recipe)."""
        return cls(
            ego3d_reso=options.get("ego3d_reso"),
            crop_augment=not options.get("no_crop_augment", False),
            depth_dropout=float(options.get("depth_dropout", 0.0)),
            depth_dropout_tasks=tuple(options.get("depth_dropout_tasks") or ()),
        )

    def pretrain_flags(self) -> list[str]:
        """The ``spatialvla.train.pretrain`` options that express this recipe (none for the defaults)."""
        flags = [] if self.ego3d_reso is None else ["--ego3d_patch_reso", str(self.ego3d_reso)]
        flags += [] if self.crop_augment else ["--augment_crop", "False"]
        flags += ["--depth_dropout", f"{self.depth_dropout:g}"] if self.depth_dropout else []
        if self.depth_dropout_tasks:
            from spatialvla.sim.tasks import task_instruction

            flags += ["--depth_dropout_tasks", *[task_instruction(t) for t in self.depth_dropout_tasks]]
        return flags


def train_argv(
    data: Path,
    out: Path,
    max_steps: int,
    seed: int,
    recipe: TrainRecipe = TrainRecipe(),
    views: Views = SHIPPED_VIEWS,
) -> list[str]:
    """The pre-training command line of the shipped policy, changed by ``recipe`` and ``views``."""
    extra = recipe.pretrain_flags()
    return [
        "--preset",
        "metaworld",
        "--dataset",
        f"{DATASET_KEY}={data}",
        *views.pretrain_flags(),
        "--preload_frames",
        "--output_dir",
        str(out),
        "--max_steps",
        str(max_steps),
        "--per_device_train_batch_size",
        "32",
        "--learning_rate",
        "3e-3",
        "--lr_scheduler_type",
        "linear",
        "--warmup_steps",
        "90",
        "--weight_decay",
        "0.0",
        "--use_cpu",
        "--logging_steps",
        "25",
        "--save_steps",
        "1000",
        "--seed",
        str(seed),
        "--report_to",
        "none",
        "--resume_from_checkpoint",
        "last",
        *extra,
    ]


def train_dirs(work: Path, seeds: list[int]) -> dict[int, Path]:
    """{seed: training output folder}: ``train`` for the first seed (the single-seed layout), ``train-seedS``
    for the others."""
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds must be distinct training seeds, got {seeds}")
    return {s: work / ("train" if i == 0 else f"train-seed{s}") for i, s in enumerate(seeds)}


def stage_train(
    work: Path,
    data: Path,
    max_steps: int,
    seeds: list[int],
    threads: int,
    recipe: TrainRecipe = TrainRecipe(),
    views: Views = SHIPPED_VIEWS,
    frame_cache: Path | None = None,
) -> dict[int, Path]:
    """One ``spatialvla.train.pretrain`` run per seed, all at once with ``threads`` OMP threads each (a
    single seed streams its log; several write ``<folder>.log`` each). Raises naming the failed seeds.
    ``frame_cache``: the folder of the decoded frames every seed maps (``--frame_cache_dir``; one copy in
    memory for all seeds); it changes no sample."""
    dirs = train_dirs(work, seeds)
    pretrain = [sys.executable, "-m", "spatialvla.train.pretrain"]
    cache = [] if frame_cache is None else ["--frame_cache_dir", str(frame_cache)]
    argvs = {
        s: [*pretrain, *train_argv(data, d, max_steps, s, recipe, views), *cache] for s, d in dirs.items()
    }
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    procs = {}
    if len(seeds) == 1:
        print("+", shlex.join(argvs[seeds[0]]), flush=True)
        procs[seeds[0]] = subprocess.Popen(argvs[seeds[0]], env=env)
        logs = {seeds[0]: "the output above"}
    else:
        logs = {s: d.with_name(d.name + ".log") for s, d in dirs.items()}
        for s, argv in argvs.items():
            print("+", " ".join(argv), f"> {logs[s]}", flush=True)
            with open(logs[s], "a") as fh:
                procs[s] = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, env=env)
    failed = wait_timing_invocation(procs, work)
    if failed:
        names = ", ".join(str(logs[s]) for s in failed)
        raise RuntimeError(f"training failed for seeds {failed}; see {names}")
    return dirs


def wait_timing_invocation(procs: dict[int, subprocess.Popen], work: Path, heartbeat_s: float = 30.0) -> list:
    """Wait for the training processes, writing this invocation's wall seconds so far into ``recipe.json``
    (``train_invocations[-1]["seconds"]``) every ``heartbeat_s``: a run killed mid-way keeps its time to
    within ``heartbeat_s``, so a resumed run's budget counts every invocation. Kills the processes if the
    wait is interrupted. Returns the keys of the processes that failed."""
    start = time.perf_counter()
    try:
        while running := [p for p in procs.values() if p.poll() is None]:
            try:
                running[0].wait(timeout=heartbeat_s)
            except subprocess.TimeoutExpired:
                pass
            record_training_seconds(work, time.perf_counter() - start)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    record_training_seconds(work, time.perf_counter() - start)
    return [k for k, p in procs.items() if p.returncode != 0]
