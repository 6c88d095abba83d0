import os
import re
import struct

import numpy as np
import pytest
import torch

from geomvs.io import PFMImage, atomic, read_pfm, read_pfm_with_scale, write_pfm


def _image(shape, seed=0):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def _hand_written(path, array, *, byteorder, scale=1.0):
    """A PFM file built independently of write_pfm: header text, then rows bottom-up via struct."""
    h, w = array.shape[:2]
    magic = b"PF" if array.ndim == 3 else b"Pf"
    signed = -scale if byteorder == "<" else scale
    with open(path, "wb") as f:
        f.write(magic + b"\n" + f"{w} {h}\n{signed:f}\n".encode())
        for row in range(h - 1, -1, -1):
            values = array[row].reshape(-1).tolist()
            f.write(struct.pack(f"{byteorder}{len(values)}f", *values))


def test_smoke(tmp_path):
    path = tmp_path / "depth.pfm"
    write_pfm(path, np.ones((2, 3), np.float32))
    out = read_pfm(path)
    assert out.shape == (2, 3) and out.dtype == np.float32
    assert np.all(out == 1)


@pytest.mark.parametrize("byteorder", ["<", ">"])
@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("hw", [(1, 1), (3, 5), (7, 2), (16, 9)])
def test_round_trip(tmp_path, byteorder, channels, hw):
    shape = hw if channels == 1 else (*hw, 3)
    array = _image(shape)
    path = tmp_path / "x.pfm"
    write_pfm(path, array, byteorder=byteorder)
    image = read_pfm_with_scale(path)
    assert isinstance(image, PFMImage)
    assert image.data.shape == shape
    assert image.data.dtype == np.float32 and image.data.dtype.isnative
    np.testing.assert_array_equal(image.data, array)
    assert image.byteorder == byteorder
    assert image.scale == 1.0


@pytest.mark.parametrize("byteorder", ["<", ">"])
@pytest.mark.parametrize("shape", [(3, 5), (4, 2, 3)])
def test_read_hand_written_bottom_up(tmp_path, byteorder, shape):
    array = _image(shape, seed=1)
    path = tmp_path / "hand.pfm"
    _hand_written(path, array, byteorder=byteorder, scale=2.5)
    image = read_pfm_with_scale(path)
    np.testing.assert_array_equal(image.data, array)
    assert image.scale == 2.5 and image.byteorder == byteorder


@pytest.mark.parametrize("byteorder", ["<", ">"])
def test_written_bytes_are_bottom_up(tmp_path, byteorder):
    array = np.arange(15, dtype=np.float32).reshape(3, 5)
    path = tmp_path / "x.pfm"
    write_pfm(path, array, byteorder=byteorder)
    raw = path.read_bytes()
    header = b"Pf\n5 3\n" + (b"-1.000000\n" if byteorder == "<" else b"1.000000\n")
    assert raw.startswith(header)
    body = raw[len(header):]
    first_row = struct.unpack(f"{byteorder}5f", body[:20])
    assert first_row == (10.0, 11.0, 12.0, 13.0, 14.0)  # bottom image row comes first
    hand = tmp_path / "hand.pfm"
    _hand_written(hand, array, byteorder=byteorder)
    assert hand.read_bytes() == raw


def test_three_channel_header_and_interleaving(tmp_path):
    array = np.arange(2 * 2 * 3, dtype=np.float32).reshape(2, 2, 3)
    path = tmp_path / "rgb.pfm"
    write_pfm(path, array)
    raw = path.read_bytes()
    assert raw.startswith(b"PF\n2 2\n-1.000000\n")
    body = np.frombuffer(raw[len(b"PF\n2 2\n-1.000000\n"):], dtype="<f4")
    np.testing.assert_array_equal(body, array[::-1].reshape(-1))


def test_scale_kept(tmp_path):
    path = tmp_path / "x.pfm"
    write_pfm(path, _image((2, 2)), scale=0.125, byteorder=">")
    assert path.read_bytes().split(b"\n")[2] == b"0.125000"
    assert read_pfm_with_scale(path).scale == 0.125
    write_pfm(path, _image((2, 2)), scale=1e-9)
    assert read_pfm_with_scale(path).scale == 1e-9


def test_torch_and_other_dtypes(tmp_path):
    path = tmp_path / "x.pfm"
    tensor = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    write_pfm(path, tensor)
    np.testing.assert_array_equal(read_pfm(path), tensor.detach().numpy().astype(np.float32))
    write_pfm(path, torch.randn(3, 2, 3, dtype=torch.bfloat16))
    assert read_pfm(path).shape == (3, 2, 3)
    write_pfm(path, np.arange(6, dtype=np.int64).reshape(2, 3))
    np.testing.assert_array_equal(read_pfm(path), np.arange(6).reshape(2, 3))


def test_single_channel_last_axis(tmp_path):
    path = tmp_path / "x.pfm"
    array = _image((3, 4, 1))
    write_pfm(path, array)
    assert path.read_bytes().startswith(b"Pf\n4 3\n")
    np.testing.assert_array_equal(read_pfm(path), array[:, :, 0])


def test_non_finite_values_survive(tmp_path):
    path = tmp_path / "x.pfm"
    array = np.array([[np.inf, -np.inf], [np.nan, 0.0]], np.float32)
    write_pfm(path, array)
    np.testing.assert_array_equal(read_pfm(path), array)


def test_tolerant_header_whitespace(tmp_path):
    path = tmp_path / "x.pfm"
    array = _image((2, 3))
    with open(path, "wb") as f:
        f.write(b"Pf \r\n3  2 \n-1\n" + np.flipud(array).astype("<f4").tobytes())
    np.testing.assert_array_equal(read_pfm(path), array)


def _write_raw(path, header, nbytes):
    path.write_bytes(header + b"\0" * nbytes)
    return path


@pytest.mark.parametrize(
    "header,nbytes,message",
    [
        (b"P6\n2 2\n-1\n", 16, "line 1: expected 'PF'"),
        (b"Pf\n2\n-1\n", 16, "line 2: expected 'width height'"),
        (b"Pf\n2 x\n-1\n", 16, "line 2: expected 'width height'"),
        (b"Pf\n0 2\n-1\n", 0, "line 2: expected 'width height'"),
        (b"Pf\n2 -2\n-1\n", 16, "line 2: expected 'width height'"),
        (b"Pf\n2 2\n0\n", 16, "line 3: expected a non-zero finite scale"),
        (b"Pf\n2 2\nabc\n", 16, "line 3: expected a non-zero finite scale"),
        (b"Pf\n2 2\nnan\n", 16, "line 3: expected a non-zero finite scale"),
        (b"Pf\n2 2\n-1\n", 15, "truncated: expected 16 bytes"),
        (b"PF\n2 2\n-1\n", 16, "truncated: expected 48 bytes"),
        (b"Pf\n2 2\n-1\n", 20, "longer than its header says: expected 16 bytes"),
        (b"Pf\n2 2", 0, "line 2: expected a complete PFM header line"),
        (b"", 0, "line 1: expected a complete PFM header line"),
        (b"\xff\xfe\n2 2\n-1\n", 16, "line 1: expected an ASCII PFM header line"),
    ],
)
def test_malformed(tmp_path, header, nbytes, message):
    path = _write_raw(tmp_path / "broken_file.pfm", header, nbytes)
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*" + re.escape(message)):
        read_pfm(path)


def test_binary_garbage_without_newlines(tmp_path):
    path = tmp_path / "garbage.pfm"
    path.write_bytes(bytes(b for b in range(256) if b != 10) * 10)
    with pytest.raises(ValueError, match="garbage.pfm: line 1"):
        read_pfm(path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_pfm(tmp_path / "nope.pfm")
    with pytest.raises(FileNotFoundError):
        write_pfm(tmp_path / "no_folder" / "x.pfm", _image((2, 2)))


@pytest.mark.parametrize(
    "array,kwargs,message",
    [
        (np.zeros((2, 2, 2)), {}, r"array: expected shape \(H, W\)"),
        (np.zeros((3, 4, 5)), {}, r"array: expected shape"),
        (np.zeros(4), {}, r"array: expected shape"),
        (np.zeros((0, 4)), {}, r"array: expected shape"),
        (np.zeros((2, 2)), {"byteorder": "="}, "byteorder: expected '<'"),
        (np.zeros((2, 2)), {"scale": -1.0}, "scale: expected a positive"),
        (np.zeros((2, 2)), {"scale": float("inf")}, "scale: expected a positive"),
    ],
)
def test_write_rejects(tmp_path, array, kwargs, message):
    path = tmp_path / "x.pfm"
    with pytest.raises(ValueError, match=message):
        write_pfm(path, array, **kwargs)
    assert not path.exists()


def test_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "x.pfm"
    original = _image((2, 2))
    write_pfm(path, original)
    before = path.read_bytes()

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(atomic.os, "fsync", fail)
    with pytest.raises(OSError, match="disk full"):
        write_pfm(path, _image((5, 5), seed=3))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["x.pfm"]


def test_write_overwrites_and_keeps_umask_permissions(tmp_path):
    path = tmp_path / "x.pfm"
    write_pfm(path, _image((2, 2)))
    write_pfm(path, _image((3, 3), seed=4))
    np.testing.assert_array_equal(read_pfm(path), _image((3, 3), seed=4))
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~umask)
    assert os.listdir(tmp_path) == ["x.pfm"]
