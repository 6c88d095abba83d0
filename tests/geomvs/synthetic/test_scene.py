import numpy as np
import pytest
import torch
import trimesh

from geomvs.synthetic.mesh import MeshObject
from geomvs.synthetic.scene import Box, Lighting, Plane, Scene, Sphere
from geomvs.synthetic.textures import constant_texture


def _random_rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _rays_towards(target, count, seed, spread=60.0, distance=500.0):
    rng = np.random.default_rng(seed)
    origins = target + rng.normal(size=(count, 3)) * 20.0 + np.array([0.0, -distance, 0.3 * distance])
    aim = target + rng.uniform(-spread, spread, (count, 3))
    return origins, (aim - origins) * rng.uniform(0.5, 2.0, (count, 1))


def test_plane_intersection_closed_form():
    plane = Plane((0, 0, 100), (1, 0, 0), (0, 1, 0), (50, 20))
    dirs = np.array([[0.1, 0.05, 1.0], [0.6, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]).T
    t, face = plane.intersect(np.zeros(3), dirs)
    assert t[0] == 100.0 and np.all(face == 0)
    assert np.isinf(t[1]) and np.isinf(t[2]) and np.isinf(t[3])  # outside, behind, parallel
    assert plane.area == 4000.0


def test_plane_axes_are_orthonormalised_and_validated():
    plane = Plane((0, 0, 0), (2, 0, 0), (1, 1, 0), (1, 1))
    np.testing.assert_allclose(plane.axis_v, [0, 1, 0])
    np.testing.assert_allclose(plane.normal, [0, 0, 1])
    with pytest.raises(ValueError, match="non-parallel"):
        Plane((0, 0, 0), (1, 0, 0), (2, 0, 0), (1, 1))
    with pytest.raises(ValueError, match="half_size"):
        Plane((0, 0, 0), (1, 0, 0), (0, 1, 0), (1, -1))
    with pytest.raises(ValueError, match="albedo"):
        Plane((0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1), albedo=2.0)


def test_sphere_intersection_closed_form():
    sphere = Sphere((0, 0, 600), 80)
    dirs = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 3.0], [0.5, 0.0, 1.0]]).T
    t, _ = sphere.intersect(np.zeros(3), dirs)
    assert t[0] == 520.0
    assert t[1] == pytest.approx(520.0 / 3.0, rel=1e-15)
    assert np.isinf(t[2])
    # From the inside the far side is hit.
    t_in, _ = sphere.intersect(np.array([0.0, 0.0, 600.0]), np.array([[1.0], [0.0], [0.0]]))
    assert t_in[0] == pytest.approx(80.0, rel=1e-15)
    with pytest.raises(ValueError, match="radius"):
        Sphere((0, 0, 0), 0.0)


@pytest.mark.parametrize("count", [1, 5, 300])
def test_box_agrees_with_trimesh_ray_casting(count):
    rot = _random_rotation(count)
    centre = np.array([10.0, 20.0, 30.0])
    half = np.array([40.0, 25.0, 60.0])
    box = Box(centre, half, rot)
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rot, centre
    mesh = trimesh.creation.box(extents=2 * half, transform=transform)
    origins, dirs = _rays_towards(centre, count, seed=count, spread=60.0 if count > 1 else 5.0)
    t, face = box.intersect(origins.T, dirs.T)
    locations, index_ray, index_tri = trimesh.ray.ray_triangle.RayMeshIntersector(mesh).intersects_location(
        origins, dirs, multiple_hits=False
    )
    hit = np.isfinite(t)
    assert hit.any()
    assert set(index_ray.tolist()) == set(np.flatnonzero(hit).tolist())
    np.testing.assert_allclose(origins[index_ray] + t[index_ray, None] * dirs[index_ray], locations, atol=1e-8)
    points = (origins + np.where(hit, t, 0)[:, None] * dirs).T
    normals = box.normals(points[:, index_ray], face[index_ray]).T
    np.testing.assert_allclose(normals, mesh.face_normals[index_tri], atol=1e-9)


def test_box_from_inside_and_parallel_rays():
    box = Box((0, 0, 0), (10, 20, 30))
    dirs = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 2.0]]).T
    t, face = box.intersect(np.zeros(3), dirs)
    np.testing.assert_allclose(t, [10.0, 20.0, 15.0])
    np.testing.assert_array_equal(face, [1, 2, 5])
    # Parallel to a slab, outside it: miss; exactly on its boundary plane: counts as inside.
    t_out, _ = box.intersect(np.array([0.0, 25.0, -100.0]), np.array([[0.0], [0.0], [1.0]]))
    t_edge, _ = box.intersect(np.array([0.0, 20.0, -100.0]), np.array([[0.0], [0.0], [1.0]]))
    assert np.isinf(t_out[0]) and t_edge[0] == 70.0
    with pytest.raises(ValueError, match="rotation"):
        Box((0, 0, 0), (1, 1, 1), np.diag([1.0, 1.0, -1.0]))


def test_mesh_object_matches_analytic_box():
    rot = _random_rotation(5)
    centre, half = np.array([0.0, 0.0, 50.0]), np.array([30.0, 45.0, 20.0])
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rot, centre
    mesh_obj = MeshObject(trimesh.creation.box(extents=2 * half, transform=transform))
    box = Box(centre, half, rot)
    origins, dirs = _rays_towards(centre, 200, seed=9)
    t_mesh, tri = mesh_obj.intersect(origins.T, dirs.T)
    t_box, face = box.intersect(origins.T, dirs.T)
    np.testing.assert_array_equal(np.isfinite(t_mesh), np.isfinite(t_box))
    hit = np.isfinite(t_box)
    np.testing.assert_allclose(t_mesh[hit], t_box[hit], rtol=1e-12)
    points = (origins + np.where(hit, t_box, 0)[:, None] * dirs).T[:, hit]
    np.testing.assert_allclose(mesh_obj.normals(points, tri[hit]), box.normals(points, face[hit]), atol=1e-9)
    assert mesh_obj.area == pytest.approx(box.area)
    uvw = mesh_obj.texture_coords(points, box.normals(points, face[hit]), tri[hit])
    assert len(uvw) == 3 and np.allclose(sum(w for _, w in uvw), 1.0)
    with pytest.raises(ValueError, match="mapping"):
        MeshObject(mesh_obj.mesh, mapping="spherical")
    with pytest.raises(ValueError, match="trimesh"):
        MeshObject(np.zeros((3, 3)))


def test_sample_surface_lies_on_the_surfaces():
    rot = _random_rotation(2)
    sphere = Sphere((100, 0, 0), 30)
    box = Box((-100, 0, 0), (10, 20, 30), rot)
    plane = Plane((0, 200, 0), (1, 1, 0), (0, 0, 1), (40, 15))
    mesh = MeshObject(trimesh.creation.icosphere(subdivisions=1, radius=25.0))
    scene = Scene([sphere, box, plane, mesh])
    points = scene.sample_surface(4000, seed=3).numpy()
    assert points.shape == (4000, 3)
    on_sphere = np.abs(np.linalg.norm(points - sphere.centre, axis=1) - 30) < 1e-9
    local = (points - box.centre) @ rot
    on_box = (np.abs(np.abs(local) - box.half_size).min(axis=1) < 1e-9) & (np.abs(local) <= box.half_size + 1e-9).all(1)
    rel = points - plane.centre
    on_plane = (np.abs(rel @ plane.normal) < 1e-9) & (np.abs(rel @ plane.axis_u) <= 40 + 1e-9)
    on_mesh = np.abs(trimesh.proximity.signed_distance(mesh.mesh, points)) < 1e-6
    assert np.all(on_sphere | on_box | on_plane | on_mesh)
    areas = np.array([o.area for o in scene.objects])
    counts = np.array([on_sphere.sum(), on_box.sum(), on_plane.sum(), on_mesh.sum()])
    np.testing.assert_allclose(counts / 4000, areas / areas.sum(), atol=0.03)


def test_sample_surface_seed_and_cardinality():
    scene = Scene([Sphere((0, 0, 0), 10), Plane((0, 0, -20), (1, 0, 0), (0, 1, 0), (30, 30))])
    torch.testing.assert_close(scene.sample_surface(50, seed=1), scene.sample_surface(50, seed=1))
    assert not torch.equal(scene.sample_surface(50, seed=1), scene.sample_surface(50, seed=2))
    for count in (0, 1, 17):
        assert scene.sample_surface(count).shape == (count, 3)
    with pytest.raises(ValueError, match="count"):
        scene.sample_surface(-1)


def test_scene_nearest_hit_and_validation():
    far, near = Sphere((0, 0, 500), 80), Sphere((0, 0, 200), 20)
    scene = Scene([far, near])
    t, obj, face = scene.intersect(np.zeros((3, 3)), np.array([[0, 0, 1.0], [0.12, 0, 1.0], [0, 1.0, 0]]))
    np.testing.assert_allclose(t[:2], [180.0, far.intersect(np.zeros(3), np.array([[0.12], [0], [1.0]]))[0][0]])
    np.testing.assert_array_equal(obj, [1, 0, -1])
    assert np.isinf(t[2])
    with pytest.raises(ValueError, match="objects"):
        Scene([])
    with pytest.raises(ValueError, match="directions"):
        scene.intersect(np.zeros((3, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="background"):
        Scene([far], background=(2, 0, 0))


def test_lighting_is_lambertian_and_validated():
    light = Lighting([(0, 0, 2), (1, 0, 0)], [0.5, 0.2], 0.3)
    np.testing.assert_allclose(light.directions, [[0, 0, 1], [1, 0, 0]])
    normals = np.array([[0, 0, 1.0], [np.sin(0.3), 0, np.cos(0.3)], [0, 0, -1.0]]).T
    np.testing.assert_allclose(light.shade(normals), [0.8, 0.3 + 0.5 * np.cos(0.3) + 0.2 * np.sin(0.3), 0.3])
    with pytest.raises(ValueError, match="ambient"):
        Lighting((0, 0, 1), 0.8, 0.3)
    with pytest.raises(ValueError, match="directions"):
        Lighting((0, 0, 0), 0.5)
    assert constant_texture((1, 1, 1)).size == 1
