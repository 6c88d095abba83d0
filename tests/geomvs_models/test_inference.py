"""The installed ``geomvs`` command with TransMVSNet as the estimator."""

import json
from pathlib import Path

import numpy as np

from geomvs.data import write_synthetic_dtu
from geomvs.io import read_pfm
from geomvs_models.cli import main

CHECKPOINT = Path(__file__).resolve().parents[1] / "data" / "transmvsnet_reference" / "checkpoint.ckpt"


def test_transmvsnet_predict_writes_the_official_layout(tmp_path):
    syn = write_synthetic_dtu(tmp_path / "dtu", scans=(1,), num_views=3, train_size=(64, 80), raw_size=(128, 160),
                              num_src=2, num_points=5000)
    out = tmp_path / "out"
    code = main(["predict", "--layout", "dtu-test", "--data", str(syn.testing_root), "--scans", "scan1",
                 "--nviews", "3", "--out", str(out), "--estimator", "transmvsnet", "--checkpoint", str(CHECKPOINT),
                 "--quiet"])
    assert code == 0
    for view in range(3):
        depth = read_pfm(out / "scan1" / "depth_est" / f"{view:08d}.pfm")
        confidence = read_pfm(out / "scan1" / "confidence" / f"{view:08d}.pfm")
        assert depth.shape == confidence.shape == (128, 160)
        assert np.isfinite(depth).all() and (confidence > 0).all() and (confidence <= 1).all()


def test_demo_runs_the_learned_model_beside_the_plane_sweep(tmp_path, capsys):
    out = tmp_path / "demo"
    code = main(["demo", "--out", str(out), "--checkpoint", str(CHECKPOINT), "--num-views", "3", "--height", "64",
                 "--width", "96", "--num-depths", "48", "--num-sources", "2", "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "transmvsnet" in printed and "plane-sweep" in printed
    scores = json.loads((out / "scores.json").read_text())
    assert list(scores["methods"]) == ["transmvsnet", "plane-sweep"]  # the learned model by default, baseline beside
    for method in scores["methods"]:
        depth = read_pfm(out / method / "depth" / "00000000.pfm")
        assert depth.shape == (64, 96) and np.isfinite(depth).all()
        assert (out / method / "fused.ply").is_file()


def test_missing_weights_are_named(tmp_path):
    import pytest

    from geomvs_models.inference import load_transmvsnet

    with pytest.raises(FileNotFoundError, match="nope.ckpt"):
        load_transmvsnet(tmp_path / "nope.ckpt")
