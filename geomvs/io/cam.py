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

Cameras that cannot project are refused by the reader and the writer alike, so no work starts on
them: a non-finite number; a singular K or rotation block (smallest singular value at most
``1e-9`` of the largest, which no real camera nears: a zero focal length is singular); an
extrinsic whose last row is not ``0 0 0 1`` (the official warp inverts the 4x4); a depth line
with ``depth_min <= 0`` (the first number in every layout), or, with 3 or 4 numbers, a
non-positive ``depth_interval`` or ``depth_max <= depth_min``. A rotation block that is not quite
orthonormal is accepted: the published cameras are rotations to about ``1e-6`` only, and a
looser one still projects. With 2 numbers the second is an interval or ``depth_max`` (see above),
which the data set's loader checks.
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


def read_cam_txt(path: str | os.PathLike, *, depth_range: bool = True) -> MVSCamera:
    """Read an MVSNet ``cam.txt`` file.

    Args:
        path: the file to read.
        depth_range: check the depth line (module docstring). False for readers that never use it, such as
            fusion: the official ``test.py`` writes its output cameras with the depth line ``0.0 0.0 0.0 0.0``.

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

    def block(count: int, what: str) -> tuple[list[int], np.ndarray]:
        rows, line_numbers = [], []
        for r in range(count):
            no, line = take(f"{count} numbers (row {r + 1} of the {what})")
            line_numbers.append(no)
            values = _numbers(name, no, line, f"row {r + 1} of the {what}")
            if len(values) != count:
                raise ValueError(
                    f"{name}: line {no}: expected {count} numbers (row {r + 1} of the {what}), "
                    f"got {len(values)}: {line!r}"
                )
            rows.append(values)
        return line_numbers, np.array(rows, dtype=np.float64)

    keyword("extrinsic")
    extrinsic_lines, extrinsic = block(4, "4x4 extrinsic")
    keyword("intrinsic")
    intrinsic_lines, intrinsic = block(3, "3x3 intrinsic")

    what = "depth_min depth_interval [depth_num [depth_max]]"
    no, line = take(f"the depth line '{what}'")
    depth = _numbers(name, no, line, what)
    if not 2 <= len(depth) <= 4:
        raise ValueError(f"{name}: line {no}: expected 2 to 4 numbers ({what}), got {len(depth)}: {line!r}")
    problem = _camera_problem(extrinsic, intrinsic, depth if depth_range else None)
    if problem is not None:
        part, expected = problem
        where = {
            "rotation": f"lines {extrinsic_lines[0]}-{extrinsic_lines[2]}",
            "last row": f"line {extrinsic_lines[3]}",
            "intrinsic": f"lines {intrinsic_lines[0]}-{intrinsic_lines[2]}",
            "depth": f"line {no}",
        }[part]
        raise ValueError(f"{name}: {where}: {expected}")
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
        ValueError: for wrong shapes, non-finite values, a depth line of the wrong length, or a
            camera :func:`read_cam_txt` would refuse (see the module docstring).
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
    problem = _camera_problem(ext.to(torch.float64).numpy(), k.to(torch.float64).numpy(), depth)
    if problem is not None:
        part, expected = problem
        argument = {"rotation": "extrinsic", "last row": "extrinsic", "depth": "depth_values"}.get(part, part)
        raise ValueError(f"{argument}: {expected}")

    def fmt(matrix: torch.Tensor) -> list[str]:
        return [" ".join(repr(float(v)) for v in r) for r in matrix.to(torch.float64).tolist()]

    depth_text = [repr(v) for v in depth]
    if len(depth) >= 3:
        depth_text[2] = str(int(depth[2]))
    lines = ["extrinsic", *fmt(ext), "", "intrinsic", *fmt(k), "", " ".join(depth_text)]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode("ascii"))


# A condition number of 1e9: far beyond any real camera's (about 1e3 for DTU's K, 1 for a rotation), and far
# above float64's rounding, so that only a degenerate matrix (a zero focal length, a zero row) is refused.
_SINGULAR = 1e-9


def _camera_problem(extrinsic: np.ndarray, intrinsic: np.ndarray,
                    depth: Sequence[float] | None) -> tuple[str, str] | None:
    """What makes a finite camera unusable, as ``(part, "expected ..., got ...")``, or None (``depth`` None: unchecked).

    ``part`` is ``"rotation"``, ``"last row"`` (of the extrinsic), ``"intrinsic"`` or ``"depth"``, in file
    order, so that the reader names the lines and the writer the argument. The rules are the module docstring's.
    """
    if _is_singular(extrinsic[:3, :3]):
        return "rotation", f"expected an invertible rotation block (3x3 upper left), got {extrinsic[:3, :3].tolist()}"
    if not np.allclose(extrinsic[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=1e-6):
        return "last row", f"expected the last row of the extrinsic to be 0 0 0 1, got {extrinsic[3].tolist()}"
    if _is_singular(intrinsic):
        return "intrinsic", f"expected an invertible intrinsic K (non-zero focal lengths), got {intrinsic.tolist()}"
    if depth is None:
        return None
    numbers = " ".join(repr(float(v)) for v in depth)
    if not depth[0] > 0:
        return "depth", f"expected a positive depth_min (1st number), got '{numbers}'"
    if len(depth) >= 3 and not (float(depth[2]).is_integer() and depth[2] >= 1):
        return "depth", f"expected depth_num (3rd number) to be a positive integer, got {depth[2]}"
    if len(depth) >= 3 and not depth[1] > 0:
        return "depth", f"expected a positive depth_interval (2nd number), got '{numbers}'"
    if len(depth) == 4 and not depth[3] > depth[0]:
        return "depth", f"expected depth_max (4th number) above depth_min (1st), got '{numbers}'"
    return None


def _is_singular(matrix: np.ndarray) -> bool:
    """Whether the smallest singular value is at most ``_SINGULAR`` times the largest (scale-free)."""
    values = np.linalg.svd(matrix, compute_uv=False)
    return not values[-1] > _SINGULAR * values[0]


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
