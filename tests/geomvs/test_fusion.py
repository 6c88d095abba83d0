import functools
import weakref

import numpy as np
import pytest
import torch

from geomvs.cameras import project, unproject
from geomvs.consistency import dynamic_consistency, filter_depth
from geomvs.fusion import FusedCloud, FusedView, FusionView, fuse_depth_maps, fuse_views, iter_fused_views
from geomvs.synthetic import Scene, Sphere, random_scene, render, ring_cameras

RADIUS = 100.0


@functools.cache
def _sphere(num_views: int, height: int, width: int, dtype=torch.float64):
    """Exact depth maps and images of a sphere of radius RADIUS at the origin, nothing behind it."""
    rig = ring_cameras(num_views, height=height, width=width)
    rendering = render(Scene([Sphere((0.0, 0.0, 0.0), RADIUS)]), *rig, return_normals=False, dtype=dtype)
    return rendering.depths, rendering.images, rig.intrinsics.to(dtype), rig.extrinsics.to(dtype)


@functools.cache
def _room(num_views: int, height: int, width: int):
    rig = ring_cameras(num_views, height=height, width=width)
    rendering = render(random_scene(1), *rig, return_normals=False, dtype=torch.float64)
    return rendering.depths, rendering.images, rig.intrinsics, rig.extrinsics


def _all_pairs(num_views):
    return [(i, [j for j in range(num_views) if j != i]) for i in range(num_views)]


def _surface_error(points):
    return np.abs(np.linalg.norm(points.astype(np.float64), axis=1) - RADIUS) / RADIUS


def test_min_views_that_no_view_can_meet_is_an_error():
    depths, images, k, e = _sphere(3, 16, 20)
    # two sources per view; the geometric default (5, the official value for 10 sources) cannot be met
    with pytest.raises(ValueError, match="at most 2 sources"):
        fuse_depth_maps(depths, None, images, k, e, _all_pairs(3), progress=False)


def test_smoke():
    depths, images, k, e = _sphere(3, 16, 20)
    cloud = fuse_depth_maps(depths, None, images, k, e, _all_pairs(3), min_views=1, progress=False)
    assert isinstance(cloud, FusedCloud)
    assert cloud.points.dtype == np.float32 and cloud.points.shape[1] == 3
    assert cloud.colors.dtype == np.uint8 and cloud.colors.shape == cloud.points.shape
    assert cloud.view_index.shape == (len(cloud.points),) and len(cloud.points) > 0


@pytest.mark.parametrize("method", ["geometric", "dynamic"])
@pytest.mark.parametrize("average", ["depth", "points"])
def test_fused_ground_truth_lies_on_the_sphere(method, average):
    depths, images, k, e = _sphere(5, 72, 96)
    pairs = _all_pairs(5)
    cloud = fuse_depth_maps(
        depths, None, images, k, e, pairs, method=method, average=average, min_views=2, progress=False
    )
    error = _surface_error(cloud.points)
    assert len(cloud.points) > 0.8 * int((depths > 0).sum())
    # Bilinear depth between pixel centres cuts the sphere's chords: ~1e-4 of the radius at this scale.
    assert np.median(error) < 3e-4
    # The fixed thresholds bound how far an averaged point may stray; tight ones keep it on the surface.
    assert error.max() < 0.02
    if method == "geometric":
        tight = fuse_depth_maps(
            depths,
            None,
            images,
            k,
            e,
            pairs,
            average=average,
            min_views=2,
            pixel_threshold=0.1,
            depth_threshold=2e-4,
            progress=False,
        )
        assert len(tight.points) > 0.7 * len(cloud.points)
        assert _surface_error(tight.points).max() < 1e-3


def test_depth_average_stays_on_the_pixel_ray_and_colours_match():
    depths, images, k, e = _room(4, 24, 32)
    fused = list(
        iter_fused_views(
            lambda i: FusionView(depths[i], k[i], e[i], images[i]), _all_pairs(4), min_views=2, progress=False
        )
    )
    assert [f.view for f in fused] == [0, 1, 2, 3]
    for f in fused:
        assert isinstance(f, FusedView) and f.mask.shape == (24, 32) and f.mask.sum() == len(f.points)
        pixels, _ = project(torch.from_numpy(f.points).double()[None], k[f.view][None], e[f.view][None])
        rows, cols = np.nonzero(f.mask)
        np.testing.assert_allclose(pixels[0].numpy(), np.stack([cols, rows], -1), atol=2e-3)
        expected = np.round(images[f.view].numpy()[:, rows, cols].T * 255).astype(np.uint8)
        np.testing.assert_array_equal(f.colors, expected)


def test_depth_average_points_are_the_exact_lift_of_the_averaged_depth():
    depths, images, k, e = _room(4, 24, 32)
    gen = torch.Generator().manual_seed(1)
    noisy = (depths * (1 + 0.002 * torch.randn(depths.shape, generator=gen, dtype=torch.float64))).float()
    k32, e32 = k.float(), e.float()
    as_uint8 = (images * 255).round().to(torch.uint8)
    pairs = [(1, [0, 2, 3]), (3, [2, 1])]
    def load_view(i):
        return FusionView(noisy[i], k32[i], e32[i], as_uint8[i])

    fused = iter_fused_views(load_view, pairs, method="dynamic", min_views=2, progress=False)
    for (ref, srcs), f in zip(pairs, fused, strict=True):
        check = dynamic_consistency(
            noisy[ref][None], noisy[srcs][None], k32[ref][None], e32[ref][None], k32[srcs][None], e32[srcs][None],
            min_views=2,
        )
        rows, cols = np.nonzero(f.mask)
        assert len(rows) > 100
        # Naive reference: every kept pixel lifted in float64 through the inverse projection, rounded once.
        depth = check.depth[0].double().numpy()[rows, cols]
        projection = np.eye(4)
        projection[:3] = k32[ref].double().numpy() @ e32[ref].double().numpy()[:3]
        lifted = np.linalg.inv(projection) @ np.stack((cols * depth, rows * depth, depth, np.ones_like(depth)))
        np.testing.assert_array_max_ulp(f.points, lifted[:3].T.astype(np.float32), maxulp=1)
        # cameras.unproject in float32 agrees up to its own rounding.
        pixels = torch.from_numpy(np.stack((cols, rows), -1)).float()
        loose = unproject(pixels[None], check.depth[0][rows, cols][None], k32[ref][None], e32[ref][None])[0]
        np.testing.assert_allclose(f.points, loose.numpy(), rtol=0, atol=1e-5 * np.abs(lifted).max())
        np.testing.assert_array_equal(f.colors, as_uint8[ref].numpy()[:, rows, cols].T)


def test_masks_follow_the_consistency_functions():
    depths, images, k, e = _room(5, 20, 24)
    gen = torch.Generator().manual_seed(0)
    noisy = depths * (1 + 0.003 * torch.randn(depths.shape, generator=gen, dtype=torch.float64))
    confidence = torch.rand(depths.shape, generator=gen, dtype=torch.float64)
    pairs = [(2, [1, 3, 0]), (0, [1, 2, 3, 4])]
    for method, check in (("geometric", filter_depth), ("dynamic", dynamic_consistency)):
        for conf_threshold, sampling in ((None, "bilinear"), (0.4, "bilinear"), (0.4, "opencv")):
            fused = list(
                iter_fused_views(
                    lambda i: FusionView(noisy[i], k[i], e[i], images[i], confidence[i]),
                    pairs,
                    method=method,
                    conf_threshold=conf_threshold,
                    min_views=2,
                    sampling=sampling,
                    progress=False,
                )
            )
            for (ref, srcs), f in zip(pairs, fused, strict=True):
                expected = check(
                    noisy[ref][None],
                    noisy[srcs][None],
                    k[ref][None],
                    e[ref][None],
                    k[srcs][None],
                    e[srcs][None],
                    min_views=2,
                    sampling=sampling,
                ).mask[0]
                photo = confidence[ref] > conf_threshold if conf_threshold is not None else torch.ones_like(expected)
                np.testing.assert_array_equal(f.geo_mask, expected.numpy())
                np.testing.assert_array_equal(f.photo_mask, photo.numpy())
                np.testing.assert_array_equal(f.mask, (expected & photo).numpy())


@pytest.mark.parametrize("method", ["geometric", "dynamic"])
def test_confident_only_and_missing_depths_change_no_point(method):
    depths, images, k, e = _room(5, 20, 24)
    gen = torch.Generator().manual_seed(3)
    noisy = depths * (1 + 0.003 * torch.randn(depths.shape, generator=gen, dtype=torch.float64))
    noisy[:, 5:9, 3:11] = 0  # holes: pixels without a depth are left out of the check automatically
    confidence = torch.rand(depths.shape, generator=gen, dtype=torch.float64)
    pairs = [(2, [1, 3, 0]), (0, [1, 2, 3, 4])]
    options = dict(method=method, conf_threshold=0.4, min_views=2, progress=False)
    load = lambda i: FusionView(noisy[i], k[i], e[i], images[i], confidence[i])  # noqa: E731
    every = list(iter_fused_views(load, pairs, **options))
    confident = list(iter_fused_views(load, pairs, confident_only=True, **options))
    check = filter_depth if method == "geometric" else dynamic_consistency
    for (ref, srcs), a, b in zip(pairs, every, confident, strict=True):
        unmasked = check(noisy[ref][None], noisy[srcs][None], k[ref][None], e[ref][None], k[srcs][None],
                         e[srcs][None], min_views=2).mask[0].numpy()
        np.testing.assert_array_equal(a.geo_mask, unmasked)  # the automatic subset changes no mask
        assert a.mask.any() and (a.geo_mask & ~a.photo_mask).any()
        np.testing.assert_array_equal(b.geo_mask, a.geo_mask & a.photo_mask)
        for field in ("points", "colors", "mask", "photo_mask"):
            np.testing.assert_array_equal(getattr(b, field), getattr(a, field), err_msg=field)
    clouds = [fuse_views(load, pairs, **options), fuse_views(load, pairs, confident_only=False, **options)]
    for field in FusedCloud._fields:
        np.testing.assert_array_equal(getattr(clouds[0], field), getattr(clouds[1], field), err_msg=field)


def test_loader_streams_and_matches_in_memory():
    depths, images, k, e = _room(6, 16, 20)
    pairs = [(i, [(i + 1) % 6, (i + 2) % 6, (i + 5) % 6]) for i in range(6)]
    alive: list[weakref.ref] = []
    loads: list[int] = []

    def load_view(i):
        loads.append(i)
        depth = depths[i].clone()
        alive.append(weakref.ref(depth))
        return FusionView(depth, k[i], e[i], images[i])

    most = 0
    for _ in iter_fused_views(load_view, pairs, min_views=2, progress=False):
        most = max(most, sum(ref() is not None for ref in alive))
    assert most <= 4  # the reference and its three sources
    assert len(loads) < 4 * len(pairs)  # views shared by consecutive entries are not reloaded
    streamed = fuse_views(load_view, pairs, min_views=2, progress=False)
    in_memory = fuse_depth_maps(depths, None, images, k, e, pairs, min_views=2, progress=False)
    for a, b in zip(streamed, in_memory, strict=True):
        np.testing.assert_array_equal(a, b)
    counts = [f.mask.sum() for f in iter_fused_views(load_view, pairs, min_views=2, progress=False)]
    np.testing.assert_array_equal(np.bincount(in_memory.view_index, minlength=6), counts)


def test_float32_and_float64_agree():
    pairs = _all_pairs(4)
    d64, i64, k64, e64 = _sphere(4, 32, 40)
    d32, i32, k32, e32 = _sphere(4, 32, 40, torch.float32)
    c64 = fuse_depth_maps(d64, None, i64, k64, e64, pairs, min_views=2, progress=False)
    c32 = fuse_depth_maps(d32, None, i32, k32, e32, pairs, min_views=2, progress=False)
    assert c64.points.dtype == c32.points.dtype == np.float32
    assert abs(len(c64.points) - len(c32.points)) <= 0.01 * len(c64.points)
    assert np.median(_surface_error(c32.points)) < 1e-3


def test_defaults_and_uint8_images():
    depths, images, k, e = _sphere(6, 16, 20)
    pairs = _all_pairs(6)
    as_uint8 = (images * 255).round().to(torch.uint8)
    geometric = fuse_depth_maps(depths, None, as_uint8, k, e, pairs, progress=False)  # min_views 5
    loose = fuse_depth_maps(depths, None, as_uint8, k, e, pairs, min_views=1, progress=False)
    dynamic = fuse_depth_maps(depths, None, as_uint8, k, e, pairs, method="dynamic", progress=False)
    assert 0 < len(geometric.points) < len(loose.points)
    assert len(dynamic.points) > 0
    white = fuse_depth_maps(depths, None, None, k, e, pairs, min_views=1, progress=False)
    assert (white.colors == 255).all() and len(white.points) == len(loose.points)


def test_reference_without_sources_and_progress_bar(capsys):
    depths, images, k, e = _sphere(3, 12, 14)
    cloud = fuse_depth_maps(depths, None, images, k, e, [(0, []), (1, [0, 2])], min_views=1)
    assert set(np.unique(cloud.view_index)) == {1}
    assert "fusing" in capsys.readouterr().err
    empty = fuse_depth_maps(depths, None, images, k, e, [], progress=False)
    assert empty.points.shape == (0, 3) and empty.colors.shape == (0, 3) and empty.view_index.shape == (0,)


def test_bad_inputs_raise():
    depths, images, k, e = _sphere(3, 12, 14)
    pairs = _all_pairs(3)
    with pytest.raises(ValueError, match="images"):
        fuse_depth_maps(depths, None, images[:, :2], k, e, pairs, progress=False)
    with pytest.raises(ValueError, match="dimension V"):
        fuse_depth_maps(depths, None, images, k[:2], e, pairs, progress=False)
    with pytest.raises(ValueError, match="confidences"):
        fuse_depth_maps(depths, depths[:, :5], images, k, e, pairs, progress=False)
    with pytest.raises(ValueError, match="out of range"):
        fuse_depth_maps(depths, None, images, k, e, [(0, [3])], min_views=1, progress=False)
    with pytest.raises(ValueError, match="method"):
        fuse_depth_maps(depths, None, images, k, e, pairs, method="gipuma", progress=False)
    with pytest.raises(ValueError, match="average"):
        fuse_depth_maps(depths, None, images, k, e, pairs, average="median", progress=False)
    with pytest.raises(ValueError, match="sampling: expected one of bilinear, opencv"):
        fuse_depth_maps(depths, None, images, k, e, pairs, sampling="cubic", progress=False)
    with pytest.raises(ValueError, match="min_views"):
        fuse_depth_maps(depths, None, images, k, e, pairs, min_views=0, progress=False)

    def uneven(i):
        return FusionView(depths[i] if i else depths[i][:, :10], k[i], e[i])

    with pytest.raises(ValueError, match="view 1: depth"):
        fuse_views(uneven, [(0, [1])], min_views=1, progress=False)
    with pytest.raises(ValueError, match="view 2: intrinsics"):
        fuse_views(lambda i: FusionView(depths[i], k[i][:2], e[i]), [(2, [0])], min_views=1, progress=False)
    with pytest.raises(ValueError, match="view 0: expected a FusionView"):
        fuse_views(lambda i: depths[i], [(0, [1])], min_views=1, progress=False)
