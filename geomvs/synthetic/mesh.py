"""Triangle meshes as scene primitives, ray cast with trimesh (rtree-based, no embree)."""

from __future__ import annotations

import numpy as np

from .._optional import require
from .scene import T_MIN, Box, Primitive

__all__ = ["MeshObject"]


class MeshObject(Primitive):
    """Any triangle mesh, ray cast with trimesh's rtree-based intersector, flat-shaded.

    Rays are first clipped against the mesh's bounding box (trimesh loops over rays in
    Python, so this matters), and ``t`` is recomputed from the hit triangle's plane so depths
    are as exact as for the analytic primitives. Texture mapping is ``"triplanar"`` (three
    world-axis projections blended by ``|n|^4``) or ``"planar"`` (projection along world axis
    ``axis``). Normals are the face normals, outward for a consistently wound mesh.

    Args:
        mesh: a ``trimesh.Trimesh`` in world coordinates (mm).
        mapping: ``"triplanar"`` or ``"planar"``.
        axis: projection axis (0, 1, 2) for ``"planar"``.
        texture, albedo, tile: see :class:`Primitive`.
    """

    def __init__(self, mesh, *, mapping: str = "triplanar", axis: int = 2, **kwargs) -> None:
        trimesh = require("trimesh", extra="synthetic", purpose="ray casting synthetic meshes")
        from trimesh.ray.ray_triangle import RayMeshIntersector

        super().__init__(**kwargs)
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"mesh: expected a non-empty trimesh.Trimesh, got {type(mesh).__name__}")
        if mapping not in ("triplanar", "planar"):
            raise ValueError(f"mapping: expected 'triplanar' or 'planar', got {mapping!r}")
        if axis not in (0, 1, 2):
            raise ValueError(f"axis: expected 0, 1 or 2, got {axis!r}")
        self.mesh = mesh
        self.mapping = mapping
        self.axis = axis
        self._intersector = RayMeshIntersector(mesh)
        lo, hi = np.asarray(mesh.bounds, dtype=np.float64)
        pad = 1e-6 * max(float(np.max(hi - lo)), 1.0)
        self._bounds_box = Box((lo + hi) / 2.0, (hi - lo) / 2.0 + pad)

    @property
    def area(self) -> float:
        """Total surface area of the mesh in mm^2."""
        return float(self.mesh.area)

    @property
    def bounding_sphere(self):
        """``(centre (3,), radius)`` of the sphere around the (padded) bounding box of the mesh."""
        return self._bounds_box.bounding_sphere

    def intersect(self, origins, directions):
        """First hit ``t`` `(N,)` (``inf`` on a miss) and hit triangle ``face`` `(N,)` for rays `(3, N)`."""
        num = directions.shape[1]
        t = np.full(num, np.inf)
        face = np.zeros(num, dtype=np.int64)
        candidates = np.flatnonzero(np.isfinite(self._bounds_box.intersect(origins, directions)[0]))
        if len(candidates) == 0:
            return t, face
        orig = np.broadcast_to(origins.reshape(3, -1), (3, num))[:, candidates].T
        dirs = directions[:, candidates].T
        tri, ray = self._intersector.intersects_id(orig, dirs, multiple_hits=False, return_locations=False)
        normal = self.mesh.face_normals[tri]
        vertex = self.mesh.triangles[tri, 0]
        t_hit = np.einsum("ij,ij->i", vertex - orig[ray], normal) / np.einsum("ij,ij->i", dirs[ray], normal)
        keep = t_hit > T_MIN
        t[candidates[ray[keep]]] = t_hit[keep]
        face[candidates[ray[keep]]] = tri[keep]
        return t, face

    def normals(self, points, face):
        """Face normals `(3, N)` of the hit triangles ``face`` `(N,)`."""
        return np.asarray(self.mesh.face_normals[face], dtype=np.float64).T

    def texture_coords(self, points, normals, face):
        """Planar: one ``(uv (N, 2), None)`` entry; triplanar: three ``(uv (N, 2), weight (N,))`` entries."""
        if self.mapping == "planar":
            a = self.axis
            return [(np.stack([points[(a + 1) % 3], points[(a + 2) % 3]], axis=1) / self.tile, None)]
        weights = np.abs(normals) ** 4
        weights /= weights.sum(axis=0, keepdims=True)
        return [
            (np.stack([points[(a + 1) % 3], points[(a + 2) % 3]], axis=1) / self.tile, weights[a]) for a in range(3)
        ]

    def sample_surface(self, count, rng):
        """``count`` points drawn uniformly over the mesh (area-weighted triangles), shape `(count, 3)`."""
        areas = self.mesh.area_faces
        tri = rng.choice(len(areas), size=count, p=areas / areas.sum())
        r1 = np.sqrt(rng.random((count, 1)))
        r2 = rng.random((count, 1))
        corners = self.mesh.triangles[tri]
        return (1.0 - r1) * corners[:, 0] + r1 * (1.0 - r2) * corners[:, 1] + r1 * r2 * corners[:, 2]
