"""Plane-sweep warping: source features sampled on the reference grid at per-pixel depth hypotheses.

For reference pixel ``(u, v)`` and hypothesis ``d``, the source point is ``T @ (u d, v d, d, 1)`` with
``T = src_pix_from_ref_pix`` (:func:`geomvs.cameras.pixel_transform`), and the feature is read there by
bilinear interpolation with zero padding (``grid_sample``, ``align_corners=True``: integer pixel
centres). Points with source depth below ``min_depth`` (behind or at the camera) read zero.

Everything is differentiable in the features, the depths and the transform (hence the poses). Under
autocast the grid and the bilinear sampling are computed in float32 (see :mod:`geomvs.precision`); warped
features come back in the source features' dtype.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import NamedTuple

import torch
import torch.nn.functional as F

from geomvs.cameras import MultiViewCameras
from geomvs.checks import check_shapes
from geomvs.precision import at_least_float32, autocast_disabled, full_precision

__all__ = ["Warped", "WarpChunk", "sampling_grid", "warp_features", "warp_chunks", "warp_views", "warp_source_views"]

# Source depths below this (behind or at the camera) read zero: the default of ``min_depth``.
MIN_SOURCE_DEPTH = 1e-6


class Warped(NamedTuple):
    """Result of :func:`warp_features` (one source view) and :func:`warp_views` (S views, shapes with an S).

    Attributes:
        features: shape `(B, C, D, H, W)` or `(B, S, C, D, H, W)`: source features on the reference grid.
        valid: shape `(B, D, H, W)` or `(B, S, D, H, W)`: in front of the source camera and inside its image
            (pixel centres within ``[0, W - 1] x [0, H - 1]``, up to a few ulps of rounding).
    """

    features: torch.Tensor
    valid: torch.Tensor


class WarpChunk(NamedTuple):
    """One chunk of hypotheses from :func:`warp_chunks`.

    Attributes:
        start: first hypothesis of the chunk.
        stop: one past its last hypothesis.
        features: shape `(B, C, stop - start, H, W)`: float32 or wider (the source features' dtype when wider).
        valid: shape `(B, stop - start, H, W)` bool, or None when not asked for.
    """

    start: int
    stop: int
    features: torch.Tensor
    valid: torch.Tensor | None


@full_precision
def sampling_grid(
    depths: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    src_height: int,
    src_width: int,
    *,
    min_depth: float = MIN_SOURCE_DEPTH,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised ``grid_sample`` coordinates of every (hypothesis, reference pixel) in the source image.

    Args:
        depths: shape `(B, D, H, W)`: reference-view depth hypotheses.
        src_pix_from_ref_pix: shape `(B, 4, 4)`.
        src_height: source image height.
        src_width: source image width.
        min_depth: source depths below this sample zero.

    Returns:
        ``(grid, valid)``: shapes `(B, D * H, W, 2)` (x, y in ``[-1, 1]`` for ``align_corners=True``; -3, outside,
        for points behind the camera), float32 or wider, and `(B, D, H, W)` bool. The grid is a view of x and
        y planes (``grid[..., 0]`` contiguous), which ``grid_sample`` reads as fast as an interleaved one.
    """
    check_shapes({"depths": (depths, "B D H W"), "src_pix_from_ref_pix": (src_pix_from_ref_pix, "B 4 4")})
    rays, translation = _rays(src_pix_from_ref_pix, depths.shape[2], depths.shape[3], src_height, src_width)
    grid, valid = _grid(depths, rays, translation, min_depth * (src_width - 1) / 2, with_valid=True)
    return grid, valid


def _rays(
    transform: torch.Tensor, height: int, width: int, src_height: int, src_width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays `(B, 4, H * W)` and translation `(B, 4, 1)` of the four rows of grid coordinates, see :func:`_grid`.

    With ``c = ((Ws - 1) / 2, (Hs - 1) / 2)``, the rows of ``src_pix_from_ref_pix`` ``x``, ``y``, ``z`` become
    ``x - cx z``, ``y - cy z``, ``cx z``, ``cy z``: the first two divided by the last two are the
    ``align_corners=True`` grid coordinates ``x / z / c - 1`` of the MVSNet family, in one division instead of a
    division and two normalising passes over every (hypothesis, pixel). An identity warp still puts the border
    pixel centres on exactly -1 and 1, and the float32 grid is as close to the float64 one as the family's or
    closer (3.2e-4 vs 6.4e-4 px at 1152x1600 with the warping benchmark's cameras). The rays are these rows'
    rotation part applied to the pixels ``(u, v, 1)``, summed by broadcasting (no homogeneous pixel grid, no
    matrix product over the pixels).
    """
    half_width, half_height = (src_width - 1) / 2, (src_height - 1) / 2
    grid_rows_from_pix = transform.new_tensor(
        [[1.0, 0.0, -half_width], [0.0, 1.0, -half_height], [0.0, 0.0, half_width], [0.0, 0.0, half_height]]
    )
    rows_from_ref_pix = grid_rows_from_pix @ transform[:, :3]  # (B, 4, 4)
    rotation = rows_from_ref_pix[:, :, :3, None, None]  # (B, 4, 3, 1, 1)
    cols = torch.arange(width, dtype=transform.dtype, device=transform.device)
    rows = torch.arange(height, dtype=transform.dtype, device=transform.device)[:, None]
    rays = torch.addcmul(torch.addcmul(rotation[:, :, 2], rotation[:, :, 1], rows), rotation[:, :, 0], cols)
    return rays.reshape(transform.shape[0], 4, height * width), rows_from_ref_pix[:, :, 3:]


def _grid(
    depths: torch.Tensor,
    rays: torch.Tensor,
    translation: torch.Tensor,
    min_divisor: float,
    *,
    with_valid: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """:func:`sampling_grid` from the rays of :func:`_rays`; ``valid`` is None unless asked for.

    ``min_divisor`` is ``min_depth * (Ws - 1) / 2``: the third row is ``cx z``.
    """
    batch, num_depths, height, width = depths.shape
    # All hypotheses at once, one pass over (2, D, H * W) planes per step: each row is ray * depth +
    # translation (the MVSNet family's rotate once, scale by depth, translate), then numerators / divisors.
    # Numerators and divisors are separate buffers: half the size, the allocator reuses them from call to
    # call instead of mapping (and page-faulting) fresh memory: 32 vs 43 ms of CPU time at 512x640, D = 8.
    flat_depths = depths.reshape(batch, 1, num_depths, -1)
    numerators = torch.addcmul(translation[:, :2, None], rays[:, :2, None], flat_depths)
    divisors = torch.addcmul(translation[:, 2:, None], rays[:, 2:, None], flat_depths)
    behind = divisors[:, :1] < min_divisor
    # Behind the camera the point reads -3 / 1: three half-widths outside the image, where bilinear zero
    # padding reads exactly zero, and a divisor of 1 keeps the gradient finite (a zero z would be 0 / 0).
    numerators.masked_fill_(behind, -3.0)
    divisors.masked_fill_(behind, 1.0)
    coords = numerators / divisors  # (B, 2, D, H * W)
    valid = None
    if with_valid:
        # A few ulps of slack: a point exactly on the border (the last column of an identity warp, say)
        # must not flip to invalid on the rounding of the divide.
        inside = coords.abs() <= 1 + 8 * torch.finfo(coords.dtype).eps
        valid = inside[:, 0].logical_and_(inside[:, 1]).view(batch, num_depths, height, width)
    grid = coords.permute(0, 2, 3, 1).view(batch, num_depths * height, width, 2)
    return grid, valid


class _Grouped(NamedTuple):
    """Source features `(B * groups, C / groups, Hs, Ws)` for :func:`_grid_sample`."""

    features: torch.Tensor
    groups: int


def _group_channels(src_features: torch.Tensor) -> _Grouped:
    """Split the channels into groups, one batch entry each, so that CPU ``grid_sample`` uses every thread.

    On CPU, ``grid_sample`` spreads the batch over the threads and nothing else: a batch of one runs on one
    thread. As groups of channels, one batch entry each, all reading the same grid, every output value is
    computed exactly as without the split, and the groups' outputs are, in order, the memory of the
    `(B, C, ...)` result, so nothing is copied back. Within a group of 4 channels or more the channels are
    made innermost (a copy of the source features, not of the output): the four corners of all its channels
    then share a few cache lines, which makes ``grid_sample`` 10-30% faster on CPU.
    """
    batch, channels, src_height, src_width = src_features.shape
    groups = 1
    if src_features.device.type == "cpu":
        wanted = min(-(-torch.get_num_threads() // batch), channels)
        groups = max(g for g in range(1, wanted + 1) if channels % g == 0)
    per_group = channels // groups
    grouped = src_features.reshape(batch, groups, per_group, src_height, src_width)
    if per_group >= 4:
        grouped = grouped.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
    return _Grouped(grouped.flatten(0, 1), groups)


def _grid_sample(grouped: _Grouped, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear ``grid_sample`` (zero padding, ``align_corners=True``) of grouped features: `(B, C, D * H, W)`."""
    features, groups = grouped
    batch = grid.shape[0]
    if groups > 1:
        grid = grid[:, None].expand(batch, groups, *grid.shape[1:]).flatten(0, 1)
    sampled = F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return sampled.view(batch, groups * features.shape[1], *sampled.shape[2:])


def warp_features(
    src_features: torch.Tensor,
    depths: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    *,
    depth_chunk: int | None = None,
    min_depth: float = MIN_SOURCE_DEPTH,
) -> Warped:
    """Warp source features onto the reference grid at every depth hypothesis.

    Args:
        src_features: shape `(B, C, Hs, Ws)`: source-view features (or image).
        depths: shape `(B, D, H, W)`: per-pixel reference depth hypotheses; H, W define the reference grid.
        src_pix_from_ref_pix: shape `(B, 4, 4)`: from :func:`geomvs.cameras.pixel_transform`, with both
            intrinsics at the resolution of these grids.
        depth_chunk: build the sampling grid for at most this many hypotheses at a time, bounding the
            temporary memory to one chunk; the result is the same.
        min_depth: source depths below this read zero.

    Returns:
        :class:`Warped` with features `(B, C, D, H, W)` in the dtype of ``src_features`` (sampled in float32
        or wider, whatever the autocast) and valid `(B, D, H, W)`.

    >>> feats = torch.rand(1, 4, 6, 8)
    >>> depths = torch.ones(1, 3, 6, 8)
    >>> warp_features(feats, depths, torch.eye(4)[None]).features.shape
    torch.Size([1, 4, 3, 6, 8])
    """
    chunks = warp_chunks(src_features, depths, src_pix_from_ref_pix, depth_chunk=depth_chunk, min_depth=min_depth)
    batch, channels = src_features.shape[:2]
    num_depths, height, width = depths.shape[1:]
    if depth_chunk is None or depth_chunk >= num_depths:
        _, _, features, valid = next(chunks)
        return Warped(features.to(src_features.dtype), valid)
    # Filling preallocated outputs keeps the peak at output + one chunk (a cat would hold two outputs).
    features = src_features.new_empty(batch, channels, num_depths, height, width)
    valid = torch.empty(batch, num_depths, height, width, dtype=torch.bool, device=depths.device)
    for start, stop, sampled, chunk_valid in chunks:
        features[:, :, start:stop], valid[:, start:stop] = sampled, chunk_valid
    return Warped(features, valid)


def warp_views(
    src_features: torch.Tensor,
    depths: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    *,
    depth_chunk: int | None = None,
    min_depth: float = MIN_SOURCE_DEPTH,
) -> Warped:
    """Warp S source views onto the reference grid at every depth hypothesis: :func:`warp_features` per view.

    The result is that of :func:`warp_features` on each view, stacked; the views are warped one at a time
    into the stacked output, so the temporaries (grids) are those of one view. Same precision policy as
    :func:`warp_features`.

    Args:
        src_features: shape `(B, S, C, Hs, Ws)`: source-view features.
        depths: shape `(B, D, H, W)`: per-pixel reference depth hypotheses, shared by the views.
        src_pix_from_ref_pix: shape `(B, S, 4, 4)`: per view, from :func:`geomvs.cameras.pixel_transform`
            (``MultiViewCameras.pixel_transforms()[:, 1:]``).
        depth_chunk: as in :func:`warp_features`.
        min_depth: source depths below this read zero.

    Returns:
        :class:`Warped` with features `(B, S, C, D, H, W)` in the dtype of ``src_features`` and valid
        `(B, S, D, H, W)`.

    >>> warped = warp_views(torch.rand(1, 2, 4, 6, 8), torch.ones(1, 3, 6, 8), torch.eye(4).expand(1, 2, 4, 4))
    >>> tuple(warped.features.shape), tuple(warped.valid.shape)
    ((1, 2, 4, 3, 6, 8), (1, 2, 3, 6, 8))
    """
    dims = check_shapes(
        {
            "src_features": (src_features, "B S C Hs Ws"),
            "depths": (depths, "B D H W"),
            "src_pix_from_ref_pix": (src_pix_from_ref_pix, "B S 4 4"),
        }
    )
    batch, views, channels = dims["B"], dims["S"], dims["C"]
    num_depths, height, width = dims["D"], dims["H"], dims["W"]
    features = src_features.new_empty(batch, views, channels, num_depths, height, width)
    valid = torch.empty(batch, views, num_depths, height, width, dtype=torch.bool, device=depths.device)
    for view in range(views):
        warped = warp_features(
            src_features[:, view], depths, src_pix_from_ref_pix[:, view], depth_chunk=depth_chunk, min_depth=min_depth
        )
        features[:, view], valid[:, view] = warped
    return Warped(features, valid)


def warp_source_views(
    src_features: torch.Tensor,
    depths: torch.Tensor,
    cameras: MultiViewCameras,
    *,
    depth_chunk: int | None = None,
    min_depth: float = MIN_SOURCE_DEPTH,
) -> Warped:
    """:func:`warp_views` of the source views of ``cameras`` (views 1 to V - 1) onto its reference (view 0).

    Kornia cameras come in through :meth:`geomvs.cameras.MultiViewCameras.from_kornia`.

    Args:
        src_features: shape `(B, V - 1, C, H, W)`: features of the source views, in the cameras' order.
        depths: shape `(B, D, H, W)`: reference depth hypotheses.
        cameras: the V cameras, intrinsics at ``H x W`` (the features' and the hypotheses' size).
        depth_chunk: as in :func:`warp_features`.
        min_depth: source depths below this read zero.

    Returns:
        :class:`Warped` with features `(B, V - 1, C, D, H, W)` and valid `(B, V - 1, D, H, W)`.

    Raises:
        ValueError: for shapes that do not match the cameras (batch, views, size).
    """
    check_shapes(
        {"src_features": (src_features, "B S C H W"), "depths": (depths, "B D H W")},
        {"B": cameras.batch_size, "S": cameras.num_views - 1, "H": cameras.height, "W": cameras.width},
    )
    return warp_views(
        src_features, depths, cameras.pixel_transforms()[:, 1:], depth_chunk=depth_chunk, min_depth=min_depth
    )


def warp_chunks(
    src_features: torch.Tensor,
    depths: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    *,
    depth_chunk: int | None = None,
    min_depth: float = MIN_SOURCE_DEPTH,
    with_valid: bool = True,
) -> Iterator[WarpChunk]:
    """Warp source features onto the reference grid a chunk of hypotheses at a time, for fused costs.

    A cost built chunk by chunk (e.g. :func:`geomvs.correlation_volume`) holds one chunk of warped features
    at a time instead of the whole `(B, C, D, H, W)` volume. The pixel rays are rotated once for all chunks.
    Grids and samples are computed in float32 or wider with autocast off (see :mod:`geomvs.precision`),
    and the features are not cast back, so a cost reduced from them keeps that precision; autocast is
    off only while a chunk is computed, not while the caller holds it. Concatenated over chunks, the
    features are :func:`warp_features`' (before its cast to the source dtype).

    Args:
        src_features: shape `(B, C, Hs, Ws)`: source-view features.
        depths: shape `(B, D, H, W)`: per-pixel reference depth hypotheses.
        src_pix_from_ref_pix: shape `(B, 4, 4)`: see :func:`geomvs.cameras.pixel_transform`.
        depth_chunk: hypotheses per chunk (None: all in one chunk).
        min_depth: source depths below this read zero.
        with_valid: also compute each chunk's validity mask.

    Returns:
        An iterator of :class:`WarpChunk`, in order of the hypotheses.

    >>> chunks = warp_chunks(torch.rand(1, 4, 6, 8), torch.ones(1, 5, 6, 8), torch.eye(4)[None], depth_chunk=2)
    >>> [(c.start, c.stop, tuple(c.features.shape)) for c in chunks]
    [(0, 2, (1, 4, 2, 6, 8)), (2, 4, (1, 4, 2, 6, 8)), (4, 5, (1, 4, 1, 6, 8))]
    """
    check_shapes(
        {
            "src_features": (src_features, "B C Hs Ws"),
            "depths": (depths, "B D H W"),
            "src_pix_from_ref_pix": (src_pix_from_ref_pix, "B 4 4"),
        }
    )
    if depth_chunk is not None and depth_chunk < 1:
        raise ValueError(f"depth_chunk: expected a positive chunk size or None, got {depth_chunk}")
    return _warp_chunks(src_features, depths, src_pix_from_ref_pix, depth_chunk, min_depth, with_valid=with_valid)


def _warp_chunks(
    src_features: torch.Tensor,
    depths: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    depth_chunk: int | None,
    min_depth: float,
    *,
    with_valid: bool,
) -> Iterator[WarpChunk]:
    """:func:`warp_chunks` without the checks."""
    batch, channels = src_features.shape[:2]
    num_depths, height, width = depths.shape[1:]
    src_height, src_width = src_features.shape[2:]
    chunk = num_depths if depth_chunk is None else min(depth_chunk, num_depths)
    depths = at_least_float32(depths)
    with autocast_disabled(src_features, depths):
        rays, translation = _rays(src_pix_from_ref_pix.to(depths.dtype), height, width, src_height, src_width)
    min_divisor = min_depth * (src_width - 1) / 2
    grouped = _group_channels(at_least_float32(src_features))
    for start in range(0, num_depths, chunk):
        stop = min(start + chunk, num_depths)
        with autocast_disabled(src_features, depths):
            grid, valid = _grid(depths[:, start:stop], rays, translation, min_divisor, with_valid=with_valid)
            sampled = _grid_sample(grouped, grid.to(grouped.features.dtype))
        yield WarpChunk(start, stop, sampled.view(batch, channels, stop - start, height, width), valid)
