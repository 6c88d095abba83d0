"""MVSNet ``cam.txt`` camera files.

Layout of a file (0-based line numbers as published)::

    0       extrinsic
    1-4     4x4 world-to-camera matrix, one row per line
    5       (blank)
    6       intrinsic
    7-9     3x3 K in pixels, one row per line
    10      (blank)
    11      depth_min depth_interval [depth_num [depth_max]]

The depth line holds 2, 3 or 4 numbers. The Tanks and Temples ``cams_1/`` files put
``depth_min depth_max`` on it instead of ``depth_min depth_interval``; the file itself does not
say which, so the reader returns the raw numbers in :attr:`MVSCamera.depth` and the caller, who
knows the data set, interprets them.

The published files vary in whitespace, so the reader accepts any runs of spaces or tabs,
CRLF line endings, missing or extra blank lines and trailing blank lines; the non-blank lines
must come in the order above.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from geomvs.checks import check_finite, check_shapes
from geomvs.io.atomic import atomic_write_bytes

__all__ = ["MVSCamera", "read_cam_txt", "write_cam_txt"]


class MVSCamera(NamedTuple):
    """One camera of an MVSNet ``cam.txt`` file.

    Attributes:
        extrinsic: shape `(4, 4)`, float64: world-to-camera transform.
        intrinsic: shape `(3, 3)`, float64: pinhole K in pixels.
        depth: the 2 to 4 raw numbers of the depth line, in file order.
    """

    extrinsic: np.ndarray
    intrinsic: np.ndarray
    depth: tuple[float, ...]

    @property
    def depth_min(self) -> float:
        """The first depth number: the nearest depth."""
        return self.depth[0]

    @property
    def depth_interval(self) -> float:
        """The second depth number: the hypothesis spacing (``depth_max`` in T&T ``cams_1/`` files)."""
        return self.depth[1]

    @property
    def depth_num(self) -> int | None:
        """The third depth number, the hypothesis count, or None when the line has only two."""
        return int(self.depth[2]) if len(self.depth) >= 3 else None

    @property
    def depth_max(self) -> float | None:
        """The fourth depth number, the farthest depth, or None when the line has fewer."""
        return self.depth[3] if len(self.depth) >= 4 else None


def read_cam_txt(path: str | os.PathLike) -> MVSCamera:
    """Read an MVSNet ``cam.txt`` file.

    Args:
        path: the file to read.

    Returns:
        MVSCamera with ``extrinsic`` `(4, 4)` and ``intrinsic`` `(3, 3)` float64 and the raw
        depth numbers (see the module docstring for the Tanks and Temples caveat).

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: naming the file, the 1-based line number and what was expected.
    """
    name = os.fspath(path)
    with open(name, encoding="utf-8-sig") as f:
        text = f.read()
    lines = [(i + 1, line.strip()) for i, line in enumerate(text.splitlines())]
    content = iter([(no, line) for no, line in lines if line])
    last = lines[-1][0] if lines else 0

    def take(what: str) -> tuple[int, str]:
        item = next(content, None)
        if item is None:
            raise ValueError(f"{name}: line {last + 1}: expected {what}, found the end of the file")
        return item

    def keyword(word: str) -> None:
        no, line = take(f"'{word}'")
        if line.lower() != word:
            raise ValueError(f"{name}: line {no}: expected '{word}', got {line!r}")

    def row(count: int, what: str) -> list[float]:
        no, line = take(f"{count} numbers ({what})")
        values = _numbers(name, no, line, what)
        if len(values) != count:
            raise ValueError(f"{name}: line {no}: expected {count} numbers ({what}), got {len(values)}: {line!r}")
        return values

    keyword("extrinsic")
    extrinsic = np.array([row(4, f"row {r + 1} of the 4x4 extrinsic") for r in range(4)], dtype=np.float64)
    keyword("intrinsic")
    intrinsic = np.array([row(3, f"row {r + 1} of the 3x3 intrinsic") for r in range(3)], dtype=np.float64)

    what = "depth_min depth_interval [depth_num [depth_max]]"
    no, line = take(f"the depth line '{what}'")
    depth = _numbers(name, no, line, what)
    if not 2 <= len(depth) <= 4:
        raise ValueError(f"{name}: line {no}: expected 2 to 4 numbers ({what}), got {len(depth)}: {line!r}")
    if len(depth) >= 3 and not (depth[2].is_integer() and depth[2] >= 1):
        raise ValueError(f"{name}: line {no}: expected depth_num (3rd number) to be a positive integer, got {depth[2]}")
    extra = next(content, None)
    if extra is not None:
        raise ValueError(
            f"{name}: line {extra[0]}: expected the end of the file after the depth line, got {extra[1]!r}"
        )
    return MVSCamera(extrinsic=extrinsic, intrinsic=intrinsic, depth=tuple(depth))


def write_cam_txt(
    path: str | os.PathLike,
    extrinsic: np.ndarray | torch.Tensor,
    intrinsic: np.ndarray | torch.Tensor,
    depth_values: Sequence[float],
) -> None:
    """Write an MVSNet ``cam.txt`` file atomically, in the published layout.

    Numbers are written in Python's shortest round-trip form, so reading the file back gives
    the same float64 values; ``depth_num`` is written as an integer.

    Args:
        path: destination; its folder must exist.
        extrinsic: shape `(4, 4)`: world-to-camera transform.
        intrinsic: shape `(3, 3)`: pinhole K in pixels.
        depth_values: 2 to 4 numbers: ``depth_min depth_interval [depth_num [depth_max]]``
            (or the data set's own meaning, e.g. T&T ``depth_min depth_max``).

    Raises:
        ValueError: for wrong shapes, non-finite values, a depth line of the wrong length or a
            ``depth_num`` that is not a positive integer.
    """
    ext = torch.as_tensor(_to_numpy(extrinsic))
    k = torch.as_tensor(_to_numpy(intrinsic))
    check_shapes({"extrinsic": (ext, "4 4"), "intrinsic": (k, "3 3")})
    check_finite("extrinsic", ext)
    check_finite("intrinsic", k)
    depth = [float(v) for v in depth_values]
    if not 2 <= len(depth) <= 4:
        raise ValueError(
            "depth_values: expected 2 to 4 numbers (depth_min depth_interval [depth_num [depth_max]]), "
            f"got {len(depth)}"
        )
    if not all(math.isfinite(v) for v in depth):
        raise ValueError(f"depth_values: expected finite numbers, got {depth}")
    if len(depth) >= 3 and not (depth[2].is_integer() and depth[2] >= 1):
        raise ValueError(f"depth_values: expected depth_num (3rd value) to be a positive integer, got {depth[2]}")

    def fmt(matrix: torch.Tensor) -> list[str]:
        return [" ".join(repr(float(v)) for v in r) for r in matrix.to(torch.float64).tolist()]

    depth_text = [repr(v) for v in depth]
    if len(depth) >= 3:
        depth_text[2] = str(int(depth[2]))
    lines = ["extrinsic", *fmt(ext), "", "intrinsic", *fmt(k), "", " ".join(depth_text)]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode("ascii"))


def _numbers(name: str, no: int, line: str, what: str) -> list[float]:
    try:
        values = [float(tok) for tok in line.split()]
    except ValueError:
        raise ValueError(f"{name}: line {no}: expected numbers ({what}), got {line!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}: line {no}: expected finite numbers ({what}), got {line!r}")
    return values


def _to_numpy(x: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)
