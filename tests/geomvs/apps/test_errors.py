"""Faults a user meets on the command line, each ending in one line that names its cause.

Exit status 2, and no earlier output changes (issue 14's first cases; ``--debug`` shows the traceback instead).
"""

import errno

import pytest
import torch

from geomvs.apps import pipeline
from geomvs.apps.cli import main
from geomvs.data import write_synthetic_dtu


@pytest.fixture(scope="module")
def testing_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("dtu")
    return write_synthetic_dtu(root, scans=(1,), num_views=3, train_size=(32, 40), raw_size=(64, 80),
                               num_sources=2, num_points=2000).testing_root


def _predict(data, out, *extra):
    return ["predict", "--layout", "dtu-test", "--data", str(data), "--out", str(out), "--nviews", "3",
            "--num-depths", "8", "--device", "cpu", "--quiet", *extra]


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err.strip()


def _tree(root):
    """Every file under ``root`` with its bytes: what must not change."""
    return {path.relative_to(root): path.read_bytes() for path in sorted(root.rglob("*")) if path.is_file()}


def test_a_missing_data_folder_is_named(tmp_path, capsys):
    assert main(_predict(tmp_path / "nowhere", tmp_path / "out", "--scans", "scan1")) == 2
    line = _one_line(capsys)
    assert line.startswith("geomvs predict: ") and str(tmp_path / "nowhere") in line
    assert not (tmp_path / "out").exists()


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(FileNotFoundError):
        main(_predict(tmp_path / "nowhere", tmp_path / "out", "--scans", "scan1", "--debug"))


@pytest.mark.parametrize("name", ["../victim", "scan1/../../victim", "/tmp/victim", ".."])
def test_scan_names_cannot_leave_the_output_folder(testing_root, tmp_path, capsys, name):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "depth_est.pfm").write_bytes(b"an earlier run's output")
    before = _tree(tmp_path)
    listed = tmp_path / "list.txt"
    listed.write_text(f"scan1\n{name}\n")
    assert main(_predict(testing_root, tmp_path / "out", "--list", str(listed))) == 2
    assert _one_line(capsys) == (f"geomvs predict: {listed}: line 2: expected a plain scan name (no path "
                                 f"separators, '.' or '..'), got {name!r}")
    assert main(_predict(testing_root, tmp_path / "out", "--scans", name)) == 2
    assert f"got {name!r}" in _one_line(capsys)
    after = _tree(tmp_path)
    del after[listed.relative_to(tmp_path)]
    assert after == before


def test_scans_and_a_list_together_are_refused(testing_root, tmp_path, capsys):
    listed = tmp_path / "list.txt"
    listed.write_text("scan1\n")
    assert main(_predict(testing_root, tmp_path / "out", "--scans", "scan1", "--list", str(listed))) == 2
    assert _one_line(capsys) == "geomvs predict: give --scans NAME... or --list FILE, not both"


def test_cuda_where_there_is_none_is_named(testing_root, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    argv = _predict(testing_root, tmp_path / "out", "--scans", "scan1")
    argv[argv.index("--device") + 1] = "cuda"
    assert main(argv) == 2
    assert _one_line(capsys).startswith("geomvs predict: --device cuda: CUDA is not available on this machine")
    argv[argv.index("--device") + 1] = "gpu0"
    assert main(argv) == 2
    assert _one_line(capsys) == "geomvs predict: --device: expected cpu, cuda or cuda:N, got 'gpu0'"
    assert not (tmp_path / "out").exists()


def test_a_full_disk_names_the_file(testing_root, tmp_path, capsys, monkeypatch):
    def full(path, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(pipeline, "write_pfm", full)
    assert main(_predict(testing_root, tmp_path / "out", "--scans", "scan1")) == 2
    line = _one_line(capsys)
    assert "No space left on device" in line and str(tmp_path / "out" / "scan1" / "depth_est") in line


def test_ctrl_c_ends_with_130(testing_root, tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "predict_dataset", interrupted)
    assert main(_predict(testing_root, tmp_path / "out", "--scans", "scan1")) == 130
    assert _one_line(capsys) == "geomvs predict: interrupted"
