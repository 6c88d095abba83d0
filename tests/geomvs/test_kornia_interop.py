"""Kornia's own functions as independent references for geomvs's cameras and warps.

Conventions, and where they differ:

* Pixel centres are integers in both (pixel ``(u, v)`` is the ray through ``K^-1 [u, v, 1]``), and both sample
  with ``grid_sample(align_corners=True)``, zero padding: no conversion is needed for the pixels.
* Kornia's ``project_points`` / ``unproject_points`` / ``depth_to_3d_v2`` read ``fx, fy, cx, cy`` only and drop the
  skew ``K[0, 1]``, which geomvs honours: these comparisons use skew-free intrinsics (``PinholeCamera.project``,
  which multiplies the full 4x4, is compared with a skew).
* Kornia works in camera frames and geomvs in world frames with world-to-camera extrinsics: kornia's camera
  points go to the world through the inverse extrinsics before they are compared.
* Kornia's depth warps read every point, also those behind the source camera (mirrored); geomvs reads zero
  there. The scenes here keep every point in front of every camera, so nothing is masked.
* ``create_meshgrid(normalized_coordinates=False)`` is ``(x, y)`` on the last axis, ``(1, H, W, 2)``.
* ``warp_frame_depth`` calls the view that holds the depth ``dst`` and ``DepthWarper`` calls it ``src``;
  geomvs calls it the reference. Both kornia warps sample the image of the other view (geomvs's source).
"""

import pytest
import torch
from kornia.geometry import create_meshgrid
from kornia.geometry.camera import project_points, unproject_points
from kornia.geometry.conversions import convert_points_to_homogeneous
from kornia.geometry.depth import DepthWarper, depth_to_3d_v2, warp_frame_depth
from kornia.geometry.linalg import transform_points

from geomvs.cameras import (
    MultiViewCameras,
    _pixel_grid,
    depth_to_points,
    homogeneous_pixels,
    pixel_transform,
    project,
    unproject,
)
from geomvs.warping import warp_features, warp_source_views


def _tol(dtype):
    return {"atol": 1e-5, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-10}


def _depth_map(batch, height, width, dtype, rng):
    """A smooth positive depth map (2.5 to 4 units): in front of every rig camera."""
    return (2.5 + 1.5 * torch.rand(batch, height, width, generator=rng, dtype=torch.float64)).to(dtype)


# --------------------------------------------------------------------------------------- unprojection


@pytest.mark.parametrize("batch", [1, 3])
def test_depth_to_points_matches_depth_to_3d_v2(rig, dtype, rng, batch):
    cams = rig(batch=batch, height=6, width=7, dtype=dtype)
    depth = _depth_map(batch, 6, 7, dtype, rng)
    for view in range(cams.num_views):
        k, e = cams.intrinsics[:, view], cams.extrinsics[:, view]
        camera_points = depth_to_3d_v2(depth, k)  # (B, H, W, 3) in the camera frame
        expected = transform_points(torch.linalg.inv(e)[:, None], camera_points)
        torch.testing.assert_close(depth_to_points(depth, k, e), expected, **_tol(dtype))


@pytest.mark.parametrize("batch", [1, 2])
def test_unproject_and_project_match_kornia_points(rig, dtype, rng, batch):
    cams = rig(batch=batch, dtype=dtype)
    pixels = (torch.rand(batch, 9, 2, generator=rng, dtype=torch.float64) * torch.tensor([16.0, 12.0])).to(dtype)
    depth = _depth_map(batch, 1, 9, dtype, rng)[:, 0]
    for view in range(cams.num_views):
        k, e = cams.intrinsics[:, view], cams.extrinsics[:, view]
        camera_points = unproject_points(pixels, depth[..., None], k)
        world = transform_points(torch.linalg.inv(e), camera_points)
        torch.testing.assert_close(unproject(pixels, depth, k, e), world, **_tol(dtype))
        # and back: kornia's projection of the camera-frame points, geomvs's of the world points
        uv, z = project(world, k, e)
        torch.testing.assert_close(uv, project_points(camera_points, k), **_tol(dtype))
        torch.testing.assert_close(z, camera_points[..., 2], **_tol(dtype))


def test_project_with_skew_matches_pinhole_camera(rig, rng):
    cams = rig(batch=2, skew=0.7)
    points = torch.cat((torch.rand(2, 7, 2, generator=rng, dtype=torch.float64) - 0.5,
                        2.5 + torch.rand(2, 7, 1, generator=rng, dtype=torch.float64)), dim=-1)
    for view, pinhole in enumerate(cams.to_kornia()):
        uv, _ = project(points, cams.intrinsics[:, view], cams.extrinsics[:, view])
        torch.testing.assert_close(uv, pinhole.project(points), atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(unproject(uv, transform_points(cams.extrinsics[:, view], points)[..., 2],
                                             cams.intrinsics[:, view], cams.extrinsics[:, view]),
                                   points, atol=1e-10, rtol=1e-10)


# ------------------------------------------------------------------------------------------- warping


@pytest.mark.parametrize("batch", [1, 2])
def test_warp_at_the_true_depth_matches_warp_frame_depth(rig, dtype, rng, batch):
    """warp_frame_depth shares one K between the views: geomvs gets the same K twice and the relative pose."""
    cams = rig(batch=batch, views=3, height=10, width=12, dtype=dtype)
    image = torch.rand(batch, 3, 10, 12, generator=rng, dtype=torch.float64).to(dtype)
    depth = _depth_map(batch, 10, 12, dtype, rng)
    k = cams.intrinsics[:, 0]
    for view in (1, 2):
        src_from_ref = cams.src_from_ref()[:, view]
        expected = warp_frame_depth(image, depth[:, None], src_from_ref, k)
        eye = torch.eye(4, dtype=dtype).expand(batch, 4, 4)
        warped = warp_features(image, depth[:, None], pixel_transform(k, eye, k, src_from_ref))
        torch.testing.assert_close(warped.features[:, :, 0], expected, **_tol(dtype))
        assert warped.valid.any() and not warped.valid.all()  # some reads fall outside: zero in both


def test_warp_backward_matches_warp_frame_depth(rig, rng):
    cams = rig(batch=1, height=6, width=8)
    k, src_from_ref = cams.intrinsics[:, 0], cams.src_from_ref()[:, 2]
    transform = pixel_transform(k, torch.eye(4, dtype=torch.float64)[None], k, src_from_ref)
    image = torch.rand(1, 2, 6, 8, generator=rng, dtype=torch.float64)
    depth = _depth_map(1, 6, 8, torch.float64, rng)[:, None]
    weights = torch.randn(1, 2, 6, 8, generator=rng, dtype=torch.float64)
    grads = []
    for warp in (lambda i, d: warp_features(i, d, transform).features[:, :, 0],
                 lambda i, d: warp_frame_depth(i, d, src_from_ref, k)):
        inputs = [image.clone().requires_grad_(), depth.clone().requires_grad_()]
        (warp(*inputs) * weights).sum().backward()
        grads.append([x.grad for x in inputs])
    for ours, theirs in zip(*grads, strict=True):
        torch.testing.assert_close(ours, theirs, atol=1e-10, rtol=1e-10)


def test_warp_matches_kornia_depth_warper_on_fronto_parallel_planes(rig, dtype, rng):
    """DepthWarper sweeps fronto-parallel planes of its "src" (our reference), reading its "dst" (our source)."""
    cams = rig(batch=2, height=12, width=16, dtype=dtype)
    image = torch.rand(2, 3, 12, 16, generator=rng, dtype=torch.float64).to(dtype)
    planes = torch.tensor([2.5, 3.5, 5.0], dtype=dtype)
    depths = planes[None, :, None, None].expand(2, 3, 12, 16)
    pinholes = cams.to_kornia()
    for view in (1, 2):
        warped = warp_features(image, depths, cams.pixel_transforms()[:, view])
        warper = DepthWarper(pinholes[view], 12, 16)
        warper.compute_projection_matrix(pinholes[0])
        for d in range(3):
            torch.testing.assert_close(warped.features[:, :, d], warper(depths[:, d : d + 1], image), **_tol(dtype))


def test_warp_source_views_from_kornia_cameras_matches_depth_warper(rig, rng):
    """The multi-view warp, fed with kornia cameras, against one DepthWarper per source view."""
    pinholes = rig(batch=1, views=3, height=12, width=16).to_kornia()
    images = torch.rand(1, 2, 3, 12, 16, generator=rng, dtype=torch.float64)
    depths = torch.full((1, 2, 12, 16), 3.0, dtype=torch.float64)
    depths[:, 1] = 4.5
    warped = warp_source_views(images, depths, MultiViewCameras.from_kornia(pinholes))
    for source in range(2):
        warper = DepthWarper(pinholes[source + 1], 12, 16)
        warper.compute_projection_matrix(pinholes[0])
        for d in range(2):
            expected = warper(depths[:, d : d + 1], images[:, source])
            torch.testing.assert_close(warped.features[:, source, :, d], expected, atol=1e-10, rtol=1e-10)


# ---------------------------------------------------------------------------------------------- grids


@pytest.mark.parametrize("height,width", [(1, 1), (5, 7), (512, 640)])
def test_pixel_grids_are_kornias_create_meshgrid(dtype, height, width):
    """The pixel grids geomvs builds itself (faster, see their docstrings) hold kornia's values."""
    like = torch.zeros(1, dtype=dtype)
    grid = create_meshgrid(height, width, normalized_coordinates=False, dtype=dtype)[0]  # (H, W, 2) as (x, y)
    assert torch.equal(_pixel_grid(height, width, like), grid)
    rows = convert_points_to_homogeneous(grid.reshape(-1, 2)).T
    assert torch.equal(homogeneous_pixels(height, width, like), rows)
