"""The shipped policy's reproduction recipe (``python -m recipes.metaworld``): training seeds, checkpoint
averaging and validation-seed selection, the run record, the card's text."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from recipes.metaworld.cli import build_parser, main
from recipes.metaworld.collect import collected_noise_m
from recipes.metaworld.evaluate import final_reports
from recipes.metaworld.export import card_fields, card_path, results_record
from recipes.metaworld.records import (
    DEFAULT_EXPORT,
    recipe_options,
    record_recipe,
    recorded_command,
    reproduction_command,
)
from recipes.metaworld.report import (
    measured_budget,
    plot_learning_curve,
    results_table,
    selection_text,
    summary_text,
    training_text,
    write_final_summary,
)
from recipes.metaworld.select import (
    SELECT_TARGET,
    candidate_label,
    curve_candidates,
    seed_prefix,
    select_candidate,
)
from recipes.metaworld.train import TrainRecipe, train_argv, train_dirs, wait_timing_invocation
from spatialvla.train.checkpoints import average_checkpoints


def _point(step: int, success: dict[str, float], kind: str = "checkpoint") -> dict:
    return {
        "kind": kind,
        "step": step,
        "folder": f"/runs/{kind}-{step}",
        "success": success,
        "mean_success": sum(success.values()) / len(success),
    }


def test_selection_counts_tasks_at_target_before_the_mean():
    three_at_bar = _point(6000, {"a": 0.8, "b": 0.9, "c": 0.8, "d": 0.0})  # mean 0.625
    two_high = _point(12000, {"a": 1.0, "b": 1.0, "c": 0.7, "d": 0.7})  # mean 0.85, higher
    assert select_candidate([two_high, three_at_bar]) is three_at_bar
    assert SELECT_TARGET == 0.8  # the per-task bar; the 0.8 entries above count as at the bar


def test_selection_ties_go_to_the_mean_then_the_later_step_then_a_plain_checkpoint():
    low = _point(4000, {"a": 0.9, "b": 0.1})
    high = _point(2000, {"a": 0.9, "b": 0.3})
    assert select_candidate([low, high]) is high
    early, late = _point(2000, {"a": 0.9, "b": 0.3}), _point(8000, {"a": 0.9, "b": 0.3})
    assert select_candidate([late, early]) is late
    plain, avg = _point(8000, {"a": 0.9, "b": 0.3}), _point(8000, {"a": 0.9, "b": 0.3}, kind="average")
    assert select_candidate([avg, plain]) is plain
    assert select_candidate([plain, avg]) is plain


def test_selection_without_candidates_says_which_stage_is_missing():
    with pytest.raises(ValueError, match="curve stage"):
        select_candidate([])


def _fake_checkpoint(train_dir: Path, step: int, seed: int) -> Path:
    """A checkpoint folder holding a model.safetensors of random float and integer tensors, and the
    side files a Trainer checkpoint has."""
    folder = train_dir / f"checkpoint-{step}"
    folder.mkdir(parents=True)
    g = torch.Generator().manual_seed(seed)
    tensors = {
        "w": torch.randn(3, 4, generator=g),
        "h": torch.randn(5, generator=g).to(torch.bfloat16),
        "index": torch.randint(0, 100, (6,), generator=g),
    }
    save_file(tensors, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps({"step": step}))
    (folder / "optimizer.pt").write_bytes(b"not needed")
    return folder


def test_candidates_are_the_multiples_the_last_and_the_average_of_the_last_saves(tmp_path):
    train_dir = tmp_path / "train"
    folders = [_fake_checkpoint(train_dir, step, seed=step) for step in (1000, 2000, 3000, 4000, 5000)]
    (train_dir / "checkpoint-5000-tmp").mkdir()  # not a checkpoint-N folder
    candidates = curve_candidates(tmp_path, train_dir, every=2000, average_last=3)
    assert [(kind, step) for kind, step, _ in candidates] == [
        ("checkpoint", 2000),
        ("checkpoint", 4000),
        ("checkpoint", 5000),
        ("average", 5000),
    ]
    avg_dir = candidates[-1][2]
    assert avg_dir.name == "average-3000-5000"
    states = [load_file(str(f / "model.safetensors")) for f in folders[-3:]]
    avg = load_file(str(avg_dir / "model.safetensors"))
    torch.testing.assert_close(avg["w"], (states[0]["w"] + states[1]["w"] + states[2]["w"]) / 3)
    expected_h = torch.stack([st["h"].float() for st in states]).mean(0).to(torch.bfloat16)
    assert avg["h"].dtype == torch.bfloat16 and torch.equal(avg["h"], expected_h)
    assert torch.equal(avg["index"], states[-1]["index"])  # integers are not averaged
    assert json.loads((avg_dir / "config.json").read_text()) == {"step": 5000}
    assert not (avg_dir / "optimizer.pt").exists()
    assert json.loads((avg_dir / "averaged_from.json").read_text()) == [f.name for f in folders[-3:]]
    assert [k for k, _, _ in curve_candidates(tmp_path, train_dir, every=2000, average_last=1)] == [
        "checkpoint"
    ] * 3


def test_averaging_checkpoints_with_other_tensors_is_refused(tmp_path):
    a = _fake_checkpoint(tmp_path, 1000, seed=0)
    b = tmp_path / "checkpoint-2000"
    b.mkdir()
    save_file({"w": torch.zeros(3, 5), "h": torch.zeros(5), "index": torch.zeros(6, dtype=torch.long)},
              str(b / "model.safetensors"))  # fmt: skip
    with pytest.raises(ValueError, match="other tensors"):
        average_checkpoints([a, b], tmp_path / "avg")
    with pytest.raises(FileNotFoundError, match="train stage"):
        curve_candidates(tmp_path, tmp_path / "empty", every=1000, average_last=2)


def test_average_of_two_saved_models_loads_and_holds_the_mean_weights(tmp_path, tiny_model_factory):
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    models = [tiny_model_factory(seed=s) for s in (0, 1)]
    folders = []
    for step, model in zip((1000, 2000), models):
        folders.append(tmp_path / f"checkpoint-{step}")
        model.save_pretrained(folders[-1])
    out = average_checkpoints(folders, tmp_path / "avg")
    loaded = SpatialVLAForConditionalGeneration.from_pretrained(out).state_dict()
    first, second = (m.state_dict() for m in models)
    assert set(loaded) == set(first)
    for key, value in loaded.items():
        torch.testing.assert_close(value, (first[key] + second[key]) / 2, msg=key)


def test_each_training_seed_gets_its_own_folder_and_the_first_keeps_the_single_seed_layout(tmp_path):
    assert train_dirs(tmp_path, [0]) == {0: tmp_path / "train"}
    assert train_dirs(tmp_path, [3, 0]) == {3: tmp_path / "train", 0: tmp_path / "train-seed0"}
    for bad in ([], [1, 1]):
        with pytest.raises(ValueError, match="distinct"):
            train_dirs(tmp_path, bad)


def test_candidates_of_two_seeds_never_share_a_name(tmp_path):
    seeds = [0, 1]
    labels = []
    for seed, folder in train_dirs(tmp_path, seeds).items():
        for step in (1000, 2000):
            _fake_checkpoint(folder, step, seed=10 * seed + step)
        pre = seed_prefix(seed, seeds)
        labels += [candidate_label(pre, f) for *_, f in curve_candidates(tmp_path, folder, 1000, 2, pre)]
    assert labels == [
        "checkpoint-1000",
        "checkpoint-2000",
        "average-1000-2000",
        "seed1-checkpoint-1000",
        "seed1-checkpoint-2000",
        "seed1-average-1000-2000",
    ]
    # the two seeds' averages are different folders holding different weights
    a = load_file(str(tmp_path / "averaged" / "average-1000-2000" / "model.safetensors"))
    b = load_file(str(tmp_path / "averaged" / "seed1-average-1000-2000" / "model.safetensors"))
    assert not torch.equal(a["w"], b["w"])


def _write_run(work: Path, seeds: list[int], runtimes: list[float]) -> dict[int, Path]:
    """Trainer outputs of finished runs: train_results.json and a last checkpoint's trainer_state.json."""
    dirs = train_dirs(work, seeds)
    for (seed, folder), runtime in zip(dirs.items(), runtimes):
        ckpt = folder / "checkpoint-2000"
        ckpt.mkdir(parents=True)
        logs = [{"step": s, "loss": 1.0 / s + seed, "action_accuracy": 0.5} for s in (1000, 2000)]
        (ckpt / "trainer_state.json").write_text(json.dumps({"log_history": logs}))
        (folder / "train_results.json").write_text(json.dumps({"train_runtime": runtime}))
    return dirs


def test_budget_counts_seeds_trained_side_by_side_once_and_reads_the_collected_noise(tmp_path):
    dirs = _write_run(tmp_path, [0, 1], [3000.0, 3300.0])
    meta = tmp_path / "data" / "meta"
    meta.mkdir(parents=True)
    (meta / "collect.json").write_text(json.dumps({"seconds": 900.0, "frames": 123, "action_noise_m": 0.005}))
    assert measured_budget(tmp_path, dirs) == {
        "collect_s": 900.0,
        "frames": 123,
        "train_s": 3300.0,
        "training_seeds": 2,
    }
    assert collected_noise_m(tmp_path) == 0.005
    with pytest.raises(FileNotFoundError, match="collect stage"):
        collected_noise_m(tmp_path / "elsewhere")


def test_a_resumed_runs_budget_sums_every_timed_invocation_a_killed_one_included(tmp_path):
    """The Trainer's ``train_runtime`` covers its last invocation only; a resumed run's card used to
    report that alone (a resumed 12,000-step run's card once said 1,575 s)."""
    record_recipe(tmp_path, {}, threads=2)
    sleeper = [sys.executable, "-c", "import time; time.sleep(1.0)"]
    killed = subprocess.Popen(sleeper)
    killed.kill()  # a killed invocation: its last heartbeat stays in recipe.json
    assert wait_timing_invocation({0: killed}, tmp_path, heartbeat_s=0.1) == [0]
    record_recipe(tmp_path, {}, threads=2)  # the resume
    failing = subprocess.Popen([sys.executable, "-c", "import time, sys; time.sleep(0.3); sys.exit(3)"])
    failed = wait_timing_invocation({0: subprocess.Popen(sleeper), 1: failing}, tmp_path, heartbeat_s=0.1)
    assert failed == [1]
    timed = [i["seconds"] for i in json.loads((tmp_path / "recipe.json").read_text())["train_invocations"]]
    assert timed[0] < 1.0 <= timed[1] < 10.0  # the second waited for its slowest process
    dirs = _write_run(tmp_path, [0], [0.5])
    budget = measured_budget(tmp_path, dirs)
    assert budget["train_s"] == pytest.approx(sum(timed), abs=0.1)
    assert budget["train_s_by_invocation"] == timed
    assert "2 training invocations" in budget["train_s_note"]
    record = json.loads((tmp_path / "recipe.json").read_text())
    del record["train_invocations"][0]["seconds"]  # a run from before the heartbeat
    (tmp_path / "recipe.json").write_text(json.dumps(record))
    budget = measured_budget(tmp_path, dirs)
    assert budget["train_s"] == 0.5 and "were not timed" in budget["train_s_note"]


def test_two_seed_curve_names_the_chosen_seed_in_the_card_and_the_plot(tmp_path):
    pytest.importorskip("matplotlib")
    dirs = _write_run(tmp_path, [0, 1], [1.0, 1.0])
    points = [
        {**_point(step, {"a": 0.1 * step / 1000 + 0.5 * seed, "b": 0.2}), "seed": seed}
        for seed in (0, 1)
        for step in (1000, 2000)
    ]
    chosen = select_candidate(points)
    assert (chosen["seed"], chosen["step"]) == (1, 2000)
    curve = tmp_path / "curve"
    curve.mkdir()
    (curve / "curve.json").write_text(json.dumps(points))
    (curve / "selection.json").write_text(json.dumps({**chosen, "rule": "r"}))
    text = selection_text(tmp_path)
    assert "of training seed 1" in text and "4 candidates from training seeds [0, 1]" in text
    out = plot_learning_curve(tmp_path, dirs, points, tmp_path / "curve.png")
    assert out is not None and out.stat().st_size > 0


def _report(successes: dict[str, list[bool]]) -> dict:
    tasks = {}
    for task, flags in successes.items():
        k, n = sum(flags), len(flags)
        tasks[task] = {"episodes": n, "successes": k, "success_rate": k / n, "ci95": [0.0, 1.0],
                       "mean_steps_to_success": 50.0, "episode_success": flags}  # fmt: skip
    return {"tasks": tasks}


def test_the_final_summary_reports_the_depth_checks_against_the_same_first_episodes():
    main = _report({"reach": [True, True, False, True], "push": [False, True, True, False]})
    final = {
        "main": main,
        "blank": _report({"reach": [True, False], "push": [False, False]}),
        "blank_depth": _report({"reach": [False, False], "push": [True, False]}),
        "blank_both": _report({"reach": [False, False], "push": [False, False]}),
    }
    text = summary_text(final)
    # the first 2 main episodes: reach 2/2, push 1/2
    assert "Vision check (a constant image, depth and instruction kept; first 2 episodes" in text
    assert "Depth check (a constant depth map, image and instruction kept; first 2 episodes of each task, " \
        "real -> blanked): reach 2/2 -> 0/2, push 1/2 -> 1/2." in text  # fmt: skip
    assert "Instruction only (constant image and depth; first 2 episodes of each task, real -> blanked): " \
        "reach 2/2 -> 0/2, push 1/2 -> 0/2." in text  # fmt: skip
    header, rule, *rows = results_table(final).splitlines()
    assert "blank depth (2 ep.)" in header and "blank image + depth (2 ep.)" in header
    assert header.count("|") == rule.count("|") == rows[0].count("|")
    assert "Depth check" not in summary_text({"main": main})


def test_the_final_summary_file_holds_the_table_and_the_sentences(tmp_path):
    main = _report({"reach": [True, False], "push": [True, True]})
    path = write_final_summary(tmp_path, {"main": main, "blank": _report({"reach": [False], "push": [True]})})
    text = path.read_text()
    assert path == tmp_path / "final" / "summary.md"
    assert text.startswith("| task | success, chunk (2 ep.)") and "reach 1/1 -> 0/1, push 1/1 -> 1/1" in text
    assert write_final_summary(tmp_path / "other", {}) is None  # nothing evaluated yet: no file


def test_the_exported_cards_fields_carry_the_runs_command_numbers_limitations_and_note(tmp_path):
    from spatialvla.sim.tasks import task_instruction

    meta = tmp_path / "data" / "meta"
    meta.mkdir(parents=True)
    (meta / "collect.json").write_text(json.dumps({"seconds": 60.0, "frames": 10, "action_noise_m": 0.003}))
    run = {"execution": "chunk", "blank_image": False, "seed": 0}
    final = {
        "main": {**_report({"reach": [True, True, False], "push": [False, False, True]}), **run},
        "blank": {**_report({"reach": [False], "push": [False]}), **run, "blank_image": True},
    }
    fields = card_fields(tmp_path, final, {"collect_s": 60.0, "frames": 10}, "CMD --x", "Training: t.",
                         limitations=["Push misses the puck."], note="Release note.")  # fmt: skip
    assert fields["results"] == results_record(final)
    assert fields["results"]["main"]["tasks"]["reach"] == {
        "success_rate": 2 / 3, "ci95": [0.0, 1.0], "episodes": 3, "successes": 2, "mean_steps_to_success": 50.0,
    }  # fmt: skip
    assert fields["results"]["blank"]["blank_image"] is True and "episode_success" not in str(
        fields["results"]
    )
    assert fields["instruction"] == task_instruction("reach")
    data = fields["training_data"]
    assert "CMD --x" in data and "Training: t." in data and "3 mm/step" in data
    assert "Checkpoint: the last one (no validation curve was run)." in data
    assert "Push misses the puck." in fields["limitations"]
    assert fields["provenance"] == "Release note."
    assert "provenance" not in card_fields(tmp_path, final, {}, "CMD", "T.")


def test_the_card_takes_only_the_final_reports_of_the_exported_policy(tmp_path, capsys):
    policy, last = tmp_path / "averaged" / "average-9000-12000", tmp_path / "train" / "checkpoint-12000"
    written = {"chunk": policy, "blank": policy, "blank_depth": last, "last_checkpoint": last}
    for folder, evaluated in written.items():
        (tmp_path / "final" / folder).mkdir(parents=True)
        (tmp_path / "final" / folder / "report.json").write_text(json.dumps({"policy": str(evaluated)}))
    # blank_depth evaluated the last checkpoint under an earlier choice: not this policy's depth check
    assert sorted(final_reports(tmp_path, policy, last)) == ["blank", "last", "main"]
    assert "skipping" in capsys.readouterr().out
    # when the last checkpoint is the exported policy, its runs are "main" and no "last" column repeats it
    assert sorted(final_reports(tmp_path, last, last)) == ["blank_depth"]


def _options(*argv: str) -> dict:
    parser = build_parser()
    return recipe_options(parser.parse_args(list(argv)), parser)


def test_the_reproduction_command_names_the_recipe_options_and_parses_back_to_them():
    assert reproduction_command(_options("--workdir", "elsewhere", "--eval-jobs", "1")) == (
        "python -m recipes.metaworld --workdir runs/metaworld"
    )
    options = _options(
        "--seeds", "1", "2", "--ego3d-reso", "8", "--action-noise-m", "0.005", "--no-crop-augment", "--stages", "train"
    )  # fmt: skip
    assert options == {"seeds": [1, 2], "action_noise_m": 0.005, "ego3d_reso": 8, "no_crop_augment": True}
    command = reproduction_command(options)
    assert "--seeds 1 2" in command and "--ego3d-reso 8" in command and "--stages" not in command
    assert "--no-crop-augment" in command and "True" not in command  # a switch, not an option with a value
    argv = command.split()[3:]  # after "python -m MODULE"
    assert _options(*argv) == options


def test_the_recipe_record_refuses_a_resume_with_another_recipe_and_names_each_machine(tmp_path):
    options = _options("--seeds", "1", "--ego3d-reso", "8")
    record_recipe(tmp_path, options, threads=2)
    record = record_recipe(tmp_path, {**options, "threads": 1}, threads=1)  # threads may change on resume
    assert [i["threads"] for i in record["train_invocations"]] == [2, 1]
    assert record["train_invocations"][0]["machine"]["cpu"]
    with pytest.raises(ValueError, match="ego3d_reso"):
        record_recipe(tmp_path, _options("--seeds", "1"), threads=2)
    # the card's command is the recorded one, whatever options the export stage is given
    assert recorded_command(tmp_path, {}) == reproduction_command(options)
    assert recorded_command(tmp_path / "older-run", {"seeds": [3]}).endswith("--seeds 3")
    dirs = _write_run(tmp_path, [1], [100.0])
    machines = measured_budget(tmp_path, dirs)["trained_on"]
    assert len(machines) == 1 and "cores, torch" in machines[0]
    assert machines[0].endswith(f", {torch.backends.cpu.get_cpu_capability()} kernels")


def test_the_card_states_the_recorded_augmentation_and_steps_and_pretrain_gets_the_switch(tmp_path):
    assert "random crop of 90%" in training_text(tmp_path, {}) and "12000 steps" in training_text(
        tmp_path, {}
    )
    record_recipe(tmp_path, _options("--no-crop-augment", "--max-steps", "500"), threads=2)
    text = training_text(tmp_path, {})  # the recorded recipe wins over the export command's options
    assert "colour jitter only (no crop)" in text and "500 steps" in text and "random crop" not in text
    argv = train_argv(tmp_path / "data", tmp_path / "out", 500, 0, TrainRecipe(crop_augment=False))
    assert argv[argv.index("--augment_crop") + 1] == "False"
    assert "--augment_crop" not in train_argv(tmp_path / "data", tmp_path / "out", 500, 0)
    assert "--depth_dropout" not in train_argv(tmp_path / "data", tmp_path / "out", 500, 0)


def test_depth_dropout_reaches_pretrain_the_card_and_the_reproduction_command(tmp_path):
    recipe = TrainRecipe(crop_augment=False, depth_dropout=0.3)
    argv = train_argv(tmp_path / "data", tmp_path / "out", 500, 0, recipe)
    assert argv[argv.index("--depth_dropout") + 1] == "0.3"
    options = _options("--no-crop-augment", "--depth-dropout", "0.3")
    assert options == {"no_crop_augment": True, "depth_dropout": 0.3}
    assert TrainRecipe.from_options(options) == recipe  # what the train stage builds from the command line
    assert reproduction_command(options).endswith("--no-crop-augment --depth-dropout 0.3")
    record_recipe(tmp_path, options, threads=2)
    assert "median depth with probability 0.3" in training_text(tmp_path, {})
    with pytest.raises(SystemExit):
        main(["--workdir", str(tmp_path / "w"), "--depth-dropout", "1.0", "--stages", "export"])


def test_depth_dropout_tasks_reach_pretrain_as_instructions_and_the_card(tmp_path):
    """``--depth-dropout-tasks reach``: pretrain gets the dataset's instruction for reach (what the
    frames carry), the card and the reproduction command name the task; without a rate it is an error."""
    from spatialvla.sim.tasks import task_instruction

    argv = train_argv(
        tmp_path / "d", tmp_path / "o", 500, 0, TrainRecipe(depth_dropout=0.3, depth_dropout_tasks=("reach",))
    )
    i = argv.index("--depth_dropout_tasks")
    assert argv[i + 1] == task_instruction("reach")
    assert i + 2 == len(argv) or argv[i + 2].startswith("--")  # one instruction, a single argv element
    options = _options("--depth-dropout", "0.3", "--depth-dropout-tasks", "reach")
    assert options == {"depth_dropout": 0.3, "depth_dropout_tasks": ["reach"]}
    assert reproduction_command(options).endswith("--depth-dropout 0.3 --depth-dropout-tasks reach")
    record_recipe(tmp_path, options, threads=2)
    assert "probability 0.3, on the samples of reach only" in training_text(tmp_path, {})
    two = _options("--depth-dropout", "0.3", "--depth-dropout-tasks", "reach", "push")
    argv = train_argv(tmp_path / "d", tmp_path / "o", 500, 0, TrainRecipe.from_options(two))
    i = argv.index("--depth_dropout_tasks")
    assert argv[i + 1 : i + 3] == [task_instruction("reach"), task_instruction("push")]
    (tmp_path / "two").mkdir()
    record_recipe(tmp_path / "two", two, threads=2)
    assert "probability 0.3, on the samples of reach and push only" in training_text(tmp_path / "two", {})
    for bad in (
        ["--depth-dropout-tasks", "reach"],
        ["--depth-dropout", "0.3", "--depth-dropout-tasks", "rech"],
    ):
        with pytest.raises(SystemExit):
            main(["--workdir", str(tmp_path / "w"), *bad, "--stages", "export"])


def test_the_cards_usage_path_is_repository_relative_inside_the_repository(tmp_path):
    """The shipped card's snippet must name ``examples/metaworld_policy``, not the exporting machine's path."""
    assert card_path(DEFAULT_EXPORT) == "examples/metaworld_policy"
    assert card_path(tmp_path / "export") == str(tmp_path / "export")  # outside: the path as given


def test_a_missing_card_note_is_refused_before_any_stage_runs(tmp_path):
    with pytest.raises(SystemExit):
        main(
            ["--workdir", str(tmp_path / "w"), "--card-note", str(tmp_path / "nope.md"), "--stages", "export"]
        )
    assert not (tmp_path / "w").exists()  # refused at parse time: no work folder made


@pytest.mark.parametrize(
    "recipe, entry_point, option",
    [
        ("recipes.metaworld", "spatialvla.examples.train_metaworld", "--depth-dropout-tasks"),
        ("recipes.ablation", "spatialvla.examples.ablation_study", "--adaptations"),
    ],
)
def test_each_recipe_runs_as_a_module_of_the_clone_and_through_its_examples_entry_point(
    tmp_path, recipe, entry_point, option
):
    """``python -m recipes.X`` from the clone's root, and the examples entry point from anywhere, give the
    same command line."""
    root = Path(__file__).resolve().parents[1]
    helps = [
        subprocess.run(
            [sys.executable, "-m", module, "--help"], cwd=cwd, capture_output=True, text=True, check=True
        ).stdout
        for module, cwd in ((recipe, root), (entry_point, tmp_path))
    ]
    assert helps[0] == helps[1]
    assert helps[0].startswith(f"usage: python -m {recipe} ") and option in helps[0]


def test_checkpoint_folders_are_listed_by_step_and_other_names_are_refused(tmp_path):
    from spatialvla.train.checkpoints import checkpoint_step, list_checkpoints

    for name in ("checkpoint-1000", "checkpoint-200", "checkpoint-300-tmp", "runs"):
        (tmp_path / name).mkdir()
    (tmp_path / "checkpoint-50").write_text("a file, not a folder")
    assert [p.name for p in list_checkpoints(tmp_path)] == ["checkpoint-200", "checkpoint-1000"]
    assert list_checkpoints(tmp_path / "missing") == []
    assert checkpoint_step(tmp_path / "checkpoint-1000") == 1000
    with pytest.raises(ValueError, match="checkpoint-300-tmp is not a checkpoint-N folder"):
        checkpoint_step(tmp_path / "checkpoint-300-tmp")


def test_card_limitations_are_one_per_line_and_a_missing_file_is_refused_at_parse_time(tmp_path):
    from recipes.metaworld.cli import read_limitations

    path = tmp_path / "limits.md"
    path.write_text("- Push misses the puck.\n\nReach passes near the goal.\n")
    assert read_limitations(str(path)) == ["Push misses the puck.", "Reach passes near the goal."]
    assert read_limitations(None) == []
    with pytest.raises(SystemExit):
        main(
            [
                "--workdir",
                str(tmp_path / "w"),
                "--card-limitations",
                str(tmp_path / "nope"),
                "--stages",
                "export",
            ]
        )
    assert not (tmp_path / "w").exists()
