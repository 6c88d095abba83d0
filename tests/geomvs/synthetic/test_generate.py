import numpy as np
import pytest

from geomvs.synthetic import Box, Plane, Sphere, random_scene


def _describe(scene):
    return [(type(o).__name__, o.bounding_sphere[0].tolist(), o.bounding_sphere[1]) for o in scene.objects]


def test_random_scene_is_deterministic_by_seed():
    a, b, c = random_scene(3, texture_size=32), random_scene(3, texture_size=32), random_scene(4, texture_size=32)
    assert _describe(a) == _describe(b)
    assert _describe(a) != _describe(c)
    for x, y in zip(a.objects, b.objects):
        np.testing.assert_array_equal(x.texture.image, y.texture.image)
    np.testing.assert_array_equal(a.lights[3].directions, b.lights[3].directions)


@pytest.mark.parametrize("num_objects", [0, 1, 3, 8])
def test_random_scene_cardinality(num_objects):
    scene = random_scene(0, num_objects=num_objects, num_lights=2, texture_size=32)
    assert len(scene.objects) == num_objects + 2 and len(scene.lights) == 2
    kinds = {type(o) for o in scene.objects[2:]}
    if num_objects >= 3:
        assert kinds == {Sphere, Box, Plane}


@pytest.mark.parametrize("seed", range(4))
def test_random_scene_objects_are_apart_and_above_the_floor(seed):
    scene = random_scene(seed, floor=-90.0, texture_size=32)
    objects = scene.objects[2:]
    for i, first in enumerate(objects):
        for second in objects[i + 1:]:
            (c1, r1), (c2, r2) = first.bounding_sphere, second.bounding_sphere
            assert np.linalg.norm(c1 - c2) > r1 + r2
    for obj in objects:
        points = obj.sample_surface(500, np.random.default_rng(0))
        assert points[:, 2].min() >= -90.0 - 1e-9
        assert np.hypot(*obj.bounding_sphere[0][:2]) <= 110.0 + 1e-9
        assert 0.0 <= obj.albedo.min() and obj.albedo.max() <= 1.0


def test_random_scene_errors():
    with pytest.raises(ValueError, match="num_objects"):
        random_scene(0, num_objects=-1)
    with pytest.raises(ValueError, match="num_lights"):
        random_scene(0, num_lights=0)


def test_random_scene_checker_share_changes_textures_only():
    plain, checkered = random_scene(5, texture_size=32), random_scene(5, texture_size=32, checker_share=1.0)
    assert _describe(plain) == _describe(checkered)  # same geometry, lights and tiles
    assert all(o.texture.name.startswith("checker") for o in checkered.objects)
    assert [o.tile for o in plain.objects] == [o.tile for o in checkered.objects]
