from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.autograd import gradcheck

from geomvs.cameras import (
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
    assert torch.equal(out, pixel_transform(half_k[:, 0].float(), half_e[:, 0].float(), half_k[:, 1].float(), half_e[:, 1].float()))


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
