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


def test_written_file_has_the_permissions_of_a_plain_write(tmp_path):
    """mkstemp's private 0o600 is not the report's mode: a new file gets 0o666 less the umask, like
    ``open(path, "w")`` (compared with a file written that way), and a rewrite keeps the file's own mode."""
    import os
    import stat

    plain = tmp_path / "plain.json"
    plain.write_text("{}")
    ours = write_json(tmp_path / "report.json", {"a": 1})
    assert stat.S_IMODE(ours.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)
    old = os.umask(0o027)
    try:
        assert stat.S_IMODE(write_json(tmp_path / "r2.json", {}).stat().st_mode) == 0o640
    finally:
        os.umask(old)
    os.chmod(ours, 0o604)
    write_json(ours, {"a": 2})
    assert stat.S_IMODE(ours.stat().st_mode) == 0o604 and json.loads(ours.read_text()) == {"a": 2}
