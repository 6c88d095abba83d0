"""MVSNet's view-selection score, as in its ``colmap2mvsnet`` script.

For views i, j and every sparse 3D point p seen by both, with camera centres c::

    theta_ij(p) = (180 / pi) * arccos( (c_i - p) . (c_j - p) / (|c_i - p| |c_j - p|) )
    score(i, j) = sum_p G(theta_ij(p))
    G(theta)    = exp(-(theta - theta0)^2 / (2 sigma1^2))   if theta <= theta0
                  exp(-(theta - theta0)^2 / (2 sigma2^2))   otherwise

so pairs whose rays meet at about theta0 degrees score highest, narrower baselines fall off
fast (sigma1) and wider ones slowly (sigma2). :func:`select_views` turns the scores into the
entries of a ``pair.txt``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from geomvs.checks import check_finite, check_shapes
from geomvs.io.pair import ViewPair

__all__ = ["view_selection_scores", "select_views"]


def view_selection_scores(
    points: np.ndarray | torch.Tensor,
    visibility: np.ndarray | torch.Tensor | Sequence[Sequence[int]],
    camera_centers: np.ndarray | torch.Tensor,
    *,
    theta0: float = 5.0,
    sigma1: float = 1.0,
    sigma2: float = 10.0,
) -> np.ndarray:
    """MVSNet's pairwise view-selection scores from a sparse reconstruction.

    Vectorised over the co-visible (point, view, view) triples, so the work and memory grow
    with the number of such triples, not with points x views^2. A view listed twice for the
    same point counts once (the script counts it twice only for COLMAP tracks that observe a
    point twice in one image, a rarity). The cosine is clipped to [-1, 1] against rounding.

    Args:
        points: shape `(P, 3)`: sparse 3D points, world coordinates.
        visibility: either a bool matrix of shape `(P, V)` (``True`` where view v sees point p)
            or a length-P sequence of per-point arrays of view indices in ``[0, V)``.
        camera_centers: shape `(V, 3)`: camera centres, world coordinates (see
            :func:`geomvs.cameras.camera_centers`).
        theta0: the preferred triangulation angle, degrees.
        sigma1: spread below ``theta0``, degrees.
        sigma2: spread above ``theta0``, degrees.

    Returns:
        shape `(V, V)`: float64, symmetric, zero diagonal.

    Raises:
        ValueError: for mismatched shapes, non-finite coordinates, view indices out of range,
            a point on a camera centre it is seen from, or non-positive sigmas.
    """
    pts = _as_float64(points)
    centres = _as_float64(camera_centers)
    dims = check_shapes({"points": (pts, "P 3"), "camera_centers": (centres, "V 3")})
    num_points, num_views = dims["P"], dims["V"]
    check_finite("points", pts)
    check_finite("camera_centers", centres)
    if not math.isfinite(theta0):
        raise ValueError(f"theta0: expected a finite angle in degrees, got {theta0}")
    for label, sigma in (("sigma1", sigma1), ("sigma2", sigma2)):
        if not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"{label}: expected a positive finite spread in degrees, got {sigma}")
    point_of, view_of = _observations(visibility, num_points, num_views)
    if point_of.size == 0:
        return np.zeros((num_views, num_views), dtype=np.float64)

    # One key per (point, view) observation: sorting the keys groups each point's observations
    # in increasing view order, and dropping equal neighbours removes repeated views (a sort
    # and a mask: np.unique is several times slower here).
    keys = np.sort(point_of * num_views + view_of)
    keys = keys[np.r_[True, keys[1:] != keys[:-1]]]
    point_of, view_of = keys // num_views, keys % num_views
    rays = centres.numpy()[view_of] - pts.numpy()[point_of]
    lengths = np.linalg.norm(rays, axis=1)
    if np.any(lengths == 0):
        e = int(np.argmax(lengths == 0))
        raise ValueError(
            f"points: point {int(point_of[e])} lies on the centre of camera {int(view_of[e])}, "
            f"which sees it: its viewing angle is undefined"
        )
    rays /= lengths[:, None]

    # Observation e pairs with e + m when both belong to the same point; since a point's
    # observations are contiguous, "remaining" (later observations of the same point) says
    # which e still have a partner at offset m, and the active set shrinks as m grows.
    starts = np.flatnonzero(np.r_[True, point_of[1:] != point_of[:-1]])
    sizes = np.diff(np.r_[starts, len(keys)])
    remaining = np.repeat(starts + sizes, sizes) - np.arange(len(keys)) - 1
    flat = np.zeros(num_views * num_views, dtype=np.float64)
    active = np.flatnonzero(remaining >= 1)
    offset = 1
    while active.size:
        partner = active + offset
        cos = np.einsum("ek,ek->e", rays[active], rays[partner])
        theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        sigma = np.where(theta <= theta0, sigma1, sigma2)
        weight = np.exp(-((theta - theta0) ** 2) / (2.0 * sigma**2))
        flat += np.bincount(view_of[active] * num_views + view_of[partner], weights=weight, minlength=flat.size)
        offset += 1
        active = active[remaining[active] >= offset]
    upper = flat.reshape(num_views, num_views)
    return upper + upper.T


def select_views(scores: np.ndarray | torch.Tensor, *, num_sources: int = 10) -> list[ViewPair]:
    """Pick each view's best source views, as entries for :func:`geomvs.io.write_pair_txt`.

    Only views with a positive score are kept (never the reference itself), at most
    ``num_sources`` of them, sorted by score descending; ties go to the lower view id.

    Args:
        scores: shape `(V, V)`: pairwise scores, row = reference view.
        num_sources: the largest number of source views per reference view.

    Returns:
        V :class:`ViewPair` entries, reference views 0 to V-1 in order.

    Raises:
        ValueError: for a non-square or non-finite ``scores`` or ``num_sources`` < 1.
    """
    table = _as_float64(scores)
    check_shapes({"scores": (table, "V V")})
    check_finite("scores", table)
    if isinstance(num_sources, bool) or not isinstance(num_sources, int) or num_sources < 1:
        raise ValueError(f"num_sources: expected a positive integer, got {num_sources!r}")
    table = table.numpy()
    entries = []
    for ref, row in enumerate(table):
        order = np.argsort(-row, kind="stable")
        keep = [int(v) for v in order if v != ref and row[v] > 0][:num_sources]
        entries.append(ViewPair(ref_view=ref, src_views=keep, scores=[float(row[v]) for v in keep]))
    return entries


def _as_float64(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float64)
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def _observations(
    visibility: np.ndarray | torch.Tensor | Sequence[Sequence[int]],
    num_points: int,
    num_views: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Flatten either visibility form into (point index, view index) arrays of int64."""
    if isinstance(visibility, torch.Tensor):
        visibility = visibility.detach().cpu().numpy()
    if isinstance(visibility, np.ndarray) and visibility.ndim == 2:
        if visibility.dtype != np.bool_:
            raise ValueError(
                f"visibility: a 2-D array must be a bool (P, V) matrix, got dtype {visibility.dtype}; "
                f"pass per-point view indices as a list of arrays"
            )
        check_shapes({"visibility": (torch.from_numpy(visibility), "P V")}, {"P": num_points, "V": num_views})
        point_of, view_of = np.nonzero(visibility)
        return point_of.astype(np.int64), view_of.astype(np.int64)
    if len(visibility) != num_points:
        raise ValueError(f"visibility: expected one view list per point ({num_points}), got {len(visibility)}")
    tracks = [np.asarray(t).reshape(-1) for t in visibility]
    sizes = np.array([t.size for t in tracks], dtype=np.int64)
    # Empty tracks are left out of the concatenation: np.asarray([]) is float64 and would
    # turn every index into a float.
    nonempty = [t for t in tracks if t.size]
    for t in nonempty:
        if not np.issubdtype(t.dtype, np.integer):
            raise ValueError(f"visibility: expected integer view indices, got dtype {t.dtype}")
    view_of = np.concatenate(nonempty).astype(np.int64) if nonempty else np.zeros(0, dtype=np.int64)
    bad = (view_of < 0) | (view_of >= num_views)
    if bad.any():
        raise ValueError(f"visibility: expected view indices in [0, {num_views}), got {int(view_of[bad][0])}")
    return np.repeat(np.arange(num_points, dtype=np.int64), sizes), view_of
