"""Pictures to read: depth, confidence and error maps with colorbars and units, shaded point clouds, PNG files.

A picture is a row of :class:`Panel` s, each an RGB image or a scalar map with its colormap, range and
colorbar label, built by :func:`depth_panels`, :func:`error_panels` or :func:`cloud_panels`, drawn by
:func:`render_panels` into a uint8 array and written by :func:`save_panels` (atomically, as every PNG here).
Drawing (:func:`draw_figure`) uses matplotlib's object API (``Figure`` + ``FigureCanvasAgg``): no pyplot, no
GUI backend, and a lock, so threads can draw pictures. matplotlib is imported on the first picture.

Each kind of map has its own colormap (depth :data:`DEPTH_CMAP`, confidence :data:`CONFIDENCE_CMAP`,
error :data:`ERROR_CMAP`), so a depth panel is never read as a confidence; pixels without data are grey.
"""

from __future__ import annotations

import math
import textwrap
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from geomvs._optional import require
from geomvs.apps.rendering import _array, orbit_camera, render_points, render_shaded
from geomvs.cameras import scale_intrinsics
from geomvs.checks import check_shapes
from geomvs.io.atomic import atomic_write_bytes

iio = require("imageio.v3", extra="io", purpose="writing PNG pictures")

__all__ = [
    "DEPTH_CMAP",
    "CONFIDENCE_CMAP",
    "ERROR_CMAP",
    "Panel",
    "DepthErrors",
    "robust_range",
    "colorize",
    "depth_panels",
    "stage_confidence_panels",
    "depth_errors",
    "error_panels",
    "render_panels",
    "save_panels",
    "draw_figure",
    "save_png",
    "cloud_panels",
]

DEPTH_CMAP = "viridis"
CONFIDENCE_CMAP = "magma"
ERROR_CMAP = "YlOrRd"
# Pixels of a map without data (no ground truth, an invalid depth).
_NO_DATA = "#9a9a9a"
# Within / outside the error bound: blue and orange stay apart for red-green colour blindness.
_WITHIN_COLOURS = ("#e66101", "#2c7bb6")
_FONT = 8.0
_DRAWING = threading.Lock()


class Panel(NamedTuple):
    """One panel of a picture.

    Attributes:
        title: the text above it (wrapped to the panel's width).
        values: shape `(H, W, 3)` uint8: an image shown as it is; or `(H, W)` float: a map drawn with ``cmap``
            from ``vmin`` to ``vmax`` (NaN: no data, grey; values beyond the range get the end colours and an
            arrow on the colorbar).
        cmap: a matplotlib colormap name, or a tuple of colours for a discrete map; None for an image.
        vmin: the value of the first colour.
        vmax: the value of the last colour.
        label: the colorbar's label, with its units; None: no colorbar.
        ticks: ``(value, text)`` pairs naming the colorbar's ticks (a discrete map's classes); empty: numbers.
    """

    title: str
    values: np.ndarray
    cmap: str | tuple[str, ...] | None = None
    vmin: float = 0.0
    vmax: float = 1.0
    label: str | None = None
    ticks: tuple[tuple[float, str], ...] = ()


class DepthErrors(NamedTuple):
    """Per-pixel errors of a depth estimate, over the pixels with ground truth.

    Attributes:
        abs_error: shape `(H, W)` float64: ``|estimate - ground truth|``, ``inf`` where the estimate is not
            finite, NaN without ground truth.
        within: shape `(H, W)` bool: ground-truth pixels with ``abs_error <= multiple * interval``.
        mask: shape `(H, W)` bool: the pixels with ground truth.
    """

    abs_error: np.ndarray
    within: np.ndarray
    mask: np.ndarray


def _check_maps(**maps: np.ndarray) -> None:
    """Every map `(H, W)` (an image `(H, W, 3)`), one size for all: geomvs's shape check on numpy arrays."""
    check_shapes({name: (torch.empty(array.shape, device="meta"), "H W 3" if name == "image" else "H W")
                  for name, array in maps.items() if array is not None})


def robust_range(
    values: np.ndarray | torch.Tensor,
    mask: np.ndarray | torch.Tensor | None = None,
    *,
    percentiles: tuple[float, float] = (2.0, 98.0),
) -> tuple[float, float]:
    """The range of a map that a few outliers do not stretch: percentiles of its valid values.

    Args:
        values: shape `(H, W)`.
        mask: shape `(H, W)` bool: the valid pixels (default: the finite ones; non-finite ones never count).
        percentiles: the low and high percentile.

    Returns:
        ``(low, high)``; ``(0.0, 1.0)`` when no pixel is valid.

    >>> robust_range(np.arange(101.0)[None], percentiles=(10, 90))
    (10.0, 90.0)
    """
    array = _array(values, np.float64)
    mask = None if mask is None else _array(mask, bool)
    _check_maps(values=array, mask=mask)
    keep = np.isfinite(array) if mask is None else np.isfinite(array) & mask
    if not keep.any():
        return 0.0, 1.0
    low, high = np.percentile(array[keep], percentiles)
    return float(low), float(high)


def _range(values: np.ndarray, keep: np.ndarray, vmin: float | None, vmax: float | None) -> tuple[float, float]:
    """The range given, robust (:func:`robust_range` over ``keep``) where not."""
    low, high = robust_range(values, keep)
    return low if vmin is None else vmin, high if vmax is None else vmax


def colorize(
    values: np.ndarray | torch.Tensor,
    *,
    mask: np.ndarray | torch.Tensor | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str = DEPTH_CMAP,
) -> np.ndarray:
    """Map a 2D array to RGB colours with a matplotlib colormap (masked-out pixels black), without a colorbar.

    Args:
        values: shape `(H, W)`.
        mask: shape `(H, W)` bool: pixels to colour (default: the finite ones).
        vmin: value mapped to the first colour (default: 2nd percentile of the masked values).
        vmax: value mapped to the last colour (default: 98th percentile).
        cmap: the colormap's name.

    Returns:
        shape `(H, W, 3)` uint8.
    """
    array = _array(values, np.float64)
    mask = None if mask is None else _array(mask, bool)
    _check_maps(values=array, mask=mask)
    keep = np.isfinite(array) if mask is None else np.isfinite(array) & mask
    low, high = _range(array, keep, vmin, vmax)
    colormap = require("matplotlib", extra="io", purpose="colour maps").colormaps[cmap]
    out = np.zeros(array.shape + (3,), dtype=np.uint8)
    out[keep] = colormap(np.clip((array[keep] - low) / max(high - low, 1e-12), 0, 1), bytes=True)[:, :3]
    return out


def _image_panel(image: np.ndarray | torch.Tensor) -> Panel:
    rgb = _array(image)
    if rgb.dtype != np.uint8:
        rgb = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    return Panel("image", rgb)


def _map_panel(title: str, values: np.ndarray, keep: np.ndarray, cmap: str, label: str,
               vmin: float | None = None, vmax: float | None = None) -> Panel:
    """A scalar panel: NaN outside ``keep``; the range robust over ``keep`` unless given."""
    return Panel(title, np.where(keep, values, np.nan), cmap, *_range(values, keep, vmin, vmax), label)


def _confidence_panel(confidence: np.ndarray) -> Panel:
    return _map_panel("confidence", confidence, np.isfinite(confidence), CONFIDENCE_CMAP, "confidence", 0.0, 1.0)


def depth_panels(
    image: np.ndarray | torch.Tensor,
    depth: np.ndarray | torch.Tensor,
    confidence: np.ndarray | torch.Tensor,
    *,
    units: str,
    mask: np.ndarray | torch.Tensor | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
) -> list[Panel]:
    """The preview of one depth estimate: image | depth (colorbar in ``units``) | confidence (0..1).

    Args:
        image: shape `(H, W, 3)`: uint8, or float in [0, 1].
        depth: shape `(H, W)`.
        confidence: shape `(H, W)`: in [0, 1].
        units: the depth's units, e.g. ``"mm"`` for DTU.
        mask: shape `(H, W)` bool: the valid depths (default: finite and positive).
        vmin: the depth of the first colour (default: 2nd percentile of the valid depths).
        vmax: the depth of the last colour (default: 98th percentile).

    Returns:
        Three :class:`Panel` s, for :func:`render_panels` or :func:`save_panels`.
    """
    depth, confidence = _array(depth, np.float64), _array(confidence, np.float64)
    keep = np.isfinite(depth) & (depth > 0) if mask is None else _array(mask, bool)
    _check_maps(image=_array(image), depth=depth, confidence=confidence, mask=keep)
    return [
        _image_panel(image),
        _map_panel("depth", depth, keep, DEPTH_CMAP, f"depth ({units})", vmin, vmax),
        _confidence_panel(confidence),
    ]


def stage_confidence_panels(
    stage_confidences: Sequence[np.ndarray | torch.Tensor],
    confidence: np.ndarray | torch.Tensor,
) -> list[Panel]:
    """A coarse-to-fine estimate's confidences: each stage's | the one written (0..1 each).

    A stage's map is shown at the written map's size by repeating its pixels (nearest neighbour: its own
    pixels, not an interpolation); its title gives its resolution.

    Args:
        stage_confidences: coarsest first, each `(h_s, w_s)` with ``H / h_s`` and ``W / w_s`` whole numbers.
        confidence: shape `(H, W)`: the confidence written (e.g. the stages' product).

    Returns:
        ``len(stage_confidences) + 1`` :class:`Panel` s.
    """
    confidence = _array(confidence, np.float64)
    _check_maps(confidence=confidence)
    height, width = confidence.shape
    panels = []
    for index, stage in enumerate(stage_confidences):
        stage = _array(stage, np.float64)
        _check_maps(**{f"stage_confidences[{index}]": stage})
        h, w = stage.shape
        if height % h or width % w:
            raise ValueError(f"stage_confidences[{index}]: shape {(h, w)} does not divide the written confidence's "
                             f"{(height, width)}")
        shown = np.repeat(np.repeat(stage, height // h, axis=0), width // w, axis=1)
        panels.append(_map_panel(f"stage {index + 1} confidence ({h}x{w})", shown, np.isfinite(shown),
                                 CONFIDENCE_CMAP, "confidence", 0.0, 1.0))
    panels.append(_map_panel(f"confidence written ({height}x{width})", confidence, np.isfinite(confidence),
                             CONFIDENCE_CMAP, "confidence", 0.0, 1.0))
    return panels


def depth_errors(
    depth_est: np.ndarray | torch.Tensor,
    depth_gt: np.ndarray | torch.Tensor,
    mask: np.ndarray | torch.Tensor,
    *,
    interval: float,
    multiple: float = 2.0,
) -> DepthErrors:
    """Per-pixel errors of a depth estimate, as :func:`geomvs.metrics.depth_metrics` scores them.

    The fraction of ``within`` over ``mask`` is ``depth_metrics(...).within_interval[multiple]`` (in percent).

    Args:
        depth_est: shape `(H, W)`: the estimate.
        depth_gt: shape `(H, W)`: the ground truth.
        mask: shape `(H, W)` bool: the pixels with ground truth.
        interval: the depth interval.
        multiple: the error bound in intervals.

    Returns:
        :class:`DepthErrors`.
    """
    est, gt, mask = _array(depth_est, np.float64), _array(depth_gt, np.float64), _array(mask, bool)
    _check_maps(depth_est=est, depth_gt=gt, mask=mask)
    with np.errstate(invalid="ignore"):
        error = np.where(np.isfinite(est), np.abs(est - gt), np.inf)
    return DepthErrors(np.where(mask, error, np.nan), mask & (error <= multiple * interval), mask)


def error_panels(
    image: np.ndarray | torch.Tensor,
    depth_gt: np.ndarray | torch.Tensor,
    depth_est: np.ndarray | torch.Tensor,
    confidence: np.ndarray | torch.Tensor,
    *,
    mask: np.ndarray | torch.Tensor,
    interval: float,
    units: str,
    multiple: float = 2.0,
) -> list[Panel]:
    """An estimate against its ground truth: image | ground truth | estimate | confidence | error | within bound.

    Ground truth and estimate share one depth range (robust over the ground truth); the error panel's range is
    0 to the 98th percentile of the errors; the last panel shows the ground-truth pixels within
    ``multiple`` intervals (:func:`depth_errors`). The titles give the mean error and that percentage.

    Args:
        image: shape `(H, W, 3)`: uint8, or float in [0, 1].
        depth_gt: shape `(H, W)`: the ground truth.
        depth_est: shape `(H, W)`: the estimate.
        confidence: shape `(H, W)`: in [0, 1].
        mask: shape `(H, W)` bool: the pixels with ground truth.
        interval: the depth interval, in ``units``.
        units: the depth's units, e.g. ``"mm"``.
        multiple: the error bound in intervals.

    Returns:
        Six :class:`Panel` s.
    """
    gt, est, confidence = (_array(a, np.float64) for a in (depth_gt, depth_est, confidence))
    errors = depth_errors(est, gt, mask, interval=interval, multiple=multiple)
    _check_maps(image=_array(image), depth_gt=gt, confidence=confidence)
    low, high = robust_range(gt, errors.mask)
    measured = errors.abs_error[errors.mask]
    mean = float(np.mean(measured)) if measured.size else math.nan
    percent = 100.0 * errors.within.sum() / max(errors.mask.sum(), 1)
    return [
        _image_panel(image),
        _map_panel("ground truth", gt, errors.mask, DEPTH_CMAP, f"depth ({units})", low, high),
        _map_panel("estimate", est, np.isfinite(est) & (est > 0), DEPTH_CMAP, f"depth ({units})", low, high),
        _confidence_panel(confidence),
        _map_panel(f"|estimate - truth|\nMAE {mean:.3g} {units}", errors.abs_error, errors.mask, ERROR_CMAP,
                   f"error ({units})", 0.0),
        Panel(f"error ≤ {multiple:g} intervals ({multiple * interval:.3g} {units})\n{percent:.1f}% of the pixels",
              np.where(errors.mask, errors.within.astype(np.float64), np.nan), _WITHIN_COLOURS, 0.0, 1.0,
              "", ((0.25, "outside"), (0.75, "within"))),
    ]


def draw_figure(width: int, height: int, paint: Callable[[Any], None], *, dpi: int = 100) -> np.ndarray:
    """Draw a picture: ``paint(figure)`` fills a fresh matplotlib ``Figure`` of ``width x height`` pixels.

    The figure has its own Agg canvas (no pyplot, no GUI backend, no global state of ours). matplotlib itself
    is not thread-safe (its text and font caches are shared), so pictures are drawn one at a time, under a lock.

    Args:
        width: pixels.
        height: pixels.
        paint: adds axes and artists to the ``matplotlib.figure.Figure`` it is given.
        dpi: pixels per inch (font sizes are in points).

    Returns:
        shape `(height, width, 3)` uint8.
    """
    figure_module = require("matplotlib.figure", extra="io", purpose="drawing pictures")
    agg = require("matplotlib.backends.backend_agg", extra="io", purpose="drawing pictures")
    with _DRAWING:
        figure = figure_module.Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor="white")
        agg.FigureCanvasAgg(figure)
        paint(figure)
        figure.canvas.draw()
        return np.array(figure.canvas.buffer_rgba())[..., :3]


def _draw_panel(figure, panel: Panel, box: tuple[float, float, float, float], colorbar: tuple[float, float],
                scale: float) -> None:
    """One panel in ``box`` (left, bottom, width, height: figure fractions); its colorbar at (bottom, height)."""
    matplotlib = require("matplotlib", extra="io", purpose="drawing pictures")
    colors = require("matplotlib.colors", extra="io", purpose="drawing pictures")
    ticker = require("matplotlib.ticker", extra="io", purpose="drawing pictures")
    ax = figure.add_axes(box)
    ax.set_xticks([])
    ax.set_yticks([])
    pixels = box[2] * figure.bbox.width
    title = "\n".join(textwrap.fill(line, max(10, int(pixels / 5.2))) for line in panel.title.split("\n"))
    ax.set_title(title, fontsize=_FONT, pad=3)
    # Upscaled pixels stay square; downscaled maps are averaged rather than aliased.
    options = {"interpolation": "nearest" if scale >= 1 else "antialiased", "aspect": "auto"}
    if panel.cmap is None:
        ax.imshow(panel.values, **options)
        return
    cmap = (matplotlib.colormaps[panel.cmap] if isinstance(panel.cmap, str)
            else colors.ListedColormap(list(panel.cmap))).with_extremes(bad=_NO_DATA)
    vmin, vmax = panel.vmin, max(panel.vmax, panel.vmin + 1e-9)
    data = panel.values[~np.isnan(panel.values)]
    extend = ("neither", "min", "max", "both")[int((data < vmin).any()) + 2 * int((data > vmax).any())]
    image = ax.imshow(np.clip(panel.values, vmin, vmax), cmap=cmap, vmin=vmin, vmax=vmax, **options)
    if panel.label is None:
        return
    cax = figure.add_axes((box[0], colorbar[0], box[2], colorbar[1]))
    bar = figure.colorbar(image, cax=cax, orientation="horizontal", extend=extend, extendfrac=0.04)
    if panel.ticks:
        bar.set_ticks([value for value, _ in panel.ticks], labels=[text for _, text in panel.ticks])
    else:
        bar.locator = ticker.MaxNLocator(nbins=max(2, int(pixels) // 50))
        bar.update_ticks()
    bar.ax.tick_params(labelsize=_FONT - 0.5, length=2, pad=1)
    bar.set_label(panel.label, fontsize=_FONT, labelpad=1)


def render_panels(panels: Sequence[Panel], *, min_width: int = 160, max_width: int = 640) -> np.ndarray:
    """Draw panels side by side, each with its title and (for maps) a colorbar below.

    A panel is shown at the data's resolution, scaled up to ``min_width`` or down to ``max_width`` pixels.

    Args:
        panels: one size `(H, W)` for all.
        min_width: the narrowest panel, in pixels.
        max_width: the widest panel, in pixels.

    Returns:
        shape `(height, width, 3)` uint8: the picture.
    """
    if not panels:
        raise ValueError("panels: expected at least one panel, got none")
    check_shapes({f"panels[{i}].values": (torch.empty(p.values.shape, device="meta"), "H W 3" if p.cmap is None
                                          else "H W") for i, p in enumerate(panels)})
    height, width = panels[0].values.shape[:2]
    scale = min(max(1.0, min_width / width), max_width / width)
    pw, ph = round(width * scale), round(height * scale)
    # Pixels: the margins, the gap between panels (room for the colorbars' end labels), the titles' two lines.
    margin, gap, top = 10, 30, 34
    bottom = 50 if any(p.label is not None for p in panels) else margin
    fw, fh = 2 * margin + len(panels) * pw + (len(panels) - 1) * gap, top + ph + bottom

    def paint(figure) -> None:
        for i, panel in enumerate(panels):
            box = ((margin + i * (pw + gap)) / fw, bottom / fh, pw / fw, ph / fh)
            _draw_panel(figure, panel, box, ((bottom - 15) / fh, 9 / fh), scale)

    return draw_figure(fw, fh, paint)


def save_png(path: str | Path, image: np.ndarray) -> None:
    """Write an `(H, W)` or `(H, W, 3)` uint8 image (or float in [0, 1]) as PNG, atomically."""
    array = np.asarray(image)
    if array.dtype != np.uint8:
        array = np.round(np.clip(array, 0, 1) * 255).astype(np.uint8)
    atomic_write_bytes(path, iio.imwrite("<bytes>", array, extension=".png"))


def save_panels(path: str | Path, panels: Sequence[Panel], **options) -> None:
    """Write :func:`render_panels` of ``panels`` (and its ``**options``) as PNG, atomically."""
    save_png(path, render_panels(panels, **options))


def cloud_panels(
    points: np.ndarray | torch.Tensor,
    colors: np.ndarray | torch.Tensor,
    intrinsics: np.ndarray | torch.Tensor,
    extrinsics: np.ndarray | torch.Tensor,
    height: int,
    width: int,
    *,
    yaw: float = 35.0,
    pitch: float = 25.0,
    scale: float = 1.0,
) -> list[Panel]:
    """A point cloud: its colours from a reference camera | its shape, shaded, from an oblique camera.

    The oblique camera is :func:`~geomvs.apps.rendering.orbit_camera` of the reference round the cloud's median
    point (robust to stray points), with the reference's intrinsics; both views are rendered at ``scale`` times
    the reference's resolution.

    Args:
        points: shape `(N, 3)`: world points (e.g. a PLY's vertices).
        colors: shape `(N, 3)` uint8.
        intrinsics: shape `(3, 3)`: of the reference camera.
        extrinsics: shape `(4, 4)`: world-to-camera of the reference camera.
        height: the reference's image height.
        width: the reference's image width.
        yaw: degrees to the right of the oblique camera.
        pitch: degrees up of the oblique camera.
        scale: the pictures' size over the reference's image size.

    Returns:
        Two :class:`Panel` s.
    """
    pts = _array(points, np.float64)
    k = scale_intrinsics(torch.as_tensor(_array(intrinsics, np.float64)), scale, convention="center").numpy()
    size = round(height * scale), round(width * scale)
    # Splats and the normals' window grow with the resolution, so both views stay free of holes.
    reference = render_points(pts, colors, k, extrinsics, *size, radius=int(scale // 2))
    e = _array(extrinsics, np.float64)
    # An empty cloud still gets a picture: the oblique camera then turns round a point ahead of the reference.
    center = np.median(pts, axis=0) if len(pts) else e[:3, :3].T @ (np.array([0.0, 0.0, 1.0]) - e[:3, 3])
    oblique = orbit_camera(extrinsics, center, yaw=yaw, pitch=pitch)
    shading = render_shaded(pts, k, oblique, *size, radius=max(1, int(scale // 2)),
                            window=max(2, round(1.5 * scale))).shading
    gray = np.round(np.nan_to_num(shading, nan=0.0) * 255).astype(np.uint8)
    return [
        Panel(f"{len(pts)} points, seen by the reference camera", reference),
        Panel(f"shaded, from {yaw:g}° right, {pitch:g}° up", np.repeat(gray[..., None], 3, axis=-1)),
    ]
