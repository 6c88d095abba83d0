"""Camera rigs for synthetic scenes: look-at extrinsics and DTU-like rings of views.

OpenCV convention: world-to-camera extrinsics (``x_cam = R x_world + t``), x right, y down,
z forward, intrinsics in pixels with pixel centres at integer coordinates. The world is z-up,
in millimetres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

__all__ = ["CameraRig", "look_at", "intrinsics_matrix", "ring_cameras"]


class CameraRig(NamedTuple):
    """A set of cameras sharing one image size.

    Attributes:
        intrinsics: shape `(V, 3, 3)` float64: pixel intrinsics.
        extrinsics: shape `(V, 4, 4)` float64: world-to-camera transforms.
        height: image height in pixels.
        width: image width in pixels.
    """

    intrinsics: torch.Tensor
    extrinsics: torch.Tensor
    height: int
    width: int


def look_at(
    eye: torch.Tensor | Sequence[float],
    target: torch.Tensor | Sequence[float],
    up: torch.Tensor | Sequence[float] = (0.0, 0.0, 1.0),
) -> torch.Tensor:
    """World-to-camera extrinsics of cameras at ``eye`` looking at ``target``, image "up" along ``up``.

    Args:
        eye: shape `(..., 3)`: camera centres in world coordinates.
        target: shape `(..., 3)`: points on the optical axes (broadcast with ``eye``).
        up: shape `(..., 3)`: world direction that appears upwards (towards -y) in the image.

    Returns:
        shape `(..., 4, 4)`: extrinsics, dtype of ``eye`` if it is a floating tensor, else float64.

    Raises:
        ValueError: if ``eye`` equals ``target`` or the view direction is parallel to ``up``.

    >>> look_at(torch.tensor([0.0, -600.0, 0.0]), torch.zeros(3)).shape
    torch.Size([4, 4])
    """
    ref = eye if isinstance(eye, torch.Tensor) and eye.is_floating_point() else None
    dtype = ref.dtype if ref is not None else torch.float64
    device = ref.device if ref is not None else None
    eye_t, target_t, up_t = (torch.as_tensor(x, dtype=dtype, device=device) for x in (eye, target, up))
    eye_t, target_t, up_t = torch.broadcast_tensors(eye_t, target_t, up_t)
    if eye_t.shape[-1] != 3:
        raise ValueError(f"eye, target, up: expected shape (..., 3), got {tuple(eye_t.shape)}")
    forward = target_t - eye_t
    fnorm = forward.norm(dim=-1, keepdim=True)
    right = torch.linalg.cross(forward, up_t, dim=-1)
    rnorm = right.norm(dim=-1, keepdim=True)
    if bool((fnorm == 0).any()) or bool((rnorm <= 1e-12 * fnorm * up_t.norm(dim=-1, keepdim=True)).any()):
        raise ValueError("eye, target, up: expected eye != target and a view direction not parallel to up")
    z = forward / fnorm
    x = right / rnorm
    y = torch.linalg.cross(z, x, dim=-1)
    rot = torch.stack([x, y, z], dim=-2)
    extrinsics = torch.zeros(eye_t.shape[:-1] + (4, 4), dtype=dtype, device=eye_t.device)
    extrinsics[..., :3, :3] = rot
    extrinsics[..., :3, 3] = -(rot @ eye_t.unsqueeze(-1)).squeeze(-1)
    extrinsics[..., 3, 3] = 1.0
    return extrinsics


def intrinsics_matrix(
    focal: float | tuple[float, float],
    *,
    height: int,
    width: int,
    principal: tuple[float, float] | None = None,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """A pinhole intrinsics matrix.

    Args:
        focal: ``f`` or ``(fx, fy)`` in pixels.
        height: image height (for the default principal point).
        width: image width (for the default principal point).
        principal: ``(cx, cy)``; the image centre ``((W - 1) / 2, (H - 1) / 2)`` if ``None``.
        dtype: floating dtype of the result.

    Returns:
        shape `(3, 3)`: ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
    """
    fx, fy = (focal, focal) if np.ndim(focal) == 0 else focal
    cx, cy = principal if principal is not None else ((width - 1) / 2.0, (height - 1) / 2.0)
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def ring_cameras(
    num_views: int,
    *,
    height: int,
    width: int,
    distance: float = 600.0,
    focal: float | None = None,
    target: Sequence[float] = (0.0, 0.0, 0.0),
    elevation: tuple[float, float] = (20.0, 50.0),
    rows: int | None = None,
    azimuth_step: float = 9.0,
    azimuth_center: float = -90.0,
    jitter: float = 1.0,
    seed: int = 0,
) -> CameraRig:
    """Cameras on rows of an arc around ``target``, all looking at it (like DTU's 49 views).

    Views fill ``rows`` rows of constant elevation, evenly spaced over ``elevation`` (degrees
    above the target's horizontal plane), ``azimuth_step`` degrees apart within a row and
    centred on ``azimuth_center`` (degrees from +x; -90 puts the cameras on the -y side
    looking towards +y). Rows are ordered by elevation and traversed in alternating directions,
    so consecutive indices are neighbours. ``jitter`` scales small seeded perturbations:
    +-0.5 deg of azimuth and elevation, +-1% distance, +-4 mm of look-at point, +-0.5% focal
    length and +-0.5% of the image size of principal point.

    Args:
        num_views: number of views V.
        height: image height H in pixels.
        width: image width W in pixels.
        distance: camera-to-target distance in mm.
        focal: focal length in pixels; ``2.25 * width`` (360 px at 160 wide) if ``None``.
        target: shape `(3,)`: the point all cameras look at.
        elevation: ``(lowest, highest)`` row elevation in degrees.
        rows: number of rows; ``round(sqrt(V / 2))`` (5 for 49 views, 1 below 8) if ``None``.
        azimuth_step: degrees between neighbours in a row.
        azimuth_center: azimuth of the middle of each row, degrees.
        jitter: scale of the random perturbations (0 for an exact, regular rig).
        seed: random seed for the jitter.

    Returns:
        The rig: intrinsics `(V, 3, 3)` and extrinsics `(V, 4, 4)`, float64.

    Raises:
        ValueError: for non-positive counts, sizes, distance or focal length.

    >>> rig = ring_cameras(49, height=128, width=160)
    >>> rig.intrinsics.shape, rig.extrinsics.shape
    (torch.Size([49, 3, 3]), torch.Size([49, 4, 4]))
    """
    if int(num_views) < 1:
        raise ValueError(f"num_views: expected at least 1, got {num_views}")
    if int(height) < 1 or int(width) < 1:
        raise ValueError(f"height, width: expected positive sizes, got {height}x{width}")
    focal = 2.25 * width if focal is None else float(focal)
    if not (distance > 0 and focal > 0):
        raise ValueError(f"distance, focal: expected positive values, got {distance}, {focal}")
    num_views = int(num_views)
    rows = (1 if num_views < 8 else max(1, round(math.sqrt(num_views / 2)))) if rows is None else int(rows)
    if not 1 <= rows <= num_views:
        raise ValueError(f"rows: expected 1..{num_views}, got {rows}")
    rng = np.random.default_rng(seed)
    per_row = [num_views // rows + (1 if r < num_views % rows else 0) for r in range(rows)]
    elevations = np.linspace(elevation[0], elevation[1], rows) if rows > 1 else [0.5 * (elevation[0] + elevation[1])]
    az, el = [], []
    for r, count in enumerate(per_row):
        offsets = (np.arange(count) - (count - 1) / 2.0) * azimuth_step
        az.extend(azimuth_center + (offsets if r % 2 == 0 else offsets[::-1]))
        el.extend([elevations[r]] * count)
    az_rad = np.radians(np.asarray(az) + jitter * rng.uniform(-0.5, 0.5, num_views))
    el_rad = np.radians(np.asarray(el) + jitter * rng.uniform(-0.5, 0.5, num_views))
    dist = distance * (1.0 + jitter * rng.uniform(-0.01, 0.01, num_views))
    centre = np.asarray(target, dtype=np.float64)
    eye = centre + dist[:, None] * np.stack(
        [np.cos(el_rad) * np.cos(az_rad), np.cos(el_rad) * np.sin(az_rad), np.sin(el_rad)], axis=1
    )
    aim = centre + jitter * rng.uniform(-4.0, 4.0, (num_views, 3))
    extrinsics = look_at(torch.from_numpy(eye), torch.from_numpy(aim))
    focals = focal * (1.0 + jitter * rng.uniform(-0.005, 0.005, (num_views, 2)))
    principal = np.array([(width - 1) / 2.0, (height - 1) / 2.0]) + jitter * rng.uniform(
        -0.005, 0.005, (num_views, 2)
    ) * np.array([width, height])
    intrinsics = torch.stack(
        [
            intrinsics_matrix(tuple(f), height=height, width=width, principal=tuple(p))
            for f, p in zip(focals.tolist(), principal.tolist())
        ]
    )
    return CameraRig(intrinsics, extrinsics, int(height), int(width))
