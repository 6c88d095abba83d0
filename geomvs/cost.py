"""Matching costs between the reference view and warped source views, and their aggregation over views.

Similarities are "higher is better" (correlations); the variance cost is "lower is better". Costs are
computed in float32 or wider whatever the caller's autocast, and returned so (see :mod:`geomvs.precision`):
a mean over channels or views in bfloat16 loses the differences between neighbouring hypotheses.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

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
    "VarianceVolume",
    "variance_volume",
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

    The clamp keeps an anti-correlated view from flipping the sign of the weighted average. On grouped
    similarities the maximum is taken over the groups and the depths of the group means (the strongest
    match any group finds), so one group is enough to make a view count.

    Args:
        similarities: shape `(B, S, D, H, W)`, or `(B, S, G, D, H, W)` grouped.

    Returns:
        shape `(B, S, H, W)`.
    """
    _check_similarities(similarities)
    return similarities.flatten(2, -3).amax(dim=2).clamp_min(0)


@full_precision
def aggregate_views(
    similarities: torch.Tensor, weights: torch.Tensor | None = None, *, eps: float = 1e-5
) -> torch.Tensor:
    """Weighted average over source views, ``sum(w * s) / (eps + sum(w))`` (plain mean without weights).

    Args:
        similarities: shape `(B, S, D, H, W)`, or `(B, S, G, D, H, W)` grouped.
        weights: shape `(B, S, H, W)`: per-pixel view weights (the same for every group), or None for a
            plain mean.
        eps: added to the weight sum, as the official code does.

    Returns:
        shape `(B, D, H, W)`, or `(B, G, D, H, W)` grouped.
    """
    spec = _check_similarities(similarities)
    if weights is None:
        return similarities.mean(1)
    check_shapes({"similarities": (similarities, spec), "weights": (weights, "B S H W")})
    # Broadcast the (B, S, H, W) weights over the depth (and group) dimensions.
    weights = weights.reshape(*weights.shape[:2], *[1] * (similarities.dim() - 4), *weights.shape[2:])
    return (similarities * weights).sum(1) / (eps + weights.sum(1))


def _check_similarities(similarities: torch.Tensor) -> str:
    """Check per-view similarities, pairwise or grouped; returns the spec that matched."""
    spec = "B S G D H W" if isinstance(similarities, torch.Tensor) and similarities.dim() == 6 else "B S D H W"
    check_shapes({"similarities": (similarities, spec)})
    return spec


class CostVolume(NamedTuple):
    """Result of :func:`correlation_volume`.

    Attributes:
        volume: shape `(B, D, H, W)`, or `(B, G, D, H, W)` with groups: view-aggregated similarity.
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
    groups: int | None = None,
    depth_chunk: int | None = None,
    eps: float = 1e-5,
) -> CostVolume:
    """The view-aggregated pairwise- or group-wise-correlation volume, built view by view and chunk by chunk.

    Never holds a full warped volume: per source view it warps ``depth_chunk`` hypotheses at a time and
    keeps only their channel-mean (or group-mean) correlation, so the peak memory is about one chunk of
    `(B, C, depth_chunk, H, W)` plus the `(B, [G,] D, H, W)` similarities. The result equals warping every
    view, correlating (:func:`pairwise_correlation`, or :func:`groupwise_correlation` with ``groups``) and
    aggregating (:func:`aggregate_views`).

    Args:
        ref_features: shape `(B, C, H, W)`.
        src_features: shape `(B, S, C, Hs, Ws)`.
        hypotheses: shape `(B, D, H, W)`.
        src_pix_from_ref_pix: shape `(B, S, 4, 4)`: per source view (see :func:`geomvs.cameras.pixel_transform`).
        view_weights: how views are weighted: None (plain mean), a tensor `(B, S, H, W)` (e.g. from a
            learned network at an earlier stage), ``"max"`` (:func:`max_correlation_weights`, the paper; with
            groups the maximum over groups and depths of the group means), or a callable mapping one view's
            similarity `(B, D, H, W)` (`(B, G, D, H, W)` with groups) to its weight `(B, H, W)` (the official
            per-pixel network).
        groups: G, dividing C: group-wise correlation (CasMVSNet, PatchmatchNet); None: the pairwise
            channel mean (TransMVSNet). ``groups=1`` is the pairwise result with a group dimension of 1.
        depth_chunk: hypotheses warped at a time (default: all).
        eps: added to the weight sum.

    Returns:
        :class:`CostVolume` with volume `(B, D, H, W)` (`(B, G, D, H, W)` with groups) and view_weights
        `(B, S, H, W)`, float32 or wider whatever the autocast (a ``view_weights`` callable runs under the
        caller's autocast).

    >>> ref, src = torch.rand(1, 8, 6, 8), torch.rand(1, 2, 8, 6, 8)
    >>> hyp, transforms = torch.ones(1, 3, 6, 8), torch.eye(4).expand(1, 2, 4, 4)
    >>> correlation_volume(ref, src, hyp, transforms, groups=4).volume.shape
    torch.Size([1, 4, 3, 6, 8])
    """
    extra = {"view_weights": (view_weights, "B S H W")} if isinstance(view_weights, torch.Tensor) else {}
    dims = _check_volume_inputs(ref_features, src_features, hypotheses, src_pix_from_ref_pix, depth_chunk, extra)
    views = dims["S"]
    if isinstance(view_weights, str) and view_weights != "max":
        raise ValueError(f"view_weights: expected None, a tensor, 'max' or a callable, got {view_weights!r}")
    if groups is not None and (groups < 1 or dims["C"] % groups):
        raise ValueError(f"groups: expected None or a divisor of the channel count {dims['C']}, got {groups}")

    ref_features = at_least_float32(ref_features)
    weighted_sum = 0
    weight_sum = eps
    weights = []
    for view in range(views):
        similarity = _view_similarity(
            ref_features, src_features[:, view], hypotheses, src_pix_from_ref_pix[:, view], depth_chunk, groups
        )
        if view_weights is None:
            weight = torch.ones_like(hypotheses[:, 0], dtype=similarity.dtype)
        elif isinstance(view_weights, torch.Tensor):
            weight = at_least_float32(view_weights[:, view])
        elif view_weights == "max":
            weight = similarity.flatten(1, -3).amax(dim=1).clamp_min(0)
        else:
            # A learned weight network runs under the caller's autocast, like any other layer.
            weight = at_least_float32(view_weights(similarity))
            check_shapes({"hypotheses": (hypotheses, "B D H W"), "view_weights(similarity)": (weight, "B H W")})
        weights.append(weight)
        # (B, H, W) -> (B, 1, H, W) or (B, 1, 1, H, W): one weight for every depth (and group)
        weight = weight.reshape(weight.shape[0], *[1] * (similarity.dim() - 3), *weight.shape[1:])
        weighted_sum = weighted_sum + similarity * weight
        weight_sum = weight_sum + weight
    volume = weighted_sum / weight_sum if view_weights is not None else weighted_sum / views
    return CostVolume(volume, torch.stack(weights, dim=1))


def _check_volume_inputs(
    ref_features: torch.Tensor,
    src_features: torch.Tensor,
    hypotheses: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    depth_chunk: int | None,
    extra: dict[str, tuple[torch.Tensor, str]] | None = None,
) -> dict[str, int]:
    """The input checks the volume builders share; returns the bound dimensions."""
    specs = {
        "ref_features": (ref_features, "B C H W"),
        "src_features": (src_features, "B S C Hs Ws"),
        "hypotheses": (hypotheses, "B D H W"),
        "src_pix_from_ref_pix": (src_pix_from_ref_pix, "B S 4 4"),
        **(extra or {}),
    }
    dims = check_shapes(specs)
    if depth_chunk is not None and depth_chunk < 1:
        raise ValueError(f"depth_chunk: expected a positive chunk size or None, got {depth_chunk}")
    return dims


def _view_similarity(
    ref_features: torch.Tensor,
    src_features: torch.Tensor,
    hypotheses: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    depth_chunk: int | None,
    groups: int | None,
) -> torch.Tensor:
    """Correlation `(B, D, H, W)` (`(B, G, D, H, W)` with groups) of one source view, warped chunk by chunk."""
    batch, num_depths, height, width = hypotheses.shape
    chunks = warp_chunks(src_features, hypotheses, src_pix_from_ref_pix, depth_chunk=depth_chunk, with_valid=False)
    if depth_chunk is None or depth_chunk >= num_depths:
        return _correlate(ref_features, next(chunks).features, groups)
    # ref_features is float32 or wider already; promoting with the source dtype gives the chunks' dtype
    dtype = torch.promote_types(ref_features.dtype, src_features.dtype)
    group_dims = () if groups is None else (groups,)
    similarity = ref_features.new_empty(batch, *group_dims, num_depths, height, width, dtype=dtype)
    for start, stop, warped, _ in chunks:
        similarity[..., start:stop, :, :] = _correlate(ref_features, warped, groups)
    return similarity


def _correlate(ref_features: torch.Tensor, warped: torch.Tensor, groups: int | None) -> torch.Tensor:
    """:func:`pairwise_correlation` (or :func:`groupwise_correlation`) without the checks, autocast off.

    In place on ``warped`` when no gradient needs it. ``ref_features`` is float32 or wider (``warped`` is,
    coming from :func:`~geomvs.warping.warp_chunks`).
    """
    with autocast_disabled(warped):
        needs_grad = torch.is_grad_enabled() and (warped.requires_grad or ref_features.requires_grad)
        if needs_grad or warped.dtype != ref_features.dtype:
            product = warped * ref_features[:, :, None]
        else:
            product = warped.mul_(ref_features[:, :, None])
        if groups is None:
            return product.mean(1)
        return product.unflatten(1, (groups, -1)).mean(2)


class VarianceVolume(NamedTuple):
    """Result of :func:`variance_volume`.

    Attributes:
        volume: shape `(B, C, D, H, W)`: variance over the contributing views (lower is better).
        view_count: shape `(B, D, H, W)`: how many views contributed to each cell (the reference always does),
            integer valued in the volume's dtype, in ``[1, S + 1]``.
    """

    volume: torch.Tensor
    view_count: torch.Tensor


def variance_volume(
    ref_features: torch.Tensor,
    src_features: torch.Tensor,
    hypotheses: torch.Tensor,
    src_pix_from_ref_pix: torch.Tensor,
    *,
    masked: bool = True,
    depth_chunk: int | None = None,
) -> VarianceVolume:
    """MVSNet's variance cost ``mean_v (f_v - mean f)^2``, built view by view and chunk by chunk.

    Runs a sum and a sum of squares over the reference and the warped sources (in float32 or wider), so the
    views are never stacked: the peak memory is the two `(B, C, D, H, W)` sums plus one warped chunk of
    `(B, C, depth_chunk, H, W)`, against `(B, S, C, D, H, W)` for :func:`variance_cost` on a stacked warp. The
    variance is ``sum_sq / n - (sum / n)^2`` with ``n`` the number of contributing views, as
    :func:`variance_cost` computes it.

    With ``masked`` a source contributes to a (depth, pixel) cell only where its warp is valid (in front of
    the source camera and inside its image, :class:`geomvs.warping.Warped`); elsewhere its zero-padded
    sample would pull the mean towards zero and inflate the variance. Without it every view counts
    everywhere, which is :func:`variance_cost` on the stacked warp (MVSNet).

    Args:
        ref_features: shape `(B, C, H, W)`.
        src_features: shape `(B, S, C, Hs, Ws)`.
        hypotheses: shape `(B, D, H, W)`.
        src_pix_from_ref_pix: shape `(B, S, 4, 4)`: per source view (see :func:`geomvs.cameras.pixel_transform`).
        masked: count a source only where its warp is valid.
        depth_chunk: hypotheses warped at a time (default: all).

    Returns:
        :class:`VarianceVolume` with volume `(B, C, D, H, W)` and view_count `(B, D, H, W)`, float32 or wider
        whatever the autocast.

    >>> ref, src = torch.rand(1, 4, 6, 8), torch.rand(1, 2, 4, 6, 8)
    >>> result = variance_volume(ref, src, torch.ones(1, 3, 6, 8), torch.eye(4).expand(1, 2, 4, 4))
    >>> tuple(result.volume.shape), tuple(result.view_count.shape)
    ((1, 4, 3, 6, 8), (1, 3, 6, 8))
    """
    dims = _check_volume_inputs(ref_features, src_features, hypotheses, src_pix_from_ref_pix, depth_chunk)
    batch, views, channels, num_depths = dims["B"], dims["S"], dims["C"], dims["D"]
    height, width = dims["H"], dims["W"]

    ref_features = at_least_float32(ref_features)
    # the chunks' dtype: float32 or wider, float64 if either input is
    dtype = torch.promote_types(ref_features.dtype, src_features.dtype)
    with autocast_disabled(ref_features, src_features):
        ref = ref_features.to(dtype)[:, :, None].expand(batch, channels, num_depths, height, width)
        total = ref.clone()
        total_sq = ref.pow(2)
        count = ref.new_ones(batch, 1, num_depths, height, width)
        for view in range(views):
            chunks = warp_chunks(
                src_features[:, view], hypotheses, src_pix_from_ref_pix[:, view], depth_chunk=depth_chunk,
                with_valid=masked,
            )
            for start, stop, warped, valid in chunks:
                if masked:
                    valid = valid[:, None].to(warped.dtype)
                    # in place is safe for autograd: the product's backward needs only the mask
                    warped = warped.mul_(valid)
                    count[:, :, start:stop] += valid
                total[:, :, start:stop] += warped
                total_sq[:, :, start:stop].addcmul_(warped, warped)
        if not masked:
            count = count + views
        if torch.is_grad_enabled() and total.requires_grad:
            volume = total_sq / count - (total / count).pow(2)
        else:
            # the same arithmetic in place: the peak stays at the two sums
            volume = total_sq.div_(count).sub_(total.div_(count).pow_(2))
    return VarianceVolume(volume, count[:, 0])
