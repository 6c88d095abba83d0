"""Geometric consistency of depth maps across views: the MVSNet-family reprojection check.

A reference pixel ``(u, v)`` with depth ``d`` is lifted to 3D and projected into a source view at
``(x, y)``; the source depth there (bilinear, pixel centres at integers) is lifted back to 3D and
projected into the reference view at ``(x', y')`` with depth ``d'``. The source agrees with the
reference when ``|(x', y') - (u, v)|`` and ``|d' - d| / d`` are small. Every function here is
vectorised over the ``S`` source views of a reference view. The consistency checks take ``mask=`` to check
only some reference pixels (fusion passes the photometric mask: the others can give no point), and the
round trip runs over the pixels in chunks, so its temporaries stay bounded on large images; neither changes
a value at a checked pixel.

Two ways to sample the source depth at ``(x, y)`` (``sampling=``):

- ``"bilinear"`` (default): exact bilinear, differentiable; a source sample counts only where ``(x, y)`` lies
  inside the source image (``0 <= x <= W - 1``, ``0 <= y <= H - 1``).
- ``"opencv"``: the official numpy/OpenCV code's ``cv2.remap(depth_src, x, y, cv2.INTER_LINEAR)`` rule by rule.
  OpenCV turns each float coordinate into fixed point, ``X = round(32 x)`` (to nearest, ties to even), whose
  integer part ``X >> 5`` picks the top-left pixel and whose fraction ``(X & 31) / 32`` sets the bilinear
  weights (each weight a product of two multiples of 1/32, exact in float32); the four taps are summed in
  float32 in the order top-left, top-right, bottom-left, bottom-right, and a tap outside the image reads 0
  (``BORDER_CONSTANT``), so a sample straddling the border is blended with zeros, and one wholly outside is 0.
  A sample counts where any tap is inside (the official check then rejects blended samples through the depth
  test, as it does). Not differentiable in the sample position (the weights are piecewise constant).

Either way a sample also needs the point in front of the source camera, positive depths, and a positive
reprojected depth.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from geomvs.cameras import pixel_transform, projection_matrix
from geomvs.checks import check_finite, check_shapes
from geomvs.precision import full_precision

__all__ = [
    "Reprojection",
    "GeometricConsistency",
    "FilteredDepth",
    "DYNAMIC_LEVELS",
    "SAMPLINGS",
    "reproject_depth",
    "geometric_consistency",
    "filter_depth",
    "dynamic_consistency",
]

SAMPLINGS: tuple[str, ...] = ("bilinear", "opencv")
"""The ways to sample a source depth map (see the module docstring)."""

# OpenCV's remap fixed point: INTER_BITS = 5, INTER_TAB_SIZE = 32 steps per pixel.
_REMAP_STEPS = 32

# TransMVSNet's dynamic levels: level i passes a view when dist < i / 4 px and rel < i / 1300.
DYNAMIC_LEVELS: tuple[int, ...] = tuple(range(2, 11))


class Reprojection(NamedTuple):
    """The round trip reference -> source -> reference of every reference pixel.

    Entries where ``valid`` is False are set to zero.

    Attributes:
        src_xy: shape `(B, S, H, W, 2)`: the reference point projected into each source view, (x, y).
        src_depth: shape `(B, S, H, W)`: the source depth sampled there (bilinear, or as ``cv2.remap`` does).
        reprojected_xy: shape `(B, S, H, W, 2)`: the lifted source sample projected back into the reference.
        reprojected_depth: shape `(B, S, H, W)`: its z-depth in the reference camera.
        valid: shape `(B, S, H, W)`: reference depth > 0, point in front of the source camera and inside
            the source image (``"opencv"``: some tap inside), sampled source depth > 0 and reprojected
            depth > 0.
    """

    src_xy: torch.Tensor
    src_depth: torch.Tensor
    reprojected_xy: torch.Tensor
    reprojected_depth: torch.Tensor
    valid: torch.Tensor


class GeometricConsistency(NamedTuple):
    """Per-source-view consistency of a reference depth map.

    Attributes:
        masks: shape `(B, S, H, W)`: source view s agrees with the reference pixel.
        num_consistent: shape `(B, H, W)`: number of agreeing source views.
        depth: shape `(B, H, W)`: mean of the reference depth and the agreeing reprojected depths (the
            official ``depth_est_averaged``).
        points: shape `(B, H, W, 3)`: world points, mean of the reference point and the agreeing
            reprojected source points.
    """

    masks: torch.Tensor
    num_consistent: torch.Tensor
    depth: torch.Tensor
    points: torch.Tensor


class FilteredDepth(NamedTuple):
    """A reference depth map filtered by its source views.

    Attributes:
        mask: shape `(B, H, W)`: pixels kept.
        depth: shape `(B, H, W)`: averaged depth (see :class:`GeometricConsistency`), at every pixel.
        points: shape `(B, H, W, 3)`: averaged world points, at every pixel.
        num_consistent: shape `(B, H, W)`: number of agreeing source views (for the dynamic check:
            agreeing at its loosest level, 10).
    """

    mask: torch.Tensor
    depth: torch.Tensor
    points: torch.Tensor
    num_consistent: torch.Tensor


class _TripMaps(NamedTuple):
    """The round trip's per-camera-pair matrices, formed once for all pixel chunks (``M = B * S``)."""

    fwd: torch.Tensor  # (B, 3S, 4): reference (u d, v d, d, 1) -> source (t_x z, t_y z, z), grid units
    official: torch.Tensor | None  # (B, 3S, 4) float64: the same in pixels, as the official code forms it
    back_rot: torch.Tensor  # (M, 3, 2): source grid (t_x, t_y) -> reference (x' d', y' d', d') per unit depth
    back_col: torch.Tensor  # (M, 3, 1): the same for the homogeneous 1
    back_shift: torch.Tensor  # (M, 3, 1): the translation
    grid_scale: tuple[float, float]  # pixel -> grid units: t = x * scale - 1


class _RoundTrip(NamedTuple):
    """Planar internals of the round trip over ``n`` reference pixels; where ``valid`` is False, finite garbage."""

    depth: torch.Tensor  # (B, 1, n): the reference depths
    pixels: torch.Tensor  # (2, n): their pixel centres (u, v)
    grid: torch.Tensor  # (B, S, 2, n): source (x, y) normalised to [-1, 1] (align_corners=True), clamped to [-2, 2]
    src_depth: torch.Tensor  # (B, S, n): the sampled source depth
    back: torch.Tensor  # (B, S, 3, n): reference homogeneous pixel (x' d', y' d', d')
    valid: torch.Tensor  # (B, S, n)


def _check_inputs(
    ref_depth: torch.Tensor,
    src_depths: torch.Tensor,
    ref_intrinsics: torch.Tensor,
    ref_extrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> dict[str, int]:
    specs = {
        "ref_depth": (ref_depth, "B H W"),
        "src_depths": (src_depths, "B S Hs Ws"),
        "ref_intrinsics": (ref_intrinsics, "B 3 3"),
        "ref_extrinsics": (ref_extrinsics, "B 4 4"),
        "src_intrinsics": (src_intrinsics, "B S 3 3"),
        "src_extrinsics": (src_extrinsics, "B S 4 4"),
    }
    if mask is not None:
        specs["mask"] = (mask, "B H W")
    dims = check_shapes(specs)
    if mask is not None and mask.dtype != torch.bool:
        raise ValueError(f"mask: expected a bool tensor, got {mask.dtype}")
    if not ref_depth.is_floating_point() or src_depths.dtype != ref_depth.dtype:
        raise ValueError(
            f"ref_depth, src_depths: expected one floating dtype, got {ref_depth.dtype} and {src_depths.dtype}"
        )
    if dims["Hs"] < 2 or dims["Ws"] < 2:
        raise ValueError(
            f"src_depths: expected source maps of at least 2x2 pixels, got shape {tuple(src_depths.shape)}"
        )
    for name, tensor in (
        ("ref_depth", ref_depth),
        ("src_depths", src_depths),
        ("ref_intrinsics", ref_intrinsics),
        ("ref_extrinsics", ref_extrinsics),
        ("src_intrinsics", src_intrinsics),
        ("src_extrinsics", src_extrinsics),
    ):
        # min and max are NaN or infinite exactly when some entry is: one cheap pass over big depth
        # maps, and check_finite only to word the error.
        if tensor.numel() and not bool(torch.isfinite(torch.stack(torch.aminmax(tensor))).all()):
            check_finite(name, tensor)
    return dims


def _flat_pixels(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """Integer pixel centres as planar ``(2, H*W)`` rows (u, v), row-major, in ``like``'s dtype and device."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack((u.reshape(-1), v.reshape(-1)))


def _check_sampling(sampling: str) -> None:
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling: expected one of {', '.join(SAMPLINGS)}, got {sampling!r}")


def _remap_opencv(maps: torch.Tensor, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``cv2.remap(map, x, y, cv2.INTER_LINEAR)`` with a zero border, per map (module docstring).

    Args:
        maps: shape `(M, Hs, Ws)`.
        xy: shape `(M, 2, N)`: pixel coordinates (x, y), pixel centres at integers; finite. OpenCV's maps
            are float32: pass float32 coordinates for its rounding.

    Returns:
        The samples `(M, N)` in ``maps``' dtype, and `(M, N)` bool: some tap inside the map.
    """
    count, src_h, src_w = maps.shape
    # Far outside is outside: the clamp keeps the fixed point in int32 and changes no sample.
    fixed = torch.round(xy.clamp(-4.0 - max(src_h, src_w), 4.0 + max(src_h, src_w)) * _REMAP_STEPS).to(torch.int32)
    corner = fixed >> 5  # floor(X / 32): the top-left tap
    fraction = (fixed & (_REMAP_STEPS - 1)).to(maps.dtype) / _REMAP_STEPS
    x0, y0 = corner[:, 0], corner[:, 1]
    fx, fy = fraction[:, 0], fraction[:, 1]
    # A zero frame round the map: every tap outside reads it.
    padded = F.pad(maps, (1, 1, 1, 1)).reshape(count, -1)
    row = src_w + 2

    def tap(dy: int, dx: int) -> torch.Tensor:
        x = (x0 + (dx + 1)).clamp(0, src_w + 1)
        y = (y0 + (dy + 1)).clamp(0, src_h + 1)
        return torch.gather(padded, 1, (y * row + x).long())

    wx0, wy0 = 1 - fx, 1 - fy
    sampled = tap(0, 0) * (wy0 * wx0) + tap(0, 1) * (wy0 * fx) + tap(1, 0) * (fy * wx0) + tap(1, 1) * (fy * fx)
    inside = (x0 >= -1) & (x0 < src_w) & (y0 >= -1) & (y0 < src_h)
    return sampled, inside


def _official_pixel_map(
    ref_intrinsics: torch.Tensor,
    ref_extrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
) -> torch.Tensor:
    """Reference ``(u d, v d, d, 1)`` -> source ``(x z, y z, z)``, `(B, S, 3, 4)` float64, as the official code has it.

    The official numpy code inverts ``K_ref`` and ``E_ref`` and multiplies ``E_src @ inv(E_ref)`` in float32
    (numpy keeps the cameras' dtype), then applies them to float64 pixels. Those float32 roundings move the
    coordinates by up to ~3e-5 pixel, enough to tip a 1/32-pixel rounding now and then, so the same numpy
    steps are taken here, one camera pair at a time as the official code does, and only their product is
    formed in float64.
    """
    inv_k = [np.linalg.inv(k) for k in ref_intrinsics.detach().float().cpu().numpy()]
    inv_e = [np.linalg.inv(e) for e in ref_extrinsics.detach().float().cpu().numpy()]
    src_k, src_e = src_intrinsics.detach().float().cpu().numpy(), src_extrinsics.detach().float().cpu().numpy()
    maps = np.zeros((*src_k.shape[:2], 3, 4))
    for b, s in np.ndindex(*src_k.shape[:2]):
        relative = np.matmul(src_e[b, s], inv_e[b]).astype(np.float64)
        lift = np.eye(4)
        lift[:3, :3] = inv_k[b]
        maps[b, s] = src_k[b, s].astype(np.float64) @ (relative @ lift)[:3]
    return torch.from_numpy(maps).to(ref_intrinsics.device)


# Reference pixels per chunk times source views and batch. The round trip holds about a dozen temporaries of
# that many values (4 bytes each in float32): 2**22 caps them near 200 MB whatever the image size, without
# splitting the usual sizes (a 512x640 map with 10 sources is 3.3e6 values).
_CHUNK_VALUES = 2**22


def _trip_maps(
    ref_intrinsics: torch.Tensor,
    ref_extrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    src_size: tuple[int, int],
    dtype: torch.dtype,
    sampling: str,
) -> _TripMaps:
    batch, views = src_intrinsics.shape[:2]
    src_h, src_w = src_size
    device = ref_intrinsics.device
    # The composed pixel maps mix focal lengths with translations (both ~1e3 in DTU's mm): composing
    # and inverting them in float64 keeps them exact to the working precision (MPS has no float64).
    work = dtype if device.type == "mps" else torch.float64
    ref_k = ref_intrinsics[:, None].expand(-1, views, -1, -1).to(work)
    ref_e = ref_extrinsics[:, None].expand(-1, views, -1, -1).to(work)
    src_from_ref = pixel_transform(ref_k, ref_e, src_intrinsics.to(work), src_extrinsics.to(work))  # (B, S, 4, 4)
    ref_from_src = torch.linalg.inv(src_from_ref)[..., :3, :]
    src_from_ref = src_from_ref[..., :3, :]
    # grid_sample's align_corners=True coordinates t = x * sx - 1 are folded into the matrices:
    # (x z, y z, z) -> (t_x z, t_y z, z) on the way out, (t_x, t_y, 1) d -> (x d, y d, d) on the way back.
    scale_x, scale_y = 2.0 / (src_w - 1), 2.0 / (src_h - 1)
    to_grid = torch.tensor([[scale_x, 0.0, -1.0], [0.0, scale_y, -1.0], [0.0, 0.0, 1.0]], dtype=work, device=device)
    from_grid = torch.tensor(
        [[1 / scale_x, 0.0, 1 / scale_x], [0.0, 1 / scale_y, 1 / scale_y], [0.0, 0.0, 1.0]], dtype=work, device=device
    )
    fwd = (to_grid @ src_from_ref).to(dtype).reshape(batch, 3 * views, 4).contiguous()
    back = ref_from_src.clone()
    back[..., :3] = ref_from_src[..., :3] @ from_grid
    back = back.to(dtype)
    official = None
    if sampling == "opencv":
        official = _official_pixel_map(ref_intrinsics, ref_extrinsics, src_intrinsics, src_extrinsics).to(work)
        official = official.reshape(batch, 3 * views, 4)
    return _TripMaps(
        fwd,
        official,
        # BLAS takes the fast path only for contiguous operands.
        back[..., :2].reshape(batch * views, 3, 2).contiguous(),
        back[..., 2:3].reshape(batch * views, 3, 1),
        back[..., 3:].reshape(batch * views, 3, 1),
        (scale_x, scale_y),
    )


class _Chunk(NamedTuple):
    """Where one round trip's ``n`` pixels lie in the full `(B, ..., H * W)` outputs."""

    batch: slice  # the batch elements it covers (all of them, or one when pixels are selected)
    pixels: slice | torch.Tensor  # its flat pixel indices, a range or `(n,)` int64
    trip: _RoundTrip


def _round_trips(
    ref_depth: torch.Tensor,
    src_depths: torch.Tensor,
    ref_intrinsics: torch.Tensor,
    ref_extrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    sampling: str = "bilinear",
    mask: torch.Tensor | None = None,
) -> Iterator[_Chunk]:
    """The round trip of the reference pixels, in chunks: all pixels row-major, or those ``mask`` `(B, H, W)` keeps."""
    _check_sampling(sampling)
    batch, views, src_h, src_w = src_depths.shape
    height, width = ref_depth.shape[-2:]
    maps = _trip_maps(ref_intrinsics, ref_extrinsics, src_intrinsics, src_extrinsics, (src_h, src_w),
                      ref_depth.dtype, sampling)
    depths = ref_depth.reshape(batch, 1, -1)
    pixels = _flat_pixels(height, width, ref_depth)
    if mask is None:
        step = max(1, _CHUNK_VALUES // (batch * views))
        for start in range(0, height * width, step):
            columns = slice(start, start + step)
            trip = _round_trip(maps, depths[..., columns], pixels[:, columns], src_depths, sampling)
            yield _Chunk(slice(None), columns, trip)
        return
    # Each batch element has its own pixels: one element at a time, with its own cameras.
    step = max(1, _CHUNK_VALUES // views)
    for b in range(batch):
        rows, planes = slice(b, b + 1), slice(b * views, (b + 1) * views)
        own = _TripMaps(
            maps.fwd[rows], None if maps.official is None else maps.official[rows],
            maps.back_rot[planes], maps.back_col[planes], maps.back_shift[planes], maps.grid_scale,
        )
        selected = mask[b].reshape(-1).nonzero()[:, 0]
        for start in range(0, len(selected), step):
            columns = selected[start:start + step]
            trip = _round_trip(own, depths[rows].index_select(-1, columns), pixels.index_select(-1, columns),
                               src_depths[rows], sampling)
            yield _Chunk(rows, columns, trip)


def _round_trip(
    maps: _TripMaps, depth: torch.Tensor, pixels: torch.Tensor, src_depths: torch.Tensor, sampling: str
) -> _RoundTrip:
    # Everything per pixel is planar (..., k, n) and out of place: on CPU, elementwise kernels over a
    # contiguous last dimension are several times faster than over small interleaved ones.
    batch, views, src_h, src_w = src_depths.shape
    dtype = depth.dtype
    tiny = torch.finfo(dtype).tiny
    # valid needs positive src_z, sampled and back_z: their minimum is tested once, a comparison into bool
    # costing several times a float minimum on CPU (measured). `positive` gathers what the branch adds to it.
    if maps.official is not None:
        # OpenCV rounds pixel coordinates, so they are computed as the official numpy code computes its
        # cv2.remap maps: its float32 camera matrices applied in float64, handed over as float32 (float32
        # arithmetic would tip a coordinate within ~1e-3 of a rounding tie once in a few hundred samples).
        # Grid units for the way back, unrounded as the official code lifts them.
        work = maps.official.dtype
        wide = depth.to(work)  # (u d, v d) exact, as numpy's int64 pixels times float32 depths are
        wide_h = torch.cat((pixels.to(work)[None] * wide, wide, torch.ones_like(wide)), dim=1)
        fwd = torch.bmm(maps.official, wide_h).reshape(batch, views, 3, -1)
        src_z = fwd[:, :, 2]
        xy = (fwd[:, :, :2] / src_z.clamp(min=torch.finfo(work).tiny)[:, :, None]).clamp(-1e6, 1e6)
        sampled, tapped = _remap_opencv(src_depths.reshape(batch * views, src_h, src_w),
                                        xy.reshape(batch * views, 2, -1).float())
        sampled = sampled[:, None]
        positive = src_z.to(dtype)
        inside = tapped.reshape(batch, views, -1)
        inside &= depth > 0
        grid = (xy * torch.tensor(maps.grid_scale, dtype=work, device=depth.device)[:, None] - 1).to(dtype)
    else:
        ref_h = torch.cat((pixels[None] * depth, depth, torch.ones_like(depth)), dim=1)  # (B, 4, n): (u d, v d, d, 1)
        fwd = torch.bmm(maps.fwd, ref_h).reshape(batch, views, 3, -1)  # one GEMM for all source views
        src_z = fwd[:, :, 2]
        # Behind the camera the quotient is meaningless but must stay finite (CUDA reads a NaN grid as
        # pixel 0): the clamps keep it finite and off the image, and `positive` drops it anyway.
        grid = (fwd[:, :, :2] / src_z.clamp(min=tiny)[:, :, None]).clamp_(-2.0, 2.0)
        # A few ulps of slack keep pixel centres that land exactly on the border (a source camera equal to
        # the reference, say) inside despite rounding; bilinear weights there are ~1e-6 off the border.
        # Inside is max(|t_x|, |t_y|) <= 1 + 32 eps, i.e. < 1 + 33 eps (the next float), i.e. 1 + 33 eps minus
        # it > 0 (a difference of distinct floats is never rounded to zero): one more term of `positive`.
        bound = grid.detach().abs()
        bound = torch.maximum(bound[:, :, 0], bound[:, :, 1], out=bound[:, :, 0])
        positive = torch.minimum(bound.neg_().add_(1 + 33 * torch.finfo(dtype).eps), src_z.detach())
        inside = depth > 0
        # Dead from here: freed now, their blocks serve the next allocations while still in cache.
        del ref_h, fwd, src_z, bound
        sampled = F.grid_sample(
            src_depths.reshape(batch * views, 1, src_h, src_w),
            grid.reshape(batch * views, 2, 1, -1).permute(0, 2, 3, 1),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=True,
        ).reshape(batch * views, 1, -1)

    # (x' d', y' d', d') = R_back @ (t_x, t_y, 1) * d_src + shift.
    rotated = torch.bmm(maps.back_rot, grid.reshape(batch * views, 2, -1)).add_(maps.back_col)
    back = torch.addcmul(maps.back_shift, rotated, sampled).reshape(batch, views, 3, -1)
    del rotated
    sampled = sampled.reshape(batch, views, -1)
    # The same mask as one "> 0" per term: a NaN term makes the minimum NaN, and NaN > 0 is False either way.
    positive = torch.minimum(positive, sampled.detach(), out=positive)
    valid = torch.minimum(positive, back[:, :, 2].detach(), out=positive) > 0
    valid &= inside
    return _RoundTrip(depth, pixels, grid, sampled, back, valid)


def _errors(trip: _RoundTrip, *, depth_scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Reprojection distance and ``depth_scale`` times the relative depth difference, ``(B, S, n)`` each.

    They only feed thresholds, so they carry no gradient and are computed in place where possible (fewer
    temporaries; no faster, measured). Never NaN: where the round trip is invalid the values are finite
    garbage or inf.
    """
    back, depth = trip.back.detach(), trip.depth.detach()
    back_z = back[:, :, 2]
    tiny = torch.finfo(depth.dtype).tiny
    # -(u, v) + (x' d', y' d') / d' in one pass: the same quotient and the same rounded difference.
    offset = torch.addcdiv(-trip.pixels, back[:, :, :2], back_z.clamp(min=tiny)[:, :, None])
    dist = torch.hypot(offset[:, :, 0], offset[:, :, 1])
    rel = back_z - depth
    # One division per pixel instead of per pixel and view.
    rel.abs_().mul_(depth_scale / depth.clamp(min=tiny))
    return dist, rel


def _count_dtype(views: int) -> torch.dtype:
    """The narrowest integer type that counts up to ``views``: reductions into uint8 are much faster."""
    return torch.uint8 if views < 256 else torch.int64


# The dynamic levels as integer arithmetic on packed counts (a "SIMD within a register" trick). A view with
# level code c adds _CUMULATIVE[c], whose 5-bit field j (j = 0 .. 9) is 1 when c <= j: summed over up to 15
# views, field j holds the number of views with code <= j, i.e. passing level j + 1. Adding 16 - (j + 1) to
# field j sets its top bit (16) exactly when that number reaches j + 1, without carrying into field j + 1
# (at most 15 + 14 < 32): every level's test in one addition and one mask. A gather and a sum over the views
# and a few operations per pixel replace a histogram scatter and a loop over the levels, several times
# slower (measured).
_FIELD_BITS = 5
_FIELD_TOP = 1 << (_FIELD_BITS - 1)  # 16: the top bit of a field
_GROUP_VIEWS = _FIELD_TOP - 1  # 15: views summed into one word
_CUMULATIVE = torch.tensor(
    [sum(1 << (_FIELD_BITS * j) for j in range(code, DYNAMIC_LEVELS[-1])) for code in range(DYNAMIC_LEVELS[-1] + 1)]
)


def _field(word: torch.Tensor, j: int) -> torch.Tensor:
    return (word >> (_FIELD_BITS * j)) & (2**_FIELD_BITS - 1)


def _dynamic_levels(code: torch.Tensor, min_views: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixels kept by the dynamic rule, and the views passing level 10, of level codes `(B, S, n)` int32 in [0, 10].

    Returns:
        keep `(B, n)` bool and count `(B, n)` int64.
    """
    views, top = code.shape[1], DYNAMIC_LEVELS[-1]
    table = _CUMULATIVE.to(code.device)
    words = [
        table.index_select(0, group.reshape(-1)).reshape(group.shape).sum(dim=1)
        for group in code.split(_GROUP_VIEWS, dim=1)
    ]
    if len(words) == 1:
        word = words[0]
        count = _field(word, top - 1)
    else:
        # Fields summed over the groups, then packed again at most 15: the tests need no more (j + 1 <= 10).
        fields = [sum(_field(w, j) for w in words) for j in range(top)]
        count = fields[-1]
        word = sum(f.clamp(max=_GROUP_VIEWS) << (_FIELD_BITS * j) for j, f in enumerate(fields))
    # Level j + 1 for 2 <= j + 1 <= min(S, 10): field j >= j + 1.
    levels = range(DYNAMIC_LEVELS[0] - 1, min(views, top))
    offset = sum((_FIELD_TOP - (j + 1)) << (_FIELD_BITS * j) for j in levels)
    tops = sum(_FIELD_TOP << (_FIELD_BITS * j) for j in levels)
    keep = ((word + offset) & tops).bool()
    keep |= count >= min_views
    return keep, count


def _world_from_pixels(intrinsics: torch.Tensor, extrinsics: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``(x d, y d, d, 1)`` -> world, `(B, 3, 4)`: the inverse projection matrix, inverted in float64."""
    work = dtype if intrinsics.device.type == "mps" else torch.float64
    return torch.linalg.inv(projection_matrix(intrinsics.to(work), extrinsics.to(work)))[:, :3].to(dtype)


def _homogeneous(pixels: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """``(u d, v d, d)`` `(B, 3, n)` of pixels `(2, n)` at depths `(B, 1, n)`."""
    return torch.cat((pixels[None] * depth, depth), dim=1)


def _to_world(world_from_pix: torch.Tensor, homogeneous: torch.Tensor) -> torch.Tensor:
    """World points `(B, 3, n)` of homogeneous pixels `(B, 3, n)` (one GEMM: unproject without its per-point cost)."""
    return torch.baddbmm(world_from_pix[:, :, 3:], world_from_pix[:, :, :3].contiguous(), homogeneous)


def _averaged(
    trip: _RoundTrip, agree: torch.Tensor, count: torch.Tensor, world_from_pix: torch.Tensor | None, batch: slice
) -> tuple[torch.Tensor, ...]:
    """Mean depth `(b, n)` and mean world point `(b, 3, n)` over the reference and agreeing views.

    ``agree`` `(b, S, n)` is 1 where a view agrees and 0 elsewhere, in the depth dtype; ``batch`` picks the
    chunk's rows of ``world_from_pix`` `(B, 3, 4)`. Without ``world_from_pix`` only the mean depth is formed and
    returned (a 1-tuple): a third of the sums.
    """
    rows = slice(None) if world_from_pix is not None else slice(2, 3)
    back, agree = trip.back[:, :, rows], agree[:, :, None]
    # Summed view after view: a reduction kernel may split the views between threads depending on n, and
    # the result must not depend on how the pixels were chunked or selected. Each step adds back * agree,
    # exact since agree is 0 or 1; addcmul forms no (B, S, 3, n) product.
    summed = back[:, 0] * agree[:, 0]
    for view in range(1, back.shape[1]):
        summed = summed.addcmul_(back[:, view], agree[:, view])  # (B, 3, n) or (B, 1, n)
    mean = (summed + _homogeneous(trip.pixels, trip.depth)[:, rows]) / (count[:, None] + 1).to(trip.depth.dtype)
    if world_from_pix is None:
        return (mean[:, -1],)
    # The mean homogeneous pixel maps to the mean world point.
    return mean[:, 2], _to_world(world_from_pix[batch], mean)


def _assembled(chunks: list[tuple[_Chunk, tuple[torch.Tensor, ...]]], fills: tuple[torch.Tensor, ...] | None):
    """Per-chunk results `(b, ..., n)` placed in the full outputs `(B, ..., H * W)`.

    Without ``fills`` the chunks tile the image in order and are joined; with them (pixels were selected),
    each output starts as its fill and receives the chunks' values at their pixels (out of place for autograd).
    """
    if fills is None:
        return [torch.cat(field, dim=-1) if len(field) > 1 else field[0] for field in zip(*(v for _, v in chunks))]
    outputs = [fill.clone() for fill in fills]
    for chunk, values in chunks:
        for output, value in zip(outputs, values):
            output[chunk.batch].index_copy_(-1, chunk.pixels, value)
    return outputs


def _unchecked(
    ref_depth: torch.Tensor, world_from_pix: torch.Tensor | None, count_dtype: torch.dtype
) -> tuple[torch.Tensor, ...]:
    """What a pixel left out by ``mask`` gets: no agreeing view, so its own depth and point.

    Returns:
        The fills of the count `(B, N)` (zero), the mean depth `(B, N)` and, given ``world_from_pix``, the mean
        point `(B, 3, N)`.
    """
    batch, height, width = ref_depth.shape
    depth = ref_depth.reshape(batch, 1, -1)
    count = torch.zeros(batch, height * width, dtype=count_dtype, device=ref_depth.device)
    if world_from_pix is None:
        return count, depth[:, 0]
    return count, depth[:, 0], _to_world(world_from_pix, _homogeneous(_flat_pixels(height, width, ref_depth), depth))


@full_precision
def reproject_depth(
    ref_depth: torch.Tensor,
    src_depths: torch.Tensor,
    ref_intrinsics: torch.Tensor,
    ref_extrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    *,
    sampling: str = "bilinear",
) -> Reprojection:
    """Project every reference pixel into each source view and back with the source depth found there.

    Differentiable in both depth maps and the cameras (``sampling="opencv"``: in the depth maps only, the
    sample weights being piecewise constant in the position).

    Args:
        ref_depth: shape `(B, H, W)`: reference z-depth (<= 0 marks a missing depth).
        src_depths: shape `(B, S, Hs, Ws)`: source z-depths.
        ref_intrinsics: shape `(B, 3, 3)`.
        ref_extrinsics: shape `(B, 4, 4)`: world-to-camera.
        src_intrinsics: shape `(B, S, 3, 3)`.
        src_extrinsics: shape `(B, S, 4, 4)`.
        sampling: ``"bilinear"`` or ``"opencv"`` (the official ``cv2.remap``; see the module docstring).

    Returns:
        :class:`Reprojection` with `(B, S, H, W)` maps.

    Raises:
        ValueError: on mismatched shapes, non-floating or differing depth dtypes, or non-finite inputs.

    >>> cams = torch.eye(3)[None], torch.eye(4)[None]
    >>> out = reproject_depth(torch.ones(1, 4, 5), torch.ones(1, 2, 4, 5), *cams,
    ...                       torch.eye(3).expand(1, 2, 3, 3), torch.eye(4).expand(1, 2, 4, 4))
    >>> out.reprojected_xy.shape, out.valid.shape
    (torch.Size([1, 2, 4, 5, 2]), torch.Size([1, 2, 4, 5]))
    """
    dims = _check_inputs(ref_depth, src_depths, ref_intrinsics, ref_extrinsics, src_intrinsics, src_extrinsics)
    batch, views, height, width = dims["B"], dims["S"], dims["H"], dims["W"]
    zero = torch.zeros((), dtype=ref_depth.dtype, device=ref_depth.device)
    half_size = torch.tensor(
        [(dims["Ws"] - 1) / 2, (dims["Hs"] - 1) / 2], dtype=ref_depth.dtype, device=ref_depth.device
    )[:, None]
    chunks = []
    for chunk in _round_trips(ref_depth, src_depths, ref_intrinsics, ref_extrinsics, src_intrinsics, src_extrinsics,
                              sampling):
        trip = chunk.trip
        valid = trip.valid[:, :, None]
        back_z = trip.back[:, :, 2:]
        chunks.append((chunk, (
            torch.where(valid, (trip.grid + 1) * half_size, zero),
            torch.where(trip.valid, trip.src_depth, zero),
            torch.where(valid, trip.back[:, :, :2] / torch.where(valid, back_z, 1.0), zero),
            torch.where(valid, back_z, zero),
            trip.valid,
        )))
    src_xy, src_depth, back_xy, back_z, valid = _assembled(chunks, None)
    return Reprojection(
        src_xy=src_xy.transpose(-1, -2).reshape(batch, views, height, width, 2),
        src_depth=src_depth.reshape(batch, views, height, width),
        reprojected_xy=back_xy.transpose(-1, -2).reshape(batch, views, height, width, 2),
        reprojected_depth=back_z.reshape(batch, views, height, width),
        valid=valid.reshape(batch, views, height, width),
    )


@full_precision
def geometric_consistency(
    ref_depth: torch.Tensor,
    src_depths: torch.Tensor,
    ref_intrinsics: torch.Tensor,
    ref_extrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    *,
    pixel_threshold: float = 1.0,
    depth_threshold: float = 0.01,
    sampling: str = "bilinear",
    mask: torch.Tensor | None = None,
) -> GeometricConsistency:
    """Which source views agree with each reference pixel (MVSNet's ``check_geometric_consistency``).

    A view agrees where the round trip is valid, ``dist < pixel_threshold`` and
    ``|d' - d| / d < depth_threshold``.

    Args:
        ref_depth: shape `(B, H, W)`.
        src_depths: shape `(B, S, Hs, Ws)`.
        ref_intrinsics: shape `(B, 3, 3)`.
        ref_extrinsics: shape `(B, 4, 4)`.
        src_intrinsics: shape `(B, S, 3, 3)`.
        src_extrinsics: shape `(B, S, 4, 4)`.
        pixel_threshold: reprojection distance bound in reference pixels.
        depth_threshold: relative depth difference bound.
        sampling: ``"bilinear"`` or ``"opencv"`` (the official ``cv2.remap``; see the module docstring).
        mask: shape `(B, H, W)` bool: check only these reference pixels (e.g. those a photometric mask keeps;
            the others cost nothing). A pixel left out is treated as one no source view agrees with: no
            agreeing view, its own depth and point. ``None`` checks every pixel.

    Returns:
        :class:`GeometricConsistency`.

    Raises:
        ValueError: on mismatched shapes, non-floating or differing depth dtypes, a non-bool mask, or
            non-finite inputs.
    """
    return _geometric(
        ref_depth, src_depths, ref_intrinsics, ref_extrinsics, src_intrinsics, src_extrinsics,
        pixel_threshold=pixel_threshold, depth_threshold=depth_threshold, sampling=sampling, mask=mask, points=True,
    )


def _geometric(
    *inputs: torch.Tensor,
    pixel_threshold: float,
    depth_threshold: float,
    sampling: str,
    mask: torch.Tensor | None,
    points: bool,
) -> GeometricConsistency:
    """:func:`geometric_consistency` of its six tensors; ``points=False`` leaves the mean points out (``None``)."""
    ref_depth, _, ref_intrinsics, ref_extrinsics = inputs[:4]
    dims = _check_inputs(*inputs, mask)
    world_from_pix = _world_from_pixels(ref_intrinsics, ref_extrinsics, ref_depth.dtype) if points else None
    count_dtype = _count_dtype(dims["S"])
    chunks = []
    for chunk in _round_trips(*inputs, sampling, mask):
        dist, rel = _errors(chunk.trip)
        agree = dist < pixel_threshold
        agree &= rel < depth_threshold
        agree &= chunk.trip.valid
        count = agree.sum(dim=1, dtype=count_dtype)
        weight = agree.view(torch.uint8).to(ref_depth.dtype)  # as bytes: a bool cast is several times slower
        chunks.append((chunk, (agree, count, *_averaged(chunk.trip, weight, count, world_from_pix, chunk.batch))))
    fills = None
    if mask is not None:  # no view agrees with a pixel left out
        nothing = torch.zeros(dims["B"], dims["S"], dims["H"] * dims["W"], dtype=torch.bool, device=mask.device)
        fills = (nothing, *_unchecked(ref_depth, world_from_pix, count_dtype))
    agree, count, mean_depth, *mean_points = _assembled(chunks, fills)
    batch, height, width = dims["B"], dims["H"], dims["W"]
    return GeometricConsistency(
        agree.reshape(batch, dims["S"], height, width),
        count.to(torch.int64).reshape(batch, height, width),
        mean_depth.reshape(batch, height, width),
        mean_points[0].transpose(1, 2).reshape(batch, height, width, 3) if points else None,
    )


@full_precision
def filter_depth(
    ref_depth: torch.Tensor,
    src_depths: torch.Tensor,
    ref_intrinsics: torch.Tensor,
    ref_extrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    *,
    min_views: int = 3,
    pixel_threshold: float = 1.0,
    depth_threshold: float = 0.01,
    sampling: str = "bilinear",
    mask: torch.Tensor | None = None,
) -> FilteredDepth:
    """Keep reference pixels that at least ``min_views`` source views agree with (MVSNet's rule).

    Args:
        ref_depth: shape `(B, H, W)`.
        src_depths: shape `(B, S, Hs, Ws)`.
        ref_intrinsics: shape `(B, 3, 3)`.
        ref_extrinsics: shape `(B, 4, 4)`.
        src_intrinsics: shape `(B, S, 3, 3)`.
        src_extrinsics: shape `(B, S, 4, 4)`.
        min_views: agreeing views needed (MVSNet and CasMVSNet use 3, TransMVSNet's DTU script 5).
        pixel_threshold: see :func:`geometric_consistency`.
        depth_threshold: see :func:`geometric_consistency`.
        sampling: see :func:`geometric_consistency`.
        mask: see :func:`geometric_consistency`.

    Returns:
        :class:`FilteredDepth`.

    Raises:
        ValueError: if ``min_views < 1``, or on bad inputs.
    """
    return _filter_depth(
        ref_depth, src_depths, ref_intrinsics, ref_extrinsics, src_intrinsics, src_extrinsics,
        min_views=min_views, pixel_threshold=pixel_threshold, depth_threshold=depth_threshold, sampling=sampling,
        mask=mask, points=True,
    )


@full_precision
def _filter_depth(
    *inputs: torch.Tensor,
    min_views: int,
    pixel_threshold: float,
    depth_threshold: float,
    sampling: str,
    mask: torch.Tensor | None,
    points: bool,
) -> FilteredDepth:
    """:func:`filter_depth` of its six tensors; ``points=False`` leaves the mean points out (``None``)."""
    if int(min_views) < 1:
        raise ValueError(f"min_views: expected at least 1, got {min_views}")
    result = _geometric(
        *inputs,
        pixel_threshold=pixel_threshold, depth_threshold=depth_threshold, sampling=sampling, mask=mask, points=points,
    )
    kept = result.num_consistent >= int(min_views)
    return FilteredDepth(kept, result.depth, result.points, result.num_consistent)


@full_precision
def dynamic_consistency(
    ref_depth: torch.Tensor,
    src_depths: torch.Tensor,
    ref_intrinsics: torch.Tensor,
    ref_extrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    *,
    min_views: int = 3,
    sampling: str = "bilinear",
    mask: torch.Tensor | None = None,
) -> FilteredDepth:
    """TransMVSNet's dynamic consistency check (from D2HC-RMVSNet / AA-RMVSNet).

    Level ``i`` (2 to 10) passes a source view when the round trip is valid, ``dist < i / 4`` px and
    ``|d' - d| / d < i / 1300``. With ``S`` source views a pixel is kept when at least ``min_views``
    views pass level 10, or when, for some ``i`` in ``2 .. min(S, 10)``, at least ``i`` views pass
    level ``i``. Its depth (and point) is the mean over the reference and the views passing level 10.
    The official script stops at ``i = S`` too and would fail for ``S > 10``; here levels stop at 10.

    Each view's lowest passed level is computed once, as ``floor(max(4 dist, 1300 rel)) + 1``, which
    agrees with the threshold comparisons except within rounding of a threshold.

    Args:
        ref_depth: shape `(B, H, W)`.
        src_depths: shape `(B, S, Hs, Ws)`.
        ref_intrinsics: shape `(B, 3, 3)`.
        ref_extrinsics: shape `(B, 4, 4)`.
        src_intrinsics: shape `(B, S, 3, 3)`.
        src_extrinsics: shape `(B, S, 4, 4)`.
        min_views: views passing level 10 that suffice on their own (the official ``--thres_view``, default 3).
        sampling: see :func:`geometric_consistency`.
        mask: see :func:`geometric_consistency`; a pixel left out is not kept.

    Returns:
        :class:`FilteredDepth`, ``num_consistent`` counting the views that pass level 10.

    Raises:
        ValueError: if ``min_views < 1``, or on bad inputs.
    """
    return _dynamic(
        ref_depth, src_depths, ref_intrinsics, ref_extrinsics, src_intrinsics, src_extrinsics,
        min_views=min_views, sampling=sampling, mask=mask, points=True,
    )


@full_precision
def _dynamic(
    *inputs: torch.Tensor,
    min_views: int,
    sampling: str,
    mask: torch.Tensor | None,
    points: bool,
) -> FilteredDepth:
    """:func:`dynamic_consistency` of its six tensors; ``points=False`` leaves the mean points out (``None``)."""
    ref_depth, _, ref_intrinsics, ref_extrinsics = inputs[:4]
    if int(min_views) < 1:
        raise ValueError(f"min_views: expected at least 1, got {min_views}")
    dims = _check_inputs(*inputs, mask)
    batch, height, width = dims["B"], dims["H"], dims["W"]
    top = DYNAMIC_LEVELS[-1]
    world_from_pix = _world_from_pixels(ref_intrinsics, ref_extrinsics, ref_depth.dtype) if points else None
    chunks = []
    for chunk in _round_trips(*inputs, sampling, mask):
        trip = chunk.trip
        # Level i passes iff 4 dist < i and 1300 rel < i, i.e. iff floor(max(4 dist, 1300 rel)) <= i - 1:
        # one integer code per view, forced to `top` (passes no level) where invalid, then clamped there.
        # The thresholds grow with i, so passing a level implies passing all the higher ones. The forcing divides
        # by the 0/1 validity: an invalid view becomes inf or NaN (as may its garbage), and both become `top`.
        # masked_fill and where are several times slower on CPU, and so are casts from bool and into uint8
        # (measured), hence the bytes and int32.
        dist, scaled_rel = _errors(trip, depth_scale=1300.0)
        score = torch.maximum(dist.mul_(4), scaled_rel, out=dist)
        score = score.div_(trip.valid.view(torch.uint8).to(score.dtype)).nan_to_num_(nan=top, posinf=top, neginf=top)
        score = score.clamp_(max=top)
        code = score.to(torch.int32)
        keep, count = _dynamic_levels(code, int(min_views))
        # The averaging weight, 1 where code < top: top - score is 0 there only, and in (0, 1] once clamped
        # elsewhere (a difference of distinct floats is never 0), so its ceiling is the 0/1 weight.
        agree = torch.sub(top, score).clamp_(max=1).ceil_()
        chunks.append((chunk, (keep, count, *_averaged(trip, agree, count, world_from_pix, chunk.batch))))
    fills = None
    if mask is not None:  # a pixel left out is not kept
        fills = (torch.zeros(batch, height * width, dtype=torch.bool, device=mask.device),
                 *_unchecked(ref_depth, world_from_pix, torch.int64))
    keep, count, mean_depth, *mean_points = _assembled(chunks, fills)
    return FilteredDepth(
        keep.reshape(batch, height, width),
        mean_depth.reshape(batch, height, width),
        mean_points[0].transpose(1, 2).reshape(batch, height, width, 3) if points else None,
        count.to(torch.int64).reshape(batch, height, width),
    )
