"""Plane-sweep warping: source features sampled on the reference grid at per-pixel depth hypotheses.

For reference pixel ``(u, v)`` and hypothesis ``d``, the source point is ``T @ (u d, v d, d, 1)`` with
``T = src_pix_from_ref_pix`` (:func:`geomvs.cameras.pixel_transform`), and the feature is read there by
bilinear interpolation with zero padding (``grid_sample``, ``align_corners=True``: integer pixel
centres). Points with source depth below ``min_depth`` (behind or at the camera) read zero.

Everything is differentiable in the features, the depths and the transform (hence the poses).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from geomvs._checks import check_shapes
from geomvs.cameras import homogeneous_pixels

__all__ = ["Warped", "sampling_grid", "warp_features"]


class Warped(NamedTuple):
    """Result of :func:`warp_features`.

    Attributes:
        features: shape `(B, C, D, H, W)`: source features on the reference grid.
        valid: shape `(B, D, H, W)`: in front of the source camera and inside its image
            (pixel centres within ``[0, W - 1] x [0, H - 1]``).
    """

    features: torch.Tensor
    valid: torch.Tensor


def sampling_grid(
    depths: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    src_height: int,
    src_width: int,
    *,
    min_depth: float = 1e-6,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised ``grid_sample`` coordinates of every (hypothesis, reference pixel) in the source image.

    Args:
        depths: shape `(B, D, H, W)`: reference-view depth hypotheses.
        src_pix_from_ref_pix: shape `(B, 4, 4)`.
        src_height: source image height.
        src_width: source image width.
        min_depth: source depths below this sample zero.

    Returns:
        ``(grid, valid)``: shapes `(B, D * H, W, 2)` (x, y in ``[-1, 1]`` for ``align_corners=True``; far
        outside for points behind the camera) and `(B, D, H, W)` bool.
    """
    batch, num_depths, height, width = depths.shape
    rotation = src_pix_from_ref_pix[:, :3, :3]
    translation = src_pix_from_ref_pix[:, :3, 3:4]
    # Same order of operations as the MVSNet family: rotate the pixel rays once, scale by depth, translate,
    # divide by z, normalise; written as few full passes over the (B, D, H*W) points as possible.
    rays = rotation @ homogeneous_pixels(height, width, rotation)
    flat_depths = depths.reshape(batch, num_depths, height * width)
    x, y, z = (
        torch.addcmul(translation[:, axis, :, None], rays[:, axis, None], flat_depths) for axis in range(3)
    )
    behind = z < min_depth
    grid_x = (x / z).div_((src_width - 1) / 2).sub_(1)
    grid_y = (y / z).div_((src_height - 1) / 2).sub_(1)
    grid = torch.stack((grid_x, grid_y), dim=-1)
    # Three half-widths outside the image: bilinear zero padding reads exactly zero there.
    grid = grid.masked_fill(behind[..., None], -3.0)
    valid = (grid.abs() <= 1).all(dim=-1)
    grid = grid.reshape(batch, num_depths * height, width, 2)
    return grid, valid.reshape(batch, num_depths, height, width)


def warp_features(
    src_features: torch.Tensor,
    depths: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    *,
    depth_chunk: int | None = None,
    min_depth: float = 1e-6,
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
        :class:`Warped` with features `(B, C, D, H, W)` and valid `(B, D, H, W)`.

    >>> feats = torch.rand(1, 4, 6, 8)
    >>> depths = torch.ones(1, 3, 6, 8)
    >>> warp_features(feats, depths, torch.eye(4)[None]).features.shape
    torch.Size([1, 4, 3, 6, 8])
    """
    dims = check_shapes(
        {
            "src_features": (src_features, "B C Hs Ws"),
            "depths": (depths, "B D H W"),
            "src_pix_from_ref_pix": (src_pix_from_ref_pix, "B 4 4"),
        }
    )
    batch, channels, num_depths = dims["B"], dims["C"], dims["D"]
    height, width, src_height, src_width = dims["H"], dims["W"], dims["Hs"], dims["Ws"]
    if depth_chunk is not None and depth_chunk < 1:
        raise ValueError(f"depth_chunk: expected a positive chunk size or None, got {depth_chunk}")
    chunk = num_depths if depth_chunk is None else min(depth_chunk, num_depths)
    transform = src_pix_from_ref_pix.to(depths.dtype)

    def warp_chunk(start: int, stop: int) -> tuple[torch.Tensor, torch.Tensor]:
        grid, valid = sampling_grid(depths[:, start:stop], transform, src_height, src_width, min_depth=min_depth)
        sampled = F.grid_sample(
            src_features, grid.to(src_features.dtype), mode="bilinear", padding_mode="zeros", align_corners=True
        )
        return sampled.view(batch, channels, stop - start, height, width), valid

    if chunk == num_depths:
        return Warped(*warp_chunk(0, num_depths))
    # Filling preallocated outputs keeps the peak at output + one chunk (a cat would hold two outputs).
    features = src_features.new_empty(batch, channels, num_depths, height, width)
    valid = torch.empty(batch, num_depths, height, width, dtype=torch.bool, device=depths.device)
    for start in range(0, num_depths, chunk):
        stop = min(start + chunk, num_depths)
        features[:, :, start:stop], valid[:, start:stop] = warp_chunk(start, stop)
    return Warped(features, valid)
