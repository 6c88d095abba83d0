"""Matching costs between the reference view and warped source views, and their aggregation over views.

Similarities are "higher is better" (correlations); the variance cost is "lower is better". Costs are
computed in float32 or wider whatever the caller's autocast, and returned so (see :mod:`geomvs.precision`):
a mean over channels or views in bfloat16 loses the differences between neighbouring hypotheses.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch

from geomvs.checks import check_shapes
from geomvs.precision import at_least_float32, autocast_disabled, full_precision
from geomvs.warping import warp_chunks

__all__ = [
    "pairwise_correlation",
    "groupwise_correlation",
    "variance_cost",
    "max_correlation_weights",
    "aggregate_views",
    "CostVolume",
    "correlation_volume",
]

ViewWeights = torch.Tensor | str | Callable[[torch.Tensor], torch.Tensor] | None


@full_precision
def pairwise_correlation(ref_features: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """Mean over channels of reference x warped source features (TransMVSNet's similarity).

    Args:
        ref_features: shape `(B, C, H, W)`.
        warped: shape `(B, C, D, H, W)`: one source view warped at D hypotheses.

    Returns:
        shape `(B, D, H, W)`.
    """
    check_shapes({"ref_features": (ref_features, "B C H W"), "warped": (warped, "B C D H W")})
    return (warped * ref_features[:, :, None]).mean(1)


@full_precision
def groupwise_correlation(ref_features: torch.Tensor, warped: torch.Tensor, groups: int) -> torch.Tensor:
    """Group-wise correlation: channels split into G groups, mean product within each group.

    Args:
        ref_features: shape `(B, C, H, W)`.
        warped: shape `(B, C, D, H, W)`.
        groups: G, dividing C.

    Returns:
        shape `(B, G, D, H, W)`.
    """
    dims = check_shapes({"ref_features": (ref_features, "B C H W"), "warped": (warped, "B C D H W")})
    channels = dims["C"]
    if groups < 1 or channels % groups:
        raise ValueError(f"groups: expected a divisor of the channel count {channels}, got {groups}")
    batch, _, depth, height, width = warped.shape
    product = warped * ref_features[:, :, None]
    return product.view(batch, groups, channels // groups, depth, height, width).mean(2)


@full_precision
def variance_cost(ref_features: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """MVSNet's variance cost over the reference and all warped source views.

    Args:
        ref_features: shape `(B, C, H, W)`: the reference, the same at every depth.
        warped: shape `(B, S, C, D, H, W)`: S warped source views.

    Returns:
        shape `(B, C, D, H, W)`: ``mean(x^2) - mean(x)^2`` over the S + 1 views.
    """
    check_shapes({"ref_features": (ref_features, "B C H W"), "warped": (warped, "B S C D H W")})
    views = warped.shape[1] + 1
    ref = ref_features[:, :, None]
    total = warped.sum(1) + ref
    total_sq = warped.pow(2).sum(1) + ref.pow(2)
    return total_sq / views - (total / views).pow(2)


@full_precision
def max_correlation_weights(similarities: torch.Tensor) -> torch.Tensor:
    """The paper's per-pixel view weights: each view's maximum correlation over depth, clamped at 0.

    The clamp keeps an anti-correlated view from flipping the sign of the weighted average.

    Args:
        similarities: shape `(B, S, D, H, W)`.

    Returns:
        shape `(B, S, H, W)`.
    """
    check_shapes({"similarities": (similarities, "B S D H W")})
    return similarities.amax(dim=2).clamp_min(0)


@full_precision
def aggregate_views(similarities: torch.Tensor, weights: torch.Tensor | None = None, *, eps: float = 1e-5) -> torch.Tensor:
    """Weighted average over source views, ``sum(w * s) / (eps + sum(w))`` (plain mean without weights).

    Args:
        similarities: shape `(B, S, D, H, W)`.
        weights: shape `(B, S, H, W)`: per-pixel view weights, or None for a plain mean.
        eps: added to the weight sum, as the official code does.

    Returns:
        shape `(B, D, H, W)`.
    """
    if weights is None:
        check_shapes({"similarities": (similarities, "B S D H W")})
        return similarities.mean(1)
    check_shapes({"similarities": (similarities, "B S D H W"), "weights": (weights, "B S H W")})
    return (similarities * weights[:, :, None]).sum(1) / (eps + weights.sum(1)[:, None])


class CostVolume(NamedTuple):
    """Result of :func:`correlation_volume`.

    Attributes:
        volume: shape `(B, D, H, W)`: view-aggregated similarity.
        view_weights: shape `(B, S, H, W)`: the per-view weights used.
    """

    volume: torch.Tensor
    view_weights: torch.Tensor


def correlation_volume(
    ref_features: torch.Tensor,
    src_features: torch.Tensor,
    hypotheses: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    *,
    view_weights: ViewWeights = None,
    depth_chunk: int | None = None,
    eps: float = 1e-5,
) -> CostVolume:
    """The view-aggregated pairwise-correlation volume, built view by view and chunk by chunk.

    Never holds a full warped volume: per source view it warps ``depth_chunk`` hypotheses at a time and
    keeps only their channel-mean correlation, so the peak memory is about one chunk of
    `(B, C, depth_chunk, H, W)` plus the `(B, D, H, W)` similarities. The result equals warping every view,
    correlating (:func:`pairwise_correlation`) and aggregating (:func:`aggregate_views`).

    Args:
        ref_features: shape `(B, C, H, W)`.
        src_features: shape `(B, S, C, Hs, Ws)`.
        hypotheses: shape `(B, D, H, W)`.
        src_pix_from_ref_pix: shape `(B, S, 4, 4)`: per source view (see :func:`geomvs.cameras.pixel_transform`).
        view_weights: how views are weighted: None (plain mean), a tensor `(B, S, H, W)` (e.g. from a
            learned network at an earlier stage), ``"max"`` (:func:`max_correlation_weights`, the paper), or a
            callable mapping one view's similarity `(B, D, H, W)` to its weight `(B, H, W)` (the official
            per-pixel network).
        depth_chunk: hypotheses warped at a time (default: all).
        eps: added to the weight sum.

    Returns:
        :class:`CostVolume` with volume `(B, D, H, W)` and view_weights `(B, S, H, W)`, float32 or wider
        whatever the autocast (a ``view_weights`` callable runs under the caller's autocast).
    """
    specs = {
        "ref_features": (ref_features, "B C H W"),
        "src_features": (src_features, "B S C Hs Ws"),
        "hypotheses": (hypotheses, "B D H W"),
        "src_pix_from_ref_pix": (src_pix_from_ref_pix, "B S 4 4"),
    }
    if isinstance(view_weights, torch.Tensor):
        specs["view_weights"] = (view_weights, "B S H W")
    dims = check_shapes(specs)
    views = dims["S"]
    if isinstance(view_weights, str) and view_weights != "max":
        raise ValueError(f"view_weights: expected None, a tensor, 'max' or a callable, got {view_weights!r}")
    if depth_chunk is not None and depth_chunk < 1:
        raise ValueError(f"depth_chunk: expected a positive chunk size or None, got {depth_chunk}")

    ref_features = at_least_float32(ref_features)
    weighted_sum = 0
    weight_sum = eps
    weights = []
    for view in range(views):
        similarity = _view_similarity(
            ref_features, src_features[:, view], hypotheses, src_pix_from_ref_pix[:, view], depth_chunk
        )
        if view_weights is None:
            weight = torch.ones_like(similarity[:, 0])
        elif isinstance(view_weights, torch.Tensor):
            weight = at_least_float32(view_weights[:, view])
        elif view_weights == "max":
            weight = similarity.amax(dim=1).clamp_min(0)
        else:
            # A learned weight network runs under the caller's autocast, like any other layer.
            weight = at_least_float32(view_weights(similarity))
            check_shapes({"hypotheses": (hypotheses, "B D H W"), "view_weights(similarity)": (weight, "B H W")})
        weights.append(weight)
        weighted_sum = weighted_sum + similarity * weight[:, None]
        weight_sum = weight_sum + weight[:, None]
    volume = weighted_sum / weight_sum if view_weights is not None else weighted_sum / views
    return CostVolume(volume, torch.stack(weights, dim=1))


def _view_similarity(
    ref_features: torch.Tensor,
    src_features: torch.Tensor,
    hypotheses: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    depth_chunk: int | None,
) -> torch.Tensor:
    """Pairwise correlation `(B, D, H, W)` of one source view, warped chunk by chunk."""
    batch, num_depths, height, width = hypotheses.shape
    chunks = warp_chunks(src_features, hypotheses, src_pix_from_ref_pix, depth_chunk=depth_chunk, with_valid=False)
    if depth_chunk is None or depth_chunk >= num_depths:
        return _correlate(ref_features, next(chunks).features)
    # ref_features is float32 or wider already; promoting with the source dtype gives the chunks' dtype
    dtype = torch.promote_types(ref_features.dtype, src_features.dtype)
    similarity = ref_features.new_empty(batch, num_depths, height, width, dtype=dtype)
    for start, stop, warped, _ in chunks:
        similarity[:, start:stop] = _correlate(ref_features, warped)
    return similarity


def _correlate(ref_features: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """:func:`pairwise_correlation` without the checks, autocast off; in place on ``warped`` when no gradient
    needs it. ``ref_features`` is float32 or wider (``warped`` is, coming from :func:`~geomvs.warping.warp_chunks`)."""
    with autocast_disabled(warped):
        needs_grad = torch.is_grad_enabled() and (warped.requires_grad or ref_features.requires_grad)
        if needs_grad or warped.dtype != ref_features.dtype:
            return (warped * ref_features[:, :, None]).mean(1)
        return warped.mul_(ref_features[:, :, None]).mean(1)
