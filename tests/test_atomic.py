"""``atomic.write_json``: a write that fails half-way leaves the previous file whole and no temporary."""

from __future__ import annotations

import json

import pytest

from spatialvla.atomic import write_json


def test_write_json_round_trips(tmp_path):
    path = write_json(tmp_path / "timing.json", {"collect_s": 676.3, "train_s": [1, 2]})
    assert json.loads(path.read_text()) == {"collect_s": 676.3, "train_s": [1, 2]}


def test_a_failed_write_keeps_the_previous_file_and_leaves_no_temporary(tmp_path):
    path = write_json(tmp_path / "timing.json", {"collect_s": 1.0})
    # json.dump streams: the first keys reach the temporary file before the unserialisable value raises
    with pytest.raises(TypeError):
        write_json(path, {"collect_s": 2.0, "train_s": object()})
    assert json.loads(path.read_text()) == {"collect_s": 1.0}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["timing.json"]
