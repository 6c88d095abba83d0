"""The installed ``geomvs`` command with TransMVSNet as the estimator."""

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
