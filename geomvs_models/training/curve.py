"""The loss curve of a run as a PNG, rasterised without a plotting library."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from geomvs.apps.visualize import save_png

__all__ = ["loss_curve_image", "save_loss_curve"]


def loss_curve_image(losses: Sequence[float], *, height: int = 240, width: int = 480, margin: int = 12) -> np.ndarray:
    """Rasterise a loss curve (a dark polyline on white, y from min to max loss) without a plotting library.

    Non-finite losses are left out.

    Args:
        losses: the loss of each step, in order.
        height: image height in pixels.
        width: image width in pixels.
        margin: pixels between the border and the axes.

    Returns:
        shape `(height, width, 3)` uint8.

    >>> loss_curve_image([3.0, 2.0, 1.0], height=50, width=100).shape
    (50, 100, 3)
    """
    image = np.full((height, width, 3), 255, np.uint8)
    image[margin:height - margin, margin] = 160  # axes
    image[height - margin, margin:width - margin] = 160
    values = np.asarray(losses, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return image
    low, high = values.min(), values.max()
    span = high - low if high > low else 1.0
    xs = margin + (width - 2 * margin - 1) * (np.arange(values.size) / max(values.size - 1, 1))
    ys = height - margin - 1 - (height - 2 * margin - 1) * (values - low) / span
    if values.size == 1:
        xs, ys = np.repeat(xs, 2), np.repeat(ys, 2)
    for (x0, y0), (x1, y1) in zip(zip(xs[:-1], ys[:-1], strict=True), zip(xs[1:], ys[1:], strict=True), strict=True):
        samples = int(max(abs(x1 - x0), abs(y1 - y0))) + 2
        px = np.round(np.linspace(x0, x1, samples)).astype(int)
        py = np.round(np.linspace(y0, y1, samples)).astype(int)
        image[py, px] = (30, 60, 200)
    return image


def save_loss_curve(path: str | os.PathLike, losses: Sequence[float]) -> None:
    """Write :func:`loss_curve_image` of ``losses`` to ``path`` as a PNG, atomically.

    Args:
        path: the PNG file.
        losses: the loss of each step, in order.
    """
    save_png(path, loss_curve_image(losses))
