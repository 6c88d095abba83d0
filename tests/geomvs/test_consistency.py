import functools
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from geomvs.cameras import depth_to_points, project, unproject
from geomvs.consistency import (
    DYNAMIC_LEVELS,
    SAMPLINGS,
    FilteredDepth,
    GeometricConsistency,
    Reprojection,
    dynamic_consistency,
    filter_depth,
    geometric_consistency,
    reproject_depth,
)
from geomvs.synthetic import pixel_rays, random_scene, render, ring_cameras


@functools.cache
def _scene(num_views: int, height: int, width: int, seed: int = 0):
    """Exact float64 depth maps of a random synthetic scene seen by a ring of cameras."""
    rig = ring_cameras(num_views, height=height, width=width, seed=seed)
    scene = random_scene(seed)
    rendering = render(scene, rig.intrinsics, rig.extrinsics, height, width, return_normals=False, dtype=torch.float64)
    return scene, rendering.depths, rig.intrinsics, rig.extrinsics


def _split(depths, intrinsics, extrinsics, ref, srcs, dtype=torch.float64):
    """Batch-of-one arguments for a reference view and its sources."""
    return (
        depths[ref][None].to(dtype),
        depths[srcs][None].to(dtype),
        intrinsics[ref][None].to(dtype),
        extrinsics[ref][None].to(dtype),
        intrinsics[srcs][None].to(dtype),
        extrinsics[srcs][None].to(dtype),
    )


def _noisy(depths, sigma, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return depths * (1 + sigma * torch.randn(depths.shape, generator=gen, dtype=depths.dtype))


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Plain numpy bilinear sampling at integer pixel centres (x, y inside the image)."""
    h, w = image.shape
    x0 = np.clip(np.floor(x).astype(int), 0, w - 1)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 1)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _reference_reprojection(ref_depth, src_depth, k_ref, e_ref, k_src, e_src):
    """The round trip of one source view, through cameras.project / unproject and numpy sampling."""
    h, w = ref_depth.shape
    points = depth_to_points(ref_depth[None], k_ref[None], e_ref[None]).reshape(1, -1, 3)
    xy, z = project(points, k_src[None], e_src[None])
    xy, z = xy[0].numpy(), z[0].numpy()
    hs, ws = src_depth.shape
    inside = (z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] <= ws - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= hs - 1)
    x = np.where(inside, xy[:, 0], 0.0)
    y = np.where(inside, xy[:, 1], 0.0)
    sampled = np.where(inside, _bilinear(src_depth.numpy(), x, y), 0.0)
    lifted = unproject(
        torch.from_numpy(np.stack([x, y], -1))[None], torch.from_numpy(sampled)[None], k_src[None], e_src[None]
    )
    back_xy, back_z = project(lifted, k_ref[None], e_ref[None])
    valid = inside & (ref_depth.reshape(-1).numpy() > 0) & (sampled > 0) & (back_z[0].numpy() > 0)
    return xy, sampled, back_xy[0].numpy(), back_z[0].numpy(), valid


# --- reproject_depth -------------------------------------------------------------------------------


def test_reproject_smoke():
    _, depths, k, e = _scene(3, 12, 16)
    out = reproject_depth(*_split(depths, k, e, 0, [1, 2]))
    assert isinstance(out, Reprojection)
    assert out.src_xy.shape == (1, 2, 12, 16, 2)
    assert out.reprojected_xy.shape == (1, 2, 12, 16, 2)
    assert out.src_depth.shape == out.reprojected_depth.shape == out.valid.shape == (1, 2, 12, 16)
    assert out.valid.dtype == torch.bool and out.valid.any()


@pytest.mark.parametrize("batch", [1, 2, 3])
@pytest.mark.parametrize("views", [1, 2, 4])
def test_cardinality_and_batch_independence(batch, views):
    _, depths, k, e = _scene(5, 10, 14)
    rows = [((b + 1) % 5, [(b + 1 + j + 1) % 5 for j in range(views)]) for b in range(batch)]
    parts = [_split(_noisy(depths, 0.002, b), k, e, ref, srcs) for b, (ref, srcs) in enumerate(rows)]
    args = [torch.cat(column) for column in zip(*parts, strict=True)]
    out = reproject_depth(*args)
    geo = geometric_consistency(*args)
    dyn = dynamic_consistency(*args)
    assert out.reprojected_xy.shape == (batch, views, 10, 14, 2)
    assert geo.masks.shape == (batch, views, 10, 14) and geo.points.shape == (batch, 10, 14, 3)
    assert dyn.mask.shape == dyn.depth.shape == dyn.num_consistent.shape == (batch, 10, 14)
    for b, part in enumerate(parts):
        single = reproject_depth(*part)
        torch.testing.assert_close(out.reprojected_xy[b], single.reprojected_xy[0])
        assert torch.equal(out.valid[b], single.valid[0])
        assert torch.equal(dyn.mask[b], dynamic_consistency(*part).mask[0])
        assert torch.equal(geo.masks[b], geometric_consistency(*part).masks[0])


def test_reproject_matches_reference():
    _, depths, k, e = _scene(4, 24, 32)
    noisy = _noisy(depths, 0.003)
    srcs = [1, 2, 3]
    out = reproject_depth(*_split(noisy, k, e, 0, srcs))
    for j, s in enumerate(srcs):
        xy, sampled, back_xy, back_z, valid = _reference_reprojection(noisy[0], noisy[s], k[0], e[0], k[s], e[s])
        got_valid = out.valid[0, j].reshape(-1).numpy()
        assert valid.mean() > 0.5
        np.testing.assert_array_equal(got_valid, valid)
        np.testing.assert_allclose(out.src_xy[0, j].reshape(-1, 2).numpy()[valid], xy[valid], atol=1e-8)
        np.testing.assert_allclose(out.src_depth[0, j].reshape(-1).numpy()[valid], sampled[valid], rtol=1e-10)
        np.testing.assert_allclose(out.reprojected_xy[0, j].reshape(-1, 2).numpy()[valid], back_xy[valid], atol=1e-7)
        np.testing.assert_allclose(out.reprojected_depth[0, j].reshape(-1).numpy()[valid], back_z[valid], rtol=1e-10)
        # Invalid entries are zeroed, never NaN.
        assert (out.reprojected_depth[0, j].reshape(-1).numpy()[~got_valid] == 0).all()


def test_round_trip_same_camera_is_identity():
    _, depths, k, e = _scene(2, 9, 11)
    d = depths[0][None]
    out = reproject_depth(
        d, d[:, None].repeat(1, 2, 1, 1), k[:1], e[:1], k[:1, None].repeat(1, 2, 1, 1), e[:1, None].repeat(1, 2, 1, 1)
    )
    v, u = torch.meshgrid(
        torch.arange(9.0, dtype=torch.float64), torch.arange(11.0, dtype=torch.float64), indexing="ij"
    )
    grid = torch.stack((u, v), -1).expand(1, 2, 9, 11, 2)
    assert out.valid.all()
    torch.testing.assert_close(out.src_xy, grid, atol=1e-9, rtol=0)
    torch.testing.assert_close(out.reprojected_xy, grid, atol=1e-9, rtol=0)
    torch.testing.assert_close(out.reprojected_depth, d[:, None].expand(1, 2, 9, 11))


def test_fronto_parallel_plane_closed_form():
    # Plane at z = 10 seen by cameras translated along x: the source pixel is u - f * tx / z.
    h, w, f, z0 = 8, 12, 20.0, 10.0
    k = torch.tensor([[f, 0.0, 5.5], [0.0, f, 3.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    shifts = [0.5, -1.0]
    e_src = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    e_src[:, 0, 3] = -torch.tensor(shifts, dtype=torch.float64)  # camera centre at x = shift
    depth = torch.full((1, h, w), z0, dtype=torch.float64)
    out = reproject_depth(
        depth,
        depth[:, None].repeat(1, 2, 1, 1),
        k[None],
        torch.eye(4, dtype=torch.float64)[None],
        k.expand(1, 2, 3, 3),
        e_src[None],
    )
    u = torch.arange(w, dtype=torch.float64)
    for j, shift in enumerate(shifts):
        expected_x = u - f * shift / z0
        inside = (expected_x >= 0) & (expected_x <= w - 1)
        assert torch.equal(out.valid[0, j, 0], inside)
        torch.testing.assert_close(out.src_xy[0, j, 0, inside, 0], expected_x[inside])
        torch.testing.assert_close(out.reprojected_xy[0, j, 0, inside, 0], u[inside])
        torch.testing.assert_close(out.reprojected_depth[0, j, 0, inside], torch.full_like(u[inside], z0))


def test_missing_depth_is_invalid_and_finite():
    _, depths, k, e = _scene(3, 10, 12)
    holed = depths.clone()
    holed[:, 2:5, 3:7] = 0
    holed[0, 0, 0] = -5.0
    args = _split(holed, k, e, 0, [1, 2])
    out = reproject_depth(*args)
    assert not out.valid[0, :, 2:5, 3:7].any() and not out.valid[0, :, 0, 0].any()
    for field in out[:4]:
        assert torch.isfinite(field).all()
    dyn = dynamic_consistency(*args, min_views=1)
    geo = filter_depth(*args, min_views=1)
    for result in (dyn, geo):
        assert not result.mask[0, 2:5, 3:7].any()
        assert torch.isfinite(result.depth).all() and torch.isfinite(result.points).all()


def test_gradcheck():
    _, depths, k, e = _scene(3, 5, 6)
    args = tuple(x.clone().requires_grad_(True) for x in _split(_noisy(depths, 0.002), k, e, 0, [1, 2]))

    def round_trip(*inputs):
        out = reproject_depth(*inputs)
        return out.reprojected_xy, out.reprojected_depth, out.src_depth

    def averaged(*inputs):
        out = geometric_consistency(*inputs, pixel_threshold=2.0, depth_threshold=0.02)
        return out.depth, out.points

    assert geometric_consistency(*args, pixel_threshold=2.0, depth_threshold=0.02).num_consistent.sum() >= 10
    assert torch.autograd.gradcheck(round_trip, args, eps=1e-6, atol=1e-4)
    assert torch.autograd.gradcheck(averaged, args, eps=1e-6, atol=1e-4)


# --- geometric consistency --------------------------------------------------------------------------


def _covisibility(scene, depths, k, e, ref, src):
    """Per reference pixel: seen un-occluded inside the source image, and whether on the same object.

    The second tells whether the source's bilinear footprint (its four pixels) lies on the same object as
    the point.
    """
    h, w = depths.shape[1:]
    points = depth_to_points(depths[ref][None], k[ref][None], e[ref][None]).reshape(-1, 3)
    xy, z = project(points[None], k[src][None], e[src][None])
    xy, z = xy[0].numpy(), z[0].numpy()
    inside = (z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)
    centre = (-e[src, :3, :3].T @ e[src, :3, 3]).numpy()
    pts = points.numpy()
    t, obj, _ = scene.intersect(np.tile(centre, (len(pts), 1)), pts - centre)
    visible = inside & (t >= 1 - 1e-9) & (depths[ref].reshape(-1).numpy() > 0)
    centres, directions = pixel_rays(k[src][None], e[src][None], h, w)
    _, src_obj, _ = scene.intersect(np.tile(centres[0], (h * w, 1)), directions[0].reshape(3, -1).T.copy())
    src_obj = src_obj.reshape(h, w)
    x0 = np.clip(np.floor(xy[:, 0]).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(xy[:, 1]).astype(int), 0, h - 2)
    same = np.ones(len(pts), dtype=bool)
    for dy in (0, 1):
        for dx in (0, 1):
            same &= src_obj[y0 + dy, x0 + dx] == obj
    return visible, visible & same


def test_ground_truth_passes_on_covisible_pixels():
    scene, depths, k, e = _scene(5, 72, 96)
    srcs = [1, 2, 3, 4]
    geo = geometric_consistency(*_split(depths, k, e, 0, srcs))
    for j, s in enumerate(srcs):
        visible, smooth = _covisibility(scene, depths, k, e, 0, s)
        passed = geo.masks[0, j].reshape(-1).numpy()
        assert smooth.sum() > 1000
        # Bilinear sampling across an occlusion boundary mixes two surfaces, as in the official
        # check: away from those, ground truth passes everywhere it is co-visible.
        assert passed[smooth].mean() >= 0.99
        assert passed[visible].mean() >= 0.85
        assert passed[~visible].mean() <= 0.02


@pytest.mark.parametrize("perturb", ["scale", "noise"])
def test_perturbed_depth_fails(perturb):
    scene, depths, k, e = _scene(5, 72, 96)
    srcs = [1, 2, 3, 4]
    if perturb == "scale":
        bad = depths.clone()
        bad[0] = bad[0] * 1.05
    else:
        bad = _noisy(depths, 0.05)
    geo = geometric_consistency(*_split(bad, k, e, 0, srcs))
    for j, s in enumerate(srcs):
        _, smooth = _covisibility(scene, depths, k, e, 0, s)
        # 5 % off the surface is 5x the depth threshold; noise of 5 % lands within 1 % now and then.
        assert geo.masks[0, j].reshape(-1).numpy()[smooth].mean() < (0.02 if perturb == "scale" else 0.2)
    assert (geo.num_consistent >= 3).double().mean() < 0.01


def test_geometric_average_matches_reference():
    _, depths, k, e = _scene(4, 16, 20)
    noisy = _noisy(depths, 0.003, seed=3)
    args = _split(noisy, k, e, 1, [0, 2, 3])
    geo = geometric_consistency(*args, pixel_threshold=1.0, depth_threshold=0.01)
    rep = reproject_depth(*args)
    v, u = torch.meshgrid(
        torch.arange(16.0, dtype=torch.float64), torch.arange(20.0, dtype=torch.float64), indexing="ij"
    )
    dist = ((rep.reprojected_xy[..., 0] - u) ** 2 + (rep.reprojected_xy[..., 1] - v) ** 2).sqrt()
    rel = (rep.reprojected_depth - args[0][:, None]).abs() / args[0][:, None]
    masks = rep.valid & (dist < 1.0) & (rel < 0.01)
    assert torch.equal(geo.masks, masks)
    assert torch.equal(geo.num_consistent, masks.sum(1))
    expected_depth = (args[0] + (rep.reprojected_depth * masks).sum(1)) / (masks.sum(1) + 1)
    torch.testing.assert_close(geo.depth, expected_depth)
    # The mean of the reference point and the agreeing source points, each lifted by cameras.unproject.
    own = depth_to_points(args[0], args[2], args[3])
    src_points = torch.stack(
        [
            unproject(
                rep.reprojected_xy[:, j].reshape(1, -1, 2), rep.reprojected_depth[:, j].reshape(1, -1), args[2], args[3]
            ).reshape(1, 16, 20, 3)
            for j in range(3)
        ],
        dim=1,
    )
    expected_points = (own + (src_points * masks[..., None]).sum(1)) / (masks.sum(1) + 1)[..., None]
    torch.testing.assert_close(geo.points, expected_points)


def test_filter_depth_min_views():
    _, depths, k, e = _scene(5, 16, 20)
    args = _split(_noisy(depths, 0.004), k, e, 0, [1, 2, 3, 4])
    geo = geometric_consistency(*args)
    previous = None
    for min_views in (1, 2, 3, 4):
        out = filter_depth(*args, min_views=min_views)
        assert isinstance(out, FilteredDepth)
        assert torch.equal(out.mask, geo.num_consistent >= min_views)
        assert previous is None or bool((out.mask <= previous).all())
        previous = out.mask
    assert isinstance(geo, GeometricConsistency)


def test_float32_agrees_with_float64():
    _, depths, k, e = _scene(5, 32, 40)
    noisy = _noisy(depths, 0.003)
    out64 = dynamic_consistency(*_split(noisy, k, e, 0, [1, 2, 3, 4]))
    out32 = dynamic_consistency(*_split(noisy, k, e, 0, [1, 2, 3, 4], dtype=torch.float32))
    assert out32.depth.dtype == torch.float32 and out32.points.dtype == torch.float32
    assert (out32.mask == out64.mask).float().mean() > 0.995
    both = out32.mask & out64.mask & (out32.num_consistent == out64.num_consistent)
    torch.testing.assert_close(out32.depth[both].double(), out64.depth[both], rtol=1e-5, atol=0)


# --- dynamic consistency ------------------------------------------------------------------------------


def _naive_dynamic(args, thres_view):
    """TransMVSNet's dynamic rule, pixel by pixel, from the round trip of reproject_depth."""
    ref_depth, _, k_ref, e_ref = args[:4]
    rep = reproject_depth(*args)
    _, views, h, w = rep.valid.shape
    mask = np.zeros((h, w), dtype=bool)
    depth = np.zeros((h, w))
    points = np.zeros((h, w, 3))
    count10 = np.zeros((h, w), dtype=np.int64)
    own = depth_to_points(ref_depth, k_ref, e_ref)[0].numpy()
    lifted = [
        unproject(rep.reprojected_xy[:, j].reshape(1, -1, 2), rep.reprojected_depth[:, j].reshape(1, -1), k_ref, e_ref)[
            0
        ]
        .reshape(h, w, 3)
        .numpy()
        for j in range(views)
    ]
    for y in range(h):
        for x in range(w):
            d = float(ref_depth[0, y, x])
            passes = {i: [] for i in range(2, 11)}
            for j in range(views):
                if not bool(rep.valid[0, j, y, x]):
                    continue
                xr, yr = (float(c) for c in rep.reprojected_xy[0, j, y, x])
                dr = float(rep.reprojected_depth[0, j, y, x])
                dist = math.sqrt((xr - x) ** 2 + (yr - y) ** 2)
                rel = abs(dr - d) / d
                for i in range(2, 11):
                    if dist < i / 4 and rel < i / 1300:
                        passes[i].append(j)
            keep = len(passes[10]) >= thres_view
            for i in range(2, views + 1):
                if i <= 10 and len(passes[i]) >= i:
                    keep = True
            mask[y, x] = keep
            count10[y, x] = len(passes[10])
            depth[y, x] = (d + sum(float(rep.reprojected_depth[0, j, y, x]) for j in passes[10])) / (
                1 + len(passes[10])
            )
            points[y, x] = (own[y, x] + sum(lifted[j][y, x] for j in passes[10])) / (1 + len(passes[10]))
    return mask, depth, points, count10


# 17 sources: more views than one 4-bit field of the level counts holds (15), so they are counted in two groups.
@pytest.mark.parametrize(
    "views,thres_view,sigma", [(3, 3, 0.002), (5, 2, 0.003), (10, 3, 0.002), (10, 5, 0.004), (17, 12, 0.003)]
)
def test_dynamic_matches_naive_loop(views, thres_view, sigma):
    _, depths, k, e = _scene(max(11, views + 1), 12, 16)
    noisy = _noisy(depths, sigma, seed=views)
    args = _split(noisy, k, e, 5, [j for j in range(len(depths)) if j != 5][:views])
    out = dynamic_consistency(*args, min_views=thres_view)
    mask, depth, points, count10 = _naive_dynamic(args, thres_view)
    assert 0.05 < mask.mean() < 0.95  # the noise puts pixels on both sides
    np.testing.assert_array_equal(out.mask[0].numpy(), mask)
    np.testing.assert_array_equal(out.num_consistent[0].numpy(), count10)
    np.testing.assert_allclose(out.depth[0].numpy(), depth, rtol=1e-12)
    np.testing.assert_allclose(out.points[0].numpy(), points, rtol=1e-9, atol=1e-9)


def test_dynamic_levels_and_min_views():
    assert DYNAMIC_LEVELS == tuple(range(2, 11))
    _, depths, k, e = _scene(6, 16, 20)
    args = _split(_noisy(depths, 0.003), k, e, 0, [1, 2, 3, 4, 5])
    masks = [dynamic_consistency(*args, min_views=t).mask for t in (1, 2, 3, 5)]
    for loose, strict in itertools.pairwise(masks):
        assert bool((strict <= loose).all())
    # Level 10 is the fixed-threshold check at 2.5 px and 10 / 1300.
    level10 = geometric_consistency(*args, pixel_threshold=2.5, depth_threshold=10 / 1300)
    out = dynamic_consistency(*args, min_views=3)
    assert torch.equal(out.num_consistent, level10.num_consistent)
    torch.testing.assert_close(out.depth, level10.depth)
    torch.testing.assert_close(out.points, level10.points)


# --- exceptions ------------------------------------------------------------------------------------


def test_bad_inputs_raise():
    _, depths, k, e = _scene(3, 8, 10)
    args = list(_split(depths, k, e, 0, [1, 2]))
    with pytest.raises(ValueError, match="src_depths"):
        reproject_depth(args[0], args[1][0], *args[2:])
    with pytest.raises(ValueError, match="dimension S"):
        reproject_depth(*args[:4], args[4][:, :1], args[5])
    with pytest.raises(ValueError, match="dimension B"):
        geometric_consistency(args[0].repeat(2, 1, 1), *args[1:])
    with pytest.raises(ValueError, match="ref_intrinsics"):
        dynamic_consistency(args[0], args[1], args[2][:, :2], *args[3:])
    with pytest.raises(ValueError, match="dtype"):
        reproject_depth(args[0].float(), *args[1:])
    with pytest.raises(ValueError, match="dtype"):
        reproject_depth(args[0].long(), args[1].long(), *args[2:])
    bad = args[1].clone()
    bad[0, 1, 2, 3] = float("nan")
    with pytest.raises(ValueError, match="src_depths: expected finite"):
        filter_depth(args[0], bad, *args[2:])
    bad_e = args[5].clone()
    bad_e[0, 0, 0, 3] = float("inf")
    with pytest.raises(ValueError, match="src_extrinsics: expected finite"):
        reproject_depth(*args[:5], bad_e)
    with pytest.raises(ValueError, match="at least 2x2"):
        reproject_depth(args[0], args[1][..., :1], *args[2:])
    with pytest.raises(ValueError, match="min_views"):
        filter_depth(*args, min_views=0)
    with pytest.raises(ValueError, match="min_views"):
        dynamic_consistency(*args, min_views=0)


# ------------------------------------------------------------------------------------- mixed precision


def test_consistency_under_autocast_is_the_float32_result():
    # 512x640: bfloat16 camera products would move every reprojection by pixels
    _, depths, intrinsics, extrinsics = _scene(3, 512, 640)
    args = _split(depths, intrinsics, extrinsics, 0, [1, 2], dtype=torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        trip = reproject_depth(*args)
        filtered = filter_depth(*args, min_views=1)
        dynamic = dynamic_consistency(*args, min_views=1)
    expected_trip = reproject_depth(*args)
    expected = filter_depth(*args, min_views=1)
    assert trip.reprojected_xy.dtype == filtered.depth.dtype == torch.float32
    for name in Reprojection._fields:
        assert torch.equal(getattr(trip, name), getattr(expected_trip, name)), name
    assert torch.equal(filtered.mask, expected.mask) and filtered.mask.float().mean() > 0.5
    assert torch.equal(filtered.depth, expected.depth)
    assert torch.equal(dynamic.mask, dynamic_consistency(*args, min_views=1).mask)


def test_reduced_precision_depth_maps_are_upcast():
    _, depths, intrinsics, extrinsics = _scene(3, 64, 80)
    args = list(_split(depths, intrinsics, extrinsics, 0, [1, 2], dtype=torch.float32))
    args[0], args[1] = args[0].bfloat16(), args[1].bfloat16()
    got = filter_depth(*args, min_views=1)
    assert got.depth.dtype == torch.float32
    upcast = [a.float() for a in args]
    assert torch.equal(got.mask, filter_depth(*upcast, min_views=1).mask)


# --- sampling="opencv": the official cv2.remap ------------------------------------------------------

_OPENCV_REMAP = Path(__file__).resolve().parents[1] / "data" / "opencv_remap.npz"


def _naive_cv2_remap(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """OpenCV 4's ``remap(image, x, y, INTER_LINEAR)`` (zero border), one sample at a time, as its C++ reads."""
    h, w = image.shape
    out = np.zeros(len(x), dtype=np.float32)
    for i, (xi, yi) in enumerate(zip(x, y)):
        # cvRound (to nearest, ties to even) of the coordinate times INTER_TAB_SIZE = 32.
        fixed_x, fixed_y = int(np.rint(np.float32(xi) * np.float32(32))), int(np.rint(np.float32(yi) * np.float32(32)))
        x0, y0 = fixed_x >> 5, fixed_y >> 5
        ax, ay = np.float32((fixed_x & 31) / 32), np.float32((fixed_y & 31) / 32)
        weights = [(1 - ay) * (1 - ax), (1 - ay) * ax, ay * (1 - ax), ay * ax]
        total = np.float32(0)
        for (dy, dx), weight in zip(((0, 0), (0, 1), (1, 0), (1, 1)), weights):
            xx, yy = x0 + dx, y0 + dy
            value = image[yy, xx] if 0 <= xx < w and 0 <= yy < h else np.float32(0)  # BORDER_CONSTANT 0
            total = np.float32(total + np.float32(value * np.float32(weight)))
        out[i] = total
    return out


def test_opencv_sampling_is_cv2_remap():
    """Against OpenCV 4's own outputs (tests/data/make_opencv_remap.py): ties, borders, far outside."""
    from geomvs.consistency import _remap_opencv

    data = np.load(_OPENCV_REMAP)
    depth, x, y, expected = data["depth"], data["x"], data["y"], data["sampled"]
    sampled, inside = _remap_opencv(torch.from_numpy(depth)[None], torch.from_numpy(np.stack([x, y]))[None])
    sampled, inside = sampled[0].numpy(), inside[0].numpy()
    # OpenCV's float sums may round the last bit otherwise: a few ulps, against ~1 for exact bilinear.
    np.testing.assert_allclose(sampled, expected, rtol=3e-7, atol=0)
    assert np.array_equal(sampled == 0, expected == 0)
    h, w = depth.shape
    assert (expected[~inside] == 0).all() and inside[expected != 0].all()
    assert not inside[(np.abs(x) > 2 * w) | (np.abs(y) > 2 * h)].any()
    np.testing.assert_allclose(_naive_cv2_remap(depth, x, y), expected, rtol=3e-7, atol=0)
    # Discriminating: exact bilinear differs from cv2 by up to a 1/64-pixel step of the depth's slope.
    inner = (x > 0) & (x < w - 1) & (y > 0) & (y < h - 1)
    assert np.abs(_bilinear(depth.astype(np.float64), x[inner], y[inner]) - expected[inner]).max() > 1.0


def _official_geometric(ref_depth, k_ref, e_ref, src_depths, k_srcs, e_srcs, thres_view):
    """The official test.py's reproject_with_depth / check_geometric_consistency / filter_depth averaging, in numpy.

    float64 geometry as numpy computes it there, float32 remap coordinates, OpenCV 4's remap (naive loop).
    """
    h, w = ref_depth.shape
    x_ref, y_ref = np.meshgrid(np.arange(w), np.arange(h))
    x_ref, y_ref = x_ref.reshape(-1), y_ref.reshape(-1)
    count, reprojected_sum = np.zeros((h, w), np.int32), np.zeros((h, w))
    for depth_src, k_src, e_src in zip(src_depths, k_srcs, e_srcs):
        xyz_ref = np.linalg.inv(k_ref) @ (np.vstack((x_ref, y_ref, np.ones_like(x_ref))) * ref_depth.reshape(-1))
        xyz_src = (e_src @ np.linalg.inv(e_ref) @ np.vstack((xyz_ref, np.ones_like(x_ref))))[:3]
        k_xyz_src = k_src @ xyz_src
        xy_src = k_xyz_src[:2] / k_xyz_src[2:3]
        x_src, y_src = xy_src[0].astype(np.float32), xy_src[1].astype(np.float32)
        sampled = _naive_cv2_remap(depth_src, x_src, y_src)
        xyz_src = np.linalg.inv(k_src) @ (np.vstack((xy_src, np.ones_like(x_ref))) * sampled)
        xyz_back = (e_ref @ np.linalg.inv(e_src) @ np.vstack((xyz_src, np.ones_like(x_ref))))[:3]
        depth_back = xyz_back[2].reshape(h, w).astype(np.float32)
        k_xyz_back = k_ref @ xyz_back
        xy_back = (k_xyz_back[:2] / k_xyz_back[2:3]).astype(np.float32)
        dist = np.sqrt((xy_back[0].reshape(h, w) - x_ref.reshape(h, w)) ** 2
                       + (xy_back[1].reshape(h, w) - y_ref.reshape(h, w)) ** 2)
        relative = np.abs(depth_back - ref_depth) / ref_depth
        mask = (dist < 1) & (relative < 0.01)
        count += mask
        reprojected_sum += np.where(mask, depth_back, 0)
    return count >= thres_view, count, (reprojected_sum + ref_depth) / (count + 1)


def test_opencv_consistency_is_the_official_rule_borders_included():
    """filter_depth(sampling="opencv") against the official numpy/cv2 check, on views that leave the frame."""
    _, depths, k, e = _scene(5, 24, 32, seed=4)
    noisy = _noisy(depths, 0.002, seed=5).float()
    ref, srcs = 2, [0, 1, 3, 4]
    args = _split(noisy, k, e, ref, srcs, dtype=torch.float32)
    result = filter_depth(*args, min_views=2, sampling="opencv")
    as_np = [a[0].double().numpy() for a in args]
    mask, count, depth = _official_geometric(as_np[0].astype(np.float32), as_np[2], as_np[3],
                                             as_np[1].astype(np.float32), as_np[4], as_np[5], thres_view=2)
    # The same rule, pixel for pixel (a sum within float rounding of a threshold could differ; none does here).
    assert np.array_equal(result.num_consistent[0].numpy(), count) and np.array_equal(result.mask[0].numpy(), mask)
    np.testing.assert_allclose(result.depth[0].numpy(), depth, rtol=1e-5)
    # Exact bilinear sampling is not that rule: it counts other views at some pixels of this scene.
    assert not np.array_equal(filter_depth(*args, min_views=2).num_consistent[0].numpy(), count)
    # The scene exercises the border rule: some source samples straddle a source image's edge.
    rep = reproject_depth(*args, sampling="opencv")
    xy = rep.src_xy[0].numpy()
    straddling = rep.valid[0].numpy() & (((xy[..., 0] > -1) & (xy[..., 0] < 0)) | (xy[..., 0] > 31))
    assert straddling.any()
    # There the zero border blends the depth down, and the official depth test rejects the sample.
    blended = rep.src_depth[0].numpy()[straddling] < 0.99 * noisy[srcs].numpy().max()
    assert blended.any()


def test_opencv_sampling_differs_from_bilinear_only_by_the_rounding():
    _, depths, k, e = _scene(4, 16, 20)
    args = _split(depths, k, e, 1, [0, 2, 3], dtype=torch.float32)
    exact, rounded = reproject_depth(*args), reproject_depth(*args, sampling="opencv")
    both = exact.valid & rounded.valid
    torch.testing.assert_close(exact.src_xy[both], rounded.src_xy[both], rtol=0, atol=1e-3)
    gap = (exact.src_depth - rounded.src_depth)[both].abs()
    assert 0 < gap.max() < 0.05 * depths.max()
    with pytest.raises(ValueError, match="sampling: expected one of bilinear, opencv, got 'nearest'"):
        reproject_depth(*args, sampling="nearest")


# --- pixel subsets (mask=) and chunking -----------------------------------------------------------------

_CHECKS = {
    "geometric": functools.partial(geometric_consistency, pixel_threshold=1.0, depth_threshold=0.01),
    "filter": functools.partial(filter_depth, min_views=2),
    "dynamic": functools.partial(dynamic_consistency, min_views=2),
}


def _two_references(dtype=torch.float32):
    """A batch of two reference views with four sources each, noisy enough to put pixels on both sides."""
    _, depths, k, e = _scene(6, 24, 32)
    noisy = _noisy(depths, 0.003).to(dtype)
    refs, srcs = torch.tensor([0, 3]), torch.tensor([[1, 2, 4, 5], [0, 1, 2, 4]])
    return noisy[refs], noisy[srcs], k[refs].to(dtype), e[refs].to(dtype), k[srcs].to(dtype), e[srcs].to(dtype)


def _assert_same(got, want, where=None):
    """Fields of two consistency results equal (bool / int exactly), optionally only where `where` (B, H, W)."""
    for name, a, b in zip(type(want)._fields, got, want):
        if where is not None:
            keep = where if a.dim() == 3 else (where[..., None] if a.shape[-1] == 3 else where[:, None])
            a, b = a[keep.expand_as(a)], b[keep.expand_as(b)]
        if a.is_floating_point():
            torch.testing.assert_close(a, b, msg=name)
        else:
            assert torch.equal(a, b), name


@pytest.mark.parametrize("check", sorted(_CHECKS))
@pytest.mark.parametrize("sampling", SAMPLINGS)
def test_mask_checks_only_its_pixels(check, sampling):
    args = _two_references()
    mask = torch.rand(2, 24, 32, generator=torch.Generator().manual_seed(1)) < 0.6  # a different subset each
    full = _CHECKS[check](*args, sampling=sampling)
    part = _CHECKS[check](*args, sampling=sampling, mask=mask)
    kept = full.mask if check != "geometric" else full.num_consistent > 0
    assert kept[mask].any() and not kept[mask].all()
    _assert_same(part, full, where=mask)
    # Left out: no agreeing view, so the pixel's own depth and point (its lift along its ray, closed form).
    out = ~mask
    counts = part.num_consistent
    assert (counts[out] == 0).all()
    if check == "geometric":
        assert not part.masks[out[:, None].expand_as(part.masks)].any()
    else:
        assert not part.mask[out].any()
    ref_depth, ref_k, ref_e = args[0].double(), args[2].double(), args[3].double()
    v, u = torch.meshgrid(torch.arange(24.0, dtype=torch.float64), torch.arange(32.0, dtype=torch.float64),
                          indexing="ij")
    rays = torch.stack((u, v, torch.ones_like(u)), -1) @ torch.linalg.inv(ref_k).transpose(1, 2)[:, None]
    cam = rays * ref_depth[..., None]
    world = (cam - ref_e[:, None, None, :3, 3]) @ ref_e[:, None, :3, :3]  # R^T (X - t), as rows
    torch.testing.assert_close(part.depth[out], args[0][out], rtol=0, atol=0)
    torch.testing.assert_close(part.points[out].double(), world[out], rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("check", sorted(_CHECKS))
def test_chunked_round_trips_equal_one_pass(check, monkeypatch):
    import geomvs.consistency as consistency

    args = _two_references()
    mask = torch.rand(2, 24, 32, generator=torch.Generator().manual_seed(2)) < 0.5
    whole, whole_masked = _CHECKS[check](*args), _CHECKS[check](*args, mask=mask)
    monkeypatch.setattr(consistency, "_CHUNK_VALUES", 8 * 97)  # 97 pixels a chunk for 2 x 4 views: ragged ends
    chunked, chunked_masked = _CHECKS[check](*args), _CHECKS[check](*args, mask=mask)
    _assert_same(chunked, whole)
    _assert_same(chunked_masked, whole_masked)
    rep = reproject_depth(*args)
    monkeypatch.setattr(consistency, "_CHUNK_VALUES", 4 * 50)
    rep_chunked = reproject_depth(*args)
    _assert_same(rep_chunked, rep)


@pytest.mark.parametrize("check", ["filter", "dynamic"])
@pytest.mark.parametrize("masked", [False, True])
def test_depth_only_checks_are_the_full_ones_bit_for_bit(check, masked):
    # Fusion along the rays asks the checks for no mean points (the private points=False): the rest is the same.
    import geomvs.consistency as consistency

    args = _two_references()
    mask = torch.rand(2, 24, 32, generator=torch.Generator().manual_seed(3)) < 0.7 if masked else None
    if check == "filter":
        full = filter_depth(*args, min_views=2, mask=mask)
        lean = consistency._filter_depth(*args, min_views=2, pixel_threshold=1.0, depth_threshold=0.01,
                                         sampling="bilinear", mask=mask, points=False)
    else:
        full = dynamic_consistency(*args, min_views=2, mask=mask)
        lean = consistency._dynamic(*args, min_views=2, sampling="bilinear", mask=mask, points=False)
    assert lean.points is None and full.mask.any() and not full.mask.all()
    for name in ("mask", "depth", "num_consistent"):
        assert torch.equal(getattr(lean, name), getattr(full, name)), name


def test_mask_gradcheck():
    _, depths, k, e = _scene(3, 6, 8)
    ref_depth, src_depths, *cameras = _split(_noisy(depths, 0.0005), k, e, 0, [1, 2])
    mask = torch.ones(1, 6, 8, dtype=torch.bool)
    mask[0, 1:5:2] = False

    def dynamic(ref, src):  # the cameras' gradients take the unmasked path's code (test_gradcheck)
        out = dynamic_consistency(ref, src, *cameras, min_views=1, mask=mask)
        return out.depth, out.points

    depth_maps = (ref_depth.clone().requires_grad_(True), src_depths.clone().requires_grad_(True))
    assert dynamic_consistency(*depth_maps, *cameras, min_views=1, mask=mask).num_consistent.sum() >= 10
    assert torch.autograd.gradcheck(dynamic, depth_maps, eps=1e-6, atol=1e-4)


def test_bad_mask_raises():
    args = _two_references()
    with pytest.raises(ValueError, match="mask"):
        dynamic_consistency(*args, mask=torch.ones(2, 24, 31, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask: expected a bool tensor"):
        filter_depth(*args, mask=torch.ones(2, 24, 32))
