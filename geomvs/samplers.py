"""Per-pixel depth samplers in the style of PatchmatchNet: stratified over the depth range, and local around a depth.

PatchmatchNet (Wang et al., CVPR 2021) starts its first iteration from one random sample per equal bin of the
inverse-depth range at every pixel, and later iterations from samples spaced evenly in inverse depth around
the current depth, clamped to the range. These are those two samplers, with the bins in depth or inverse
depth and the bin centres instead of random samples when no randomness is asked for. Hypotheses are
``(B, D, H, W)`` z-depths, increasing along D (PatchmatchNet orders them by increasing inverse depth, the
reverse).
"""

from __future__ import annotations

import torch

from geomvs.checks import check_depth_range, check_finite, check_shapes
from geomvs.hypotheses import _as_batch
from geomvs.precision import full_precision

__all__ = ["stratified_hypotheses", "perturbed_hypotheses"]


@full_precision
def stratified_hypotheses(
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    num_depths: int,
    *,
    height: int,
    width: int,
    inverse: bool = False,
    jitter: bool = False,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """One sample per equal bin of the depth range at every pixel (PatchmatchNet's initialisation).

    The range is split into D equal bins, in depth or (``inverse``) in inverse depth, and bin ``i`` is
    sampled at ``t_i = (i + u) / D`` of the range, ``u`` uniform in ``[0, 1)`` per bin and pixel with
    ``jitter`` and ``u = 1/2`` (the bin centre, the same at every pixel) without. In depth the sample is
    ``depth_min + t_i (depth_max - depth_min)``; in inverse depth it is
    ``1 / (1 / depth_min + t_i (1 / depth_max - 1 / depth_min))``, PatchmatchNet's first iteration.

    Args:
        depth_min: shape `(B,)`: nearest depth (> 0 with ``inverse``).
        depth_max: shape `(B,)`: farthest depth.
        num_depths: D >= 2.
        height: H of the output.
        width: W of the output.
        inverse: make the bins equal in inverse depth.
        jitter: a random sample per bin and pixel; without, the bin centres.
        generator: the random source of ``jitter`` (reproducible draws); None: the global one.

    Returns:
        shape `(B, D, H, W)`, increasing in depth along D, each sample inside its bin.

    >>> stratified_hypotheses(torch.tensor([1.0]), torch.tensor([3.0]), 4, height=1, width=1)[0, :, 0, 0].tolist()
    [1.25, 1.75, 2.25, 2.75]
    """
    check_shapes({"depth_min": (depth_min, "B"), "depth_max": (depth_max, "B")})
    check_depth_range(depth_min, depth_max, num_depths)
    if inverse and bool((depth_min <= 0).any()):
        raise ValueError(f"depth_min: inverse-depth sampling needs depth_min > 0, got {depth_min.tolist()}")
    if generator is not None and not jitter:
        raise ValueError("generator: given without jitter=True, where the samples are the bin centres")
    batch = depth_min.shape[0]
    steps = torch.arange(num_depths, dtype=depth_min.dtype, device=depth_min.device).reshape(1, -1, 1, 1)
    if jitter:
        offset = torch.rand(
            batch, num_depths, height, width, generator=generator, dtype=depth_min.dtype, device=depth_min.device
        )
    else:
        offset = torch.full((1, 1, height, width), 0.5, dtype=depth_min.dtype, device=depth_min.device)
    fraction = (steps + offset) / num_depths
    near, far = (1.0 / depth_min, 1.0 / depth_max) if inverse else (depth_min, depth_max)
    samples = near[:, None, None, None] + fraction * (far - near)[:, None, None, None]
    samples = 1.0 / samples if inverse else samples
    return samples.expand(batch, num_depths, height, width).contiguous()


@full_precision
def perturbed_hypotheses(
    depth: torch.Tensor,
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    num_depths: int,
    *,
    spread: torch.Tensor | float,
    relative: bool = True,
) -> torch.Tensor:
    """D samples evenly spaced in inverse depth around a per-pixel depth, clamped to the range (PatchmatchNet).

    With ``q = 1 / depth`` and the inverse-depth step ``δ = spread (1 / depth_min - 1 / depth_max)`` (``relative``,
    PatchmatchNet's ``depth_interval_scale``) or ``δ = spread`` (absolute, in 1 / depth units), sample ``i`` is
    ``1 / clamp(q - (i - (D - 1) / 2) δ, 1 / depth_max, 1 / depth_min)``. The offsets are symmetric, so an odd
    D keeps the depth itself; PatchmatchNet's offsets ``-D//2 .. D//2 - 1`` are these shifted by half a
    step for an even D. PatchmatchNet detaches ``depth`` first; here the caller decides.

    Args:
        depth: shape `(B, H, W)`: the current depth (> 0).
        depth_min: shape `(B,)`: nearest depth, > 0.
        depth_max: shape `(B,)`: farthest depth.
        num_depths: D >= 2.
        spread: float or shape `(B,)`: the inverse-depth step, relative to the inverse range or absolute.
        relative: ``spread`` is a fraction of the inverse-depth range ``1 / depth_min - 1 / depth_max``.

    Returns:
        shape `(B, D, H, W)`, non-decreasing in depth along D, inside ``[depth_min, depth_max]``.

    >>> depth, near, far = torch.full((1, 1, 1), 2.0), torch.tensor([1.0]), torch.tensor([4.0])
    >>> samples = perturbed_hypotheses(depth, near, far, 3, spread=0.25, relative=False)
    >>> [round(d, 4) for d in samples[0, :, 0, 0].tolist()]
    [1.3333, 2.0, 4.0]
    """
    check_shapes({"depth": (depth, "B H W"), "depth_min": (depth_min, "B"), "depth_max": (depth_max, "B")})
    check_depth_range(depth_min, depth_max, num_depths)
    check_finite("depth", depth)
    if bool((depth_min <= 0).any()):
        raise ValueError(f"depth_min: inverse-depth sampling needs depth_min > 0, got {depth_min.tolist()}")
    if bool((depth <= 0).any()):
        raise ValueError(f"depth: inverse-depth sampling needs depths > 0, found {int((depth <= 0).sum())} others")
    step = _as_batch(spread, depth, "spread")
    check_finite("spread", step)
    if bool((step <= 0).any()):
        raise ValueError(f"spread: expected positive values, got {step.tolist()}")
    inv_near, inv_far = 1.0 / depth_min, 1.0 / depth_max
    if relative:
        step = step * (inv_near - inv_far)
    offsets = torch.arange(num_depths, dtype=depth.dtype, device=depth.device) - (num_depths - 1) / 2
    inverse = (1.0 / depth)[:, None] - offsets.reshape(1, -1, 1, 1) * step[:, None, None, None]
    inverse = torch.minimum(torch.maximum(inverse, inv_far[:, None, None, None]), inv_near[:, None, None, None])
    return 1.0 / inverse
