"""Textured primitives, lighting and scenes with exact, analytic ray intersection.

Every primitive (these and :class:`~geomvs.synthetic.mesh.MeshObject`) answers the same four
questions, in float64 numpy, vectorised over rays: where does a ray ``origin + t * direction``
first hit it (``intersect``), what is the outward unit normal there (``normals``), where does
the texture sit (``texture_coords``) and how are uniform surface samples drawn
(``sample_surface``). Directions need not be unit: ``t`` is in
units of the direction, so a camera ray whose camera-frame direction has ``z = 1`` yields the
z-depth directly. Units are millimetres; textures repeat every ``tile`` millimetres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from geomvs.checks import check_shapes

from .textures import Texture, constant_texture

__all__ = ["T_MIN", "Primitive", "Plane", "Sphere", "Box", "Lighting", "Scene"]

# Hits closer than this (mm) are ignored, so a ray leaving a surface does not hit it again.
T_MIN = 1e-6
_FACE_AXIS = np.array([0, 0, 1, 1, 2, 2])
_FACE_SIGN = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0])


def _vec3(name: str, value: Sequence[float]) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected 3 finite values, got {value!r}")
    return arr


def _positive(name: str, value: Sequence[float] | float, size: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    arr = np.full(size, float(arr)) if arr.ndim == 0 else arr
    if arr.shape != (size,) or not np.isfinite(arr).all() or (arr <= 0).any():
        raise ValueError(f"{name}: expected {size} positive finite values, got {value!r}")
    return arr


def _rotation(name: str, value: Sequence[Sequence[float]] | None) -> np.ndarray:
    if value is None:
        return np.eye(3)
    rot = np.asarray(value, dtype=np.float64)
    if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-9) or np.linalg.det(rot) < 0:
        raise ValueError(f"{name}: expected a (3, 3) rotation matrix (orthonormal, det +1), got {value!r}")
    return rot


def _dot(vec: np.ndarray, comps: np.ndarray) -> np.ndarray:
    # Component-wise products stay fast and predictable on (3, N) arrays; BLAS calls with an
    # inner size of 3 are not.
    return vec[0] * comps[0] + vec[1] * comps[1] + vec[2] * comps[2]


def _to_local(rotation: np.ndarray, comps: np.ndarray) -> np.ndarray:
    """``rotation.T @ comps`` for `(3,)` or `(3, N)` ``comps``."""
    return np.stack([_dot(rotation[:, i], comps) for i in range(3)])


class Primitive:
    """Base class: a surface with a texture, an albedo scale and a texture tile size (mm).

    Geometry methods work on component-major arrays: points and directions of shape `(3, N)`
    (one row per coordinate), which keeps the vectorised arithmetic fast.

    Args:
        texture: colour texture; a uniform 0.8 grey if ``None``.
        albedo: scalar or RGB multiplier in ``[0, 1]`` applied to the texture.
        tile: millimetres covered by one repeat of the texture.
    """

    def __init__(self, *, texture: Texture | None = None, albedo: float | Sequence[float] = 1.0, tile: float = 200.0):
        self.texture = texture if texture is not None else constant_texture((0.8, 0.8, 0.8))
        alb = np.broadcast_to(np.asarray(albedo, dtype=np.float64), (3,)).copy()
        if not np.isfinite(alb).all() or alb.min() < 0.0 or alb.max() > 1.0:
            raise ValueError(f"albedo: expected a scalar or 3 values in [0, 1], got {albedo!r}")
        self.albedo = alb
        self.tile = float(_positive("tile", tile, 1)[0])

    @property
    def area(self) -> float:
        """Surface area in mm^2."""
        raise NotImplementedError

    @property
    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """``(centre (3,), radius)`` of a sphere enclosing the surface (for view culling)."""
        raise NotImplementedError

    @property
    def uv_per_mm(self) -> float:
        """Texture-coordinate units per millimetre of surface (for mip-level selection)."""
        return 1.0 / self.tile

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit along each ray ``origin + t * direction``, ``t > T_MIN``.

        Args:
            origins: shape `(3,)` (one origin for all rays) or `(3, N)`: ray origins.
            directions: shape `(3, N)`: ray directions (any non-zero length).

        Returns:
            ``t`` of shape `(N,)` (``inf`` where the ray misses) and ``face`` of shape `(N,)`
            int64 (which face or triangle was hit, 0 for single-face primitives).
        """
        raise NotImplementedError

    def normals(self, points: np.ndarray, face: np.ndarray) -> np.ndarray:
        """Outward unit normals `(3, N)` at hit points `(3, N)` on faces `(N,)`."""
        raise NotImplementedError

    def texture_coords(
        self, points: np.ndarray, normals: np.ndarray, face: np.ndarray
    ) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """Texture coordinates at hit points `(3, N)`: a list of ``(uv (N, 2), weight (N,) or None)`` to blend."""
        raise NotImplementedError

    def sample_surface(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """``count`` points drawn uniformly over the surface, shape `(count, 3)`."""
        raise NotImplementedError


class Plane(Primitive):
    """A finite, two-sided rectangle ``centre + a * axis_u + b * axis_v``, ``|a| <= hu``, ``|b| <= hv``.

    Args:
        centre: shape `(3,)`: centre of the rectangle.
        axis_u: shape `(3,)`: first in-plane direction (normalised here).
        axis_v: shape `(3,)`: second in-plane direction (made orthonormal to ``axis_u``).
        half_size: ``(hu, hv)`` in mm.
        texture, albedo, tile: see :class:`Primitive`; the texture is laid along the axes.
    """

    def __init__(self, centre, axis_u, axis_v, half_size, **kwargs) -> None:
        super().__init__(**kwargs)
        self.centre = _vec3("centre", centre)
        u = _vec3("axis_u", axis_u)
        v = _vec3("axis_v", axis_v)
        if np.linalg.norm(u) == 0 or np.linalg.norm(np.cross(u, v)) < 1e-9 * np.linalg.norm(u) * np.linalg.norm(v):
            raise ValueError(f"axis_u, axis_v: expected two non-parallel non-zero vectors, got {axis_u}, {axis_v}")
        u = u / np.linalg.norm(u)
        v = v - (v @ u) * u
        self.axis_u = u
        self.axis_v = v / np.linalg.norm(v)
        self.normal = np.cross(self.axis_u, self.axis_v)
        self.half_size = _positive("half_size", half_size, 2)

    @property
    def area(self) -> float:
        """Area ``4 * hu * hv`` of the rectangle in mm^2."""
        return float(4.0 * self.half_size[0] * self.half_size[1])

    @property
    def bounding_sphere(self):
        """``(centre (3,), radius)``: the centre and the half-diagonal ``|half_size|``."""
        return self.centre, float(np.linalg.norm(self.half_size))

    def intersect(self, origins, directions):
        """First hit ``t`` `(N,)` (``inf`` on a miss) and ``face`` `(N,)` (all 0) for rays `(3, N)`."""
        rel_o = origins - (self.centre if np.ndim(origins) == 1 else self.centre[:, None])
        denom = _dot(self.normal, directions)
        # Rays parallel to the plane give t = +-inf or NaN, which fail the tests below.
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -_dot(self.normal, rel_o) / denom
            a = _dot(self.axis_u, rel_o) + t * _dot(self.axis_u, directions)
            b = _dot(self.axis_v, rel_o) + t * _dot(self.axis_v, directions)
        hit = (t > T_MIN) & (np.abs(a) <= self.half_size[0]) & (np.abs(b) <= self.half_size[1])
        return np.where(hit, t, np.inf), np.zeros(directions.shape[1], dtype=np.int64)

    def normals(self, points, face):
        """The plane normal ``axis_u x axis_v`` repeated for every point: shape `(3, N)`."""
        return np.repeat(self.normal[:, None], points.shape[1], axis=1)

    def texture_coords(self, points, normals, face):
        """One ``(uv (N, 2), None)`` entry: in-plane coordinates from the corner, in tiles."""
        rel = points - self.centre[:, None]
        uv = np.stack([_dot(self.axis_u, rel) + self.half_size[0], _dot(self.axis_v, rel) + self.half_size[1]], axis=1)
        return [(uv / self.tile, None)]

    def sample_surface(self, count, rng):
        """``count`` points drawn uniformly over the rectangle, shape `(count, 3)`."""
        ab = (rng.random((count, 2)) * 2.0 - 1.0) * self.half_size
        return self.centre + ab[:, :1] * self.axis_u + ab[:, 1:] * self.axis_v


class Sphere(Primitive):
    """A sphere, textured by its polar angles about the world z axis.

    The texture repeats an integer number of times around the equator (no seam) and from
    pole to pole, as close to one repeat per ``tile`` millimetres as that allows.

    Args:
        centre: shape `(3,)`: centre in mm.
        radius: radius in mm.
        texture, albedo, tile: see :class:`Primitive`.
    """

    def __init__(self, centre, radius: float, **kwargs) -> None:
        super().__init__(**kwargs)
        self.centre = _vec3("centre", centre)
        self.radius = float(_positive("radius", radius, 1)[0])
        self.repeats = (
            max(1, round(2.0 * np.pi * self.radius / self.tile)),
            max(1, round(np.pi * self.radius / self.tile)),
        )

    @property
    def area(self) -> float:
        """Surface area ``4 * pi * r^2`` in mm^2."""
        return float(4.0 * np.pi * self.radius**2)

    @property
    def bounding_sphere(self):
        """``(centre (3,), radius)``: the sphere itself."""
        return self.centre, self.radius

    @property
    def uv_per_mm(self) -> float:
        """Texture-coordinate units per millimetre along a meridian: ``repeats[1] / (pi * r)``."""
        return self.repeats[1] / (np.pi * self.radius)

    def intersect(self, origins, directions):
        """Nearest hit ``t > T_MIN`` `(N,)` (``inf`` on a miss) and ``face`` `(N,)` (all 0) for rays `(3, N)`."""
        oc = origins - (self.centre if np.ndim(origins) == 1 else self.centre[:, None])
        a = _dot(directions, directions)
        half_b = _dot(oc, directions)
        c = _dot(oc, oc) - self.radius**2
        disc = half_b * half_b - a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        # Numerically stable roots: q carries the sign of -half_b, so no cancellation.
        q = -(half_b + np.copysign(root, half_b))
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = q / a
            t2 = c / q
        near = np.fmin(t1, t2)
        far = np.fmax(t1, t2)
        t = np.where(near > T_MIN, near, np.where(far > T_MIN, far, np.inf))
        return np.where(disc >= 0, t, np.inf), np.zeros(directions.shape[1], dtype=np.int64)

    def normals(self, points, face):
        """Outward unit normals `(3, N)` at points `(3, N)` on the sphere."""
        rel = points - self.centre[:, None]
        return rel / np.sqrt(_dot(rel, rel))

    def texture_coords(self, points, normals, face):
        """One ``(uv (N, 2), None)`` entry: azimuth and polar angle scaled by the repeat counts."""
        theta = np.arccos(np.clip(normals[2], -1.0, 1.0))
        phi = np.arctan2(normals[1], normals[0])
        uv = np.stack([phi / (2.0 * np.pi) * self.repeats[0], theta / np.pi * self.repeats[1]], axis=1)
        return [(uv, None)]

    def sample_surface(self, count, rng):
        """``count`` points drawn uniformly over the sphere, shape `(count, 3)`."""
        dirs = rng.standard_normal((count, 3))
        return self.centre + self.radius * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


class Box(Primitive):
    """An oriented box: local axes are the columns of ``rotation``, ``|local_i| <= half_size_i``.

    Faces are numbered ``-x, +x, -y, +y, -z, +z`` in the local frame; each face carries the
    texture planar-mapped along its two in-face local axes. A ray starting inside the box
    hits the inside of a face (so a large box can serve as a room).

    Args:
        centre: shape `(3,)`: centre in mm.
        half_size: shape `(3,)`: half extents along the local axes.
        rotation: shape `(3, 3)`: box-to-world rotation; identity if ``None``.
        texture, albedo, tile: see :class:`Primitive`.
    """

    def __init__(self, centre, half_size, rotation=None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.centre = _vec3("centre", centre)
        self.half_size = _positive("half_size", half_size, 3)
        self.rotation = _rotation("rotation", rotation)

    @property
    def area(self) -> float:
        """Surface area ``8 * (hx * hy + hy * hz + hz * hx)`` in mm^2."""
        hx, hy, hz = self.half_size
        return float(8.0 * (hx * hy + hy * hz + hz * hx))

    @property
    def bounding_sphere(self):
        """``(centre (3,), radius)``: the centre and the half-diagonal ``|half_size|``."""
        return self.centre, float(np.linalg.norm(self.half_size))

    def intersect(self, origins, directions):
        """Slab-test hit ``t`` `(N,)` (``inf`` on a miss) and ``face`` `(N,)` in ``0..5`` for rays `(3, N)`."""
        local_o = _to_local(self.rotation, origins - (self.centre if np.ndim(origins) == 1 else self.centre[:, None]))
        local_d = _to_local(self.rotation, directions)
        near = np.full(directions.shape[1], -np.inf)
        far = np.full(directions.shape[1], np.inf)
        axis_in = np.zeros(directions.shape[1], dtype=np.int64)
        axis_out = np.zeros(directions.shape[1], dtype=np.int64)
        for i in range(3):
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / local_d[i]
                t_lo = (-self.half_size[i] - local_o[i]) * inv
                t_hi = (self.half_size[i] - local_o[i]) * inv
            # A ray parallel to a slab and exactly on its boundary gives 0 * inf = NaN: inside.
            enter = np.where(np.isnan(t_lo), -np.inf, np.fmin(t_lo, t_hi))
            leave = np.where(np.isnan(t_lo) | np.isnan(t_hi), np.inf, np.fmax(t_lo, t_hi))
            later = enter > near
            sooner = leave < far
            near = np.where(later, enter, near)
            far = np.where(sooner, leave, far)
            axis_in[later] = i
            axis_out[sooner] = i
        use_near = near > T_MIN
        t = np.where((near <= far) & (far > T_MIN), np.where(use_near, near, far), np.inf)
        axis = np.where(use_near, axis_in, axis_out)
        # Entering through the -x face happens when the ray travels towards +x, and so on.
        d_axis = np.choose(axis, local_d)
        positive_side = np.where(use_near, d_axis < 0, d_axis > 0)
        return t, 2 * axis + positive_side.astype(np.int64)

    def normals(self, points, face):
        """Outward unit normals `(3, N)` of the hit faces `(N,)` in world coordinates."""
        return self.rotation[:, _FACE_AXIS[face]] * _FACE_SIGN[face]

    def texture_coords(self, points, normals, face):
        """One ``(uv (N, 2), None)`` entry: the two in-face local coordinates from the corner, in tiles."""
        local = _to_local(self.rotation, points - self.centre[:, None]) + self.half_size[:, None]
        axis = _FACE_AXIS[face]
        uv = np.stack([np.choose((axis + 1) % 3, local), np.choose((axis + 2) % 3, local)], axis=1)
        return [(uv / self.tile, None)]

    def _face_areas(self) -> np.ndarray:
        h = self.half_size
        return np.array([4.0 * h[(a + 1) % 3] * h[(a + 2) % 3] for a in _FACE_AXIS])

    def sample_surface(self, count, rng):
        """``count`` points drawn uniformly over the six faces (area-weighted), shape `(count, 3)`."""
        areas = self._face_areas()
        face = rng.choice(6, size=count, p=areas / areas.sum())
        local = (rng.random((count, 3)) * 2.0 - 1.0) * self.half_size
        axis = _FACE_AXIS[face]
        local[np.arange(count), axis] = _FACE_SIGN[face] * self.half_size[axis]
        return self.centre + local @ self.rotation.T


@dataclass(frozen=True)
class Lighting:
    """One lighting set-up: an ambient term plus directional lights (no shadows).

    Shading is ``albedo * (ambient + sum_l diffuse_l * max(0, n . l_l))``; ``ambient +
    sum(diffuse) <= 1`` keeps images in ``[0, 1]`` without clipping.

    Args:
        directions: shape `(L, 3)` or `(3,)`: directions towards the lights (normalised here).
        diffuse: shape `(L,)` or scalar: diffuse strength per light.
        ambient: ambient strength.
    """

    directions: np.ndarray
    diffuse: np.ndarray
    ambient: float = 0.3

    def __post_init__(self) -> None:
        dirs = np.asarray(self.directions, dtype=np.float64).reshape(-1, 3)
        norms = np.linalg.norm(dirs, axis=1, keepdims=True)
        if len(dirs) == 0 or not np.isfinite(dirs).all() or (norms == 0).any():
            raise ValueError(f"directions: expected non-zero finite (L, 3) vectors, got {self.directions!r}")
        diffuse = np.broadcast_to(np.asarray(self.diffuse, dtype=np.float64), (len(dirs),)).copy()
        ambient = float(self.ambient)
        if (diffuse < 0).any() or ambient < 0 or ambient + diffuse.sum() > 1.0 + 1e-12:
            raise ValueError(
                f"diffuse, ambient: expected non-negative strengths with ambient + sum(diffuse) <= 1, "
                f"got ambient={ambient}, diffuse={diffuse.tolist()}"
            )
        object.__setattr__(self, "directions", dirs / norms)
        object.__setattr__(self, "diffuse", diffuse)
        object.__setattr__(self, "ambient", ambient)

    def shade(self, normals: np.ndarray) -> np.ndarray:
        """Irradiance factor, shape `(N,)`, for unit normals of shape `(3, N)`."""
        total = np.full(normals.shape[1], self.ambient)
        for direction, strength in zip(self.directions, self.diffuse):
            total += strength * np.maximum(_dot(direction, normals), 0.0)
        return total


class Scene:
    """Objects plus one or more lighting set-ups (``render(..., light=i)`` picks one).

    Args:
        objects: the primitives.
        lights: lighting set-ups; one light from above the cameras' side if ``None``.
        background: RGB in ``[0, 1]`` for rays that hit nothing.
    """

    def __init__(
        self,
        objects: Sequence[Primitive],
        *,
        lights: Sequence[Lighting] | None = None,
        background: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> None:
        self.objects = tuple(objects)
        if not self.objects or not all(isinstance(o, Primitive) for o in self.objects):
            raise ValueError("objects: expected a non-empty sequence of Primitive instances")
        self.lights = tuple(lights) if lights is not None else (Lighting((0.3, -0.6, 1.0), 0.7, 0.3),)
        if not self.lights or not all(isinstance(light, Lighting) for light in self.lights):
            raise ValueError("lights: expected a non-empty sequence of Lighting instances")
        bg = np.asarray(background, dtype=np.float64)
        if bg.shape != (3,) or bg.min() < 0 or bg.max() > 1:
            raise ValueError(f"background: expected 3 values in [0, 1], got {background!r}")
        self.background = bg

    def __repr__(self) -> str:
        kinds = ", ".join(type(o).__name__ for o in self.objects)
        return f"Scene([{kinds}], lights={len(self.lights)})"

    @property
    def area(self) -> float:
        """Total surface area in mm^2."""
        return float(sum(o.area for o in self.objects))

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest hit over all objects (ties go to the earlier object).

        Args:
            origins: shape `(N, 3)`: ray origins.
            directions: shape `(N, 3)`: ray directions.

        Returns:
            ``t`` `(N,)` (``inf`` on a miss), object index `(N,)` (-1 on a miss) and face `(N,)`.
        """
        check_shapes({"origins": (torch.as_tensor(origins), "N 3"), "directions": (torch.as_tensor(directions), "N 3")})
        origins_t = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).T)
        directions_t = np.ascontiguousarray(np.asarray(directions, dtype=np.float64).T)
        best_t = np.full(len(directions_t[0]), np.inf)
        best_obj = np.full(len(best_t), -1, dtype=np.int64)
        best_face = np.zeros(len(best_t), dtype=np.int64)
        for index, obj in enumerate(self.objects):
            t, face = obj.intersect(origins_t, directions_t)
            closer = t < best_t
            best_t = np.where(closer, t, best_t)
            best_obj[closer] = index
            best_face[closer] = face[closer]
        return best_t, best_obj, best_face

    def sample_surface(self, count: int, *, seed: int = 0) -> torch.Tensor:
        """Points uniformly distributed over all surfaces (area-weighted across objects).

        Hidden parts (the underside of an object resting on the floor) are included.

        Args:
            count: number of points.
            seed: random seed; equal seeds give identical points.

        Returns:
            shape `(count, 3)` float64: world points in mm.

        Raises:
            ValueError: if ``count`` is negative.
        """
        if int(count) < 0:
            raise ValueError(f"count: expected a non-negative integer, got {count}")
        rng = np.random.default_rng(seed)
        areas = np.array([o.area for o in self.objects])
        counts = rng.multinomial(int(count), areas / areas.sum())
        parts = [o.sample_surface(int(c), rng) for o, c in zip(self.objects, counts)]
        points = np.concatenate(parts, axis=0)[rng.permutation(int(count))]
        return torch.from_numpy(points)
