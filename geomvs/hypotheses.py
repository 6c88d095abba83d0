"""Depth hypotheses for plane sweeps: per-pixel stacks ``(B, D, H, W)`` of candidate z-depths.

The cascade sampler follows the official CasMVSNet / TransMVSNet semantics by default: ``D`` samples
centred on the previous depth, spanning ``D * interval`` (so the spacing is ``D * interval / (D - 1)``,
slightly more than ``interval``), *without* clamping to the scene's depth range; the samples may go below
``depth_min`` or beyond ``depth_max``. Clamping is an option.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from geomvs.checks import check_depth_range, check_finite, check_shapes
from geomvs.precision import full_precision

__all__ = [
    "uniform_hypotheses",
    "inverse_depth_hypotheses",
    "cascade_hypotheses",
    "resize_hypotheses",
    "upsample_depth",
]


def _as_batch(value: torch.Tensor | float, like: torch.Tensor, name: str) -> torch.Tensor:
    """A per-batch ``(B,)`` tensor from a scalar or a ``(B,)`` tensor."""
    tensor = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if tensor.dim() == 0:
        tensor = tensor.expand(like.shape[0])
    check_shapes({name: (tensor, "B")}, {"B": like.shape[0]})
    return tensor


@full_precision
def uniform_hypotheses(
    depth_min: torch.Tensor, depth_max: torch.Tensor, num_depths: int, *, height: int, width: int
) -> torch.Tensor:
    """``D`` depths evenly spaced from ``depth_min`` to ``depth_max`` inclusive, the same at every pixel.

    Computed as ``depth_min + i * (depth_max - depth_min) / (D - 1)``, the official stage-1 formula.

    Args:
        depth_min: shape `(B,)`: nearest depth.
        depth_max: shape `(B,)`: farthest depth.
        num_depths: D >= 2.
        height: H of the output.
        width: W of the output.

    Returns:
        shape `(B, D, H, W)`.

    >>> uniform_hypotheses(torch.tensor([1.0]), torch.tensor([2.0]), 3, height=2, width=4)[0, :, 0, 0].tolist()
    [1.0, 1.5, 2.0]
    """
    check_shapes({"depth_min": (depth_min, "B"), "depth_max": (depth_max, "B")})
    check_depth_range(depth_min, depth_max, num_depths)
    interval = (depth_max - depth_min) / (num_depths - 1)
    steps = torch.arange(num_depths, dtype=depth_min.dtype, device=depth_min.device)
    samples = depth_min[:, None] + steps[None] * interval[:, None]
    return samples[:, :, None, None].expand(-1, -1, height, width).contiguous()


@full_precision
def inverse_depth_hypotheses(
    depth_min: torch.Tensor, depth_max: torch.Tensor, num_depths: int, *, height: int, width: int
) -> torch.Tensor:
    """``D`` depths evenly spaced in inverse depth, from ``depth_min`` (i = 0) to ``depth_max``.

    Args:
        depth_min: shape `(B,)`: nearest depth, > 0.
        depth_max: shape `(B,)`: farthest depth.
        num_depths: D >= 2.
        height: H of the output.
        width: W of the output.

    Returns:
        shape `(B, D, H, W)`, increasing in depth along D.
    """
    check_shapes({"depth_min": (depth_min, "B"), "depth_max": (depth_max, "B")})
    check_depth_range(depth_min, depth_max, num_depths)
    if bool((depth_min <= 0).any()):
        raise ValueError(f"depth_min: inverse-depth sampling needs depth_min > 0, got {depth_min.tolist()}")
    inv_near, inv_far = 1.0 / depth_min, 1.0 / depth_max
    steps = torch.linspace(0.0, 1.0, num_depths, dtype=depth_min.dtype, device=depth_min.device)
    inv = inv_near[:, None] + steps[None] * (inv_far - inv_near)[:, None]
    return (1.0 / inv)[:, :, None, None].expand(-1, -1, height, width).contiguous()


@full_precision
def cascade_hypotheses(
    depth: torch.Tensor,
    num_depths: int,
    interval: torch.Tensor | float,
    *,
    clamp: tuple[torch.Tensor | float, torch.Tensor | float] | None = None,
) -> torch.Tensor:
    """Per-pixel hypotheses centred on a previous depth map (the cascade refinement step).

    Official semantics: ``min = depth - D/2 * interval``, ``max = depth + D/2 * interval``,
    samples ``min + i * (max - min) / (D - 1)``. With ``clamp=(depth_min, depth_max)`` the window ends are
    clamped to the range first (the window then shrinks near the bounds).

    Args:
        depth: shape `(B, H, W)`: the previous stage's depth, upsampled to this stage.
        num_depths: D >= 2.
        interval: float or shape `(B,)`: the per-hypothesis interval of this stage
            (``ratio * base_interval`` in the official code).
        clamp: optional ``(depth_min, depth_max)`` floats or `(B,)` tensors.

    Returns:
        shape `(B, D, H, W)`.
    """
    check_shapes({"depth": (depth, "B H W")})
    if int(num_depths) < 2:
        raise ValueError(f"num_depths: expected at least 2 hypotheses, got {num_depths}")
    check_finite("depth", depth)
    if isinstance(interval, (int, float)):
        if not (math.isfinite(interval) and interval > 0):
            raise ValueError(f"interval: expected a positive finite value, got {interval}")
        # A Python float keeps the official arithmetic (half-width in double precision) bit for bit.
        half: torch.Tensor | float = num_depths / 2 * interval
    else:
        step = _as_batch(interval, depth, "interval")
        check_finite("interval", step)
        if bool((step <= 0).any()):
            raise ValueError(f"interval: expected positive values, got {step.tolist()}")
        half = (num_depths / 2 * step)[:, None, None]
    low, high = depth - half, depth + half
    if clamp is not None:
        depth_min = _as_batch(clamp[0], depth, "clamp[0]")
        depth_max = _as_batch(clamp[1], depth, "clamp[1]")
        check_depth_range(depth_min, depth_max, num_depths)
        low = torch.minimum(torch.maximum(low, depth_min[:, None, None]), depth_max[:, None, None])
        high = torch.minimum(torch.maximum(high, depth_min[:, None, None]), depth_max[:, None, None])
    spacing = (high - low) / (num_depths - 1)
    steps = torch.arange(num_depths, dtype=depth.dtype, device=depth.device).reshape(1, -1, 1, 1)
    return low[:, None] + steps * spacing[:, None]


@full_precision
def resize_hypotheses(hypotheses: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Resize a hypothesis stack spatially, keeping D (trilinear, ``align_corners=False``, as the official code).

    Args:
        hypotheses: shape `(B, D, H, W)`.
        height: output H.
        width: output W.

    Returns:
        shape `(B, D, height, width)`.
    """
    dims = check_shapes({"hypotheses": (hypotheses, "B D H W")})
    resized = F.interpolate(
        hypotheses[:, None], size=(dims["D"], height, width), mode="trilinear", align_corners=False
    )
    return resized[:, 0]


@full_precision
def upsample_depth(depth: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Bilinearly resize a depth map (``align_corners=False``, as the official cascade).

    Args:
        depth: shape `(B, H, W)`.
        height: output H.
        width: output W.

    Returns:
        shape `(B, height, width)`.
    """
    check_shapes({"depth": (depth, "B H W")})
    return F.interpolate(depth[:, None], size=(height, width), mode="bilinear", align_corners=False)[:, 0]
