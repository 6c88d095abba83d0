"""Random synthetic scenes: a floor, a backdrop and textured objects, all drawn from one seed."""

from __future__ import annotations

import numpy as np

from .scene import Box, Lighting, Plane, Primitive, Scene, Sphere
from .textures import random_texture

__all__ = ["random_scene"]


_ATTEMPTS = 300


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    quaternion = rng.standard_normal(4)
    w, x, y, z = quaternion / np.linalg.norm(quaternion)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_scene(
    seed: int,
    *,
    num_objects: int = 6,
    num_lights: int = 7,
    radius: float = 110.0,
    floor: float = -90.0,
    backdrop: float = 260.0,
    texture_size: int = 256,
    checker_share: float = 0.1,
) -> Scene:
    """A varied scene by seed: a floor, a backdrop and spheres, boxes and cards around the origin.

    Made for :func:`~geomvs.synthetic.ring_cameras` with its defaults (cameras on the -y side,
    600 mm away, looking at the origin): the floor ``z = floor`` and the backdrop wall
    ``y = backdrop`` are large enough to fill every view, so each pixel sees a surface.
    Objects stand on the floor or float above it, within ``radius`` of the z axis and without
    touching each other (bounding spheres are kept apart; an object that finds no room even
    after shrinking is left out, so crowded requests may return fewer objects). Lighting
    set-up 0 comes from above the cameras; the others move the light around, like DTU's seven.

    Args:
        seed: random seed; equal seeds give identical scenes.
        num_objects: number of objects besides floor and backdrop (the first three are a
            sphere, a box and a card, the rest drawn at random).
        num_lights: number of lighting set-ups.
        radius: objects' centres lie within this distance (mm) of the z axis.
        floor: height of the floor plane (mm).
        backdrop: y coordinate of the backdrop wall (mm).
        texture_size: side of each texture in texels (a power of two).
        checker_share: probability that a surface gets checkers (:func:`~geomvs.synthetic.random_texture`).

    Returns:
        The scene.

    Raises:
        ValueError: for a negative object count or fewer than one light.
    """
    if int(num_objects) < 0 or int(num_lights) < 1:
        raise ValueError(f"num_objects, num_lights: expected >= 0 and >= 1, got {num_objects}, {num_lights}")
    rng = np.random.default_rng(seed)

    def texture_kwargs() -> dict:
        tex = random_texture(int(rng.integers(2**31)), size=texture_size, checker_share=checker_share)
        return {"texture": tex, "albedo": float(rng.uniform(0.75, 1.0)), "tile": float(rng.uniform(60.0, 200.0))}

    objects: list[Primitive] = [
        Plane((0.0, 0.0, floor), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (1600.0, 1600.0), **texture_kwargs()),
        Plane((0.0, backdrop, floor + 1200.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (1600.0, 1200.0), **texture_kwargs()),
    ]
    kinds = ["sphere", "box", "card"][: int(num_objects)]
    kinds += list(rng.choice(["sphere", "box", "card"], size=max(0, int(num_objects) - 3)))
    placed: list[tuple[np.ndarray, float]] = []
    for kind in rng.permutation(kinds):
        for attempt in range(_ATTEMPTS):
            # Crowded scenes get smaller objects rather than overlapping ones.
            shrink = 0.99**attempt
            polar = radius * np.sqrt(rng.random()), rng.uniform(0.0, 2.0 * np.pi)
            xy = polar[0] * np.array([np.cos(polar[1]), np.sin(polar[1])])
            lift = 0.0 if rng.random() < 0.5 else float(rng.uniform(10.0, 120.0))
            if kind == "sphere":
                size = float(rng.uniform(25.0, 60.0)) * shrink
                extent_z, bound = size, size
            elif kind == "box":
                half = rng.uniform(20.0, 55.0, 3) * shrink
                rot = _yaw(float(rng.uniform(0, 2 * np.pi))) if lift == 0.0 else _random_rotation(rng)
                extent_z, bound = float(np.abs(rot[2]) @ half), float(np.linalg.norm(half))
            else:
                half = rng.uniform(30.0, 70.0, 2) * shrink
                # Cards face the cameras' side (-y, from above), within about 55 degrees of -y.
                normal = np.array([rng.uniform(-0.8, 0.8), -1.0, rng.uniform(0.0, 1.2)])
                normal /= np.linalg.norm(normal)
                base_u = np.cross((0.0, 0.0, 1.0), normal)
                base_u /= np.linalg.norm(base_u)
                base_v = np.cross(normal, base_u)
                spin = float(rng.uniform(0, np.pi))
                axis_u = np.cos(spin) * base_u + np.sin(spin) * base_v
                axis_v = np.cross(normal, axis_u)
                extent_z = abs(axis_u[2]) * half[0] + abs(axis_v[2]) * half[1]
                bound = float(np.linalg.norm(half))
                lift = max(lift, 5.0)
            centre = np.array([xy[0], xy[1], floor + lift + extent_z])
            if all(np.linalg.norm(centre - c) > bound + b + 2.0 for c, b in placed):
                break
        else:
            continue
        placed.append((centre, bound))
        if kind == "sphere":
            objects.append(Sphere(centre, size, **texture_kwargs()))
        elif kind == "box":
            objects.append(Box(centre, half, rot, **texture_kwargs()))
        else:
            objects.append(Plane(centre, axis_u, axis_v, half, **texture_kwargs()))
    lights = []
    for k in range(int(num_lights)):
        azimuth = np.radians(-90.0 + (0.0 if k == 0 else 360.0 * k / num_lights + rng.uniform(-15, 15)))
        elevation = np.radians(60.0 if k == 0 else rng.uniform(35.0, 80.0))
        direction = (np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation))
        ambient = float(rng.uniform(0.25, 0.4))
        lights.append(Lighting(direction, 1.0 - ambient, ambient))
    return Scene(objects, lights=lights)
