"""The JSONL logs: one object per line, appended, read back, truncated atomically after a crash."""

from __future__ import annotations

import json
import os

import pytest

from geomvs_models.training import append_log, read_log, truncate_log


def test_append_then_read(tmp_path):
    path = tmp_path / "log.jsonl"
    assert read_log(path) == []
    entries = [{"step": 1, "loss": 2.5, "lr": 1e-3}, {"step": 2, "loss": float("nan"), "lr": 1e-3}]
    for entry in entries:
        append_log(path, entry)
    lines = path.read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [1, 2]  # one object per line
    assert read_log(path)[0] == entries[0] and read_log(path)[1]["step"] == 2


def test_blank_lines_are_skipped_and_bad_lines_named(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text('{"step": 1}\n\n{"step": 2}\n')
    assert read_log(path) == [{"step": 1}, {"step": 2}]
    path.write_text('{"step": 1}\n{"step": \n')
    with pytest.raises(ValueError, match="log.jsonl:2: expected one JSON object per line"):
        read_log(path)


def test_truncate_drops_later_steps_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "log.jsonl"
    for step in (1, 2, 3, 4):
        append_log(path, {"step": step, "epoch": 0})
    truncate_log(path, 2)
    assert path.read_text() == '{"step": 1, "epoch": 0}\n{"step": 2, "epoch": 0}\n'
    assert os.listdir(tmp_path) == ["log.jsonl"]
    truncate_log(tmp_path / "missing.jsonl", 2)  # a resumed run without a log gets an empty one
    assert (tmp_path / "missing.jsonl").read_text() == ""
