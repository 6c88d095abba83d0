"""predict -> fuse -> evaluate on a synthetic scan written in the DTU testing layout."""

import dataclasses
import json

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import trimesh

from geomvs.apps import pipeline
from geomvs.apps.cli import main
from geomvs.apps.estimators import load_registry
from geomvs.apps.evaluate import evaluate_point_cloud
from geomvs.apps.pipeline import FUSION_RECORD, MANIFEST
from geomvs.apps.records import LOCK_NAME, output_lock
from geomvs.data import write_synthetic_dtu
from geomvs.io import read_cam_txt, read_pair_txt, read_pfm
from geomvs.io.dmb import read_dmb


@pytest.fixture(scope="module")
def synthetic_dtu(tmp_path_factory):
    root = tmp_path_factory.mktemp("dtu")
    return write_synthetic_dtu(root, scans=(1,), num_views=5, train_size=(64, 80), raw_size=(128, 160),
                               num_sources=4, num_points=20000)


def test_plane_sweep_predict_fuse_evaluate(synthetic_dtu, tmp_path, monkeypatch):
    out = tmp_path / "out"
    units = []
    panels = pipeline.depth_panels
    monkeypatch.setattr(pipeline, "depth_panels", lambda *args, **options: units.append(options["units"])
                        or panels(*args, **options))
    args = ["predict", "--layout", "dtu-test", "--data", str(synthetic_dtu.testing_root), "--scans", "scan1",
            "--nviews", "3", "--out", str(out), "--num-depths", "64", "--quiet"]
    assert main(args) == 0
    scan = out / "scan1"
    depth = read_pfm(scan / "depth_est" / "00000000.pfm")
    assert depth.shape == (128, 160) and np.isfinite(depth).all()
    camera = read_cam_txt(scan / "cams" / "00000000_cam.txt")
    assert camera.depth_num == 192  # the data set's hypotheses, as the official output cams
    # the data set's whole selection (4 sources), not the 2 a 3-view sample used: fusion checks them all
    assert read_pair_txt(scan / "pair.txt") == read_pair_txt(synthetic_dtu.testing_root / "scan1" / "pair.txt")
    assert [len(p.src_views) for p in read_pair_txt(scan / "pair.txt")] == [4] * 5
    assert sorted(p.name for p in (scan / "preview").iterdir())[0] == "00000000.png"
    assert units == ["mm"] * 5  # DTU's depths are in mm, on the previews' colorbars
    assert main(["fuse", "--out", str(out), "--min-views", "3", "--quiet"]) == 0  # > the 2 sources used
    gt = synthetic_dtu.root / "Points" / "stl" / "stl001_total.ply"
    scores = evaluate_point_cloud(out / "scan1.ply", gt, downsample=None)
    # The scene spans ~460-1170 mm; a working reconstruction lies within a few mm of the surface.
    assert scores["dtu"]["num_pred"] > 5000
    assert scores["dtu"]["accuracy"] < 6.0


def test_fuse_without_predictions_names_the_folder(tmp_path, capsys):
    assert main(["fuse", "--out", str(tmp_path), "--quiet"]) == 2
    assert "pair.txt" in capsys.readouterr().err


def test_plane_sweep_refuses_a_checkpoint(synthetic_dtu, tmp_path):
    with pytest.raises(SystemExit):
        main(["predict", "--data", str(synthetic_dtu.testing_root), "--layout", "dtu-test", "--scans", "scan1",
              "--out", str(tmp_path), "--checkpoint", "x.ckpt"])


# Nothing lost or mixed: manifests, reruns, the lock (issue 14) ------------------------------------------------


@pytest.fixture(scope="module")
def small_dtu(tmp_path_factory):
    root = tmp_path_factory.mktemp("small")
    return write_synthetic_dtu(root, scans=(1, 2), num_views=4, train_size=(32, 40), raw_size=(64, 80),
                               num_sources=3, num_points=4000).testing_root


class _Counting:
    """A registry whose plane sweep counts the views it estimates and can be interrupted at the n-th one."""

    def __init__(self, stop_at=None):
        self.calls, self.stop_at = [], stop_at
        self.registry = load_registry(plugins=False)
        spec = self.registry.estimators["plane-sweep"]
        build = spec.build

        def counted(**options):
            estimate = build(**options)

            def run(images, cameras, depth_min, depth_max):
                if self.stop_at is not None and len(self.calls) == self.stop_at:
                    raise KeyboardInterrupt
                self.calls.append(images.shape)
                return estimate(images, cameras, depth_min, depth_max)

            return run

        self.registry.estimators["plane-sweep"] = dataclasses.replace(spec, build=counted)

    def __call__(self, argv):
        return main(argv, registry=self.registry)


def _predict(data, out, *extra):
    return ["predict", "--layout", "dtu-test", "--data", str(data), "--out", str(out), "--nviews", "3",
            "--num-depths", "8", "--device", "cpu", "--quiet", *extra]


def _tree(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_predict_writes_a_manifest_per_scan(small_dtu, tmp_path):
    out = tmp_path / "out"
    assert main(_predict(small_dtu, out, "--scans", "scan1", "scan2")) == 0
    for scan in ("scan1", "scan2"):
        record = json.loads((out / scan / MANIFEST).read_text())
        assert record["complete"] and record["views"] == record["done"] == [0, 1, 2, 3]
        settings = record["settings"]
        assert settings["estimator"] == "plane-sweep" and settings["options"] == {"num_depths": 8}
        assert settings["nviews"] == 3 and settings["layout"] == "dtu-test"
        assert settings["data"] == str(small_dtu.resolve())
    assert not (out / LOCK_NAME).exists()


def test_an_interrupted_predict_continues_with_the_views_left(small_dtu, tmp_path, capsys):
    out = tmp_path / "out"
    first = _Counting(stop_at=5)
    assert first(_predict(small_dtu, out, "--scans", "scan1", "scan2")) == 130
    record = json.loads((out / "scan2" / MANIFEST).read_text())
    assert record["done"] == [0] and not record["complete"] and not (out / LOCK_NAME).exists()
    assert capsys.readouterr().err == "geomvs predict: interrupted\n"
    # fuse refuses the unfinished scan before fusing any
    assert main(["fuse", "--out", str(out), "--min-views", "2", "--quiet"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"geomvs fuse: {out / 'scan2' / MANIFEST}: predict did not finish this scan (1 of 4 views); rerun the same "
        "geomvs predict command to finish it")
    assert not list(out.glob("*.ply"))
    again = _Counting()
    assert again(_predict(small_dtu, out, "--scans", "scan1", "scan2")) == 0
    assert len(again.calls) == 3  # scan2's views 1-3 only
    whole = tmp_path / "whole"
    assert main(_predict(small_dtu, whole, "--scans", "scan1", "scan2")) == 0
    assert _tree(out) == _tree(whole)  # the continued run wrote what one uninterrupted run writes


def test_a_rerun_with_the_same_settings_predicts_nothing(small_dtu, tmp_path):
    out = tmp_path / "out"
    assert main(_predict(small_dtu, out, "--scans", "scan1")) == 0
    before = _tree(out)
    again = _Counting()
    assert again(_predict(small_dtu, out, "--scans", "scan1")) == 0
    assert again.calls == [] and _tree(out) == before


def test_other_settings_are_refused_unless_overwrite(small_dtu, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(_predict(small_dtu, out, "--scans", "scan1")) == 0
    assert main(["fuse", "--out", str(out), "--min-views", "2", "--quiet"]) == 0
    before = _tree(out)
    argv = _predict(small_dtu, out, "--scans", "scan1")
    argv[argv.index("--num-depths") + 1] = "16"
    assert main(argv) == 2
    assert capsys.readouterr().err.strip() == (
        f"geomvs predict: {out / 'scan1' / MANIFEST}: predicted with other settings (options.num_depths: 8 -> 16); "
        "pass --overwrite to replace this scan's results, or choose another --out")
    assert _tree(out) == before
    assert main([*argv, "--overwrite"]) == 0
    assert json.loads((out / "scan1" / MANIFEST).read_text())["settings"]["options"] == {"num_depths": 16}
    assert not (out / "scan1.ply").exists()  # the cloud of the old depth maps went with them
    assert read_pfm(out / "scan1" / "depth_est" / "00000000.pfm").shape == (64, 64)


def test_a_second_predict_into_the_same_folder_is_refused(small_dtu, tmp_path, capsys):
    out = tmp_path / "out"
    with output_lock(out, "predict"):
        assert main(_predict(small_dtu, out, "--scans", "scan1")) == 2
    assert "is writing here; wait for it to end" in capsys.readouterr().err
    assert not (out / "scan1").exists()


def test_depth_maps_without_a_manifest_are_not_overwritten(small_dtu, tmp_path, capsys):
    out = tmp_path / "out"
    (out / "scan1" / "depth_est").mkdir(parents=True)
    (out / "scan1" / "depth_est" / "00000000.pfm").write_bytes(b"another tool's depth map")
    before = _tree(out)
    assert main(_predict(small_dtu, out, "--scans", "scan1")) == 2
    assert capsys.readouterr().err.strip() == (
        f"geomvs predict: {out / 'scan1'}: holds depth maps without {MANIFEST} (another tool's or an earlier "
        "geomvs's, e.g. scan1/depth_est/00000000.pfm); pass --overwrite to replace them, or choose another --out")
    assert _tree(out) == before


def test_fuse_refuses_mixed_and_missing_outputs(small_dtu, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(_predict(small_dtu, out, "--scans", "scan1")) == 0
    record_path = out / "scan1" / MANIFEST
    record = json.loads(record_path.read_text())
    record["done"] = record["views"] = [0, 1, 2]  # view 3's files are then not of this run
    record_path.write_text(json.dumps(record))
    assert main(["fuse", "--out", str(out), "--min-views", "2", "--quiet"]) == 2
    assert capsys.readouterr().err.strip().startswith(
        f"geomvs fuse: {out / 'scan1' / 'cams' / '00000003_cam.txt'}: not of the predict run")
    (out / "scan1" / "cams" / "00000003_cam.txt").unlink()
    for sub in ("depth_est", "confidence", "images", "preview"):
        next((out / "scan1" / sub).glob("00000003*")).unlink()
    (out / "scan1" / "confidence" / "00000001.pfm").unlink()
    assert main(["fuse", "--out", str(out), "--min-views", "2", "--quiet"]) == 2
    assert capsys.readouterr().err.strip().startswith(
        f"geomvs fuse: {out / 'scan1' / 'confidence' / '00000001.pfm'}: missing, though")
    assert not list(out.glob("*.ply"))


def test_fuse_keeps_its_cloud_for_the_same_settings_and_refuses_others(small_dtu, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(_predict(small_dtu, out, "--scans", "scan1")) == 0
    assert main(["fuse", "--out", str(out), "--min-views", "2", "--quiet"]) == 0
    before = _tree(out)
    assert main(["fuse", "--out", str(out), "--min-views", "2", "--quiet"]) == 0
    assert _tree(out) == before
    capsys.readouterr()
    assert main(["fuse", "--out", str(out), "--min-views", "2", "--conf-threshold", "0.1", "--quiet"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"geomvs fuse: {out / 'scan1.ply'}: fused with other settings (conf_threshold: 0.3 -> 0.1); pass "
        "--overwrite to replace it, or fuse another --out")
    assert _tree(out) == before
    assert main(["fuse", "--out", str(out), "--min-views", "2", "--conf-threshold", "0.1", "--overwrite",
                 "--quiet"]) == 0
    assert json.loads((out / "scan1" / FUSION_RECORD).read_text())["settings"]["conf_threshold"] == 0.1


def test_fuse_with_nothing_passing_writes_no_cloud_and_says_so(small_dtu, tmp_path, capsys, caplog):
    out = tmp_path / "out"
    assert main(_predict(small_dtu, out, "--scans", "scan1")) == 0
    capsys.readouterr()
    with caplog.at_level("WARNING"):
        assert main(["fuse", "--out", str(out), "--min-views", "2", "--conf-threshold", "1.5", "--quiet"]) == 2
    assert ("scan1: view(s) 0, 1, 2, 3 keep under 1 % of their pixels; the photometric mask keeps 0.0 % there: "
            "conf_threshold 1.5 is high for this confidence") in caplog.text
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("geomvs fuse: scan1: no pixel passed the filters (geometric, "
                                                   "--conf-threshold 1.5, --min-views 2), no PLY written")
    assert not (out / "scan1.ply").exists() and not (out / "scan1" / FUSION_RECORD).exists()
    assert not (out / "scan1_cloud.png").exists()


def test_fuse_writes_the_official_masks_and_their_shares(small_dtu, tmp_path, caplog):
    out = tmp_path / "out"
    assert main(_predict(small_dtu, out, "--scans", "scan1")) == 0
    with caplog.at_level("INFO"):
        assert main(["fuse", "--out", str(out), "--min-views", "2", "--quiet"]) == 0
    masks = {name: np.stack([iio.imread(out / "scan1" / "mask" / f"{view:08d}_{name}.png") > 0 for view in range(4)])
             for name in ("photo", "geo", "final")}
    np.testing.assert_array_equal(masks["final"], masks["photo"] & masks["geo"])
    confidence = np.stack([read_pfm(out / "scan1" / "confidence" / f"{view:08d}.pfm") for view in range(4)])
    np.testing.assert_array_equal(masks["photo"], confidence > 0.3)
    # the points are the final masks' pixels, one each
    assert trimesh.load(out / "scan1.ply").vertices.shape[0] == masks["final"].sum()
    picture = iio.imread(out / "scan1_cloud.png")  # the cloud from view 0's camera and from an oblique one
    assert picture.ndim == 3 and picture.shape[1] > picture.shape[0]
    shares = [100 * masks[name].mean() for name in ("photo", "geo", "final")]
    assert (f"scan1: pixels kept: photometric {shares[0]:.1f} %, geometric {shares[1]:.1f} %, both {shares[2]:.1f} %"
            in caplog.text)


def test_gipuma_fusion_end_to_end(synthetic_dtu, tmp_path, caplog):
    out = tmp_path / "out"
    args = ["predict", "--layout", "dtu-test", "--data", str(synthetic_dtu.testing_root), "--scans", "scan1",
            "--nviews", "3", "--out", str(out), "--num-depths", "64", "--quiet"]
    assert main(args) == 0
    with caplog.at_level("INFO"):
        assert main(["fuse", "--out", str(out), "--method", "gipuma", "--prob-threshold", "0.3",
                     "--num-consistent", "2", "--gipuma-input", "--quiet"]) == 0
    record = json.loads((out / "scan1" / FUSION_RECORD).read_text())
    assert record["settings"] == {"method": "gipuma", "prob_threshold": 0.3, "disp_threshold": 0.25,
                                  "num_consistent": 2}
    gt = synthetic_dtu.root / "Points" / "stl" / "stl001_total.ply"
    scores = evaluate_point_cloud(out / "scan1.ply", gt, downsample=None)
    assert scores["dtu"]["num_pred"] > 3000 and scores["dtu"]["accuracy"] < 6.0
    assert "scan1: pixels kept: photometric" in caplog.text
    final = np.stack([iio.imread(out / "scan1" / "mask" / f"{v:08d}_final.png") > 0 for v in range(5)])
    assert final.sum() == trimesh.load(out / "scan1.ply").vertices.shape[0]
    # the official binary's input, as gipuma.py writes it
    given = out / "scan1" / "gipuma_input"
    camera = read_cam_txt(out / "scan1" / "cams" / "00000002_cam.txt")
    projection = np.loadtxt(given / "cams" / "00000002.jpg.P")
    np.testing.assert_allclose(projection, camera.intrinsic @ camera.extrinsic[:3], rtol=1e-12)
    depth = read_pfm(out / "scan1" / "depth_est" / "00000002.pfm")
    confidence = read_pfm(out / "scan1" / "confidence" / "00000002.pfm")
    np.testing.assert_array_equal(read_dmb(given / "2333__00000002" / "disp.dmb"), np.where(confidence < 0.3, 0, depth))
    normals = read_dmb(given / "2333__00000002" / "normals.dmb")
    np.testing.assert_allclose(normals[depth * (confidence >= 0.3) > 0], 1 / 1.732050808, rtol=1e-6)
    assert "--disp_thresh=0.25 --num_consistent=2" in (given / "fusibile.sh").read_text()
    assert sorted(p.name for p in (given / "images").iterdir()) == [f"{v:08d}.jpg" for v in range(5)]


def test_stage_confidences_get_a_preview_of_their_own(small_dtu, tmp_path):
    """An estimator with stages (coarsest first) adds preview/{ref}_stages.png; overwriting removes it."""
    import torch.nn.functional as F

    from geomvs.apps.estimators import DepthEstimate
    from geomvs.apps.visualize import render_panels, stage_confidence_panels

    def stages_of(confidence):
        return tuple(F.avg_pool2d(confidence[:, None], factor)[:, 0] for factor in (4, 2)) + (confidence,)

    registry = load_registry(plugins=False)
    spec = registry.estimators["plane-sweep"]

    def staged(**options):
        estimate = spec.build(**options)

        def run(*inputs):
            result = estimate(*inputs)
            return DepthEstimate(result.depth, result.confidence, stages_of(result.confidence))

        return run

    registry.estimators["plane-sweep"] = dataclasses.replace(spec, build=staged)
    out = tmp_path / "out"
    assert main(_predict(small_dtu, out, "--scans", "scan1"), registry=registry) == 0
    for ref in range(4):
        confidence = torch.from_numpy(read_pfm(out / "scan1" / "confidence" / f"{ref:08d}.pfm").copy())
        picture = iio.imread(out / "scan1" / "preview" / f"{ref:08d}_stages.png")
        stages = [stage[0] for stage in stages_of(confidence[None])]
        expected = render_panels(stage_confidence_panels(stages, confidence))
        assert np.array_equal(picture[..., :3], expected)
    assert main(_predict(small_dtu, out, "--scans", "scan1", "--num-depths", "16", "--overwrite")) == 0
    assert not list((out / "scan1" / "preview").glob("*_stages.png"))
    assert len(list((out / "scan1" / "preview").glob("*.png"))) == 4


def test_fuse_reads_the_official_test_py_output_folder(small_dtu, tmp_path):
    """test.py's folder: no manifest, cameras with the depth line 0 0 0 0; fused as geomvs's own output is."""
    import shutil

    ours = tmp_path / "ours"
    assert main(_predict(small_dtu, ours, "--scans", "scan1")) == 0
    official = tmp_path / "official"
    for sub in ("depth_est", "confidence", "cams", "images"):
        shutil.copytree(ours / "scan1" / sub, official / "scan1" / sub)
    shutil.copy(ours / "scan1" / "pair.txt", official / "scan1" / "pair.txt")
    for cam in (official / "scan1" / "cams").iterdir():
        lines = cam.read_text().splitlines()
        cam.write_text("\n".join(lines[:-1] + ["0.0 0.0 0.0 0.0"]) + "\n")
    fuse = ["fuse", "--method", "geometric", "--min-views", "1", "--sampling", "opencv", "--quiet"]
    assert main([*fuse, "--out", str(ours)]) == 0 and main([*fuse, "--out", str(official)]) == 0
    assert (official / "scan1.ply").read_bytes() == (ours / "scan1.ply").read_bytes()
    assert len(trimesh.load(ours / "scan1.ply").vertices) > 0
