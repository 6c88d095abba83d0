"""PFM (portable float map) images, as the MVSNet family writes depth and confidence maps.

Layout of a file::

    PF | Pf            magic: 3 channels | 1 channel
    width height
    scale              its sign is the byte order: negative = little-endian, positive = big-endian
    <float32 data>     rows stored bottom-up: the first row in the file is the bottom image row

Arrays in memory are top-down, ``(H, W)`` for one channel and ``(H, W, 3)`` for three.
"""

from __future__ import annotations

import math
import os
from typing import BinaryIO, NamedTuple

import numpy as np
import torch

from geomvs.io.atomic import atomic_write_bytes

__all__ = ["PFMImage", "read_pfm", "read_pfm_with_scale", "write_pfm"]

_MAX_HEADER_LINE = 256


class PFMImage(NamedTuple):
    """A PFM image with its header information.

    Attributes:
        data: shape `(H, W)` or `(H, W, 3)`, float32, rows top-down.
        scale: the absolute value of the header's scale.
        byteorder: ``"<"`` (little-endian) or ``">"`` (big-endian), as stored in the file.
    """

    data: np.ndarray
    scale: float
    byteorder: str


def read_pfm_with_scale(path: str | os.PathLike) -> PFMImage:
    """Read a PFM file and its scale and byte order.

    Args:
        path: the file to read.

    Returns:
        PFMImage with ``data`` of shape `(H, W)` ("Pf") or `(H, W, 3)` ("PF"), native float32,
        top-down.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: naming the file and what was expected, for a bad magic, bad dimensions, a
            bad scale, or data that is truncated or too long.
    """
    name = os.fspath(path)
    with open(name, "rb") as f:
        line = _header_line(name, 1, f)
        if line.strip() not in ("PF", "Pf"):
            raise ValueError(f"{name}: line 1: expected 'PF' (3 channels) or 'Pf' (1 channel), got {line!r}")
        channels = 3 if line.strip() == "PF" else 1

        line = _header_line(name, 2, f)
        dims = line.split()
        if len(dims) != 2 or not all(d.isascii() and d.isdigit() and int(d) > 0 for d in dims):
            raise ValueError(f"{name}: line 2: expected 'width height' as two positive integers, got {line!r}")
        width, height = int(dims[0]), int(dims[1])

        line = _header_line(name, 3, f)
        try:
            scale = float(line.strip())
        except ValueError:
            scale = math.nan
        if not math.isfinite(scale) or scale == 0.0:
            raise ValueError(
                f"{name}: line 3: expected a non-zero finite scale (negative = little-endian), got {line!r}"
            )
        byteorder = "<" if scale < 0 else ">"
        payload = f.read()

    expected = width * height * channels * 4
    if len(payload) != expected:
        what = "truncated" if len(payload) < expected else "longer than its header says"
        raise ValueError(
            f"{name}: data {what}: expected {expected} bytes of float32 for {width}x{height}x{channels}, "
            f"found {len(payload)}"
        )
    data = np.frombuffer(payload, dtype=np.dtype(byteorder + "f4"))
    shape = (height, width, 3) if channels == 3 else (height, width)
    data = np.flipud(data.reshape(shape)).astype(np.float32)
    return PFMImage(data=data, scale=abs(scale), byteorder=byteorder)


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file.

    Args:
        path: the file to read.

    Returns:
        shape `(H, W)` ("Pf") or `(H, W, 3)` ("PF"): native float32, rows top-down.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: for a malformed file (see :func:`read_pfm_with_scale`).
    """
    return read_pfm_with_scale(path).data


def write_pfm(
    path: str | os.PathLike,
    array: np.ndarray | torch.Tensor,
    *,
    scale: float = 1.0,
    byteorder: str = "<",
) -> None:
    """Write a PFM file atomically, rows bottom-up, as the MVSNet tools do.

    Args:
        path: destination; its folder must exist.
        array: shape `(H, W)`, `(H, W, 1)` (written as "Pf") or `(H, W, 3)` (written as "PF"),
            rows top-down; numpy array or torch tensor of any real dtype, stored as float32.
            Channels-first `(3, H, W)` images must be permuted by the caller.
        scale: positive header scale; its sign is set from ``byteorder``.
        byteorder: ``"<"`` little-endian (header scale ``-1.000000``) or ``">"`` big-endian.

    Raises:
        ValueError: for an unsupported shape, a non-positive scale or an unknown byte order.
    """
    if isinstance(array, torch.Tensor):
        array = array.detach().to("cpu", torch.float32).numpy()
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3)) or 0 in array.shape:
        raise ValueError(f"array: expected shape (H, W), (H, W, 1) or (H, W, 3), got {tuple(array.shape)}")
    if byteorder not in ("<", ">"):
        raise ValueError(f"byteorder: expected '<' (little-endian) or '>' (big-endian), got {byteorder!r}")
    scale = float(scale)
    if not math.isfinite(scale) or scale <= 0.0:
        raise ValueError(f"scale: expected a positive finite number (the sign encodes the byte order), got {scale}")

    height, width = array.shape[:2]
    magic = "PF" if array.ndim == 3 else "Pf"
    signed = -scale if byteorder == "<" else scale
    # "%f" is what the MVSNet tools write; fall back to repr where "%f" would lose the value.
    scale_text = f"{signed:f}" if float(f"{signed:f}") == signed else repr(signed)
    header = f"{magic}\n{width} {height}\n{scale_text}\n".encode("ascii")
    body = np.ascontiguousarray(np.flipud(array), dtype=np.dtype(byteorder + "f4")).tobytes()
    atomic_write_bytes(path, header + body)


def _header_line(name: str, lineno: int, f: BinaryIO) -> str:
    # Header lines are short; bounding readline keeps a binary file without newlines from being
    # read whole as one line.
    line = f.readline(_MAX_HEADER_LINE)
    if not line.endswith(b"\n"):
        raise ValueError(f"{name}: line {lineno}: expected a complete PFM header line, got {line[:40]!r}")
    try:
        return line.decode("ascii").rstrip("\r\n")
    except UnicodeDecodeError:
        raise ValueError(f"{name}: line {lineno}: expected an ASCII PFM header line, got {line[:40]!r}") from None
