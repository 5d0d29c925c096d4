"""Reproduce the shipped MetaWorld policy (``examples/metaworld_policy``) from nothing, on a CPU.

    python -m spatialvla.examples.train_metaworld --workdir runs/metaworld

Stages (each resumable; re-running the command continues where it stopped):

1. ``collect``: scripted-expert demos with ``spatialvla-collect`` (train split of seed 0).
2. ``train``: ``spatialvla.train.pretrain --preset metaworld`` from scratch, one run per training seed
   (``--seeds``; the shipped recipe has one, seed 0) side by side, ``--resume_from_checkpoint last``.
3. ``curve``: every seed's checkpoints at multiples of ``--curve-every`` steps, plus the uniform weight
   average of its last ``--average-last`` saved checkpoints, closed-loop on held-out configurations of
   seed 1 (``--curve-episodes`` per task). Seed 1 is the validation seed: the shipped candidate is chosen on
   it among all seeds' candidates (most tasks at >= 80%, then the higher mean success, then the later
   step; ``curve/selection.json``), so selection never looks at the final test configurations.
4. ``final``: the chosen candidate on ``--final-episodes`` held-out configurations of seed 0, the vision
   check (``--blank-image``) on reach and push, the chunk-execution comparison, and the last plain
   checkpoint on the same episodes (what the run gives without selection).
5. ``export``: the Hub folder (model, processor, remote code, ``metaworld.json`` camera, model card with the
   measured table) and ``learning_curve.png``.

Budget measured on the 2-core development machine: see the model card (``examples/metaworld_policy/README.md``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ..atomic import write_json

HERE = Path(__file__).resolve().parent
DEFAULT_EXPORT = HERE / "metaworld_policy"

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
}
VISION_CHECK_TASKS = ["reach", "push"]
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
SELECT_TARGET = 0.8  # the per-task bar; selection counts the tasks at or above it
SELECT_RULE = (
    f"most tasks at >= {SELECT_TARGET:.0%} success, then the higher mean success, then the later step, "
    "then a plain checkpoint over an average"
)
DATASET_KEY = "metaworld"
# training seeds of the shipped recipe; several (--seeds 0 1) train side by side, the 2 cores shared
SEEDS = (0,)
CORES = 2  # the development machine's; seeds training side by side share them


# the options that shape the trained and the chosen policy; a card's reproduction command lists those
# that differ from their defaults (the rest only change where files go and how much is evaluated)
RECIPE_OPTIONS = (
    "seeds", "max_steps", "threads", "action_noise_m", "ego3d_reso", "no_crop_augment", "depth_dropout",
    "depth_dropout_tasks",
    "curve_episodes", "curve_every", "average_last",
)  # fmt: skip
COMMAND = "python -m spatialvla.examples.train_metaworld --workdir runs/metaworld"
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


def _kernels(machine: dict) -> str:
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


def training_text(work: Path, options: dict) -> str:
    """The card's sentence on how the policy was trained: optimiser, steps and augmentation (the recorded
    recipe's options, else ``options``)."""
    record = read_recipe(work)
    options = record["options"] if record is not None else options
    recipe = TrainRecipe.from_options(options)
    argv = train_argv(work / "data", work / "train", options.get("max_steps", MAX_STEPS), 0, recipe)
    value = {  # the options pretrain gets; switches such as --use_cpu have no value
        flag: nxt
        for flag, nxt in zip(argv[:-1], argv[1:])
        if flag.startswith("--") and not nxt.startswith("--")
    }
    wd = value["--weight_decay"]
    decay = "no weight decay" if float(wd) == 0 else f"weight decay {wd}"
    augmentation = "colour jitter only (no crop)" if not recipe.crop_augment else (
        "a random crop of 90% of the image's area resized back (K follows the crop) + colour jitter"
    )  # fmt: skip
    if recipe.depth_dropout:
        augmentation += (
            f"; depth dropout: each sample's depth map is one plane at its median depth with probability "
            f"{recipe.depth_dropout:g}"
        )
        if recipe.depth_dropout_tasks:
            *head, last = recipe.depth_dropout_tasks
            augmentation += f", on the samples of {', '.join(head) + ' and ' if head else ''}{last} only"
    return (
        f"Training: `spatialvla.train.pretrain --preset {value['--preset']}`, {value['--max_steps']} steps of "
        f"batch {value['--per_device_train_batch_size']}, AdamW at learning rate {value['--learning_rate']} with "
        f"{value['--warmup_steps']} warm-up steps and {value['--lr_scheduler_type']} decay, {decay}; "
        f"augmentation: {augmentation}."
    )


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
            from ..sim.metaworld_env import task_instruction

            flags += ["--depth_dropout_tasks", *[task_instruction(t) for t in self.depth_dropout_tasks]]
        return flags


def train_argv(
    data: Path, out: Path, max_steps: int, seed: int, recipe: TrainRecipe = TrainRecipe()
) -> list[str]:
    """The pre-training command line of the shipped policy, changed by ``recipe``."""
    extra = recipe.pretrain_flags()
    return [
        "--preset",
        "metaworld",
        "--dataset",
        f"{DATASET_KEY}={data}",
        "--depth_key",
        "observation.depth",
        "--intrinsic_feature",
        "observation.intrinsic",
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


def _run(argv: list[str], env: dict | None = None) -> None:
    print("+", shlex.join(argv), flush=True)  # quoted: an instruction with spaces stays one argument
    subprocess.run(argv, check=True, env={**os.environ, **(env or {})})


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
        "--out", str(out), "--overwrite",
    ]  # fmt: skip
    if crop is not None:
        argv += ["--crop", ",".join(str(v) for v in crop)]
    if action_scale_m is not None:
        argv += ["--action-scale-m", str(action_scale_m)]
    _run(argv)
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
) -> dict[int, Path]:
    """One ``spatialvla.train.pretrain`` run per seed, all at once with ``threads`` OMP threads each (a
    single seed streams its log; several write ``<folder>.log`` each). Raises naming the failed seeds."""
    dirs = train_dirs(work, seeds)
    pretrain = [sys.executable, "-m", "spatialvla.train.pretrain"]
    argvs = {s: [*pretrain, *train_argv(data, d, max_steps, s, recipe)] for s, d in dirs.items()}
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


def record_training_seconds(work: Path, seconds: float) -> None:
    """Set the wall seconds of the newest ``train_invocations`` entry of ``recipe.json`` (if recorded)."""
    record = read_recipe(work)
    if record is None or not record["train_invocations"]:
        return
    record["train_invocations"][-1]["seconds"] = round(seconds, 1)
    write_json(work / "recipe.json", record)


def _step(ckpt: Path) -> int:
    """N of a ``checkpoint-N`` folder."""
    return int(ckpt.name.split("-")[1])


def checkpoints(train_dir: Path) -> list[Path]:
    found = [p for p in train_dir.glob("checkpoint-*") if re.fullmatch(r"checkpoint-\d+", p.name)]
    return sorted(found, key=_step)


def demo_counts() -> dict[str, int]:
    """{task: successful demos} the collect stage asks for."""
    from ..sim.collect import parse_episodes

    return parse_episodes(COLLECT["episodes"], TASKS)


def write_camera(
    folder: Path,
    tasks: list[str] | None = None,
    camera: str | None = None,
    crop: tuple[float, float, float, float] | None = None,
    unnorm_key: str = DATASET_KEY,
    action_scale_m: float | None = None,
) -> None:
    """``metaworld.json``: the camera (and robot step) the policy was trained with (``spatialvla-eval``
    reads it); defaults: the shipped policy's."""
    c = COLLECT
    name, crop = (camera, crop) if camera else (c["camera"], c["crop"])
    meta = {
        "tasks": list(tasks or TASKS),
        "camera": {"name": name, "image_size": c["image_size"], "crop": list(crop) if crop else None},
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
    _run(eval_argv(policy, tasks, episodes, seed, out, *extra), env={"OMP_NUM_THREADS": "1"})
    return json.loads(report.read_text())


def parallel(jobs: int, calls: list) -> list:
    """Run the zero-argument ``calls`` (each starts its own evaluation process) ``jobs`` at a time, in order."""
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        return list(pool.map(lambda call: call(), calls))


def average_checkpoints(ckpts: list[Path], out: Path) -> Path:
    """A Hub folder at ``out`` whose weights are the uniform average of ``ckpts``' ``model.safetensors``.

    Floating-point tensors are averaged in float32 and cast back to their dtype; other tensors (none in
    this model) come from the last checkpoint, as do config, processor and remote-code files. Every
    checkpoint must hold the same tensor names and shapes. Skipped when ``out`` already averages the same
    checkpoints (``out/averaged_from.json``)."""
    import torch
    from safetensors.torch import load_file, save_file

    if not ckpts:
        raise ValueError("average_checkpoints: no checkpoints given")
    names = [c.name for c in ckpts]
    record = out / "averaged_from.json"
    if record.exists() and json.loads(record.read_text()) == names:
        return out
    states = [load_file(str(c / "model.safetensors")) for c in ckpts]
    keys = set(states[-1])
    for c, st in zip(ckpts, states):
        if set(st) != keys or any(st[k].shape != states[-1][k].shape for k in keys):
            raise ValueError(f"average_checkpoints: {c} holds other tensors than {ckpts[-1]}")
    averaged = {}
    for key, last in states[-1].items():
        if last.is_floating_point():
            mean = torch.stack([st[key].to(torch.float32) for st in states]).mean(0)
            averaged[key] = mean.to(last.dtype).contiguous()
        else:
            averaged[key] = last
    if out.exists():
        shutil.rmtree(out)
    skip = {"model.safetensors", "optimizer.pt", "scheduler.pt", "rng_state.pth", "trainer_state.json"}
    shutil.copytree(ckpts[-1], out, ignore=lambda _dir, files: [f for f in files if f in skip])
    save_file(averaged, str(out / "model.safetensors"), metadata={"format": "pt"})
    write_json(record, names, indent=None)
    return out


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
    ckpts = checkpoints(train_dir)
    if not ckpts:
        raise FileNotFoundError(f"no checkpoint-N folders in {train_dir} (run the train stage first)")
    out = [("checkpoint", _step(c), c) for c in ckpts if _step(c) % every == 0 or c == ckpts[-1]]
    if average_last >= 2:
        tail = ckpts[-average_last:]
        name = f"{prefix}average-{_step(tail[0])}-{_step(tail[-1])}"
        out.append(("average", _step(tail[-1]), average_checkpoints(tail, work / "averaged" / name)))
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
    for *_, folder in candidates:
        write_camera(folder)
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
    return checkpoints(train_dir)[-1]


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
    write_camera(policy)
    write_camera(last)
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


def plot_learning_curve(work: Path, dirs: dict[int, Path], points: list[dict], path: Path) -> Path | None:
    """Closed-loop success per task vs step (the chosen seed's run; the mean success of every other seed
    dashed), and training loss / action-token accuracy of every seed (``dirs``: {seed: training folder})."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("plot skipped: matplotlib is not installed (pip install matplotlib)")
        return None
    seeds = list(dirs)
    chosen = read_selection(work)
    shown = chosen.get("seed", seeds[0]) if chosen else seeds[0]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.8))
    of_seed = [p for p in points if p.get("seed", seeds[0]) == shown]
    plain = [p for p in of_seed if p.get("kind", "checkpoint") == "checkpoint"]
    averages = [p for p in of_seed if p.get("kind") == "average"]
    steps = [p["step"] for p in plain]
    for task in plain[0]["success"] if plain else []:
        (line,) = ax0.plot(steps, [p["success"][task] for p in plain], marker="o", label=task)
        for avg in averages:
            ax0.plot([avg["step"]], [avg["success"][task]], marker="*", ms=11, color=line.get_color())
    mean_label = "mean" if len(seeds) == 1 else f"mean, training seed {shown}"
    ax0.plot(steps, [p["mean_success"] for p in plain], "k--", lw=2, label=mean_label)
    for avg in averages:
        ax0.plot(
            [avg["step"]], [avg["mean_success"]], "k*", ms=13, label=f"{Path(avg['folder']).name} (stars)"
        )
    for seed in seeds:
        other = [
            p
            for p in points
            if p.get("seed", seeds[0]) == seed and p.get("kind", "checkpoint") == "checkpoint"
        ]
        if seed != shown and other:
            ax0.plot([p["step"] for p in other], [p["mean_success"] for p in other], ls="--", color="grey",
                     lw=1.5, label=f"mean, training seed {seed}")  # fmt: skip
    if chosen is not None:
        name = Path(chosen["folder"]).name + ("" if len(seeds) == 1 else f" of seed {shown}")
        ax0.axvline(chosen["step"], color="grey", lw=1.2, ls=":", label=f"chosen on validation: {name}")
    ax0.set(
        xlabel="training step", ylabel="validation success (seed 1)", ylim=(-0.02, 1.02), title="closed loop"
    )
    # below the axes: inside, it covers curves and the chosen-candidate label
    ax0.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, frameon=False)
    twin = ax1.twinx()
    for seed, d in dirs.items():
        state = json.loads((checkpoints(d)[-1] / "trainer_state.json").read_text())
        logs = [r for r in state["log_history"] if "loss" in r]
        suffix = "" if len(seeds) == 1 else f", seed {seed}"
        ax1.plot([r["step"] for r in logs], [r["loss"] for r in logs], lw=1, label=f"loss{suffix}")
        twin.plot([r["step"] for r in logs], [float(r["action_accuracy"]) for r in logs], "g", lw=1,
                  alpha=1.0 if seed == shown else 0.5, label=f"action accuracy{suffix}")  # fmt: skip
    ax1.set(xlabel="training step", ylabel="loss", yscale="log", title="training")
    twin.set(ylabel="action-token accuracy", ylim=(0, 1))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _rate(report: dict | None, task: str) -> str:
    r = (report or {}).get("tasks", {}).get(task)
    return "-" if r is None else f"{r['success_rate']:.2f}"


def results_table(final: dict) -> str:
    """Markdown table: per task success (Wilson 95%) of the shipped setting and the compared ones."""

    def head(name: str, label: str) -> str:
        rep = final.get(name)
        return f"{label} ({next(iter(rep['tasks'].values()))['episodes']} ep.)" if rep else label

    lines = [
        f"| task | {head('main', 'success, chunk')} | Wilson 95% | mean steps to success "
        f"| {head('last', 'last checkpoint')} | {head('receding', 'receding k=2')} "
        f"| {head('ensemble', 'ensemble')} | {head('blank', 'blank image')} "
        f"| {head('blank_depth', 'blank depth')} | {head('blank_both', 'blank image + depth')} |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task, r in final["main"]["tasks"].items():
        lo, hi = r["ci95"]
        steps = "-" if r["mean_steps_to_success"] is None else f"{r['mean_steps_to_success']:.0f}"
        lines.append(
            f"| {task} | {r['successes']}/{r['episodes']} = {r['success_rate']:.2f} | [{lo:.2f}, {hi:.2f}] | {steps} "
            f"| {_rate(final.get('last'), task)} | {_rate(final.get('receding'), task)} "
            f"| {_rate(final.get('ensemble'), task)} | {_rate(final.get('blank'), task)} "
            f"| {_rate(final.get('blank_depth'), task)} | {_rate(final.get('blank_both'), task)} |"
        )
    return "\n".join(lines)


def summary_text(final: dict, target: float = 0.8) -> str:
    """Plain sentences from the measured reports: which tasks reach ``target``, what the blank image
    costs, and how the chunk executions compare on the shared episodes."""
    main = final["main"]["tasks"]
    good = [t for t, r in main.items() if r["success_rate"] >= target]
    below = {t: r["success_rate"] for t, r in main.items() if r["success_rate"] < target}
    lines = [
        f"Tasks at >= {target:.0%} held-out success: {', '.join(good) or 'none'}"
        + (f"; below: {', '.join(f'{t} {v:.2f}' for t, v in below.items())}." if below else ".")
    ]
    checks = {
        "blank": "Vision check (a constant image, depth and instruction kept",
        "blank_depth": "Depth check (a constant depth map, image and instruction kept",
        "blank_both": "Instruction only (constant image and depth",
    }
    for name, words in checks.items():
        rep = final.get(name)
        if not rep:
            continue
        n = next(iter(rep["tasks"].values()))["episodes"]
        pairs = [f"{t} {_first_n_successes(final['main'], t, n)}/{n} -> {r['successes']}/{n}"
                 for t, r in rep["tasks"].items()]  # fmt: skip
        lines.append(f"{words}; first {n} episodes of each task, real -> blanked): " + ", ".join(pairs) + ".")
    totals = {
        name: sum(r["successes"] for r in rep["tasks"].values())
        for name, rep in final.items()
        if name in ("receding", "ensemble") and rep
    }
    if totals:
        n = next(iter(final["receding" if "receding" in totals else "ensemble"]["tasks"].values()))[
            "episodes"
        ]
        chunk = sum(_first_n_successes(final["main"], t, n) for t in main)
        others = ", ".join(f"{name} {v}" for name, v in totals.items())
        lines.append(
            f"Chunk execution (all 4 actions, then re-plan) on the same first {n} episodes per task: chunk {chunk} "
            f"successes of {n * len(main)}, {others} (receding re-plans every 2 steps, ensemble every step)."
        )
    return " ".join(lines)


def _first_n_successes(report: dict, task: str, n: int) -> int:
    """Successes among the first ``n`` episodes of ``task`` in a report (episode records in order)."""
    return int(sum(bool(s) for s in report["tasks"][task]["episode_success"][:n]))


def measured_budget(work: Path, dirs: dict[int, Path]) -> dict:
    """Seconds spent collecting (``meta/collect.json``) and training (the Trainer's ``train_runtime``; the
    longest seed's, since the seeds train at the same time; for a resumed run, the sum of the timed
    invocations of ``recipe.json``), the number of training seeds and, from ``recipe.json``, the machines
    the training ran on."""
    out = {}
    collect = work / "data" / "meta" / "collect.json"
    if collect.exists():
        c = json.loads(collect.read_text())
        out.update(collect_s=c["seconds"], frames=c["frames"])
    # written by the Trainer at the end (runtime of its last invocation)
    runtimes = [json.loads(log.read_text()).get("train_runtime") for d in dirs.values()
                if (log := d / "train_results.json").exists()]  # fmt: skip
    if runtimes:
        out.update(train_s=max(runtimes), training_seeds=len(dirs))
    recipe = read_recipe(work)
    invocations = recipe["train_invocations"] if recipe is not None else []
    if len(invocations) > 1:  # resumed: the Trainer's runtime is its last invocation's only
        timed = [i.get("seconds") for i in invocations]
        if None in timed:
            out["train_s_note"] = (
                f"the last of {len(invocations)} training invocations only: the earlier ones were not timed"
            )
        else:
            out.update(
                train_s=round(sum(timed), 1),
                train_s_by_invocation=timed,
                train_s_note=f"wall time of {len(timed)} training invocations (resumed), data loading included",
            )
    if recipe is not None:  # every machine the training ran on (a resume may run on another)
        machines = [i["machine"] for i in invocations]
        out["trained_on"] = sorted(
            {f"{m['cpu']}, {m['logical_cores']} cores, torch {m['torch']}" + _kernels(m) for m in machines}
        )
    return out


def selection_text(work: Path) -> str:
    """One sentence: which candidate was shipped and its validation (seed 1) success per task."""
    chosen = read_selection(work)
    if chosen is None:
        return "Shipped: the last checkpoint (no validation curve was run)."
    points = json.loads((work / "curve" / "curve.json").read_text())
    n = len(points)
    scores = ", ".join(f"{t} {v:.2f}" for t, v in chosen["success"].items())
    seeds = sorted({p.get("seed", 0) for p in points})
    of_seed = f" of training seed {chosen['seed']}" if len(seeds) > 1 else ""
    among = f"{n} candidates" + (f" from training seeds {seeds}" if len(seeds) > 1 else "")
    return (
        f"Shipped: `{Path(chosen['folder']).name}`{of_seed} ({chosen['kind']}, step {chosen['step']}), chosen "
        f"among {among} on validation configurations of seed {CURVE_SEED} ({chosen['rule']}): {scores}."
    )


def collected_noise_m(work: Path) -> float:
    """The executed-action noise (metres/step) the run's data was collected with (``meta/collect.json``)."""
    summary = work / "data" / "meta" / "collect.json"
    if not summary.exists():
        raise FileNotFoundError(f"{summary} is missing: run the collect stage first")
    return float(json.loads(summary.read_text())["action_noise_m"])


def card_path(export: Path) -> str:
    """The folder as the card's usage snippet names it: relative to the repository when inside it (the
    shipped ``examples/metaworld_policy``), so no machine's absolute path ends up in a shipped card."""
    try:
        return Path(export).resolve().relative_to(HERE.parent).as_posix()
    except ValueError:
        return str(export)


def stage_export(
    work: Path,
    policy: Path,
    final: dict,
    export: Path,
    budget: dict,
    command: str = COMMAND,
    training: str | None = None,
    note: str = "",
) -> Path:
    """The Hub folder of ``policy`` with its card: ``command`` (the run's reproduction command), data,
    ``budget``, ``training`` (default ``training_text(work, {})``), the validation choice, the ``final``
    stage's table and ``note`` (markdown after the table's summary, e.g. why this policy is the shipped one)."""
    training = training_text(work, {}) if training is None else training
    from transformers import AutoModel, AutoProcessor

    from ..hub import save_hub_folder

    model = AutoModel.from_pretrained(str(policy), trust_remote_code=True).eval()
    processor = AutoProcessor.from_pretrained(str(policy), trust_remote_code=True)
    if export.exists():
        shutil.rmtree(export)
    table = results_table(final)
    note_md = f"{note.strip()}\n\n" if note.strip() else ""
    provenance = (
        "Trained from scratch on CPU by this repository's own scripts on MetaWorld scripted-expert demos:\n\n"
        f"```bash\n{command}\n```\n\n"
        f"Data: successful demos per task {demo_counts()} with {collected_noise_m(work) * 1000:g} mm/step "
        "executed-action noise (clean expert labels), MT1 train configurations "
        f"of seed {COLLECT['seed']}, {COLLECT['camera']} camera, workspace crop {COLLECT['crop']} resized to "
        f"{COLLECT['image_size']} px, metric depth + per-frame K. Budget: {json.dumps(budget)}.\n\n"
        f"{training}\n\n"
        f"{selection_text(work)}\n\n"
        f"Held-out success (MT1 held-out configurations of seed {FINAL_SEED}, {COLLECT['max_steps']} steps, "
        "Wilson 95% intervals; `spatialvla-eval --policy examples/metaworld_policy --tasks ... --episodes 50`):\n\n"
        f"{table}\n\n{summary_text(final)}\n\n{note_md}![learning curve](learning_curve.png)\n"
    )
    save_hub_folder(
        model,
        processor,
        export,
        title="SpatialVLA MetaWorld policy (small, from scratch)",
        provenance=provenance,
        extra_tags=["metaworld"],
        repo_id=card_path(export),
    )
    write_camera(export)
    (export / "results.json").write_text(
        json.dumps(
            {
                k: {
                    "tasks": {
                        t: {
                            kk: r[kk]
                            for kk in (
                                "success_rate",
                                "ci95",
                                "episodes",
                                "successes",
                                "mean_steps_to_success",
                            )
                        }
                        for t, r in v["tasks"].items()
                    },
                    "execution": v["execution"],
                    "blank_image": v["blank_image"],
                    "blank_depth": v.get("blank_depth", False),  # reports before --blank-depth lack it
                    "seed": v["seed"],
                }
                for k, v in final.items()
            },
            indent=2,
        )
    )
    return export


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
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
        help="export: a markdown file whose text the model card carries after its results (release notes)",
    )
    p.add_argument(
        "--stages",
        nargs="+",
        default=["collect", "train", "curve", "final", "export"],
        choices=["collect", "train", "curve", "final", "export"],
    )
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    try:  # the augmentation's own check, now rather than after the collection stage
        from ..train.data import AugmentConfig

        AugmentConfig(depth_dropout=args.depth_dropout, depth_dropout_tasks=args.depth_dropout_tasks)
    except ValueError as err:
        p.error(f"--depth-dropout / --depth-dropout-tasks: {err}")
    if args.card_note is not None and not Path(args.card_note).is_file():
        p.error(f"--card-note: {args.card_note} is not a file (a markdown file for the card's closing text)")
    work = Path(args.workdir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    timing_path = work / "timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.exists() else {}
    threads = args.threads or default_threads(len(args.seeds))
    data, dirs = work / "data", train_dirs(work, args.seeds)
    first_dir = dirs[args.seeds[0]]
    for stage in args.stages:
        t0 = time.perf_counter()
        if stage == "collect":
            data = stage_collect(work, args.action_noise_m)
        elif stage == "train":
            options = recipe_options(args, p)
            record_recipe(work, options, threads)
            recipe = TrainRecipe.from_options(options)
            dirs = stage_train(work, data, args.max_steps, args.seeds, threads, recipe)
        elif stage == "curve":
            points = stage_curve(
                work, dirs, args.curve_episodes, args.curve_every, args.average_last, args.eval_jobs
            )
            plot_learning_curve(work, dirs, points, work / "learning_curve.png")
        elif stage == "final":
            policy, last = selected_policy(work, first_dir), checkpoints(first_dir)[-1]
            stage_final(
                work,
                policy,
                last,
                args.final_episodes,
                args.compare_episodes,
                args.final_runs,
                args.eval_jobs,
            )
        elif stage == "export":
            policy = selected_policy(work, first_dir)
            final = final_reports(work, policy, checkpoints(first_dir)[-1])
            budget = measured_budget(work, dirs)
            options = recipe_options(args, p)
            command, training = recorded_command(work, options), training_text(work, options)
            note = Path(args.card_note).read_text() if args.card_note else ""
            export = stage_export(work, policy, final, Path(args.export), budget, command, training, note)
            if (work / "learning_curve.png").exists():
                shutil.copy(work / "learning_curve.png", export / "learning_curve.png")
        timing[f"{stage}_s"] = round(timing.get(f"{stage}_s", 0) + time.perf_counter() - t0, 1)
        write_json(timing_path, timing)
    return 0


if __name__ == "__main__":
    sys.exit(main())
