"""A classical, weight-free plane-sweep depth estimator made only of geomvs ops.

Each source image is warped onto the reference view at every depth hypothesis
(:func:`geomvs.warping.warp_features`), compared with the reference by zero-mean normalised
cross-correlation (ZNCC) over a square window, aggregated over views by averaging the best half of
the views at each hypothesis (robust to occlusions, as Kang et al.'s "shiftable windows / temporal
selection"), then reduced by winner-take-all with a softmax confidence. It gives later learned models a
baseline to beat on the same data.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

from geomvs.cameras import MultiViewCameras
from geomvs.checks import check_shapes
from geomvs.hypotheses import inverse_depth_hypotheses, uniform_hypotheses
from geomvs.regression import max_probability, winner_take_all
from geomvs.warping import warp_features

__all__ = ["PlaneSweepResult", "zncc", "plane_sweep_depth"]


class PlaneSweepResult(NamedTuple):
    """Result of :func:`plane_sweep_depth`.

    Attributes:
        depth: `(B, H, W)` winner-take-all depth.
        confidence: `(B, H, W)` maximum of the softmax over the matching scores.
        score: `(B, D, H, W)` aggregated ZNCC (higher is better, in [-1, 1]).
        hypotheses: `(B, D, H, W)`.
    """

    depth: torch.Tensor
    confidence: torch.Tensor
    score: torch.Tensor
    hypotheses: torch.Tensor


def _box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a ``window x window`` neighbourhood of the last two dims (replicate padding).

    Not ``kornia.filters.box_blur(..., border_type="replicate")``, although its border mode is this one and it is
    faster on CPU (separable: 357 vs 683 ms for a `(16, 1, 512, 640)` stack, window 9, median of
    ``torch.utils.benchmark`` on a loaded 2-core CPU): its two 1D passes round differently (up to 6e-7 on the
    means), and the ZNCC's ``E[x^2] - E[x]^2`` amplifies that on flat patches, to 0.034 (median 4e-5) on
    skimage's camera image, so the scores would change; its 2D form is a convolution on CPU, which autocast runs
    in bfloat16, and was not faster (176 vs 140 ms).
    """
    shape = x.shape
    flat = x.reshape(-1, 1, *shape[-2:])
    pad = window // 2
    flat = F.pad(flat, (pad, pad, pad, pad), mode="replicate")
    return F.avg_pool2d(flat, window, stride=1).reshape(shape)


def zncc(reference: torch.Tensor, warped: torch.Tensor, *, window: int = 7, eps: float = 1e-8) -> torch.Tensor:
    """Zero-mean normalised cross-correlation of ``window x window`` patches, averaged over channels.

    Args:
        reference: shape `(B, C, H, W)`.
        warped: shape `(B, C, D, H, W)`: a source view warped at D hypotheses.
        window: odd patch size.
        eps: added to the variance product; flat patches score about 0.

    Returns:
        shape `(B, D, H, W)`, in [-1, 1].
    """
    check_shapes({"reference": (reference, "B C H W"), "warped": (warped, "B C D H W")})
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window: expected an odd positive size, got {window}")
    ref = reference[:, :, None]
    mean_ref, mean_src = _box_mean(ref, window), _box_mean(warped, window)
    var_ref = (_box_mean(ref * ref, window) - mean_ref**2).clamp_min(0)
    var_src = (_box_mean(warped * warped, window) - mean_src**2).clamp_min(0)
    cov = _box_mean(ref * warped, window) - mean_ref * mean_src
    return (cov / torch.sqrt(var_ref * var_src + eps)).mean(1)


def plane_sweep_depth(
    images: torch.Tensor,
    cameras: MultiViewCameras,
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    *,
    num_depths: int = 128,
    window: int = 9,
    best_views: int | None = None,
    inverse_depth: bool = False,
    temperature: float = 0.05,
    grayscale: bool = True,
    depth_chunk: int = 16,
) -> PlaneSweepResult:
    """Depth of the reference view (view 0) by a ZNCC plane sweep.

    Args:
        images: shape `(B, V, C, H, W)`: images in [0, 1] (colour or grey), view 0 the reference.
        cameras: cameras of those images (intrinsics at H x W).
        depth_min: shape `(B,)`.
        depth_max: shape `(B,)`.
        num_depths: D hypotheses.
        window: ZNCC patch size (odd).
        best_views: how many of the S source views are averaged at each hypothesis (default: half, at
            least one).
        inverse_depth: sample hypotheses uniformly in inverse depth.
        temperature: softmax temperature over the ZNCC scores for the confidence.
        grayscale: match on luminance (Rec. 601 weights) instead of every colour channel (3x cheaper).
        depth_chunk: hypotheses processed at a time (bounds memory).

    Returns:
        :class:`PlaneSweepResult`.
    """
    dims = check_shapes(
        {"images": (images, "B V C H W"), "depth_min": (depth_min, "B"), "depth_max": (depth_max, "B")},
        {"B": cameras.batch_size, "V": cameras.num_views},
    )
    views, height, width = dims["V"], dims["H"], dims["W"]
    if views < 2:
        raise ValueError(f"images: expected a reference and at least one source view, got V={views}")
    if (cameras.height, cameras.width) != (height, width):
        raise ValueError(f"cameras: intrinsics are for {cameras.height}x{cameras.width}, images are {height}x{width}")
    sampler = inverse_depth_hypotheses if inverse_depth else uniform_hypotheses
    hypotheses = sampler(depth_min, depth_max, num_depths, height=height, width=width)
    keep = best_views or max(1, math.ceil((views - 1) / 2))
    transforms = cameras.pixel_transforms()
    if grayscale and images.shape[2] == 3:
        luma = images.new_tensor([0.299, 0.587, 0.114]).reshape(1, 1, 3, 1, 1)
        images = (images * luma).sum(2, keepdim=True)
    reference = images[:, 0]
    scores = []
    for start in range(0, num_depths, depth_chunk):
        chunk = hypotheses[:, start:start + depth_chunk]
        per_view = torch.stack(
            [zncc(reference, warp_features(images[:, v], chunk, transforms[:, v]).features, window=window)
             for v in range(1, views)],
            dim=1,
        )
        scores.append(per_view.topk(min(keep, views - 1), dim=1).values.mean(1))
    score = torch.cat(scores, dim=1)
    prob = torch.softmax(score / temperature, dim=1)
    return PlaneSweepResult(winner_take_all(score, hypotheses), max_probability(prob), score, hypotheses)
