"""Binary PLY point clouds, written by numpy and atomically, and read back through trimesh.

The file holds one ``vertex`` element: ``float x, y, z`` and, with colours, ``uchar red, green, blue``, binary
little-endian and no comments: the layout the official MVSNet-family fusion scripts write through plyfile
(``PlyElement.describe`` of float32 x, y, z and uint8 red, green, blue), which MeshLab, CloudCompare, Open3D,
plyfile and trimesh read. The header and the packed records are built in one buffer and go to a temporary file in
the destination's folder first, then replace the destination, so a reader never sees a half-written cloud; a
cloud of millions of points is packed in a few vectorised copies, with no per-point Python work and no second copy
of the file's bytes.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from geomvs._optional import require
from geomvs.io.atomic import atomic_write_bytes

__all__ = ["read_ply_points", "read_ply_colors", "write_ply"]

# A vertex record as opaque bytes: 12 of position, 3 of colour. Whole opaque items copy several times faster
# than float fields at the records' unaligned 15-byte stride.
_POSITION = np.dtype([("xyz", "V12")])
_COLORED = np.dtype([("xyz", "V12"), ("rgb", "V3")])


def _as_numpy(name: str, array: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(array, torch.Tensor):
        array = array.detach().cpu().numpy()
    if not isinstance(array, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array or torch tensor, got {type(array).__name__}")
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {array.shape}")
    return array


def _header(count: int, *, colors: bool) -> bytes:
    properties = ["float x", "float y", "float z"] + (["uchar red", "uchar green", "uchar blue"] if colors else [])
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {count}"]
    lines += [f"property {p}" for p in properties] + ["end_header", ""]
    return "\n".join(lines).encode("ascii")


def write_ply(
    path: str | os.PathLike,
    points: np.ndarray | torch.Tensor,
    colors: np.ndarray | torch.Tensor | None = None,
) -> None:
    """Write a (coloured) point cloud as binary little-endian PLY.

    Args:
        path: destination file; its folder must exist.
        points: shape `(N, 3)`: positions, stored as float32.
        colors: shape `(N, 3)` uint8: RGB per point, or ``None`` for none.

    Raises:
        ValueError: on bad shapes, non-finite points, or colours that are not uint8.
        FileNotFoundError: if the destination's folder does not exist.
    """
    pts = _as_numpy("points", points)
    if not np.issubdtype(pts.dtype, np.floating) and not np.issubdtype(pts.dtype, np.integer):
        raise ValueError(f"points: expected a real-valued array, got dtype {pts.dtype}")
    pts = np.ascontiguousarray(pts, dtype="<f4")
    if not np.isfinite(pts).all():
        raise ValueError(f"points: expected finite values, found {int((~np.isfinite(pts)).sum())} non-finite entries")
    rgb = None
    if colors is not None:
        rgb = _as_numpy("colors", colors)
        if rgb.dtype != np.uint8:
            raise ValueError(f"colors: expected dtype uint8, got {rgb.dtype}")
        if len(rgb) != len(pts):
            raise ValueError(f"colors: expected {len(pts)} rows (one per point), got {len(rgb)}")
    header = _header(len(pts), colors=rgb is not None)
    record = _POSITION if rgb is None else _COLORED
    data = np.empty(len(header) + len(pts) * record.itemsize, dtype=np.uint8)
    data[: len(header)] = np.frombuffer(header, dtype=np.uint8)
    body = data[len(header) :].view(record)
    body["xyz"] = pts.view("V12")[:, 0]
    if rgb is not None:
        body["rgb"] = np.ascontiguousarray(rgb).view("V3")[:, 0]
    atomic_write_bytes(path, data.data)


def read_ply_points(path: str | Path) -> np.ndarray:
    """The vertices `(N, 3)` float64 of a PLY point cloud or mesh.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file holds no vertices.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: point cloud not found")
    trimesh = require("trimesh", extra="io", purpose="reading PLY files")
    loaded = trimesh.load(path, process=False)
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise ValueError(f"{path}: expected a PLY file with vertices, found none")
    return vertices


def read_ply_colors(path: str | Path) -> np.ndarray:
    """The vertex colours `(N, 3)` uint8 of a PLY point cloud (grey where the file has none).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file holds no vertices.
    """
    count = len(read_ply_points(path))
    trimesh = require("trimesh", extra="io", purpose="reading PLY files")
    loaded = trimesh.load(path, process=False)
    colors = getattr(getattr(loaded, "visual", None), "vertex_colors", None)
    if colors is None or len(colors) != count:
        return np.full((count, 3), 200, np.uint8)
    return np.asarray(colors)[:, :3].astype(np.uint8)
