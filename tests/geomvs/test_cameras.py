from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from kornia.geometry.camera import PinholeCamera
from torch.autograd import gradcheck
from torch.utils.data import default_collate

from geomvs.cameras import (
    STAGE_SCALES,
    MultiViewCameras,
    camera_centers,
    crop_intrinsics,
    depth_to_points,
    pixel_transform,
    project,
    projection_matrix,
    relative_transform,
    scale_intrinsics,
    unproject,
)
from geomvs.data import STAGES, MVSNetFolderDataset
from geomvs.io import write_cam_txt, write_pair_txt

REFERENCE = Path(__file__).resolve().parents[1] / "data" / "transmvsnet_reference"


def _points_in_front(batch, count, dtype, generator):
    """World points 2.5-5 units in front of the reference camera, roughly inside every rig view."""
    xy = (torch.rand(batch, count, 2, generator=generator, dtype=torch.float64) - 0.5) * 2.0
    z = 2.5 + 2.5 * torch.rand(batch, count, 1, generator=generator, dtype=torch.float64)
    return torch.cat((xy, z), dim=-1).to(dtype)


def _naive_project(point, intrinsics, extrinsics):
    cam = extrinsics[:3, :3] @ point + extrinsics[:3, 3]
    uvw = intrinsics @ cam
    return uvw[:2] / uvw[2], cam[2]


def _tol(dtype):
    return {"atol": 1e-4, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-10}


# ------------------------------------------------------------------------------------------------- project


@pytest.mark.parametrize("batch", [1, 2, 4])
def test_project_matches_naive_loop(rig, dtype, rng, batch):
    cams = rig(batch=batch, dtype=dtype, skew=0.7)
    points = _points_in_front(batch, 5, dtype, rng)
    for view in range(cams.num_views):
        pixels, depth = project(points, cams.intrinsics[:, view], cams.extrinsics[:, view])
        assert pixels.shape == (batch, 5, 2) and depth.shape == (batch, 5)
        for b in range(batch):
            for n in range(5):
                uv, z = _naive_project(points[b, n], cams.intrinsics[b, view], cams.extrinsics[b, view])
                torch.testing.assert_close(pixels[b, n], uv, **_tol(dtype))
                torch.testing.assert_close(depth[b, n], z, **_tol(dtype))


@pytest.mark.parametrize("skew", [0.0, 0.7])
def test_project_unproject_round_trip(rig, dtype, rng, skew):
    cams = rig(batch=2, dtype=dtype, skew=skew)
    points = _points_in_front(2, 20, dtype, rng)
    for view in range(cams.num_views):
        k, e = cams.intrinsics[:, view], cams.extrinsics[:, view]
        pixels, depth = project(points, k, e)
        torch.testing.assert_close(unproject(pixels, depth, k, e), points, **_tol(dtype))
        # And the other way: pixels at depths -> points -> the same pixels and depths.
        again, again_depth = project(unproject(pixels, depth, k, e), k, e)
        torch.testing.assert_close(again, pixels, **_tol(dtype))
        torch.testing.assert_close(again_depth, depth, **_tol(dtype))


def test_project_at_zero_depth_is_not_finite():
    pixels, depth = project(torch.tensor([[[1.0, 2.0, 0.0]]]), torch.eye(3)[None], torch.eye(4)[None])
    assert depth.item() == 0.0
    assert not torch.isfinite(pixels).any()


def test_pinhole_projects_like_project(rig, rng):
    cams = rig(batch=2, skew=0.7)
    points = _points_in_front(2, 7, torch.float64, rng)
    for view in range(cams.num_views):
        pinhole = cams.pinhole(view)
        expected, _ = project(points, cams.intrinsics[:, view], cams.extrinsics[:, view])
        torch.testing.assert_close(pinhole.project(points), expected, atol=1e-9, rtol=1e-9)
        assert int(pinhole.height[0]) == cams.height and int(pinhole.width[0]) == cams.width


def test_project_unproject_gradcheck(rig, rng):
    cams = rig(batch=1)
    points = _points_in_front(1, 3, torch.float64, rng).requires_grad_()
    extrinsics = cams.extrinsics[:, 2].clone().requires_grad_()
    intrinsics = cams.intrinsics[:, 2].clone().requires_grad_()
    assert gradcheck(lambda p, k, e: project(p, k, e)[0], (points, intrinsics, extrinsics))
    pixels = torch.rand(1, 3, 2, generator=rng, dtype=torch.float64).mul(10).requires_grad_()
    depth = torch.rand(1, 3, generator=rng, dtype=torch.float64).add(1).requires_grad_()
    assert gradcheck(unproject, (pixels, depth, intrinsics, extrinsics))


def test_project_rejects_bad_shapes():
    with pytest.raises(ValueError, match="points"):
        project(torch.zeros(1, 4, 2), torch.eye(3)[None], torch.eye(4)[None])
    with pytest.raises(ValueError, match="intrinsics.*B"):
        project(torch.zeros(1, 4, 3), torch.eye(3).expand(2, 3, 3), torch.eye(4)[None])
    with pytest.raises(ValueError, match="extrinsics"):
        project(torch.zeros(1, 4, 3), torch.eye(3)[None], torch.eye(3)[None])
    with pytest.raises(ValueError, match="depth"):
        unproject(torch.zeros(1, 4, 2), torch.zeros(1, 5), torch.eye(3)[None], torch.eye(4)[None])


# ------------------------------------------------------------------------------------ depth_to_points


@pytest.mark.parametrize("batch", [1, 3])
def test_depth_to_points_matches_naive_loop(rig, dtype, rng, batch):
    cams = rig(batch=batch, height=4, width=5, dtype=dtype, skew=0.4)
    depth = (1.0 + 3.0 * torch.rand(batch, 4, 5, generator=rng, dtype=torch.float64)).to(dtype)
    view = 2
    points = depth_to_points(depth, cams.intrinsics[:, view], cams.extrinsics[:, view])
    assert points.shape == (batch, 4, 5, 3)
    for b in range(batch):
        k_inv = torch.linalg.inv(cams.intrinsics[b, view].double())
        world_from_cam = torch.linalg.inv(cams.extrinsics[b, view].double())
        for v in range(4):
            for u in range(5):
                ray = k_inv @ torch.tensor([u, v, 1.0], dtype=torch.float64)
                cam_point = torch.cat((ray * depth[b, v, u].double(), torch.ones(1, dtype=torch.float64)))
                expected = (world_from_cam @ cam_point)[:3]
                torch.testing.assert_close(points[b, v, u].double(), expected, **_tol(dtype))


def test_depth_to_points_rejects_bad_shapes():
    with pytest.raises(ValueError, match="depth"):
        depth_to_points(torch.ones(1, 1, 4, 5), torch.eye(3)[None], torch.eye(4)[None])
    with pytest.raises(ValueError, match="intrinsics"):
        depth_to_points(torch.ones(2, 4, 5), torch.eye(3)[None], torch.eye(4).expand(2, 4, 4))


# ----------------------------------------------------------------------------- centres and transforms


def test_camera_centers_are_where_the_camera_is(rig, dtype):
    cams = rig(batch=2, views=4, dtype=dtype)
    centres = camera_centers(cams.extrinsics)
    assert centres.shape == (2, 4, 3)
    homogeneous = torch.cat((centres, torch.ones_like(centres[..., :1])), dim=-1)
    in_camera = (cams.extrinsics @ homogeneous[..., None])[..., 0]
    torch.testing.assert_close(in_camera[..., :3], torch.zeros_like(centres), **_tol(dtype))
    # The rig puts view 1 of batch element b at (0.5 (1 + 0.1 b), 0, 0).
    torch.testing.assert_close(centres[:, 1], torch.tensor([[0.5, 0, 0], [0.55, 0, 0]], dtype=dtype), **_tol(dtype))
    torch.testing.assert_close(cams.centers(), centres)


def test_relative_transform_maps_between_camera_frames(rig, rng):
    cams = rig(batch=2, views=3)
    points = _points_in_front(2, 6, torch.float64, rng)
    homogeneous = torch.cat((points, torch.ones_like(points[..., :1])), dim=-1)[..., None]
    src_from_ref = relative_transform(cams.extrinsics[:, 2], cams.extrinsics[:, 0])
    in_ref = cams.extrinsics[:, :1] @ homogeneous
    in_src = cams.extrinsics[:, 2:3] @ homogeneous
    torch.testing.assert_close(src_from_ref[:, None] @ in_ref, in_src)
    torch.testing.assert_close(cams.src_from_ref()[:, 2], src_from_ref)
    torch.testing.assert_close(cams.src_from_ref()[:, 0], torch.eye(4, dtype=torch.float64).expand(2, 4, 4))


def test_projection_matrix_maps_world_to_scaled_pixels(rig, rng):
    cams = rig(batch=2, skew=0.3)
    points = _points_in_front(2, 4, torch.float64, rng)
    proj = projection_matrix(cams.intrinsics[:, 1], cams.extrinsics[:, 1])
    homogeneous = torch.cat((points, torch.ones_like(points[..., :1])), dim=-1)
    mapped = (proj[:, None] @ homogeneous[..., None])[..., 0]
    pixels, depth = project(points, cams.intrinsics[:, 1], cams.extrinsics[:, 1])
    torch.testing.assert_close(mapped[..., :2] / mapped[..., 2:3], pixels)
    torch.testing.assert_close(mapped[..., 2], depth)
    torch.testing.assert_close(mapped[..., 3], torch.ones_like(depth))
    torch.testing.assert_close(cams.projection_matrices()[:, 1], proj)


@pytest.mark.parametrize("batch", [1, 3])
def test_pixel_transform_equals_unproject_then_project(rig, dtype, rng, batch):
    cams = rig(batch=batch, dtype=dtype, skew=0.5)
    count = 10
    pixels = (torch.rand(batch, count, 2, generator=rng, dtype=torch.float64) * 12).to(dtype)
    depth = (2.0 + 3.0 * torch.rand(batch, count, generator=rng, dtype=torch.float64)).to(dtype)
    transforms = cams.pixel_transforms()
    assert transforms.shape == (batch, cams.num_views, 4, 4)
    torch.testing.assert_close(transforms[:, 0], torch.eye(4, dtype=dtype).expand(batch, 4, 4), **_tol(dtype))
    ref_k, ref_e = cams.intrinsics[:, 0], cams.extrinsics[:, 0]
    for view in range(1, cams.num_views):
        transform = pixel_transform(ref_k, ref_e, cams.intrinsics[:, view], cams.extrinsics[:, view])
        torch.testing.assert_close(transforms[:, view], transform)
        scaled = torch.cat((pixels * depth[..., None], depth[..., None], torch.ones_like(depth[..., None])), dim=-1)
        mapped = (transform[:, None] @ scaled[..., None])[..., 0]
        expected, expected_depth = project(
            unproject(pixels, depth, ref_k, ref_e), cams.intrinsics[:, view], cams.extrinsics[:, view]
        )
        torch.testing.assert_close(mapped[..., :2] / mapped[..., 2:3], expected, **_tol(dtype))
        torch.testing.assert_close(mapped[..., 2], expected_depth, **_tol(dtype))
        torch.testing.assert_close(mapped[..., 3], torch.ones_like(depth), **_tol(dtype))


def test_pixel_transform_gradcheck(rig):
    cams = rig(batch=1)
    inputs = [
        cams.intrinsics[:, 0].clone().requires_grad_(),
        cams.extrinsics[:, 0].clone().requires_grad_(),
        cams.intrinsics[:, 2].clone().requires_grad_(),
        cams.extrinsics[:, 2].clone().requires_grad_(),
    ]
    assert gradcheck(pixel_transform, inputs)


def test_transforms_reject_bad_shapes(rig):
    cams = rig(batch=2)
    k, e = cams.intrinsics[:, 0], cams.extrinsics[:, 0]
    with pytest.raises(ValueError, match="src_extrinsics"):
        pixel_transform(k, e, k, e[:, :3])
    with pytest.raises(ValueError, match="leading.*ref_intrinsics.*src_extrinsics"):
        pixel_transform(k, e, k, e[:1])
    with pytest.raises(ValueError, match="leading"):
        projection_matrix(k[:1], e)
    with pytest.raises(ValueError, match="extrinsics"):
        camera_centers(torch.eye(3))
    with pytest.raises(ValueError, match="src_from_world"):
        relative_transform(e, k)


# ------------------------------------------------------------------------------- intrinsics on resize


@pytest.mark.parametrize("factor", [2, 4])
def test_corner_convention_is_strided_subsampling(rig, rng, factor):
    height, width = 16, 24
    cams = rig(batch=1, height=height, width=width, skew=0.3)
    k = cams.intrinsics[:, 1]
    small_k = scale_intrinsics(k, 1 / factor)
    # A 3D point's projection u in the full image is u / k in the subsampled one ...
    points = _points_in_front(1, 8, torch.float64, rng)
    full, _ = project(points, k, cams.extrinsics[:, 1])
    small, _ = project(points, small_k, cams.extrinsics[:, 1])
    torch.testing.assert_close(small, full / factor)
    # ... and the subsampled pixel (j, i) IS the full pixel (k j, k i): same ray, same image value.
    rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    image = (cols * 1000 + rows).double()
    subsampled = image[::factor, ::factor]
    for i in range(subsampled.shape[0]):
        for j in range(subsampled.shape[1]):
            assert subsampled[i, j] == (factor * j) * 1000 + factor * i
            small_ray = torch.linalg.inv(small_k[0]) @ torch.tensor([j, i, 1.0], dtype=torch.float64)
            full_ray = torch.linalg.inv(k[0]) @ torch.tensor([factor * j, factor * i, 1.0], dtype=torch.float64)
            torch.testing.assert_close(small_ray, full_ray)


def _bilinear_at(image, uv):
    """Sample ``image`` `(H, W)` at pixel coordinates ``uv`` `(N, 2)` (integer pixel centres)."""
    height, width = image.shape
    grid = torch.stack((uv[:, 0] / ((width - 1) / 2) - 1, uv[:, 1] / ((height - 1) / 2) - 1), dim=-1)
    return F.grid_sample(image[None, None], grid[None, None], align_corners=True)[0, 0, 0]


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_center_convention_is_bilinear_interpolate(rig, rng, scale):
    height, width = 16, 24
    cams = rig(batch=1, height=height, width=width)
    k, e = cams.intrinsics[:, 1], cams.extrinsics[:, 1]
    rows, cols = torch.meshgrid(
        torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
    )
    points = _points_in_front(1, 30, torch.float64, rng)
    full, _ = project(points, k, e)
    # Interpolation of a linear ramp is exact away from the border, where F.interpolate clamps.
    inside = ((full[0, :, 0] > 1) & (full[0, :, 0] < width - 2) & (full[0, :, 1] > 1) & (full[0, :, 1] < height - 2))
    assert inside.sum() >= 5
    centre_k = scale_intrinsics(k, scale, convention="center")
    corner_k = scale_intrinsics(k, scale, convention="corner")
    for axis, ramp in ((0, cols), (1, rows)):
        resized = F.interpolate(ramp[None, None], scale_factor=scale, mode="bilinear", align_corners=False)[0, 0]
        small, _ = project(points, centre_k, e)
        sampled = _bilinear_at(resized, small[0, inside])
        torch.testing.assert_close(sampled, full[0, inside, axis], atol=1e-9, rtol=0)
        # The "corner" intrinsics are off by half a pixel times (1 - scale) here: the check can fail.
        wrong, _ = project(points, corner_k, e)
        off = (_bilinear_at(resized, wrong[0, inside]) - full[0, inside, axis]).abs()
        assert bool((off > 0.1).all())


def test_crop_intrinsics_shifts_the_principal_point(rig, rng):
    cams = rig(batch=2, height=16, width=24)
    k, e = cams.intrinsics[:, 2], cams.extrinsics[:, 2]
    points = _points_in_front(2, 8, torch.float64, rng)
    full, _ = project(points, k, e)
    cropped, _ = project(points, crop_intrinsics(k, top=3, left=5), e)
    torch.testing.assert_close(cropped, full - torch.tensor([5.0, 3.0], dtype=torch.float64))
    view = cams.cropped(3, 5, 8, 10)
    assert (view.height, view.width) == (8, 10)
    torch.testing.assert_close(view.intrinsics[:, 2], crop_intrinsics(k, 3, 5))


def test_scale_intrinsics_rejects_bad_input():
    with pytest.raises(ValueError, match="convention"):
        scale_intrinsics(torch.eye(3), 0.5, convention="edges")
    with pytest.raises(ValueError, match="intrinsics"):
        scale_intrinsics(torch.eye(4), 0.5)
    with pytest.raises(ValueError, match="intrinsics"):
        crop_intrinsics(torch.eye(2), 1, 1)


def _official_stage_intrinsics(intrinsics, factor):
    """The official dataset code: rows 0 and 1 of K multiplied by ``factor``."""
    stage = intrinsics.clone()
    stage[..., :2, :] = intrinsics[..., :2, :] * factor
    return stage


def test_official_stage_intrinsics_are_scaled(rig):
    cams = rig(batch=2, views=3, height=128, width=160, dtype=torch.float32)
    stages = {0.25: (32, 40), 0.5: (64, 80), 1.0: (128, 160)}
    for scale, size in stages.items():
        stage = cams.scaled(scale)
        assert (stage.height, stage.width) == size
        assert torch.equal(stage.intrinsics, _official_stage_intrinsics(cams.intrinsics, scale))
        assert torch.equal(stage.extrinsics, cams.extrinsics)
    # Stage 2 is stage 1 with those rows times 2, stage 3 stage 1 times 4.
    stage1 = cams.scaled(0.25).intrinsics
    torch.testing.assert_close(cams.scaled(0.5).intrinsics, _official_stage_intrinsics(stage1, 2.0))
    torch.testing.assert_close(cams.scaled(1.0).intrinsics, _official_stage_intrinsics(stage1, 4.0))
    # A size not divisible by 4 keeps the official K / 4 (the size is rounded).
    odd = MultiViewCameras(cams.intrinsics, cams.extrinsics, 130, 162).scaled(0.25)
    assert (odd.height, odd.width) == (32, 40)
    assert torch.equal(odd.intrinsics, _official_stage_intrinsics(cams.intrinsics, 0.25))


def test_official_stage_projections_golden():
    inputs = np.load(REFERENCE / "model_inputs.npz")
    full = MultiViewCameras.from_proj_matrices(torch.from_numpy(inputs["proj_stage3"]), 128, 160)
    for stage, scale in (("proj_stage1", 0.25), ("proj_stage2", 0.5), ("proj_stage3", 1.0)):
        expected = torch.from_numpy(inputs[stage])
        torch.testing.assert_close(full.scaled(scale).proj_matrices(), expected, atol=1e-5, rtol=1e-6)


def test_resized_uses_per_axis_ratios(rig):
    cams = rig(batch=1, height=12, width=16)
    resized = cams.resized(6, 4)
    assert (resized.height, resized.width) == (6, 4)
    torch.testing.assert_close(resized.intrinsics, scale_intrinsics(cams.intrinsics, 0.25, 0.5))


# ------------------------------------------------------------------------------------ MultiViewCameras


@pytest.mark.parametrize("batch,views", [(1, 2), (2, 3), (3, 5)])
def test_proj_matrices_round_trip(rig, batch, views):
    cams = rig(batch=batch, views=views)
    proj = cams.proj_matrices()
    assert proj.shape == (batch, views, 2, 4, 4)
    assert torch.equal(proj[:, :, 0], cams.extrinsics)
    assert torch.equal(proj[:, :, 1, :3, :3], cams.intrinsics)
    others = proj[:, :, 1].clone()
    others[:, :, :3, :3] = 0
    assert not others.any()
    back = MultiViewCameras.from_proj_matrices(proj, cams.height, cams.width)
    assert torch.equal(back.intrinsics, cams.intrinsics) and torch.equal(back.extrinsics, cams.extrinsics)
    assert (back.batch_size, back.num_views) == (batch, views)


def test_from_proj_matrices_reads_the_official_layout():
    intrinsics = torch.tensor([[361.5, 0.0, 82.9], [0.0, 360.4, 66.4], [0.0, 0.0, 1.0]])
    extrinsics = torch.eye(4)
    extrinsics[:3, 3] = torch.tensor([-191.0, 3.3, 22.5])
    proj = torch.zeros(1, 1, 2, 4, 4)
    proj[0, 0, 0] = extrinsics
    proj[0, 0, 1, :3, :3] = intrinsics
    cams = MultiViewCameras.from_proj_matrices(proj, 128, 160)
    assert torch.equal(cams.intrinsics[0, 0], intrinsics) and torch.equal(cams.extrinsics[0, 0], extrinsics)


def test_select_and_to(rig):
    cams = rig(batch=2, views=3)
    picked = cams.select([2, 0])
    assert picked.num_views == 2
    assert torch.equal(picked.intrinsics[:, 0], cams.intrinsics[:, 2])
    assert torch.equal(picked.extrinsics[:, 1], cams.extrinsics[:, 0])
    single = cams.to(torch.float32)
    assert single.intrinsics.dtype == torch.float32 and single.extrinsics.dtype == torch.float32
    assert (single.height, single.width) == (cams.height, cams.width)


def test_multiview_cameras_reject_bad_input(rig):
    cams = rig(batch=2, views=3)
    k, e = cams.intrinsics, cams.extrinsics
    bad = k.clone()
    bad[1, 2, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="intrinsics.*finite"):
        MultiViewCameras(bad, e, 12, 16)
    bad = e.clone()
    bad[0, 1, 0, 3] = float("inf")
    with pytest.raises(ValueError, match="extrinsics.*finite"):
        MultiViewCameras(k, bad, 12, 16)
    with pytest.raises(ValueError, match="intrinsics"):
        MultiViewCameras(k[..., :2, :], e, 12, 16)
    with pytest.raises(ValueError, match="extrinsics: dimension B is 1 but intrinsics has B=2"):
        MultiViewCameras(k, e[:1], 12, 16)
    with pytest.raises(ValueError, match="extrinsics: dimension V is 2 but intrinsics has V=3"):
        MultiViewCameras(k, e[:, :2], 12, 16)
    with pytest.raises(ValueError, match="height, width"):
        MultiViewCameras(k, e, 0, 16)
    with pytest.raises(ValueError, match="proj_matrices"):
        MultiViewCameras.from_proj_matrices(torch.zeros(2, 3, 4, 4), 12, 16)


# ------------------------------------------------------------------------------------------ from_sample


def _write_mvsnet_folder(path, views=3, height=40, width=70):
    """A tiny MVSNet scene folder (images, cams, pair.txt) with per-view K and poses; returns the full-size K."""
    intrinsics = []
    for folder in ("cams", "images"):
        (path / folder).mkdir(parents=True)
    for view in range(views):
        k = np.array([[50.0 + view, 0.0, width / 2], [0.0, 52.0, height / 2 - view], [0.0, 0.0, 1.0]])
        extrinsic = np.eye(4)
        extrinsic[:3, 3] = [3.0 * view, -1.0, 0.5 * view]
        write_cam_txt(path / "cams" / f"{view:08d}_cam.txt", extrinsic, k, [1.0, 0.05])
        pixels = np.random.default_rng(view).integers(0, 256, (height, width, 3), dtype=np.uint8)
        iio.imwrite(path / "images" / f"{view:08d}.png", pixels)
        intrinsics.append(k)
    pairs = [(v, [u for u in range(views) if u != v], [1.0] * (views - 1)) for v in range(views)]
    write_pair_txt(path / "pair.txt", pairs)
    return np.stack(intrinsics)


def test_from_sample_reads_a_loader_batch(tmp_path):
    intrinsics = _write_mvsnet_folder(tmp_path / "scene")
    data = MVSNetFolderDataset(tmp_path / "scene", nviews=3, ndepths=8)
    batch = default_collate([data[0], data[2]])
    assert batch["imgs"].shape == (2, 3, 3, 32, 64)  # 40x70 floored to multiples of 32
    for stage, scale in STAGE_SCALES.items():
        cams = MultiViewCameras.from_sample(batch, stage)
        assert (cams.batch_size, cams.num_views, cams.height, cams.width) == (2, 3, 32 * scale, 64 * scale)
        expected = MultiViewCameras.from_proj_matrices(batch["proj_matrices"][stage], cams.height, cams.width)
        assert torch.equal(cams.intrinsics, expected.intrinsics) and torch.equal(cams.extrinsics, expected.extrinsics)
        # Independently of the loader's layout: the K written to the files, resized to 32x64, then scaled.
        views = batch["view_ids"][1].tolist()
        k = torch.from_numpy(intrinsics[views]) * torch.tensor([64 / 70, 32 / 40, 1.0], dtype=torch.float64)[:, None]
        k[:, :2] *= scale
        torch.testing.assert_close(cams.intrinsics[1].double(), k, rtol=1e-6, atol=1e-5)
    assert STAGE_SCALES.keys() == set(STAGES)


@pytest.mark.parametrize("height,width", [(26, 38), (30, 42)])
def test_from_sample_rounds_sizes_as_scaled(rig, height, width):
    cams = rig(batch=2, views=4, height=height, width=width)
    proj = {stage: cams.scaled(scale).proj_matrices() for stage, scale in STAGE_SCALES.items()}
    sample = {"imgs": torch.zeros(2, 4, 3, height, width), "proj_matrices": proj}
    for stage, scale in STAGE_SCALES.items():
        read, scaled = MultiViewCameras.from_sample(sample, stage), cams.scaled(scale)
        assert (read.height, read.width) == (scaled.height, scaled.width)
        assert torch.equal(read.intrinsics, scaled.intrinsics)
    assert MultiViewCameras.from_sample(sample).height == height  # stage3 by default


def test_from_sample_rejects_bad_input(rig):
    cams = rig(batch=2, views=3)
    sample = {"imgs": torch.zeros(2, 3, 3, 12, 16), "proj_matrices": {"stage3": cams.proj_matrices()}}
    with pytest.raises(ValueError, match="stage: expected one of 'stage1', 'stage2', 'stage3', got 'stage4'"):
        MultiViewCameras.from_sample(sample, "stage4")
    with pytest.raises(ValueError, match="expected the key 'stage1'"):
        MultiViewCameras.from_sample(sample, "stage1")
    with pytest.raises(ValueError, match="expected the key 'imgs'"):
        MultiViewCameras.from_sample({"proj_matrices": sample["proj_matrices"]})
    with pytest.raises(ValueError, match="expected the key 'proj_matrices'"):
        MultiViewCameras.from_sample({"imgs": sample["imgs"]})
    with pytest.raises(ValueError, match=r"sample\['imgs'\]"):
        MultiViewCameras.from_sample({**sample, "imgs": sample["imgs"][0]})  # not batched
    with pytest.raises(ValueError, match=r"sample\['proj_matrices'\]\['stage3'\]: dimension V is 2"):
        MultiViewCameras.from_sample({**sample, "proj_matrices": {"stage3": cams.proj_matrices()[:, :2]}})


# ------------------------------------------------------------------------------------------------ kornia


@pytest.mark.parametrize("batch,views", [(1, 2), (2, 3), (3, 5)])
def test_kornia_round_trip(rig, batch, views):
    cams = rig(batch=batch, views=views, skew=0.3)
    pinholes = cams.to_kornia()
    assert len(pinholes) == views and all(isinstance(p, PinholeCamera) for p in pinholes)
    for view, pinhole in enumerate(pinholes):
        assert pinhole.batch_size == batch
        assert torch.equal(pinhole.intrinsics[:, :3, :3], cams.intrinsics[:, view])
        assert torch.equal(pinhole.extrinsics, cams.extrinsics[:, view])
        assert torch.equal(pinhole.intrinsics, cams.pinhole(view).intrinsics)
    back = MultiViewCameras.from_kornia(pinholes)
    assert torch.equal(back.intrinsics, cams.intrinsics) and torch.equal(back.extrinsics, cams.extrinsics)
    assert (back.height, back.width) == (cams.height, cams.width)


def test_from_kornia_cameras_of_kornia(rig):
    """Cameras filled in Kornia's own 4x4 layout (not through to_kornia) give the same transforms."""
    cams = rig(batch=2, views=3)
    pinholes = []
    size = torch.ones(2, dtype=torch.float64)
    for view in range(3):
        intrinsics = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
        pinhole = PinholeCamera(intrinsics, cams.extrinsics[:, view].clone(), 12 * size, 16 * size)
        k = cams.intrinsics[:, view]
        pinhole.intrinsics[:, 0, 0], pinhole.intrinsics[:, 1, 1] = k[:, 0, 0], k[:, 1, 1]
        pinhole.intrinsics[:, 0, 2], pinhole.intrinsics[:, 1, 2] = k[:, 0, 2], k[:, 1, 2]
        pinholes.append(pinhole)
    back = MultiViewCameras.from_kornia(pinholes)
    assert torch.equal(back.pixel_transforms(), cams.pixel_transforms())


def test_from_kornia_is_differentiable(rig):
    cams = rig(batch=1, views=2)
    intrinsics = cams.intrinsics.clone().requires_grad_()
    extrinsics = cams.extrinsics.clone().requires_grad_()

    def transforms(k, e):
        pinholes = MultiViewCameras(k, e, cams.height, cams.width).to_kornia()
        return MultiViewCameras.from_kornia(pinholes).pixel_transforms()

    assert gradcheck(transforms, (intrinsics, extrinsics))


def test_from_kornia_rejects_bad_input(rig):
    pinholes = rig(batch=2, views=3).to_kornia()
    with pytest.raises(ValueError, match="non-empty sequence of PinholeCamera"):
        MultiViewCameras.from_kornia([])
    with pytest.raises(ValueError, match="non-empty sequence of PinholeCamera"):
        MultiViewCameras.from_kornia([pinholes[0], torch.eye(4)])
    other_batch = rig(batch=1, views=3).to_kornia()
    with pytest.raises(ValueError, match="one batch for every view"):
        MultiViewCameras.from_kornia([pinholes[0], other_batch[1]])
    other_size = rig(batch=2, views=3, height=10).to_kornia()
    with pytest.raises(ValueError, match=r"one image size .* \[\[10.0, 16.0\], \[12.0, 16.0\]\]"):
        MultiViewCameras.from_kornia([pinholes[0], other_size[1]])
    padded = pinholes[1].clone()
    padded.intrinsics[:, 3, 2] = 1.0
    with pytest.raises(ValueError, match="K in the top-left and the identity elsewhere"):
        MultiViewCameras.from_kornia([pinholes[0], padded])


# ------------------------------------------------------------------------------------- mixed precision


def test_camera_products_under_autocast_are_the_float32_ones(dtu_cameras, autocast):
    device, dtype = autocast
    cams = dtu_cameras(device=device)
    with torch.autocast(device, dtype=dtype):
        transforms = cams.pixel_transforms()
        projections = cams.projection_matrices()
        relative = cams.src_from_ref()
    assert transforms.dtype == projections.dtype == relative.dtype == torch.float32
    assert torch.equal(transforms, cams.pixel_transforms())
    assert torch.equal(projections, cams.projection_matrices())
    assert torch.equal(relative, cams.src_from_ref())


def test_reduced_precision_cameras_are_upcast(dtu_cameras):
    cams = dtu_cameras()
    half_k, half_e = cams.intrinsics.bfloat16(), cams.extrinsics.bfloat16()
    out = pixel_transform(half_k[:, 0], half_e[:, 0], half_k[:, 1], half_e[:, 1])
    assert out.dtype == torch.float32
    upcast = pixel_transform(half_k[:, 0].float(), half_e[:, 0].float(), half_k[:, 1].float(), half_e[:, 1].float())
    assert torch.equal(out, upcast)


def test_project_unproject_under_autocast(dtu_cameras, autocast):
    device, dtype = autocast
    cams = dtu_cameras(device=device)
    k, e = cams.intrinsics[:, 1], cams.extrinsics[:, 1]
    pixels = torch.tensor([[[600.5, 480.25], [3.0, 500.0]]], device=device)
    depth = torch.tensor([[612.3, 701.9]], device=device)
    with torch.autocast(device, dtype=dtype):
        points = unproject(pixels, depth, k, e)
        back, z = project(points, k, e)
    assert points.dtype == back.dtype == torch.float32
    assert torch.equal(points, unproject(pixels, depth, k, e))
    torch.testing.assert_close(back, pixels, rtol=0, atol=1e-3)
    torch.testing.assert_close(z, depth, rtol=1e-6, atol=0)


def _random_extrinsics(batch, dtype=torch.float64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(*batch, 3, 3, generator=gen, dtype=dtype))
    ext = torch.eye(4, dtype=dtype).repeat(*batch, 1, 1)
    ext[..., :3, :3] = q
    ext[..., :3, 3] = torch.randn(*batch, 3, generator=gen, dtype=dtype) * 5
    return ext


@pytest.mark.parametrize("batch", [(1,), (4,), (2, 3), ()])
def test_camera_centers_batched_and_3x4(batch):
    ext = _random_extrinsics(batch)
    centres = camera_centers(ext)
    assert isinstance(centres, torch.Tensor) and centres.shape == (*batch, 3) and centres.dtype == torch.float64
    homog = torch.cat([centres, torch.ones(*batch, 1, dtype=ext.dtype)], dim=-1)
    mapped = (ext @ homog[..., None])[..., 0]
    torch.testing.assert_close(mapped[..., :3], torch.zeros_like(centres), atol=1e-12, rtol=0)
    torch.testing.assert_close(camera_centers(ext[..., :3, :]), centres)


def test_camera_centers_closed_form():
    ext = _random_extrinsics((5,), seed=1)
    centres = camera_centers(ext)
    for v in range(5):
        torch.testing.assert_close(centres[v], -ext[v, :3, :3].T @ ext[v, :3, 3], rtol=1e-12, atol=1e-12)
    assert camera_centers(torch.eye(4, dtype=torch.float64)).tolist() == [0.0, 0.0, 0.0]
    f32 = camera_centers(torch.eye(4, dtype=torch.float32))
    assert f32.dtype == torch.float32


def test_camera_centers_gradcheck():
    ext = _random_extrinsics((2,), seed=2).requires_grad_(True)
    assert torch.autograd.gradcheck(camera_centers, (ext,))


@pytest.mark.parametrize("shape", [(3,), (3, 3), (2, 4, 3), (4, 5)])
def test_camera_centers_reject(shape):
    with pytest.raises(ValueError, match=r"extrinsics: expected shape \(\.\.\., 4, 4\)"):
        camera_centers(torch.zeros(shape))
