import math

import numpy as np
import pytest
import torch
import trimesh

from geomvs.synthetic import (
    Box,
    Lighting,
    MeshObject,
    Plane,
    Scene,
    Sphere,
    constant_texture,
    depth_range,
    intrinsics_matrix,
    look_at,
    noise_texture,
    pixel_rays,
    random_scene,
    render,
    ring_cameras,
)

H, W = 24, 32


def _identity_camera(focal=40.0, principal=(15.5, 11.5), views=1):
    k = intrinsics_matrix(focal, height=H, width=W, principal=principal).expand(views, 3, 3)
    return k, torch.eye(4, dtype=torch.float64).expand(views, 4, 4)


def _unproject(depths, intrinsics, extrinsics):
    """World points (V, H, W, 3) from z-depth maps, K^-1 and E^-1, written independently of render."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1)
    cam = depths.double()[..., None] * torch.einsum("vij,hwj->vhwi", torch.linalg.inv(intrinsics), pix)
    homogeneous = torch.cat([cam, torch.ones_like(cam[..., :1])], dim=-1)
    world = torch.einsum("vij,vhwj->vhwi", torch.linalg.inv(extrinsics), homogeneous)
    return world[..., :3]


def test_fronto_parallel_plane_depth_is_exact():
    d = 437.25
    scene = Scene([Plane((3.0, -2.0, d), (1, 0, 0), (0, 1, 0), (120.0, 60.0))])
    k, e = _identity_camera()
    out = render(scene, k, e, H, W)
    x = (torch.arange(W, dtype=torch.float64) - 15.5) / 40.0 * d
    y = (torch.arange(H, dtype=torch.float64) - 11.5) / 40.0 * d
    inside = ((y[:, None] - -2.0).abs() <= 60.0) & ((x[None, :] - 3.0).abs() <= 120.0)
    assert 0 < int(inside.sum()) < H * W
    assert torch.equal(out.mask[0], inside)
    assert torch.all(out.depths[0][inside] == d) and torch.all(out.depths[0][~inside] == 0)
    assert torch.all(out.images[0][:, ~inside] == 0)
    facing_camera = torch.tensor([[0.0], [0.0], [-1.0]]).expand(3, int(inside.sum()))
    torch.testing.assert_close(out.normals[0][:, inside], facing_camera)


def test_sphere_depth_at_centre_pixel_and_closed_form():
    radius, dist = 70.0, 512.0
    eye = torch.tensor([200.0, -400.0, 250.0], dtype=torch.float64)
    centre = eye + dist * torch.nn.functional.normalize(torch.tensor([-0.3, 1.0, -0.4], dtype=torch.float64), dim=0)
    e = look_at(eye, centre)[None]
    k, _ = _identity_camera()
    out = render(Scene([Sphere(centre.tolist(), radius)]), k, e, H, W, dtype=torch.float64)
    # The principal point (15.5, 11.5) lies between pixels, so an integer one puts a pixel on the centre.
    k_int = intrinsics_matrix(40.0, height=H, width=W, principal=(16.0, 12.0))[None]
    out_int = render(Scene([Sphere(centre.tolist(), radius)]), k_int, e, H, W, dtype=torch.float64)
    assert out_int.depths[0, 12, 16].item() == pytest.approx(dist - radius, abs=1e-9)
    # Every pixel against the quadratic solved here, with ray direction (x, y, 1).
    for v, u in [(0, 0), (12, 16), (5, 20), (14, 9)]:
        direction = np.array([(u - 15.5) / 40.0, (v - 11.5) / 40.0, 1.0])
        centre_cam = np.array([0.0, 0.0, dist])  # the camera looks at the centre
        a = direction @ direction
        b = -2.0 * direction @ centre_cam
        c = centre_cam @ centre_cam - radius**2
        disc = b * b - 4 * a * c
        expected = (-b - math.sqrt(disc)) / (2 * a) if disc >= 0 else 0.0
        assert out.depths[0, v, u].item() == pytest.approx(expected, abs=1e-8)


def test_unprojected_depths_land_on_the_surfaces():
    sphere = Sphere((10.0, 20.0, 30.0), 80.0, texture=noise_texture(0, size=32))
    floor = Plane((0, 0, -50.0), (1, 0, 0), (0, 1, 0), (2000, 2000), texture=noise_texture(1, size=32))
    rig = ring_cameras(3, height=H, width=W, focal=40.0, seed=5)
    out = render(Scene([sphere, floor]), rig.intrinsics, rig.extrinsics, H, W, dtype=torch.float64)
    assert bool(out.mask.all())
    points = _unproject(out.depths, rig.intrinsics, rig.extrinsics).numpy()
    on_sphere = np.abs(np.linalg.norm(points - sphere.centre, axis=-1) - 80.0)
    on_floor = np.abs(points[..., 2] + 50.0)
    assert np.minimum(on_sphere, on_floor).max() < 1e-9
    assert (on_sphere < 1e-9).sum() > 50
    # Normals, in the camera frame, are the sphere's radial direction and face the camera.
    world_n = torch.einsum("vji,vjhw->vhwi", rig.extrinsics[:, :3, :3], out.normals).numpy()
    radial = (points - sphere.centre) / 80.0
    sel = on_sphere < 1e-9
    np.testing.assert_allclose(world_n[sel], radial[sel], atol=1e-9)


def test_box_render_agrees_with_mesh_render():
    rot = trimesh.transformations.rotation_matrix(0.7, [1.0, 2.0, 0.5])[:3, :3]
    centre, half = np.array([0.0, 0.0, 20.0]), np.array([60.0, 40.0, 50.0])
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rot, centre
    rig = ring_cameras(2, height=H, width=W, focal=40.0, seed=1)
    box = render(Scene([Box(centre, half, rot)]), *rig, dtype=torch.float64)
    mesh_obj = MeshObject(trimesh.creation.box(extents=2 * half, transform=transform))
    mesh = render(Scene([mesh_obj]), *rig, dtype=torch.float64)
    both = box.mask & mesh.mask
    assert int((box.mask ^ mesh.mask).sum()) <= 2 and int(both.sum()) > 100
    torch.testing.assert_close(box.depths[both], mesh.depths[both], atol=1e-9, rtol=0)
    torch.testing.assert_close(box.normals.permute(1, 0, 2, 3)[:, both], mesh.normals.permute(1, 0, 2, 3)[:, both])


def test_lambertian_shading_closed_form():
    grey = constant_texture((0.5, 0.6, 0.7))
    tilt = 0.6
    facing = Plane((-60.0, 0.0, 300.0), (1, 0, 0), (0, 1, 0), (40.0, 60.0), texture=grey, albedo=0.9)
    axis_u = (math.cos(tilt), 0, math.sin(tilt))
    tilted = Plane((60.0, 0.0, 300.0), axis_u, (0, 1, 0), (40.0, 60.0), texture=grey, albedo=0.9)
    light = Lighting((0.0, 0.0, -1.0), 0.75, 0.25)
    k, e = _identity_camera(focal=20.0)
    out = render(Scene([facing, tilted], lights=[light]), k, e, H, W)
    img = out.images[0]
    assert img.min() >= 0 and img.max() <= 1
    assert bool(out.mask[0, H // 2, 11]) and bool(out.mask[0, H // 2, 20])
    left, right = img[:, H // 2, 11], img[:, H // 2, 20]
    albedo = 0.9 * torch.tensor([0.5, 0.6, 0.7])
    torch.testing.assert_close(left, albedo * (0.25 + 0.75))
    torch.testing.assert_close(right, albedo * (0.25 + 0.75 * math.cos(tilt)))
    assert bool((left > right).all())


def test_lights_change_images_not_geometry():
    scene = random_scene(3, num_objects=4, num_lights=3, texture_size=32)
    rig = ring_cameras(2, height=H, width=W, focal=54.0)
    first, second = render(scene, *rig, light=0), render(scene, *rig, light=2)
    assert torch.equal(first.depths, second.depths)
    assert (first.images - second.images).abs().max() > 0.05
    with pytest.raises(ValueError, match="light"):
        render(scene, *rig, light=3)


def test_render_is_deterministic_by_seed():
    rig = ring_cameras(2, height=H, width=W, focal=54.0)
    a = render(random_scene(1, texture_size=32), *rig)
    b = render(random_scene(1, texture_size=32), *rig)
    c = render(random_scene(2, texture_size=32), *rig)
    assert torch.equal(a.images, b.images) and torch.equal(a.depths, b.depths)
    assert not torch.equal(a.images, c.images) and not torch.equal(a.depths, c.depths)


@pytest.mark.parametrize("views", [1, 2, 3])
def test_render_cardinality_and_dtypes(views):
    rig = ring_cameras(views, height=H, width=W, focal=54.0)
    scene = random_scene(0, num_objects=3, texture_size=32)
    out = render(scene, *rig, return_normals=False)
    assert out.images.shape == (views, 3, H, W) and out.images.dtype == torch.float32
    assert out.depths.shape == (views, H, W) and out.mask.dtype == torch.bool
    assert out.normals is None
    assert torch.equal(out.mask, out.depths > 0)
    out64 = render(scene, *rig, dtype=torch.float64)
    assert out64.depths.dtype == torch.float64 and out64.normals.shape == (views, 3, H, W)
    lengths = out64.normals.norm(dim=1)[out64.mask]
    torch.testing.assert_close(lengths, torch.ones_like(lengths))


def test_mipmap_only_filters_textures():
    rig = ring_cameras(1, height=H, width=W, focal=54.0)
    scene = random_scene(4, num_objects=3, texture_size=64)
    sharp, filtered = render(scene, *rig, mipmap=False), render(scene, *rig)
    assert torch.equal(sharp.depths, filtered.depths)
    assert filtered.images.min() >= 0 and filtered.images.max() <= 1
    # Pre-filtering lowers the pixel-to-pixel variance of minified textures.
    assert filtered.images.diff(dim=-1).abs().mean() < sharp.images.diff(dim=-1).abs().mean()


def test_pixel_rays_follow_the_inverse_intrinsics():
    rig = ring_cameras(2, height=H, width=W, seed=2)
    k = rig.intrinsics.clone()
    k[:, 0, 1] = 0.3  # skew
    centres, dirs = pixel_rays(k, rig.extrinsics, H, W)
    assert centres.shape == (2, 3) and dirs.shape == (2, 3, H, W)
    cam = np.einsum("vij,vjhw->vihw", rig.extrinsics[:, :3, :3].numpy(), dirs)
    np.testing.assert_allclose(cam[:, 2], 1.0, atol=1e-15)
    for view, (v, u) in [(0, (3, 7)), (1, (20, 30))]:
        expected = np.linalg.inv(k[view].numpy()) @ np.array([u, v, 1.0])
        np.testing.assert_allclose(cam[view, :, v, u], expected / expected[2], atol=1e-12)
    np.testing.assert_allclose(centres, -np.einsum("vji,vj->vi", rig.extrinsics[:, :3, :3], rig.extrinsics[:, :3, 3]))


def test_depth_range_matches_rendered_depths():
    rig = ring_cameras(3, height=H, width=W, focal=54.0)
    scene = random_scene(5, texture_size=32)
    out = render(scene, *rig, dtype=torch.float64)
    lo, hi = depth_range(scene, *rig)
    assert lo.shape == (3,) and lo.dtype == torch.float64
    torch.testing.assert_close(lo, torch.stack([d[d > 0].min() for d in out.depths]))
    torch.testing.assert_close(hi, out.depths.flatten(1).max(dim=1).values)
    nothing = depth_range(Scene([Sphere((0, 0, -10000), 1.0)]), *rig)
    assert torch.equal(nothing[0], torch.zeros(3, dtype=torch.float64))


def test_render_input_errors():
    scene = Scene([Sphere((0, 0, 300), 50)])
    k, e = _identity_camera(views=2)
    with pytest.raises(ValueError, match="intrinsics"):
        render(scene, k[0], e, H, W)
    with pytest.raises(ValueError, match="dimension V"):
        render(scene, k, e[:1], H, W)
    bad_k = k.clone()
    bad_k[:, 2, 0] = 0.1
    with pytest.raises(ValueError, match="upper-triangular"):
        render(scene, bad_k, e, H, W)
    bad_e = e.clone()
    bad_e[:, 0, 0] = 2.0
    with pytest.raises(ValueError, match="rigid"):
        render(scene, k, bad_e, H, W)
    nan_e = e.clone()
    nan_e[:, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        render(scene, k, nan_e, H, W)
    with pytest.raises(ValueError, match="height, width"):
        render(scene, k, e, 0, W)


def test_dtu_sized_random_scene_renders():
    rig = ring_cameras(49, height=128, width=160)
    out = render(random_scene(0), *rig)
    assert out.images.shape == (49, 3, 128, 160)
    assert bool(out.mask.all())
    assert 350.0 < float(out.depths.min()) and float(out.depths.max()) < 1500.0
    assert out.images.std() > 0.05


def test_view_culling_matches_brute_force_intersection():
    rig = ring_cameras(4, height=H, width=W, focal=54.0, seed=3)
    scene = random_scene(6, num_objects=8, texture_size=32)
    out = render(scene, *rig, dtype=torch.float64)
    centres, dirs = pixel_rays(rig.intrinsics, rig.extrinsics, H, W)
    origins = np.repeat(centres, H * W, axis=0)
    t, obj, _ = scene.intersect(origins, dirs.transpose(0, 2, 3, 1).reshape(-1, 3))
    expected = torch.from_numpy(np.where(obj >= 0, t, 0.0).reshape(4, H, W))
    assert torch.equal(out.depths, expected)
    assert len(set(obj.tolist())) > 4
