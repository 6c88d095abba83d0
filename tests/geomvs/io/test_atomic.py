"""Atomic writes and the clean-up of what interrupted ones leave."""

import os

import pytest

from geomvs.io import atomic
from geomvs.io.atomic import atomic_write_bytes, remove_stale_temporaries


def test_a_write_replaces_the_file_whole(tmp_path):
    path = tmp_path / "a.bin"
    atomic_write_bytes(path, b"first")
    atomic_write_bytes(path, b"second")
    assert path.read_bytes() == b"second" and os.listdir(tmp_path) == ["a.bin"]


def test_a_failed_write_leaves_the_destination_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "a.bin"
    atomic_write_bytes(path, b"kept")

    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(atomic.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_bytes(path, b"lost")
    assert path.read_bytes() == b"kept" and os.listdir(tmp_path) == ["a.bin"]
    with pytest.raises(FileNotFoundError, match="folder to write into does not exist"):
        atomic_write_bytes(tmp_path / "missing" / "a.bin", b"")


def test_stale_temporaries_are_removed_and_nothing_else(tmp_path):
    stale = [tmp_path / ".last.ckpt.0123456789ab.tmp", tmp_path / ".log.jsonl.fedcba987654.tmp"]
    kept = [tmp_path / "last.ckpt", tmp_path / "x.tmp", tmp_path / ".last.ckpt.tmp", tmp_path / ".a.0123456789AB.tmp"]
    for path in stale + kept:
        path.write_bytes(b"")
    assert remove_stale_temporaries(tmp_path) == sorted(stale)
    assert sorted(os.listdir(tmp_path)) == sorted(path.name for path in kept)
    assert remove_stale_temporaries(tmp_path / "missing") == []
