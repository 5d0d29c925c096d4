"""The inference benchmark's JSON interface (speed itself is reported by the benchmark, never asserted)."""

from __future__ import annotations

import json

import pytest

from spatialvla.bench import bench_inference

REQUIRED = {"config", "batch", "dtype", "path", "p50_ms", "p99_ms", "tokens_identical", "depth_source"}
STAGES = ("processor", "depth", "vision", "prefill", "decode_step", "decode_to_actions")


def test_json_records_for_both_paths(capsys):
    argv = ["--json", "--configs", "tiny_sensor_depth", "--batches", "2", "--dtypes", "float32",
            "--repeats", "2", "--max-record-s", "0"]  # fmt: skip
    records = bench_inference.main(argv)
    assert json.loads(capsys.readouterr().out) == records  # one JSON list on stdout
    assert [(r["batch"], r["path"]) for r in records] == [(2, "generate"), (2, "fast")]
    for r in records:
        assert REQUIRED <= set(r) and r["tokens_identical"] is True
        assert r["p99_ms"] >= r["p50_ms"] > 0 and r["repeats"] == 2
        assert 0 < r["head_share"] and r["decode_bytes"] > 0 and r["new_tokens"] == 12
    gen, fast = records[0], records[1]
    assert fast["decode_bytes"] < gen["decode_bytes"]  # the fast path reads only slot rows of the head
    assert {r["depth_source"] for r in records} == {"sensor"}
    stages = fast["stages_ms"]
    assert set(stages) == set(STAGES) and stages["depth"] is None  # no depth model here
    assert all(stages[k] > 0 for k in STAGES if k != "depth")


def test_every_case_of_a_depth_model_config_gives_the_generate_tokens():
    """``tiny`` has ZoeDepth: it is measured with its depth model and with a sensor depth map; on each
    case the fast path's tokens equal the generic ``generate`` + slot logits processor path's (an
    independent reference: dynamic cache, full-vocabulary head), and the stages include the depth model."""
    argv = ["--json", "--configs", "tiny", "--batches", "1", "--dtypes", "float32", "--repeats", "1",
            "--max-record-s", "0", "--stage-repeats", "1"]  # fmt: skip
    records = bench_inference.main(argv)
    assert [(r["depth_source"], r["path"]) for r in records] == [
        ("zoedepth", "generate"), ("zoedepth", "fast"), ("sensor", "generate"), ("sensor", "fast")
    ]  # fmt: skip
    assert all(r["tokens_identical"] is True for r in records)
    zoe, sensor = records[1]["stages_ms"], records[3]["stages_ms"]
    assert zoe["depth"] > 0 and sensor["depth"] is None  # the sensor case never runs the depth model


def test_mid_config_has_the_released_vocabulary():
    config, sensor_only = bench_inference.build_config("mid")
    assert config.text_config.vocab_size == bench_inference.RELEASED_VOCAB and not sensor_only
    assert config.use_vision_zoe and (
        config.vision_config.hidden_size,
        config.vision_config.num_hidden_layers,
    ) == (384, 6)
    assert (config.text_config.hidden_size, config.text_config.num_hidden_layers) == (512, 6)
    assert bench_inference.build_config("mid_sensor_depth")[1] is True


def test_ab_script_names_what_it_needs():
    from spatialvla.bench import ab_authors

    with pytest.raises(SystemExit):
        ab_authors.parse_args([])  # --authors-root / --authors-python are required
    with pytest.raises(SystemExit):
        ab_authors.parse_args(["--authors-root", "/nonexistent", "--authors-python", "python"])


def test_bad_arguments_name_the_choices():
    with pytest.raises(ValueError, match=r"unknown config 'huge'; choose from \['tiny', 'tiny_sensor_depth'"):
        bench_inference.build_config("huge")
    with pytest.raises(SystemExit):
        bench_inference.parse_args(["--dtypes", "float33"])
