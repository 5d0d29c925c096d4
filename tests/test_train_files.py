"""The statistics / grids files of ``spatialvla-stats`` / ``spatialvla-grids`` feed pre-training and
fine-tuning (``--statistics`` / ``--grids``), and ``--grid`` picks a new model's action tokenizer."""

from __future__ import annotations

import json

import numpy as np
import pytest
from transformers import HfArgumentParser, TrainingArguments

from spatialvla.action_tokenizer import LinearActionTokenizer, SpatialActionTokenizer
from spatialvla.cli import grids_main
from spatialvla.lerobot_io import write_synthetic_dataset
from spatialvla.train import pretrain
from spatialvla.train.arguments import DataArguments, ModelArguments
from spatialvla.train.presets import TINY_NUM_BINS
from spatialvla.train.stats import main as stats_main


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A synthetic dataset, its spatialvla-stats output and spatialvla-grids output (tiny bins)."""
    tmp = tmp_path_factory.mktemp("pipeline")
    root = write_synthetic_dataset(tmp / "ds", lengths=(9, 11), height=32, width=32)
    assert stats_main([str(root), "--out", str(tmp / "stats"), "--key", "robot"]) == 0
    assert grids_main(
        [str(tmp / "stats" / "gaussians.json"), "--out", str(tmp / "grids"), "--num-bins",
         json.dumps(TINY_NUM_BINS), "--min-sigma", "0.3", "--no-plot"]
    ) == 0  # fmt: skip
    return {"root": root, "stats": tmp / "stats" / "statistics.json", "grids": tmp / "grids" / "bin_policy.json",
            "tmp": tmp}  # fmt: skip


def _build(files, *extra: str):
    argv = [
        "--preset", "tiny", "--dataset", f"robot={files['root']}", "--depth_key", "observation.depth",
        "--intrinsic_feature", "observation.intrinsic", "--output_dir", str(files["tmp"] / "run"),
        "--use_cpu", "--max_steps", "1", "--report_to", "none", *extra,
    ]  # fmt: skip
    parser = HfArgumentParser((ModelArguments, DataArguments, TrainingArguments))
    return pretrain.build(*parser.parse_args_into_dataclasses(args=argv))


def test_pretrain_takes_the_statistics_and_grids_files(files, tmp_path):
    stats = json.loads(files["stats"].read_text())
    stats["robot"]["action"]["q99"][0] += 0.25  # a value only the file has: proves it is not recomputed
    edited = tmp_path / "statistics.json"
    edited.write_text(json.dumps(stats))
    _, processor = _build(files, "--statistics", str(edited), "--grids", str(files["grids"]))
    assert processor.statistics["robot"]["action"]["q99"] == pytest.approx(stats["robot"]["action"]["q99"])
    record = json.loads(files["grids"].read_text())
    expected = SpatialActionTokenizer.from_bin_policy(record["bin_policy"])
    assert processor.action_tokenizer == expected
    # without the files: statistics computed from the data, grids fitted with --min_sigma (default 0.5)
    _, fresh = _build(files)
    assert fresh.statistics["robot"]["action"]["q99"][0] == pytest.approx(
        stats["robot"]["action"]["q99"][0] - 0.25
    )
    assert fresh.action_tokenizer != expected


@pytest.mark.parametrize("grid", ["uniform", "quantile", "linear256"])
def test_grid_choice_builds_that_tokenizer(files, grid):
    trainer, processor = _build(files, "--grid", grid)
    tok = processor.action_tokenizer
    if grid == "linear256":
        assert isinstance(tok, LinearActionTokenizer) and tok.tokens_per_step == 7 and tok.vocab_size == 256
    else:
        assert (
            isinstance(tok, SpatialActionTokenizer)
            and tok.num_bins == SpatialActionTokenizer.uniform(TINY_NUM_BINS).num_bins
        )
        if grid == "uniform":
            assert tok == SpatialActionTokenizer.uniform(TINY_NUM_BINS)
        else:  # equal-mass bins: roll's inner edges are the quartiles of the data's normalised roll
            roll = np.clip(trainer.train_dataset.actions_norm[:, 3], -1, 1)
            np.testing.assert_allclose(tok.edges["roll"][1:-1], np.quantile(roll, [0.25, 0.5, 0.75]))
    assert trainer.model.config.action_token_layout == processor.action_token_layout.to_dict()
    # the grid kind is recorded (processor_config.json action_config) and survives a save / load
    expected = {"uniform": "uniform", "quantile": "quantile", "linear256": "linear"}[grid]
    assert processor.action_config["distribution"] == expected
    processor.save_pretrained(files["tmp"] / f"saved-{grid}")
    reloaded = type(processor).from_pretrained(files["tmp"] / f"saved-{grid}")
    assert reloaded.action_config["distribution"] == expected
    assert getattr(reloaded.action_tokenizer, "distribution", "linear") == expected


@pytest.mark.parametrize(
    "extra, error, needle",
    [
        (["--statistics", "nope.json"], FileNotFoundError, "--statistics: nope.json does not exist"),
        (["--grids", "nope.json"], FileNotFoundError, "--grids: nope.json does not exist"),
        (["--grid", "octree"], ValueError, "grid must be one of ['gaussian', 'uniform', 'quantile'"),
    ],
)
def test_bad_files_and_choices_are_named(files, extra, error, needle):
    with pytest.raises(error) as err:
        _build(files, *extra)
    assert needle in str(err.value)


def test_statistics_file_must_be_the_stats_output_with_every_key(files, tmp_path):
    gaussians = files["stats"].parent / "gaussians.json"
    with pytest.raises(ValueError, match="as written by spatialvla-stats"):
        _build(files, "--statistics", str(gaussians))
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"bridge": json.loads(files["stats"].read_text())["robot"]}))
    with pytest.raises(ValueError, match=r"no entry for dataset key 'robot' \(it has \['bridge'\]\)"):
        _build(files, "--statistics", str(other))
    with pytest.raises(ValueError, match="as written by spatialvla-grids"):
        _build(files, "--grids", str(files["stats"]))


def test_help_begins_with_our_grouped_options():
    import subprocess
    import sys

    for module, first_group in [
        ("pretrain", "model (spatialvla):"),
        ("finetune", "fine-tuning (spatialvla):"),
    ]:
        text = subprocess.run(
            [sys.executable, "-m", f"spatialvla.train.{module}", "--help"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        ours = [text.index(first_group), text.index("data (spatialvla):")]
        trainer = text.index("Trainer (transformers.TrainingArguments):")
        assert max(ours) < trainer < text.index("--learning_rate")
        assert text.index("--dataset") < trainer and text.index("--statistics") < trainer
        assert len(text.splitlines()[0]) < 120  # a one-line usage, not every Trainer option


def test_logging_default_and_explicit_value():
    from spatialvla.train.arguments import DEFAULT_LOGGING_STEPS, parse_training_cli

    types = (ModelArguments, DataArguments, TrainingArguments)
    *_, args = parse_training_cli(types, ["--output_dir", "x", "--dataset", "d"], "p")
    assert args.logging_steps == DEFAULT_LOGGING_STEPS
    *_, args = parse_training_cli(types, ["--output_dir", "x", "--dataset", "d", "--logging_steps", "3"], "p")
    assert args.logging_steps == 3


def test_missing_intrinsics_is_an_error_listing_the_features(files):
    argv = ["--preset", "tiny", "--dataset", f"robot={files['root']}", "--depth_key", "observation.depth",
            "--output_dir", str(files["tmp"] / "run_noK"), "--use_cpu", "--report_to", "none"]  # fmt: skip
    parser = HfArgumentParser((ModelArguments, DataArguments, TrainingArguments))
    with pytest.raises(ValueError) as err:
        pretrain.build(*parser.parse_args_into_dataclasses(args=argv))
    msg = str(err.value)
    assert "no camera intrinsics" in msg and "['observation.intrinsic']" in msg and "--default_camera" in msg
    _, processor = pretrain.build(*parser.parse_args_into_dataclasses(args=[*argv, "--default_camera"]))
    assert "robot" in processor.statistics


def test_resume_honours_new_logging_and_saving_steps(files):
    out = files["tmp"] / "resume"
    base = ["--preset", "tiny", "--dataset", f"robot={files['root']}", "--depth_key", "observation.depth",
            "--intrinsic_feature", "observation.intrinsic", "--output_dir", str(out), "--use_cpu",
            "--report_to", "none", "--per_device_train_batch_size", "2", "--resume_from_checkpoint", "last",
            "--disable_tqdm", "true"]  # fmt: skip
    assert pretrain.main([*base, "--max_steps", "4", "--save_steps", "4", "--logging_steps", "4"]) == 0
    assert pretrain.main([*base, "--max_steps", "8", "--save_steps", "2", "--logging_steps", "1"]) == 0
    state = json.loads((out / "checkpoint-8" / "trainer_state.json").read_text())
    logged = [r["step"] for r in state["log_history"] if "loss" in r]
    assert logged == [4, 5, 6, 7, 8]  # every step after the resume, as the new command line says
    assert sorted(p.name for p in out.glob("checkpoint-*")) == [
        "checkpoint-4",
        "checkpoint-6",
        "checkpoint-8",
    ]
