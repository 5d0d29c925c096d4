"""The inference benchmark's JSON interface (speed itself is reported by the benchmark, never asserted)."""

from __future__ import annotations

import json

import pytest

from spatialvla.bench import bench_inference

REQUIRED = {"config", "batch", "dtype", "path", "p50_ms", "p99_ms", "tokens_identical"}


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


def test_bad_arguments_name_the_choices():
    with pytest.raises(ValueError, match=r"unknown config 'huge'; choose from \['tiny', 'tiny_sensor_depth'"):
        bench_inference.build_config("huge")
    with pytest.raises(SystemExit):
        bench_inference.parse_args(["--dtypes", "float33"])
