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


def test_depth_chunk_bounds_memory_not_the_depth(tmp_path):
    import torch
    from torch.utils.data import default_collate

    from geomvs.data import DTUTestDataset
    from geomvs_models.inference import load_transmvsnet, transmvsnet_estimator

    assert load_transmvsnet(CHECKPOINT, depth_chunk=3).config.depth_chunk == 3
    syn = write_synthetic_dtu(tmp_path / "dtu", scans=(1,), num_views=3, train_size=(64, 80), raw_size=(128, 160),
                              num_src=2, num_points=2000)
    batch = default_collate([DTUTestDataset(syn.testing_root, ["scan1"], nviews=3, max_h=64, max_w=96)[0]])
    whole = transmvsnet_estimator(CHECKPOINT)(batch)
    chunked = transmvsnet_estimator(CHECKPOINT, depth_chunk=3)(batch)  # 48, 32, 8 hypotheses in chunks of 3
    torch.testing.assert_close(chunked[1], whole[1], rtol=0, atol=1e-5)
    # the same winner everywhere but at float near-ties
    assert ((chunked[0] - whole[0]).abs() < 1e-3).float().mean() > 0.999


def test_predict_refuses_a_bad_depth_chunk(tmp_path):
    import pytest

    with pytest.raises(SystemExit, match="--depth-chunk"):
        main(["predict", "--data", str(tmp_path), "--scans", "x", "--out", str(tmp_path / "o"),
              "--estimator", "transmvsnet", "--depth-chunk", "0", "--quiet"])
