import os
import struct

import numpy as np
import pytest
import torch
import trimesh

from geomvs.io import atomic
from geomvs.io.ply import read_ply_colors, read_ply_points, write_ply

# The layout the official fusion writes through plyfile: PlyElement.describe of float32 x, y, z and uint8
# red, green, blue, binary little-endian.
OFFICIAL_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
XYZ = b"property float x\nproperty float y\nproperty float z\n"
RGB = b"property uchar red\nproperty uchar green\nproperty uchar blue\n"


def _hand_written_header(count: int, colors: bool) -> bytes:
    start = b"ply\nformat binary_little_endian 1.0\nelement vertex %d\n" % count
    return start + XYZ + (RGB if colors else b"") + b"end_header\n"


def _cloud(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)).astype(np.float32) * 100, rng.integers(0, 256, size=(n, 3), dtype=np.uint8)


@pytest.mark.parametrize("n", [1, 7, 1000])
def test_round_trip_through_trimesh(tmp_path, n):
    points, colors = _cloud(n)
    path = tmp_path / "cloud.ply"
    write_ply(path, points, colors)
    loaded = trimesh.load(path)
    np.testing.assert_array_equal(np.asarray(loaded.vertices, dtype=np.float32), points)
    np.testing.assert_array_equal(np.asarray(loaded.colors)[:, :3], colors)
    assert os.listdir(tmp_path) == ["cloud.ply"]  # no temporary file left behind


def test_binary_layout_and_tensor_input(tmp_path):
    points, colors = _cloud(5)
    path = tmp_path / "t.ply"
    write_ply(path, torch.from_numpy(points).double(), torch.from_numpy(colors))
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    assert b"format binary_little_endian 1.0" in header and b"element vertex 5" in header
    assert len(body) == 5 * (3 * 4 + 3)
    plain = tmp_path / "plain.ply"
    write_ply(plain, points)
    assert len(plain.read_bytes().split(b"end_header\n", 1)[1]) == 5 * 12
    np.testing.assert_array_equal(np.asarray(trimesh.load(plain).vertices, dtype=np.float32), points)


def test_bytes_match_a_hand_written_file(tmp_path):
    points = np.array([[1.5, -2.0, 3.25], [0.0, 1e-3, -7e4]], np.float32)
    colors = np.array([[255, 0, 17], [1, 128, 254]], np.uint8)
    write_ply(tmp_path / "c.ply", points, colors)
    body = b"".join(struct.pack("<fffBBB", *p, *c) for p, c in zip(points.tolist(), colors.tolist()))
    assert (tmp_path / "c.ply").read_bytes() == _hand_written_header(2, colors=True) + body
    write_ply(tmp_path / "p.ply", points)
    body = b"".join(struct.pack("<fff", *p) for p in points.tolist())
    assert (tmp_path / "p.ply").read_bytes() == _hand_written_header(2, colors=False) + body


def test_trimesh_and_the_official_layout_read_the_same(tmp_path):
    points, colors = _cloud(301, seed=3)
    # Strided float64 and column-major inputs, as gathers produce them.
    write_ply(tmp_path / "c.ply", np.repeat(points.astype(np.float64), 2, axis=0)[::2], np.asfortranarray(colors))
    data = (tmp_path / "c.ply").read_bytes()
    official = np.frombuffer(data, OFFICIAL_VERTEX, offset=data.index(b"end_header\n") + len(b"end_header\n"))
    loaded = trimesh.load(tmp_path / "c.ply", process=False)
    np.testing.assert_array_equal(np.stack([official["x"], official["y"], official["z"]], 1), points)
    np.testing.assert_array_equal(np.stack([official["red"], official["green"], official["blue"]], 1), colors)
    np.testing.assert_array_equal(np.asarray(loaded.vertices, np.float32), points)
    np.testing.assert_array_equal(np.asarray(loaded.colors)[:, :3], colors)


def test_large_cloud_round_trip(tmp_path):
    points, colors = _cloud(2**21 + 3, seed=1)
    path = tmp_path / "large.ply"
    write_ply(path, points, colors)
    data = path.read_bytes()
    header = _hand_written_header(len(points), colors=True)
    assert data.startswith(header) and len(data) == len(header) + len(points) * 15
    loaded = trimesh.load(path, process=False)
    np.testing.assert_array_equal(np.asarray(loaded.vertices, np.float32), points)
    np.testing.assert_array_equal(np.asarray(loaded.colors)[:, :3], colors)


def test_empty_cloud_and_overwrite(tmp_path):
    path = tmp_path / "empty.ply"
    write_ply(path, *_cloud(3))
    write_ply(path, np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))
    assert path.read_bytes() == _hand_written_header(0, colors=True)
    write_ply(path, torch.zeros(0, 3))
    assert path.read_bytes() == _hand_written_header(0, colors=False)
    with pytest.raises(ValueError, match="found none"):
        read_ply_points(path)


def test_an_interrupted_write_keeps_the_earlier_cloud(tmp_path, monkeypatch):
    path = tmp_path / "cloud.ply"
    write_ply(path, *_cloud(10))
    before = path.read_bytes()

    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(atomic.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_ply(path, *_cloud(20, seed=1))
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["cloud.ply"]


def test_bad_inputs_raise(tmp_path):
    points, colors = _cloud(4)
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        write_ply(tmp_path / "a.ply", points[:, :2])
    with pytest.raises(ValueError, match="colors: expected dtype uint8"):
        write_ply(tmp_path / "a.ply", points, colors.astype(np.float32))
    with pytest.raises(ValueError, match="one per point"):
        write_ply(tmp_path / "a.ply", points, colors[:3])
    bad = points.copy()
    bad[1, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        write_ply(tmp_path / "a.ply", bad)
    with pytest.raises(ValueError, match="numpy array or torch tensor"):
        write_ply(tmp_path / "a.ply", points.tolist())
    with pytest.raises(FileNotFoundError):
        write_ply(tmp_path / "missing" / "a.ply", points)
    assert not (tmp_path / "a.ply").exists()


def test_read_back_points_and_colours(tmp_path):
    points, colors = _cloud(9)
    write_ply(tmp_path / "c.ply", points, colors)
    np.testing.assert_array_equal(read_ply_points(tmp_path / "c.ply").astype(np.float32), points)
    np.testing.assert_array_equal(read_ply_colors(tmp_path / "c.ply"), colors)
    write_ply(tmp_path / "plain.ply", points)
    np.testing.assert_array_equal(read_ply_colors(tmp_path / "plain.ply"), np.full((9, 3), 200, np.uint8))
