"""Pictures of depth maps and confidences: colour-mapped PNG previews, written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from geomvs._optional import require
from geomvs.cameras import project
from geomvs.io.atomic import atomic_write_bytes

iio = require("imageio.v3", extra="io", purpose="writing PNG pictures")

__all__ = ["colorize", "save_png", "depth_preview", "render_points"]

# Anchor colours of a perceptually ordered dark-blue -> green -> yellow map, interpolated linearly.
_ANCHORS = np.array(
    [
        [0.18, 0.02, 0.33],
        [0.23, 0.32, 0.55],
        [0.13, 0.57, 0.55],
        [0.37, 0.79, 0.38],
        [0.99, 0.91, 0.15],
    ]
)


def colorize(
    values: np.ndarray | torch.Tensor,
    *,
    mask: np.ndarray | torch.Tensor | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
) -> np.ndarray:
    """Map a 2D array to RGB colours (low values dark blue, high values yellow; masked-out pixels black).

    Args:
        values: shape `(H, W)`.
        mask: shape `(H, W)` bool: pixels to colour (default: the finite ones).
        vmin: value mapped to the first colour (default: 2nd percentile of the masked values).
        vmax: value mapped to the last colour (default: 98th percentile).

    Returns:
        shape `(H, W, 3)` uint8.
    """
    array = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
    if array.ndim != 2:
        raise ValueError(f"values: expected shape (H, W), got {array.shape}")
    keep = np.isfinite(array)
    if mask is not None:
        mask = mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
        if mask.shape != array.shape:
            raise ValueError(f"mask: expected shape {array.shape}, got {mask.shape}")
        keep &= mask.astype(bool)
    out = np.zeros(array.shape + (3,), dtype=np.uint8)
    if not keep.any():
        return out
    low = np.percentile(array[keep], 2) if vmin is None else vmin
    high = np.percentile(array[keep], 98) if vmax is None else vmax
    t = np.clip((array[keep] - low) / max(high - low, 1e-12), 0, 1) * (len(_ANCHORS) - 1)
    index = np.minimum(t.astype(int), len(_ANCHORS) - 2)
    frac = (t - index)[:, None]
    colours = _ANCHORS[index] * (1 - frac) + _ANCHORS[index + 1] * frac
    out[keep] = np.round(colours * 255).astype(np.uint8)
    return out


def save_png(path: str | Path, image: np.ndarray) -> None:
    """Write an `(H, W)` or `(H, W, 3)` uint8 image (or float in [0, 1]) as PNG, atomically."""
    array = np.asarray(image)
    if array.dtype != np.uint8:
        array = np.round(np.clip(array, 0, 1) * 255).astype(np.uint8)
    atomic_write_bytes(path, iio.imwrite("<bytes>", array, extension=".png"))


def depth_preview(
    path: str | Path,
    depth: np.ndarray | torch.Tensor,
    *,
    mask: np.ndarray | torch.Tensor | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
) -> None:
    """Save a colour-mapped depth map (see :func:`colorize`) as PNG."""
    save_png(path, colorize(depth, mask=mask, vmin=vmin, vmax=vmax))


def render_points(
    points: np.ndarray | torch.Tensor,
    colors: np.ndarray | torch.Tensor,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    height: int,
    width: int,
) -> np.ndarray:
    """A picture of a coloured point cloud seen by a camera: each pixel shows its nearest point (z-buffer).

    Args:
        points: shape `(N, 3)`: world points.
        colors: shape `(N, 3)` uint8.
        intrinsics: shape `(3, 3)`.
        extrinsics: shape `(4, 4)`: world-to-camera.
        height: image height.
        width: image width.

    Returns:
        shape `(H, W, 3)` uint8; pixels no point falls on are black.
    """
    pts = torch.as_tensor(np.asarray(points) if not isinstance(points, torch.Tensor) else points)
    rgb = np.asarray(colors.detach().cpu() if isinstance(colors, torch.Tensor) else colors)
    if pts.ndim != 2 or pts.shape[1] != 3 or rgb.shape != tuple(pts.shape):
        raise ValueError(f"points, colors: expected two (N, 3) arrays, got {tuple(pts.shape)} and {rgb.shape}")
    k, e = intrinsics.to(torch.float64), extrinsics.to(torch.float64)
    uv, z = project(pts.to(torch.float64)[None], k[None], e[None])
    u, v, z = uv[0, :, 0].round().long(), uv[0, :, 1].round().long(), z[0]
    keep = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u, v, z, rgb = u[keep].numpy(), v[keep].numpy(), z[keep].numpy(), rgb[keep.numpy()]
    # Far to near, so the nearest point of each pixel is written last.
    order = np.argsort(-z, kind="stable")
    image = np.zeros((height, width, 3), dtype=np.uint8)
    image[v[order], u[order]] = rgb[order]
    return image
