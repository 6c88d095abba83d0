"""Round trips: the synthetic DTU writer, read back by the loaders, is geometrically exact."""

from __future__ import annotations

import filecmp

import numpy as np
import pytest
import scipy.io
import torch
import trimesh

from geomvs.apps.cli import main
from geomvs.cameras import pixel_transform
from geomvs.data import DTUTestDataset, DTUTrainDataset, write_synthetic_dtu
from geomvs.io import read_cam_txt, read_pair_txt, read_pfm
from geomvs.synthetic import render
from geomvs.warping import warp_features

TRAIN = (128, 160)
RAW = (320, 384)  # multiples of 32: the testing loader keeps the images as they are


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic_dtu")
    return write_synthetic_dtu(
        root, scans=(3,), num_views=4, seed=5, train_size=TRAIN, raw_size=RAW, num_points=20000, num_sources=3
    )


def warp_error(sample, depth, view):
    """Median |source warped at ``depth`` - reference| over the pixels that land in the source."""
    mats = sample["proj_matrices"]["stage3"].double()
    k, e = mats[:, 1, :3, :3], mats[:, 0]
    transform = pixel_transform(k[:1], e[:1], k[view : view + 1], e[view : view + 1]).float()
    warped = warp_features(sample["imgs"][view : view + 1], depth[None, None], transform)
    error = (warped.features[0, :, 0] - sample["imgs"][0]).abs().mean(0)
    valid = warped.valid[0, 0]
    assert valid.float().mean() > 0.5
    return float(error[valid].median())


def test_layout(written):
    train, test = written.training_root, written.testing_root
    assert written.scans == ("scan3",) and written.train_list.read_text() == "scan3\n"
    assert len(list((train / "Rectified" / "scan3_train").glob("rect_*_r5000.png"))) == 4 * 7
    assert read_pfm(train / "Depths_raw" / "scan3" / "depth_map_0003.pfm").shape == RAW
    assert len(read_pair_txt(train / "Cameras" / "pair.txt")) == 4
    assert all(len(p.src_views) == 3 for p in read_pair_txt(test / "scan3" / "pair.txt"))
    cam = read_cam_txt(test / "scan3" / "cams" / "00000001_cam.txt")
    assert len(cam.depth) == 4 and cam.depth_num == 192
    np.testing.assert_allclose(cam.intrinsic, written.raw_intrinsics[1].numpy())
    train_cam = read_cam_txt(train / "Cameras" / "train" / "00000001_cam.txt")
    assert len(train_cam.depth) == 2
    np.testing.assert_allclose(train_cam.intrinsic[:2], written.train_intrinsics[1, :2].numpy() / 4)
    assert (test / "scan3" / "images" / "00000000.jpg").is_file()


def test_training_round_trip(written):
    data = DTUTrainDataset(written.training_root, written.train_list, nviews=3, crop_size=TRAIN)
    assert len(data) == 4 * 7
    sample = data[7 * 2 + 3]  # reference view 2, light 3
    views = sample["view_ids"].tolist()
    mats = sample["proj_matrices"]["stage3"]
    torch.testing.assert_close(mats[:, 1, :3, :3], written.train_intrinsics[views].float())
    torch.testing.assert_close(mats[:, 0], written.extrinsics[views].float())

    # The loaded (down-sampled, cropped) depth is the depth rendered with the training cameras.
    ref_k, ref_e = written.train_intrinsics[views[:1]], written.extrinsics[views[:1]]
    rendered = render(written.scenes[0], ref_k, ref_e, *TRAIN, light=3, return_normals=False)
    depth = sample["depth"]["stage3"]
    close = (depth - rendered.depths[0]).abs() <= 1e-4 * rendered.depths[0]
    assert close.float().mean() > 0.995
    assert (sample["mask"]["stage3"] == 1).all() and depth.min() > 0
    assert (sample["imgs"][0] - rendered.images[0]).abs().median() < 1 / 255
    values = sample["depth_values"]
    assert values[0] <= depth.min() and values[-1] >= depth.max()

    # Source views warped at the loaded depth with the loaded cameras reproduce the reference.
    for view in (1, 2):
        assert warp_error(sample, depth, view) < 0.01
        assert warp_error(sample, depth * 1.03, view) > 3 * warp_error(sample, depth, view)


def test_testing_round_trip(written):
    data = DTUTestDataset(written.testing_root, written.test_list, nviews=3, max_h=None, max_w=None)
    assert len(data) == 4
    sample = data[1]
    assert sample["imgs"].shape == (3, 3, *RAW)
    views = sample["view_ids"].tolist()
    torch.testing.assert_close(
        sample["proj_matrices"]["stage3"][:, 1, :3, :3], written.raw_intrinsics[views].float()
    )
    depth = torch.from_numpy(read_pfm(written.training_root / "Depths_raw" / "scan3" / f"depth_map_{views[0]:04d}.pfm"))
    values = sample["depth_values"]
    assert values[0] <= depth.min() and values[-1] >= depth.max()
    for view in (1, 2):
        assert warp_error(sample, depth, view) < 0.02  # JPEG images


def test_ground_truth_cloud_and_mask(written):
    points = np.asarray(trimesh.load(written.root / "Points" / "stl" / "stl003_total.ply").vertices)
    assert 1000 < len(points) < 20000
    mat = scipy.io.loadmat(written.root / "ObsMask" / "ObsMask3_10.mat")
    box, res, mask = mat["BB"], float(mat["Res"].item()), mat["ObsMask"].astype(bool)
    index = np.rint((points - box[0]) / res).astype(int)
    assert (index >= 0).all() and (index < mask.shape).all() and mask[tuple(index.T)].all()
    assert mask.mean() < 0.5
    plane = scipy.io.loadmat(written.root / "ObsMask" / "Plane3.mat")["P"]
    assert (np.c_[points, np.ones(len(points))] @ plane > 0).all()
    # Ray casting from each camera centre to each point: the point is the first surface the ray
    # meets (t = 1) in at least one view, i.e. it lies on the surface and is seen.
    centres = -np.einsum("vji,vj->vi", written.extrinsics[:, :3, :3].numpy(), written.extrinsics[:, :3, 3].numpy())
    seen = np.zeros(len(points), dtype=bool)
    for centre in centres:
        t, _, _ = written.scenes[0].intersect(np.repeat(centre[None], len(points), axis=0), points - centre)
        seen |= np.abs(t - 1.0) < 1e-4
    assert seen.all()


def test_deterministic(tmp_path, capsys):
    kwargs = dict(scans=(1, 2), num_views=3, seed=1, train_size=(16, 20), num_lights=2, test_light=1, num_points=3000)
    first = write_synthetic_dtu(tmp_path / "a", **kwargs)
    write_synthetic_dtu(tmp_path / "b", **kwargs)
    assert first.raw_size == (36, 50)
    names = [str(p.relative_to(tmp_path / "a")) for p in sorted((tmp_path / "a").rglob("*")) if p.is_file()]
    assert len(names) > 30
    _, mismatch, errors = filecmp.cmpfiles(tmp_path / "a", tmp_path / "b", names, shallow=False)
    assert not mismatch and not errors
    # The command writes the same files.
    assert main(["synthetic", "--out", str(tmp_path / "cli"), "--scans", "1-2", "--views", "3", "--seed", "1",
                 "--train-size", "16", "20", "--lights", "2", "--test-light", "1", "--num-points", "3000"]) == 0
    _, mismatch, errors = filecmp.cmpfiles(tmp_path / "a", tmp_path / "cli", names, shallow=False)
    assert not mismatch and not errors
    assert main(["synthetic", "--out", str(tmp_path / "bad"), "--scans", "1-x"]) == 2
    assert "1-x" in capsys.readouterr().err
    other = write_synthetic_dtu(tmp_path / "c", **{**kwargs, "seed": 2})
    assert not torch.equal(other.extrinsics, first.extrinsics)


def test_errors(tmp_path):
    with pytest.raises(ValueError, match="train_size"):
        write_synthetic_dtu(tmp_path, train_size=(10, 20))
    with pytest.raises(ValueError, match="raw_size: expected even"):
        write_synthetic_dtu(tmp_path, train_size=(16, 20), raw_size=(41, 50))
    with pytest.raises(ValueError, match="at least twice the crop size"):
        write_synthetic_dtu(tmp_path, train_size=(16, 20), raw_size=(30, 50))
    with pytest.raises(ValueError, match="test_light"):
        write_synthetic_dtu(tmp_path, train_size=(16, 20), num_lights=2)
    with pytest.raises(ValueError, match="scans"):
        write_synthetic_dtu(tmp_path, train_size=(16, 20), scans=())
    with pytest.raises(ValueError, match="checker_share"):
        write_synthetic_dtu(tmp_path, train_size=(16, 20), checker_share=2.0)
