import math

import pytest
import torch
import torch.nn.functional as F
from torch.autograd import gradcheck

from geomvs.cameras import MultiViewCameras, pixel_transform
from geomvs.hypotheses import uniform_hypotheses
from geomvs.warping import (
    WarpChunk,
    Warped,
    sampling_grid,
    warp_chunks,
    warp_features,
    warp_source_views,
    warp_views,
)


def _naive(features, depths, transform, min_depth=1e-6):
    """Per-pixel reference: project each pixel by hand, bilinear with zero padding; differentiable."""
    batch, channels = features.shape[:2]
    num_depths, height, width = depths.shape[1:]
    rows = []
    valid = torch.zeros(batch, num_depths, height, width, dtype=torch.bool)
    for b in range(batch):
        for d in range(num_depths):
            for v in range(height):
                for u in range(width):
                    value, ok = _naive_pixel(features[b], depths[b, d, v, u], transform[b], u, v, min_depth)
                    rows.append(value)
                    valid[b, d, v, u] = ok
    out = torch.stack(rows).reshape(batch, num_depths, height, width, channels).permute(0, 4, 1, 2, 3)
    return out, valid


def _naive_pixel(features, depth, transform, u, v, min_depth):
    channels, src_height, src_width = features.shape
    point = transform @ torch.stack((u * depth, v * depth, depth, torch.ones_like(depth)))
    z = point[2]
    value = torch.zeros(channels, dtype=features.dtype)
    if z < min_depth:
        return value, False
    x, y = point[0] / z, point[1] / z
    x0, y0 = math.floor(float(x.detach())), math.floor(float(y.detach()))
    wx, wy = x - x0, y - y0
    corners = ((0, 0, (1 - wx) * (1 - wy)), (1, 0, wx * (1 - wy)), (0, 1, (1 - wx) * wy), (1, 1, wx * wy))
    for dx, dy, weight in corners:
        xi, yi = x0 + dx, y0 + dy
        if 0 <= xi < src_width and 0 <= yi < src_height:
            value = value + weight * features[:, yi, xi]
    inside = bool(0 <= x <= src_width - 1) and bool(0 <= y <= src_height - 1)
    return value, inside


def _random_case(rig, rng, batch=2, num_depths=3, height=4, width=5, src_size=(6, 7), channels=3, low=-1.0, high=4.0):
    """Random features and hypotheses through the rotated rig view: some points behind, some outside."""
    cams = rig(batch=batch, height=height, width=width)
    transform = cams.pixel_transforms()[:, 2]
    features = torch.randn(batch, channels, *src_size, generator=rng, dtype=torch.float64)
    depths = low + (high - low) * torch.rand(batch, num_depths, height, width, generator=rng, dtype=torch.float64)
    return features, depths, transform


# ------------------------------------------------------------------------------------- plane (closed form)


def _texture(x, y):
    return torch.stack((torch.sin(3 * x + 1) * torch.cos(2.5 * y), 0.5 * torch.sin(5 * y + 2 * x), torch.cos(x - y)))


@pytest.mark.parametrize("batch", [1, 2])
def test_plane_at_true_depth_reproduces_reference(dtype, batch):
    height, width, focal, baseline = 48, 64, 60.0, 0.4
    cx, cy = (width - 1) / 2, (height - 1) / 2
    intrinsics = torch.tensor([[focal, 0, cx], [0, focal, cy], [0, 0, 1]], dtype=torch.float64)
    src_from_world = torch.eye(4, dtype=torch.float64)
    src_from_world[0, 3] = -baseline  # camera centre at (baseline, 0, 0): a sideways baseline
    plane_depths = [4.0, 3.0][:batch]
    rows, cols = torch.meshgrid(
        torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
    )
    ref_images, src_images = [], []
    for d0 in plane_depths:
        x, y = (cols - cx) * d0 / focal, (rows - cy) * d0 / focal
        ref_images.append(_texture(x, y))
        # The source pixel (u', v') sees the plane point ((u' - cx) d0 / f + baseline, (v' - cy) d0 / f).
        src_images.append(_texture(x + baseline, y))
    ref, src = torch.stack(ref_images).to(dtype), torch.stack(src_images).to(dtype)
    k = intrinsics.expand(batch, 3, 3).to(dtype)
    transform = pixel_transform(k, torch.eye(4, dtype=dtype).expand(batch, 4, 4), k,
                                src_from_world.expand(batch, 4, 4).to(dtype))
    truth = torch.tensor(plane_depths, dtype=dtype)[:, None, None, None]
    factors = torch.tensor([1.0, 0.7, 1.5], dtype=dtype)[None, :, None, None]
    depths = (truth * factors).expand(batch, 3, height, width)
    warped = warp_features(src, depths, transform)
    common = warped.valid.all(dim=1, keepdim=True).expand_as(warped.valid)[:, None].expand_as(warped.features)
    errors = (warped.features - ref[:, :, None]).abs()
    mean_error = [float(errors[:, :, d][common[:, :, d]].mean()) for d in range(3)]
    assert float(errors[:, :, 0][common[:, :, 0]].max()) < 0.03
    assert mean_error[1] > 10 * mean_error[0] and mean_error[2] > 10 * mean_error[0]
    # The source sits to the right: a disparity of f b / d0 = 6 pixels (d0 = 4) or 8 (d0 = 3) leaves that many
    # columns on the left without a source, and every other pixel sees the plane.
    assert not bool(warped.valid[:, 0, :, :6].any()) and bool(warped.valid[:, 0, :, 8:].all())


# ------------------------------------------------------------------------------------------ naive loop


def test_matches_naive_loop_with_points_behind_and_outside(rig, rng):
    features, depths, transform = _random_case(rig, rng)
    warped = warp_features(features, depths, transform)
    expected, expected_valid = _naive(features, depths, transform)
    torch.testing.assert_close(warped.features, expected, atol=1e-9, rtol=1e-9)
    assert torch.equal(warped.valid, expected_valid)
    rows, cols = torch.meshgrid(torch.arange(4.0), torch.arange(5.0), indexing="ij")
    rays = torch.stack((cols, rows, torch.ones_like(cols)), dim=-1).double()  # (H, W, 3)
    z = torch.einsum("bk,hwk->bhw", transform[:, 2, :3], rays)[:, None] * depths + transform[:, 2, 3, None, None, None]
    behind = z < 1e-6
    assert behind.any() and (~behind & ~warped.valid).any() and warped.valid.any()
    assert not warped.valid[behind].any()
    assert not warped.features.permute(0, 2, 3, 4, 1)[behind].any()


def test_backward_matches_naive_loop(rig, rng):
    features, depths, transform = _random_case(rig, rng, batch=1, num_depths=2, low=0.5, high=4.0)
    weights = torch.randn(1, 3, 2, 4, 5, generator=rng, dtype=torch.float64)
    grads = []
    for fn in (lambda f, d, t: warp_features(f, d, t).features, lambda f, d, t: _naive(f, d, t)[0]):
        inputs = [x.clone().requires_grad_() for x in (features, depths, transform)]
        (fn(*inputs) * weights).sum().backward()
        grads.append([x.grad for x in inputs])
    for ours, theirs in zip(*grads, strict=True):
        torch.testing.assert_close(ours, theirs, atol=1e-8, rtol=1e-8)


# ---------------------------------------------------------------------------------------- properties


def test_identity_transform_returns_the_input(rng, dtype):
    features = torch.randn(2, 4, 6, 8, generator=rng, dtype=torch.float64).to(dtype)
    depths = torch.rand(2, 3, 6, 8, generator=rng, dtype=torch.float64).add(0.5).to(dtype)
    warped = warp_features(features, depths, torch.eye(4, dtype=dtype).expand(2, 4, 4))
    assert isinstance(warped, Warped)
    assert warped.valid.all()
    torch.testing.assert_close(warped.features, features[:, :, None].expand(-1, -1, 3, -1, -1))


def test_valid_mask_semantics(rng):
    features = torch.rand(1, 2, 6, 8, generator=rng, dtype=torch.float64) + 1.0
    depths = torch.full((1, 1, 6, 8), 2.0, dtype=torch.float64)
    outside = torch.eye(4, dtype=torch.float64)[None].clone()
    outside[0, 0, 3] = 100.0  # 50 pixels to the right at depth 2
    warped = warp_features(features, depths, outside)
    assert not warped.valid.any() and not warped.features.any()
    behind = torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=torch.float64))[None]
    warped = warp_features(features, depths, behind)
    assert not warped.valid.any() and not warped.features.any()
    # Half a pixel to the right: the last column reads half zero padding and is invalid, the rest valid.
    half = torch.eye(4, dtype=torch.float64)[None].clone()
    half[0, 0, 3] = 1.0
    warped = warp_features(features, depths, half)
    assert warped.valid[..., :-1].all() and not warped.valid[..., -1].any()
    torch.testing.assert_close(warped.features[0, :, 0, :, -1], 0.5 * features[0, :, :, -1])


def test_exact_zero_source_depth_reads_zero_with_finite_gradient(rng):
    features = torch.rand(1, 2, 4, 5, generator=rng, dtype=torch.float64).requires_grad_()
    depths = torch.rand(1, 3, 4, 5, generator=rng, dtype=torch.float64).add(1.0)
    depths[0, 1] = 0.0
    depths.requires_grad_()
    transform = torch.eye(4, dtype=torch.float64)[None].clone().requires_grad_()
    warped = warp_features(features, depths, transform)
    assert not warped.valid[0, 1].any() and not warped.features[0, :, 1].any()
    warped.features.sum().backward()
    for tensor in (features, depths, transform):
        assert torch.isfinite(tensor.grad).all()
    assert not depths.grad[0, 1].any()


@pytest.mark.parametrize("chunk", [1, 2, 5, 7, 100])
def test_chunked_equals_unchunked(rig, rng, chunk):
    features, depths, transform = _random_case(rig, rng, num_depths=7, channels=8)
    whole = warp_features(features, depths, transform)
    chunked = warp_features(features, depths, transform, depth_chunk=chunk)
    assert torch.equal(whole.features, chunked.features) and torch.equal(whole.valid, chunked.valid)


@pytest.mark.parametrize("batch,num_depths", [(1, 1), (2, 3), (3, 8)])
def test_cardinality(rig, rng, batch, num_depths):
    features, depths, transform = _random_case(
        rig, rng, batch=batch, num_depths=num_depths, height=5, width=6, src_size=(9, 11), channels=2
    )
    warped = warp_features(features, depths, transform)
    assert warped.features.shape == (batch, 2, num_depths, 5, 6)
    assert warped.valid.shape == (batch, num_depths, 5, 6) and warped.valid.dtype == torch.bool
    # The output dtype is the features' (a float32 feature map with float64 hypotheses stays float32).
    single = warp_features(features.float(), depths, transform)
    assert single.features.dtype == torch.float32
    torch.testing.assert_close(single.features, warped.features.float(), atol=1e-5, rtol=1e-5)


def test_sampling_grid_matches_warp(rig, rng):
    features, depths, transform = _random_case(rig, rng, num_depths=4)
    grid, valid = sampling_grid(depths, transform, 6, 7)
    assert grid.shape == (2, 4 * 4, 5, 2) and valid.shape == (2, 4, 4, 5)
    assert torch.equal(valid, warp_features(features, depths, transform).valid)
    # Normalised coordinates: x = -1 at column 0 and +1 at column W - 1 of the source.
    identity = torch.eye(4, dtype=torch.float64)[None]
    grid, valid = sampling_grid(torch.ones(1, 1, 6, 7, dtype=torch.float64), identity, 6, 7)
    assert grid[0, 0, 0].tolist() == [-1.0, -1.0] and grid[0, -1, -1].tolist() == [1.0, 1.0] and valid.all()


# ---------------------------------------------------------------------------------------------- gradcheck


def test_gradcheck_features_depths_transform(rig, rng):
    features, depths, transform = _random_case(
        rig, rng, batch=1, num_depths=2, height=3, width=4, src_size=(4, 5), channels=2, low=1.5, high=4.0
    )
    inputs = tuple(x.clone().requires_grad_() for x in (features, depths, transform))
    assert gradcheck(lambda f, d, t: warp_features(f, d, t).features, inputs)
    assert gradcheck(lambda f, d, t: warp_features(f, d, t, depth_chunk=1).features, inputs)


def test_gradcheck_through_pixel_transform_wrt_extrinsics(rig, rng):
    cams = rig(batch=1, height=3, width=4)
    features = torch.randn(1, 2, 3, 4, generator=rng, dtype=torch.float64)
    depths = 2.0 + 2.0 * torch.rand(1, 2, 3, 4, generator=rng, dtype=torch.float64)
    ref_k, ref_e, src_k = cams.intrinsics[:, 0], cams.extrinsics[:, 0], cams.intrinsics[:, 2]
    src_e = cams.extrinsics[:, 2].clone().requires_grad_()
    ref_e_grad = ref_e.clone().requires_grad_()

    def warp(ref_extrinsics, src_extrinsics):
        return warp_features(features, depths, pixel_transform(ref_k, ref_extrinsics, src_k, src_extrinsics)).features

    assert gradcheck(warp, (ref_e_grad, src_e))


# ----------------------------------------------------------------------------------------------- errors


def test_rejects_bad_input():
    features, depths, transform = torch.rand(2, 3, 4, 5), torch.ones(2, 2, 4, 5), torch.eye(4).expand(2, 4, 4)
    with pytest.raises(ValueError, match="depths"):
        warp_features(features, depths[:, 0], transform)
    with pytest.raises(ValueError, match="depths: dimension B is 1 but src_features has B=2"):
        warp_features(features, depths[:1], transform)
    with pytest.raises(ValueError, match="src_pix_from_ref_pix"):
        warp_features(features, depths, transform[:, :3])
    with pytest.raises(ValueError, match="src_pix_from_ref_pix: dimension B"):
        warp_features(features, depths, transform[:1])
    with pytest.raises(ValueError, match="src_features"):
        warp_features(features[0], depths, transform)
    with pytest.raises(ValueError, match="depth_chunk"):
        warp_features(features, depths, transform, depth_chunk=0)
    with pytest.raises(ValueError, match="depths"):
        sampling_grid(depths[0], transform, 4, 5)


def test_official_layout_cameras_warp_like_pixel_transform(rig, rng):
    cams = rig(batch=1, views=2, height=6, width=8)
    back = MultiViewCameras.from_proj_matrices(cams.proj_matrices(), 6, 8)
    features = torch.rand(1, 2, 6, 8, generator=rng, dtype=torch.float64)
    depths = torch.full((1, 2, 6, 8), 3.0, dtype=torch.float64)
    assert torch.equal(
        warp_features(features, depths, back.pixel_transforms()[:, 1]).features,
        warp_features(features, depths, cams.pixel_transforms()[:, 1]).features,
    )


# ------------------------------------------------------------------------------------- mixed precision


def _grid_pixels(grid, height, width):
    """align_corners=True grid coordinates back to source pixels."""
    scale = torch.tensor([(width - 1) / 2, (height - 1) / 2], dtype=grid.dtype, device=grid.device)
    return (grid + 1) * scale


def test_sampling_grid_under_autocast_is_the_float32_one(dtu_cameras, autocast):
    # 512x640 coordinates: bfloat16 holds them to 2-4 px, float16 to 0.25-0.5 px
    device, dtype = autocast
    cams = dtu_cameras(device=device)
    hyp = uniform_hypotheses(
        torch.tensor([450.0], device=device), torch.tensor([750.0], device=device), 4, height=512, width=640
    )
    with torch.autocast(device, dtype=dtype):
        grid, valid = sampling_grid(hyp, cams.pixel_transforms()[:, 1], 512, 640)
    assert grid.dtype == torch.float32
    grid32, valid32 = sampling_grid(hyp, cams.pixel_transforms()[:, 1], 512, 640)
    assert valid32.float().mean() > 0.5
    error = (_grid_pixels(grid, 512, 640) - _grid_pixels(grid32, 512, 640)).norm(dim=-1)
    assert error.max() <= 1e-3
    assert torch.equal(valid, valid32)


def test_identity_warp_under_autocast_reads_every_pixel(autocast):
    device, dtype = autocast
    features = torch.randn(1, 8, 512, 640, device=device).to(dtype)
    depths = torch.full((1, 2, 512, 640), 700.0, device=device)
    with torch.autocast(device, dtype=dtype):
        warped = warp_features(features, depths, torch.eye(4, device=device)[None])
    assert warped.features.dtype == dtype
    assert bool(warped.valid.all())
    # float32 normalised coordinates put pixel centres within ~1e-5 px of themselves; the reads then
    # differ from the pixels by at most one rounding of the feature dtype
    expected = features[:, :, None].expand(-1, -1, 2, -1, -1).float()
    spacing = torch.finfo(dtype).eps * expected.abs().clamp_min(1)
    assert bool(((warped.features.float() - expected).abs() <= spacing).all())


@pytest.mark.parametrize("chunk", [None, 3])
def test_reduced_precision_features_are_sampled_in_float32(dtu_cameras, autocast, chunk):
    device, dtype = autocast
    cams = dtu_cameras(device=device)
    gen = torch.Generator(device=device).manual_seed(0)
    features = torch.randn(1, 8, 512, 640, generator=gen, device=device).to(dtype)
    hyp = 500.0 + 200.0 * torch.rand(1, 5, 512, 640, generator=gen, device=device)
    transform = cams.pixel_transforms()[:, 2]
    with torch.autocast(device, dtype=dtype):
        warped = warp_features(features, hyp, transform, depth_chunk=chunk)
    reference = warp_features(features.float(), hyp, transform)
    assert warped.features.dtype == dtype
    assert torch.equal(warped.features, reference.features.to(dtype))
    assert torch.equal(warped.valid, reference.valid)


# ------------------------------------------------------------------------------------- chunked warp


@pytest.mark.parametrize("chunk", [None, 1, 2, 3])
def test_warp_chunks_concatenate_to_the_warp(rig, rng, dtype, chunk):
    features, depths, transform = _random_case(rig, rng, num_depths=3)
    features, depths, transform = features.to(dtype), depths.to(dtype), transform.to(dtype)
    whole = warp_features(features, depths, transform)
    chunks = list(warp_chunks(features, depths, transform, depth_chunk=chunk))
    assert all(isinstance(c, WarpChunk) for c in chunks)
    assert [c.start for c in chunks] == list(range(0, 3, chunk or 3))
    assert torch.equal(torch.cat([c.features for c in chunks], dim=2), whole.features)
    assert torch.equal(torch.cat([c.valid for c in chunks], dim=1), whole.valid)
    # against the per-pixel reference as well
    expected, expected_valid = _naive(features.double(), depths.double(), transform.double())
    torch.testing.assert_close(torch.cat([c.features for c in chunks], dim=2).double(), expected,
                               rtol=1e-5, atol=1e-5)


def test_warp_chunks_without_valid_and_bad_input(rig, rng):
    features, depths, transform = _random_case(rig, rng)
    assert all(c.valid is None for c in warp_chunks(features, depths, transform, depth_chunk=2, with_valid=False))
    with pytest.raises(ValueError, match="depth_chunk"):
        warp_chunks(features, depths, transform, depth_chunk=0)
    with pytest.raises(ValueError, match="src_pix_from_ref_pix"):
        warp_chunks(features, depths, transform[:, :3])
    # bfloat16 features are sampled in float32 and stay float32 for the cost built from them
    chunk = next(warp_chunks(features.float().bfloat16(), depths.float(), transform.float()))
    assert chunk.features.dtype == torch.float32


# ------------------------------------------------------------------------------------------ several views


def _views_case(rig, rng, batch, views, num_depths, dtype=torch.float64, height=5, width=6, channels=3):
    """Source features of every rig view but the reference, and hypotheses of which some land behind a view."""
    cams = rig(batch=batch, views=views + 1, height=height, width=width, dtype=dtype)
    features = torch.randn(batch, views, channels, height, width, generator=rng, dtype=torch.float64).to(dtype)
    depths = -0.5 + 4.5 * torch.rand(batch, num_depths, height, width, generator=rng, dtype=torch.float64)
    return cams, features, depths.to(dtype)


@pytest.mark.parametrize("batch,views,num_depths,chunk", [(1, 1, 1, None), (2, 2, 3, None), (3, 4, 5, 2)])
def test_warp_views_equals_a_loop_over_views(rig, rng, dtype, batch, views, num_depths, chunk):
    cams, features, depths = _views_case(rig, rng, batch, views, num_depths, dtype)
    transforms = cams.pixel_transforms()[:, 1:]
    warped = warp_views(features, depths, transforms, depth_chunk=chunk)
    assert isinstance(warped, Warped)
    assert warped.features.shape == (batch, views, 3, num_depths, 5, 6) and warped.features.dtype == dtype
    assert warped.valid.shape == (batch, views, num_depths, 5, 6) and warped.valid.dtype == torch.bool
    for view in range(views):
        expected = warp_features(features[:, view], depths, transforms[:, view])
        assert torch.equal(warped.features[:, view], expected.features)
        assert torch.equal(warped.valid[:, view], expected.valid)
    assert warped.valid.any() and not warped.valid.all()
    # and one view against the per-pixel reference, so that the loop is not the only witness
    naive, naive_valid = _naive(features[:, -1].double(), depths.double(), transforms[:, -1].double())
    tol = {"atol": 1e-5, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-10}
    torch.testing.assert_close(warped.features[:, -1].double(), naive, **tol)
    if dtype == torch.float64:  # in float32 a point on the border may round to either side
        assert torch.equal(warped.valid[:, -1], naive_valid)


@pytest.mark.parametrize("batch,views", [(1, 1), (2, 3)])
def test_warp_source_views_slices_the_camera_transforms(rig, rng, batch, views):
    cams, features, depths = _views_case(rig, rng, batch, views, 4)
    warped = warp_source_views(features, depths, cams, depth_chunk=3, min_depth=0.1)
    expected = warp_views(features, depths, cams.pixel_transforms()[:, 1:], min_depth=0.1)
    assert torch.equal(warped.features, expected.features) and torch.equal(warped.valid, expected.valid)
    # kornia cameras reach it through from_kornia
    from_kornia = warp_source_views(features, depths, MultiViewCameras.from_kornia(cams.to_kornia()), min_depth=0.1)
    assert torch.equal(from_kornia.features, expected.features)


def test_warp_views_gradcheck(rig, rng):
    cams, features, depths = _views_case(rig, rng, 1, 2, 2, height=3, width=4, channels=2)
    depths = depths.abs() + 1.5
    inputs = (features.requires_grad_(), depths.requires_grad_(), cams.pixel_transforms()[:, 1:].requires_grad_())
    assert gradcheck(lambda f, d, t: warp_views(f, d, t).features, inputs)
    assert gradcheck(lambda f, d, t: warp_views(f, d, t, depth_chunk=1).features, inputs)
    extrinsics = cams.extrinsics.clone().requires_grad_()

    def through_cameras(e):
        return warp_source_views(features, depths, MultiViewCameras(cams.intrinsics, e, 3, 4)).features

    assert gradcheck(through_cameras, (extrinsics,))


def test_warp_views_rejects_bad_input(rig, rng):
    cams, features, depths = _views_case(rig, rng, 2, 2, 3)
    transforms = cams.pixel_transforms()[:, 1:]
    with pytest.raises(ValueError, match="src_pix_from_ref_pix: dimension S is 3 but src_features has S=2"):
        warp_views(features, depths, cams.pixel_transforms())
    with pytest.raises(ValueError, match="src_features"):
        warp_views(features[:, 0], depths, transforms)
    with pytest.raises(ValueError, match="depths: dimension B is 1"):
        warp_views(features, depths[:1], transforms)
    with pytest.raises(ValueError, match="depth_chunk"):
        warp_views(features, depths, transforms, depth_chunk=0)
    with pytest.raises(ValueError, match="src_features: dimension S is 2 but given has S=1"):
        warp_source_views(features, depths, cams.select([0, 1]))
    with pytest.raises(ValueError, match="src_features: dimension H is 5 but given has H=10"):
        warp_source_views(features, depths, cams.scaled(2.0))
    with pytest.raises(ValueError, match="depths: dimension W is 3 but"):
        warp_source_views(features, depths[..., :3], cams)


@pytest.mark.parametrize("reduced_features", [False, True])
def test_warp_views_under_autocast(dtu_cameras, autocast, reduced_features):
    device, dtype = autocast
    cams = dtu_cameras(views=3, height=128, width=160, device=device)
    gen = torch.Generator(device=device).manual_seed(0)
    features = torch.randn(1, 2, 8, 128, 160, generator=gen, device=device)
    features = features.to(dtype) if reduced_features else features
    hyp = 500.0 + 200.0 * torch.rand(1, 3, 128, 160, generator=gen, device=device)
    with torch.autocast(device, dtype=dtype):
        warped = warp_source_views(features, hyp, cams)
    reference = warp_views(features.float(), hyp, cams.pixel_transforms()[:, 1:])
    assert warped.features.dtype == features.dtype
    assert torch.equal(warped.features, reference.features.to(features.dtype))
    assert torch.equal(warped.valid, reference.valid) and reference.valid.float().mean() > 0.5


# ------------------------------------------------------------------------------- CPU threads, grid layout


@pytest.mark.parametrize("batch,channels", [(1, 12), (2, 12), (1, 3), (1, 8)])
def test_warp_is_the_same_on_any_number_of_threads(rig, rng, batch, channels):
    # on CPU the channels are split into as many groups as threads (per batch element) allow, each group one
    # grid_sample batch entry: every thread count must give the same bits, in the (B, C, D, H, W) order
    features, depths, transform = _random_case(
        rig, rng, batch=batch, num_depths=3, height=6, width=7, src_size=(8, 9), channels=channels
    )
    features, depths, transform = features.float(), depths.float(), transform.float()
    threads = torch.get_num_threads()
    try:
        results = []
        for count in (1, 2, 3, 4, 12):
            torch.set_num_threads(count)
            results.append(warp_features(features, depths, transform))
    finally:
        torch.set_num_threads(threads)
    for warped in results[1:]:
        assert torch.equal(warped.features, results[0].features) and torch.equal(warped.valid, results[0].valid)
    expected, _ = _naive(features.double(), depths.double(), transform.double())
    torch.testing.assert_close(results[0].features.double(), expected, atol=1e-5, rtol=1e-5)


def test_sampling_grid_is_read_like_its_contiguous_copy(rig, rng):
    features, depths, transform = _random_case(rig, rng, num_depths=4, channels=5)
    grid, _ = sampling_grid(depths, transform, 6, 7)
    assert grid[1, ..., 0].is_contiguous() and grid[1, ..., 1].is_contiguous()  # x and y planes
    kwargs = {"mode": "bilinear", "padding_mode": "zeros", "align_corners": True}
    assert torch.equal(F.grid_sample(features, grid, **kwargs), F.grid_sample(features, grid.contiguous(), **kwargs))
