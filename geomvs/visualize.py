"""Pictures of depth maps and confidences: colour-mapped PNG previews, written atomically."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch

from geomvs.io._atomic import atomic_write_bytes

__all__ = ["colorize", "save_png", "depth_preview"]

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
