"""The installed ``geomvs`` command with TransMVSNet as the estimator."""

import json
import re
from pathlib import Path

import numpy as np

from geomvs.apps.cli import main
from geomvs.apps.pipeline import estimator_inputs
from geomvs.apps.records import file_digest
from geomvs.data import write_synthetic_dtu
from geomvs.io import read_pfm

CHECKPOINT = Path(__file__).resolve().parents[1] / "data" / "transmvsnet_reference" / "checkpoint.ckpt"


def test_transmvsnet_predict_writes_the_official_layout(tmp_path):
    syn = write_synthetic_dtu(tmp_path / "dtu", scans=(1,), num_views=3, train_size=(64, 80), raw_size=(128, 160),
                              num_sources=2, num_points=5000)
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
        depth = read_pfm(out / method / "scene0" / "depth_est" / "00000000.pfm")
        assert depth.shape == (64, 96) and np.isfinite(depth).all()
        assert (out / method / "scene0.ply").is_file()
    settings = json.loads((out / "transmvsnet" / "scene0" / "manifest.json").read_text())["settings"]
    assert settings["files"] == {"checkpoint": file_digest(CHECKPOINT)}
    assert settings["options"]["confidence"] == "finest"  # the demo's default: one threshold for every method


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
                              num_sources=2, num_points=2000)
    batch = default_collate([DTUTestDataset(syn.testing_root, ["scan1"], nviews=3, max_h=64, max_w=96)[0]])
    whole = transmvsnet_estimator(CHECKPOINT)(*estimator_inputs(batch))
    chunked = transmvsnet_estimator(CHECKPOINT, depth_chunk=3)(*estimator_inputs(batch))  # chunks of 3 hypotheses
    torch.testing.assert_close(chunked[1], whole[1], rtol=0, atol=1e-5)
    # the same winner everywhere but at float near-ties
    assert ((chunked[0] - whole[0]).abs() < 1e-3).float().mean() > 0.999


def test_predict_refuses_a_bad_depth_chunk(tmp_path, capsys):
    code = main(["predict", "--data", str(tmp_path), "--scans", "x", "--out", str(tmp_path / "o"),
                 "--estimator", "transmvsnet", "--depth-chunk", "0", "--quiet"])
    assert code == 2
    assert capsys.readouterr().err == ("geomvs predict: --estimator transmvsnet: --depth-chunk (depth_chunk): "
                                       "expected a positive integer, got 0\n")


def test_the_depth_search_can_change_at_inference(tmp_path):
    """``num_depths`` / ``interval_ratios`` override the checkpoint's search, the same weights.

    Stage ``s`` then spans ``num_depths[s] * interval_ratios[s]`` base intervals around the previous stage's depth.
    """
    import torch
    from torch.utils.data import default_collate

    from geomvs.data import DTUTestDataset
    from geomvs_models.inference import load_transmvsnet

    syn = write_synthetic_dtu(tmp_path / "dtu", scans=(1,), num_views=3, train_size=(64, 80), raw_size=(128, 160),
                              num_sources=2, num_points=2000)
    batch = default_collate([DTUTestDataset(syn.testing_root, ["scan1"], nviews=3, max_h=64, max_w=96)[0]])
    values = batch["depth_values"][0].double()
    base = float(values[-1] - values[0]) / 192
    for search in ({}, {"num_depths": (48, 48, 16), "interval_ratios": (4, 2, 1)}):
        model = load_transmvsnet(CHECKPOINT, **search)
        depths, ratios = search.get("num_depths", (48, 32, 8)), search.get("interval_ratios", (4.0, 1.0, 0.5))
        assert model.config.num_depths == depths and model.config.interval_ratios == tuple(map(float, ratios))
        with torch.no_grad():
            out = model(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
        for index in (1, 2):
            hypotheses = out[f"stage{index + 1}"]["depth_values"][0].double()
            assert hypotheses.shape[0] == depths[index]
            span = hypotheses[-1] - hypotheses[0]
            torch.testing.assert_close(span, torch.full_like(span, depths[index] * ratios[index] * base),
                                       rtol=1e-4, atol=1e-3)


def test_predict_passes_the_depth_search_on_and_names_bad_values(tmp_path, monkeypatch, capsys):
    import pytest

    import geomvs_models.inference as inference

    seen = {}
    monkeypatch.setattr(inference, "transmvsnet_estimator", lambda **options: seen.update(options))
    common = ["predict", "--data", str(tmp_path), "--scans", "x", "--out", str(tmp_path / "o"), "--quiet"]
    # past the estimator, at the missing data set
    assert main(common + ["--estimator", "transmvsnet", "--stage-depths", "48", "48", "16",
                          "--interval-ratios", "4", "2", "1"]) == 2
    assert "pair.txt, but the file does not exist" in capsys.readouterr().err
    assert seen["stage_depths"] == [48, 48, 16] and seen["interval_ratios"] == [4.0, 2.0, 1.0]
    monkeypatch.undo()
    assert main(common + ["--estimator", "transmvsnet", "--checkpoint", str(CHECKPOINT),
                          "--stage-depths", "48", "30", "8"]) == 2
    assert re.search("--stage-depths.*multiples of 8", capsys.readouterr().err)
    with pytest.raises(SystemExit) as refused:  # not a flag of the plane sweep: argparse's usage error
        main(common + ["--interval-ratios", "4", "2", "1"])
    assert refused.value.code == 2


def test_the_estimator_interface_gives_the_official_call_exactly(tmp_path, official_confidence):
    """The estimator interface gives what the official call gives, bit for bit, and the confidence test.py saves.

    ``predict`` adapts a loader's sample to ``(images, cameras, depth_min, depth_max)``; TransMVSNet then derives
    its stage cameras and base interval itself, exactly as the official call takes them from the sample. Its
    confidence is, by default, the official saving rule's product of the three stages (written in conftest).
    """
    import torch
    from torch.utils.data import default_collate

    from geomvs.data import DTUTestDataset
    from geomvs_models.inference import load_transmvsnet, transmvsnet_estimator

    syn = write_synthetic_dtu(tmp_path / "dtu", scans=(1,), num_views=3, train_size=(64, 80), raw_size=(128, 160),
                              num_sources=2, num_points=2000)
    batch = default_collate([DTUTestDataset(syn.testing_root, ["scan1"], nviews=3, max_h=64, max_w=96)[0]])
    with torch.inference_mode():
        official = load_transmvsnet(CHECKPOINT)(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
        estimate = transmvsnet_estimator(CHECKPOINT)(*estimator_inputs(batch))
        finest = transmvsnet_estimator(CHECKPOINT, confidence="finest")(*estimator_inputs(batch)).confidence
    depth, confidence = estimate
    assert torch.equal(depth, official["depth"]) and torch.equal(finest, official["photometric_confidence"])
    # The stages' own confidences, coarsest first, at 1/4, 1/2 and full resolution: predict's stage preview.
    assert len(estimate.stage_confidences) == 3
    for s, stage in enumerate(estimate.stage_confidences, start=1):
        assert torch.equal(stage, official[f"stage{s}"]["photometric_confidence"])
    stages = [official[f"stage{s}"]["photometric_confidence"][0].double().numpy() for s in (1, 2, 3)]
    np.testing.assert_allclose(confidence[0].numpy(), official_confidence(*stages), rtol=0, atol=1e-6)
    assert not torch.equal(confidence, finest)


def test_the_plugin_registers_the_estimator_and_train():
    from geomvs.apps.estimators import load_registry

    registry = load_registry()  # through the installed entry point
    assert list(registry.estimators) == ["transmvsnet", "plane-sweep"]
    assert registry.spec("transmvsnet").options() == ("checkpoint", "depth_chunk", "stage_depths", "interval_ratios",
                                                   "confidence")
    assert list(registry.commands) == ["train"]
