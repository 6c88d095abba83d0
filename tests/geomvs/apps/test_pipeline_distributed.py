"""``predict`` and ``fuse`` under torchrun (2 gloo processes): each takes its share, the result is one process's.

One torchrun runs the whole story (``torchrun_commands.py``), as processes start once: a sharded predict
interrupted at every process's third view, the same command again (it continues; rank 1 the slower), other
settings (refused by both processes), then a sharded fuse. The tree it leaves must equal, file by file and
byte for byte, what one process writes; so must the interrupted run's output continued by one process. (At
the same thread count: torchrun's processes have one thread each, and fusion's float sums change in their
last bits with the count.)
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from geomvs.apps.cli import main
from geomvs.apps.pipeline import MANIFEST
from geomvs.apps.records import LOCK_NAME
from geomvs.data import write_synthetic_dtu

DRIVER = Path(__file__).with_name("torchrun_commands.py")


@pytest.fixture(scope="module")
def small_dtu(tmp_path_factory):
    root = tmp_path_factory.mktemp("small")
    return write_synthetic_dtu(root, scans=(1, 2), num_views=3, train_size=(32, 40), raw_size=(64, 80),
                               num_sources=2, num_points=1000, num_lights=1, test_light=0).testing_root


def _predict(data, out, *extra):
    return ["predict", "--layout", "dtu-test", "--data", str(data), "--out", str(out), "--nviews", "3",
            "--num-depths", "8", "--device", "cpu", "--quiet", "--scans", "scan1", "scan2", *extra]


def _fuse(out, *extra):
    return ["fuse", "--out", str(out), "--min-views", "2", "--quiet", *extra]


def _tree(root):
    """Every file's bytes, the output folder's path in them (gipuma_input's fusibile.sh) written as {out}."""
    return {p.relative_to(root): p.read_bytes().replace(str(root).encode(), b"{out}")
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_sharded_predict_and_fuse_equal_one_process_and_resume(small_dtu, tmp_path, torchrun, one_thread):
    whole = tmp_path / "whole"  # one process: what the sharded runs must write
    assert main(_predict(small_dtu, whole)) == 0
    predicted = _tree(whole)
    assert main(_fuse(whole, "--gipuma-input")) == 0
    fused = _tree(whole)

    out, interrupted = tmp_path / "sharded", tmp_path / "interrupted"
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps([
        {"argv": _predict(small_dtu, out), "stop_at": 2, "copy_to": str(interrupted)},
        {"argv": _predict(small_dtu, out), "slow_rank": 1},  # rank 0 must wait for rank 1's journal
        {"argv": _predict(small_dtu, out, "--num-depths", "6")},
        {"argv": _fuse(out, "--gipuma-input")},
    ]))
    done = torchrun(str(DRIVER), str(plan))
    results = [json.loads(Path(f"{plan}.rank{rank}.json").read_text()) for rank in (0, 1)]
    statuses = [[command["status"] for command in rank] for rank in results]
    assert statuses == [[130, 0, 2, 0]] * 2, done.stderr[-4000:]
    # 6 views, every other one each: rank 0 scan1's 0 and 2, rank 1 scan1's 1 and scan2's 0; then the 2 left
    assert [[command["views"] for command in rank[:3]] for rank in results] == [[2, 1, 0]] * 2
    assert done.stderr.count(f"{out / 'scan1' / MANIFEST}: predicted with other settings") == 2
    assert [line for line in done.stdout.splitlines() if "fusibile.sh" in line] == [  # rank 0 says it, in order
        f"{out / scan / 'gipuma_input'} (run {out / scan / 'gipuma_input' / 'fusibile.sh'} with the official binary)"
        for scan in ("scan1", "scan2")]
    assert _tree(out) == fused
    assert not (out / LOCK_NAME).exists()

    # the interrupted run: each process recorded its own views in its journal, the manifests none yet
    journals = {(scan, rank): json.loads((interrupted / scan / f"manifest.rank{rank}.json").read_text())["done"]
                for scan in ("scan1", "scan2") for rank in (0, 1)
                if (interrupted / scan / f"manifest.rank{rank}.json").exists()}
    assert journals == {("scan1", 0): [0, 2], ("scan1", 1): [1], ("scan2", 1): [0]}
    assert [json.loads((interrupted / scan / MANIFEST).read_text())["done"] for scan in ("scan1", "scan2")] == [[], []]
    assert main(_fuse(interrupted)) == 2  # unfinished: refused
    assert main(_predict(small_dtu, interrupted)) == 0  # one process continues it
    assert _tree(interrupted) == predicted
