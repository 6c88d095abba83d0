"""Depth hypotheses for plane sweeps: per-pixel stacks ``(B, D, H, W)`` of candidate z-depths.

``per_pixel_hypotheses`` spreads a loader's per-batch depth samples over the pixels. The cascade sampler
follows the official CasMVSNet / TransMVSNet semantics by default: ``D`` samples centred on the previous
depth, spanning ``D * interval`` (so the spacing is ``D * interval / (D - 1)``, slightly more than
``interval``), *without* clamping to the scene's depth range; the samples may go below ``depth_min`` or beyond
``depth_max``. Clamping is an option. ``inverse_cascade_hypotheses`` is its counterpart spaced evenly in
inverse depth. Stratified and local samplers in the style of PatchmatchNet are in :mod:`geomvs.samplers`.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F

from geomvs.checks import check_depth_range, check_finite, check_num_depths, check_shapes
from geomvs.precision import full_precision

__all__ = [
    "per_pixel_hypotheses",
    "uniform_hypotheses",
    "inverse_depth_hypotheses",
    "cascade_hypotheses",
    "inverse_cascade_hypotheses",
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
def per_pixel_hypotheses(depth_values: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """A loader's per-batch depth samples as a per-pixel hypothesis stack.

    The result is an expanded view of ``depth_values`` (no copy, every pixel shares the storage): call
    ``.contiguous()`` before writing into it.

    Args:
        depth_values: shape `(B, D)`: the depth samples of each batch element (MVSNet loaders' ``depth_values``).
        height: H of the output.
        width: W of the output.

    Returns:
        shape `(B, D, H, W)`, float32 or wider.

    >>> per_pixel_hypotheses(torch.tensor([[1.0, 2.0]]), 3, 4).shape
    torch.Size([1, 2, 3, 4])
    """
    check_shapes({"depth_values": (depth_values, "B D")})
    return depth_values[:, :, None, None].expand(-1, -1, height, width)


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
    low, high = _window(depth, num_depths, interval)
    if clamp is not None:
        depth_min, depth_max = _clamp_bounds(depth, num_depths, clamp)
        low = torch.minimum(torch.maximum(low, depth_min[:, None, None]), depth_max[:, None, None])
        high = torch.minimum(torch.maximum(high, depth_min[:, None, None]), depth_max[:, None, None])
    spacing = (high - low) / (num_depths - 1)
    steps = torch.arange(num_depths, dtype=depth.dtype, device=depth.device).reshape(1, -1, 1, 1)
    return low[:, None] + steps * spacing[:, None]


@full_precision
def inverse_cascade_hypotheses(
    depth: torch.Tensor,
    num_depths: int,
    inverse_interval: torch.Tensor | float,
    *,
    clamp: tuple[torch.Tensor | float, torch.Tensor | float] | None = None,
) -> torch.Tensor:
    """Per-pixel hypotheses around a previous depth map, evenly spaced in inverse depth.

    :func:`cascade_hypotheses` in inverse depth: with ``q = 1 / depth`` and ``δ = inverse_interval``, the
    window is ``[q - D/2 δ, q + D/2 δ]`` (with ``clamp=(depth_min, depth_max)`` its ends are clamped to
    ``[1 / depth_max, 1 / depth_min]`` first), and sample ``i`` is ``1 / (q_high - i (q_high - q_low) / (D - 1))``,
    so depth increases along D. The samples are denser in front of the previous depth than behind it.

    Args:
        depth: shape `(B, H, W)`: the previous stage's depth (> 0), upsampled to this stage.
        num_depths: D >= 2.
        inverse_interval: float or shape `(B,)`: the per-hypothesis interval in inverse depth (1 / depth units).
        clamp: optional ``(depth_min, depth_max)`` floats or `(B,)` tensors, depth_min > 0.

    Returns:
        shape `(B, D, H, W)`.

    Raises:
        ValueError: as :func:`cascade_hypotheses`, and if a depth is not positive or, without ``clamp``, a
            window reaches zero inverse depth (infinitely far).

    >>> [round(d, 4) for d in inverse_cascade_hypotheses(torch.full((1, 1, 1), 2.0), 2, 0.25)[0, :, 0, 0].tolist()]
    [1.3333, 4.0]
    """
    low, high = _window(depth, num_depths, inverse_interval, inverse=True)
    if clamp is not None:
        depth_min, depth_max = _clamp_bounds(depth, num_depths, clamp)
        if bool((depth_min <= 0).any()):
            raise ValueError(f"clamp[0]: inverse-depth sampling needs depth_min > 0, got {depth_min.tolist()}")
        inv_near, inv_far = (1.0 / depth_min)[:, None, None], (1.0 / depth_max)[:, None, None]
        low = torch.minimum(torch.maximum(low, inv_far), inv_near)
        high = torch.minimum(torch.maximum(high, inv_far), inv_near)
    elif bool((low <= 0).any()):
        raise ValueError(
            "inverse_interval: the window passes infinite depth (1 / depth - D/2 * inverse_interval <= 0) at "
            f"{int((low <= 0).sum())} pixels; use a smaller interval or clamp"
        )
    spacing = (high - low) / (num_depths - 1)
    steps = torch.arange(num_depths, dtype=depth.dtype, device=depth.device).reshape(1, -1, 1, 1)
    return 1.0 / (high[:, None] - steps * spacing[:, None])


def _window(
    depth: torch.Tensor, num_depths: int, interval: torch.Tensor | float, *, inverse: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Check a cascade sampler's inputs; its window ``centre -/+ D/2 * interval``, `(B, H, W)` each.

    The centre is the depth, or its inverse with ``inverse``.
    """
    check_shapes({"depth": (depth, "B H W")})
    check_num_depths(num_depths)
    check_finite("depth", depth)
    name = "inverse_interval" if inverse else "interval"
    if isinstance(interval, (int, float)):
        if not (math.isfinite(interval) and interval > 0):
            raise ValueError(f"{name}: expected a positive finite value, got {interval}")
        # A Python float keeps the official arithmetic (half-width in double precision) bit for bit.
        half: torch.Tensor | float = num_depths / 2 * interval
    else:
        step = _as_batch(interval, depth, name)
        check_finite(name, step)
        if bool((step <= 0).any()):
            raise ValueError(f"{name}: expected positive values, got {step.tolist()}")
        half = (num_depths / 2 * step)[:, None, None]
    if inverse:
        if bool((depth <= 0).any()):
            raise ValueError(f"depth: inverse-depth sampling needs depths > 0, found {int((depth <= 0).sum())} others")
        depth = 1.0 / depth
    return depth - half, depth + half


def _clamp_bounds(
    depth: torch.Tensor, num_depths: int, clamp: tuple[torch.Tensor | float, torch.Tensor | float]
) -> tuple[torch.Tensor, torch.Tensor]:
    """A cascade sampler's checked ``clamp`` as `(B,)` bounds."""
    depth_min = _as_batch(clamp[0], depth, "clamp[0]")
    depth_max = _as_batch(clamp[1], depth, "clamp[1]")
    check_depth_range(depth_min, depth_max, num_depths)
    return depth_min, depth_max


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
def upsample_depth(
    depth: torch.Tensor, height: int, width: int, *, convention: Literal["center", "corner"] = "center"
) -> torch.Tensor:
    """Bilinearly resize a depth map.

    Two pixel conventions, as :func:`geomvs.cameras.scale_intrinsics` has:

    * ``"center"`` (default, the official cascade): ``F.interpolate(bilinear, align_corners=False)``, pixel
      edges aligned: output pixel ``x`` reads the input at ``(x + 0.5) w_in / w_out - 0.5``.
    * ``"corner"``: the convention of ``MultiViewCameras.scaled`` / ``scale_intrinsics(convention="corner")``
      (``K`` scaled by ``s``): output pixel ``x`` reads the input at ``x w_in / w_out``, pixel centres at
      integers, clamped to the last pixel at the border. A depth map that is a linear function of the
      low-resolution pixel coordinates becomes the same function of the scaled coordinates.

    Args:
        depth: shape `(B, H, W)`.
        height: output H.
        width: output W.
        convention: ``"center"`` or ``"corner"``.

    Returns:
        shape `(B, height, width)`.

    >>> upsample_depth(torch.tensor([[[0.0, 2.0]]]), 1, 4, convention="corner")[0, 0].tolist()
    [0.0, 1.0, 2.0, 2.0]
    """
    check_shapes({"depth": (depth, "B H W")})
    if convention == "center":
        return F.interpolate(depth[:, None], size=(height, width), mode="bilinear", align_corners=False)[:, 0]
    if convention != "corner":
        raise ValueError(f"convention: expected 'center' or 'corner', got {convention!r}")
    # Separable: interpolate along the rows, then along the columns.
    rows = _corner_interpolate(depth, height, dim=1)
    return _corner_interpolate(rows, width, dim=2)


def _corner_interpolate(values: torch.Tensor, size: int, *, dim: int) -> torch.Tensor:
    """Linear interpolation along ``dim`` to ``size`` samples at ``x * n / size``, clamped to ``n - 1``."""
    count = values.shape[dim]
    position = (torch.arange(size, dtype=torch.float64, device=values.device) * count / size).clamp_(max=count - 1)
    lower = position.floor().long()
    upper = (lower + 1).clamp_(max=count - 1)
    fraction = (position - lower).to(values.dtype)
    shape = [1] * values.dim()
    shape[dim] = size
    fraction = fraction.view(shape)
    return torch.lerp(values.index_select(dim, lower), values.index_select(dim, upper), fraction)
