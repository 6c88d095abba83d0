"""Depth-map fusion into one coloured point cloud, the MVSNet family's ``filter_depth``.

For each reference view and its source views (a ``pair.txt`` entry): keep the pixels whose confidence
exceeds a threshold (photometric mask, optional) and that enough source views agree with (geometric
mask, :mod:`geomvs.consistency`, either MVSNet's fixed-threshold check or TransMVSNet's dynamic one),
place each kept pixel at its averaged depth and colour it with the reference image. The views are
streamed: only the current reference and its sources are held, loaded through a callable, so a scene
of hundreds of views never sits in memory; the fused points are gathered as numpy chunks.

Averaging: the official code averages the depths (its own and the agreeing reprojected ones) and lifts
the mean depth along the reference pixel's ray (``average="depth"``, the default). ``average="points"``
takes the mean of the 3D points instead (the reprojected points lie up to a threshold off that ray).
Colours: float images in ``[0, 1]`` are scaled by 255 and rounded (the official code truncates).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Literal, NamedTuple

import numpy as np
import torch

from geomvs._optional import progress_bar
from geomvs.cameras import projection_matrix
from geomvs.checks import check_shapes
from geomvs.consistency import FilteredDepth, _check_sampling, _dynamic, _filter_depth
from geomvs.io.ply import write_ply
from geomvs.precision import at_least_float32

__all__ = [
    "FusionView",
    "FusedView",
    "FusedCloud",
    "iter_fused_views",
    "fuse_views",
    "fuse_depth_maps",
    "write_ply",
]

Method = Literal["geometric", "dynamic"]
Average = Literal["depth", "points"]

# Official TransMVSNet defaults: test.py's "normal" fusion keeps >= 5 agreeing views,
# dynamic_fusion.py's --thres_view is 3; both scripts default the confidence threshold to 0.3.
_DEFAULT_MIN_VIEWS = {"geometric": 5, "dynamic": 3}


class FusionView(NamedTuple):
    """What fusion needs of one view (tensors or numpy arrays).

    Attributes:
        depth: shape `(H, W)`: z-depth (<= 0 where missing).
        intrinsics: shape `(3, 3)`.
        extrinsics: shape `(4, 4)`: world-to-camera.
        image: shape `(3, H, W)`: RGB, uint8 or floating in ``[0, 1]``; ``None`` colours points white.
        confidence: shape `(H, W)`: photometric confidence, or ``None`` for no photometric mask.
    """

    depth: torch.Tensor
    intrinsics: torch.Tensor
    extrinsics: torch.Tensor
    image: torch.Tensor | None = None
    confidence: torch.Tensor | None = None


class FusedView(NamedTuple):
    """The points one reference view contributes.

    Attributes:
        view: the reference view id.
        points: shape `(N, 3)` float32: world points.
        colors: shape `(N, 3)` uint8: RGB.
        mask: shape `(H, W)` bool: the final (photometric and geometric) mask.
        photo_mask: shape `(H, W)` bool: the photometric mask (``confidence > conf_threshold``; all True without
            a confidence or threshold).
        geo_mask: shape `(H, W)` bool: the geometric (or dynamic) consistency mask.
    """

    view: int
    points: np.ndarray
    colors: np.ndarray
    mask: np.ndarray
    photo_mask: np.ndarray
    geo_mask: np.ndarray


class FusedCloud(NamedTuple):
    """A fused point cloud.

    Attributes:
        points: shape `(N, 3)` float32: world points.
        colors: shape `(N, 3)` uint8: RGB.
        view_index: shape `(N,)` int32: the reference view each point comes from.
    """

    points: np.ndarray
    colors: np.ndarray
    view_index: np.ndarray


def _as_view(view_id: int, view: FusionView, device: torch.device | str | None) -> FusionView:
    """Tensors on ``device``, shapes checked, the error naming the view."""
    if not isinstance(view, tuple) or len(view) < 3:
        raise ValueError(
            f"view {view_id}: expected a FusionView (depth, intrinsics, extrinsics, ...), got {type(view).__name__}"
        )
    view = FusionView(*view)

    def tensor(x):
        # float16 / bfloat16 maps are fused in float32: pixel coordinates need its precision.
        return None if x is None else at_least_float32(torch.as_tensor(x, device=device))

    depth, intrinsics, extrinsics, image, confidence = (tensor(x) for x in view)
    specs = {"depth": (depth, "H W"), "intrinsics": (intrinsics, "3 3"), "extrinsics": (extrinsics, "4 4")}
    if image is not None:
        specs["image"] = (image, "3 H W")
    if confidence is not None:
        specs["confidence"] = (confidence, "H W")
    try:
        check_shapes(specs)
    except ValueError as err:
        raise ValueError(f"view {view_id}: {err}") from None
    if not depth.is_floating_point():
        raise ValueError(f"view {view_id}: depth: expected a floating dtype, got {depth.dtype}")
    return FusionView(depth, intrinsics, extrinsics, image, confidence)


def _colors(image: torch.Tensor | None, index: torch.Tensor) -> np.ndarray:
    if image is None:
        return np.full((len(index), 3), 255, dtype=np.uint8)
    # Channel-planar (3, M) until the end: elementwise kernels over transposed (M, 3) views are several times slower.
    picked = image.reshape(3, -1).index_select(1, index)  # several times faster than [:, index] (measured)
    if picked.dtype != torch.uint8:
        picked = picked.clamp(0, 1).mul_(255).round_().to(torch.uint8)
    return picked.T.cpu().numpy()


def _lift(
    index: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor, width: int
) -> torch.Tensor:
    """World points `(M, 3)` of the flat pixel indices `(M,)` at z-depths `(M,)`, along each pixel's ray.

    One affine map world <- ``(u d, v d, d)`` over planar rows, composed and applied in float64 (MPS has none and
    keeps the depth's dtype): each point is the exact lift rounded once to the caller's precision, and it costs a
    fraction of :func:`geomvs.cameras.unproject`'s per-point homogeneous layout.
    """
    work = depth.dtype if depth.device.type == "mps" else torch.float64
    world_from_pix = torch.linalg.inv(projection_matrix(intrinsics.to(work), extrinsics.to(work)))[:3]
    v = torch.div(index, width, rounding_mode="floor")
    z = depth.to(work)
    rows = torch.stack(((index - v * width).to(work) * z, v.to(work) * z, z))
    return torch.addmm(world_from_pix[:, 3:], world_from_pix[:, :3], rows).T


def _fuse_one(
    view_id: int,
    ref: FusionView,
    sources: list[FusionView],
    *,
    method: Method,
    conf_threshold: float | None,
    min_views: int,
    pixel_threshold: float,
    depth_threshold: float,
    average: Average,
    sampling: str,
    confident_only: bool,
) -> FusedView:
    height, width = ref.depth.shape
    if not sources:
        empty, nothing = np.zeros((0, 3), dtype=np.float32), np.zeros((height, width), dtype=bool)
        photo = np.ones((height, width), dtype=bool)
        if ref.confidence is not None and conf_threshold is not None:
            photo = (ref.confidence > conf_threshold).cpu().numpy()
        return FusedView(view_id, empty, empty.astype(np.uint8), nothing, photo, nothing)
    dtype = ref.depth.dtype
    args = (
        ref.depth[None],
        torch.stack([s.depth.to(dtype) for s in sources])[None],
        ref.intrinsics[None],
        ref.extrinsics[None],
        torch.stack([s.intrinsics.to(ref.intrinsics.dtype) for s in sources])[None],
        torch.stack([s.extrinsics.to(ref.extrinsics.dtype) for s in sources])[None],
    )
    photo = torch.ones_like(ref.depth, dtype=torch.bool)
    if ref.confidence is not None and conf_threshold is not None:
        photo = ref.confidence > conf_threshold
    # Pixels without a depth never agree with a view: they need no check, and leaving them out changes
    # nothing. With confident_only the photometric mask's rejects are left out too (their geo mask is False).
    checked = (ref.depth > 0) & photo if confident_only else ref.depth > 0
    check = None if bool(checked.all()) else checked[None]
    # Points along the rays need only the mean depths: the checks skip the mean points.
    with_points = average == "points"
    if method == "geometric":
        result: FilteredDepth = _filter_depth(
            *args, min_views=min_views, pixel_threshold=pixel_threshold, depth_threshold=depth_threshold,
            sampling=sampling, mask=check, points=with_points,
        )
    else:
        result = _dynamic(*args, min_views=min_views, sampling=sampling, mask=check, points=with_points)
    geo = result.mask[0]
    mask = geo & photo
    index = mask.reshape(-1).nonzero()[:, 0]
    if average == "depth":
        points = _lift(index, result.depth.reshape(-1).index_select(0, index), ref.intrinsics, ref.extrinsics, width)
    else:
        points = result.points.reshape(-1, 3).index_select(0, index)
    return FusedView(
        view_id,
        points.detach().to(torch.float32).cpu().numpy(),
        _colors(ref.image, index),
        mask.cpu().numpy(),
        photo.cpu().numpy(),
        geo.cpu().numpy(),
    )


def iter_fused_views(
    load_view: Callable[[int], FusionView],
    pairs: Sequence[tuple[int, Sequence[int]]],
    *,
    method: Method = "geometric",
    conf_threshold: float | None = 0.3,
    min_views: int | None = None,
    pixel_threshold: float = 1.0,
    depth_threshold: float = 0.01,
    average: Average = "depth",
    sampling: str = "bilinear",
    confident_only: bool = False,
    device: torch.device | str | None = None,
    progress: bool | str = True,
) -> Iterator[FusedView]:
    """Fuse view by view, yielding each reference view's points as soon as they are ready.

    Only the current reference view and its source views are held; a view needed by consecutive
    entries is loaded once.

    Args:
        load_view: view id -> :class:`FusionView`.
        pairs: ``(ref_view, [src_view, ...])`` entries (:class:`geomvs.io.ViewPair` works too).
        method: ``"geometric"`` (:func:`geomvs.consistency.filter_depth`) or ``"dynamic"``
            (:func:`geomvs.consistency.dynamic_consistency`).
        conf_threshold: photometric mask ``confidence > conf_threshold``; ``None`` disables it.
        min_views: agreeing source views needed (the official ``--thres_view`` of the dynamic check); ``None`` takes
            the official TransMVSNet default, 5 for ``"geometric"``, 3 for ``"dynamic"``.
        pixel_threshold: reprojection bound in pixels (geometric only).
        depth_threshold: relative depth bound (geometric only).
        average: ``"depth"`` (official) or ``"points"``; see the module docstring.
        sampling: how a source depth map is sampled, ``"bilinear"`` or ``"opencv"`` (the official ``cv2.remap``,
            :mod:`geomvs.consistency`).
        confident_only: check only the pixels the photometric mask keeps, which are the only ones that can
            give points: the same points, faster, but each view's ``geo_mask`` is then False wherever
            ``photo_mask`` is. :func:`fuse_views` and :func:`fuse_depth_maps`, which return only the points,
            default to True.
        device: where to compute (default: where the loader puts the tensors).
        progress: show a tqdm progress bar; a string shows it with that label (e.g. ``"fuse scan1"``).

    Yields:
        One :class:`FusedView` per entry of ``pairs``, in order.

    Raises:
        ValueError: for an unknown method or average, bad thresholds, ``min_views`` above every view's
            number of sources, or a view with bad shapes (the message names the view).
    """
    if method not in _DEFAULT_MIN_VIEWS:
        raise ValueError(f"method: expected 'geometric' or 'dynamic', got {method!r}")
    if average not in ("depth", "points"):
        raise ValueError(f"average: expected 'depth' or 'points', got {average!r}")
    _check_sampling(sampling)  # before any view is loaded
    min_views = _DEFAULT_MIN_VIEWS[method] if min_views is None else int(min_views)
    if min_views < 1:
        raise ValueError(f"min_views: expected at least 1, got {min_views}")
    entries = [(int(entry[0]), [int(s) for s in entry[1]]) for entry in pairs]
    most = max((len(src) for _, src in entries), default=0)
    if entries and min_views > most:
        raise ValueError(f"min_views: {min_views} agreeing source views can never be met, the views have at most "
                         f"{most} sources; pass min_views <= {most} or pairs with more sources")
    held: dict[int, FusionView] = {}
    for ref_id, src_ids in progress_bar(entries, desc=progress if isinstance(progress, str) else "fusing", unit="view",
                                        disable=not progress):
        needed = [ref_id, *src_ids]
        held = {view_id: held[view_id] for view_id in needed if view_id in held}
        for view_id in needed:
            if view_id not in held:
                held[view_id] = _as_view(view_id, load_view(view_id), device)
        ref = held[ref_id]
        for src_id in src_ids:
            if held[src_id].depth.shape != ref.depth.shape:
                raise ValueError(
                    f"view {src_id}: depth: expected the shape of reference view {ref_id}, "
                    f"{tuple(ref.depth.shape)}, got {tuple(held[src_id].depth.shape)}"
                )
        yield _fuse_one(
            ref_id,
            ref,
            [held[src_id] for src_id in src_ids],
            method=method,
            conf_threshold=conf_threshold,
            min_views=min_views,
            pixel_threshold=pixel_threshold,
            depth_threshold=depth_threshold,
            average=average,
            sampling=sampling,
            confident_only=confident_only,
        )


def fuse_views(
    load_view: Callable[[int], FusionView],
    pairs: Sequence[tuple[int, Sequence[int]]],
    **options,
) -> FusedCloud:
    """Fuse all reference views into one cloud, loading views on demand.

    Args:
        load_view: view id -> :class:`FusionView`.
        pairs: ``(ref_view, [src_view, ...])`` entries.
        **options: the keyword options of :func:`iter_fused_views` (``confident_only`` defaults to True here).

    Returns:
        :class:`FusedCloud`, points in the order of ``pairs``.
    """
    options.setdefault("confident_only", True)
    points, colors, views = [], [], []
    for fused in iter_fused_views(load_view, pairs, **options):
        points.append(fused.points)
        colors.append(fused.colors)
        views.append(np.full(len(fused.points), fused.view, dtype=np.int32))
    if not points:
        return FusedCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.int32))
    return FusedCloud(np.concatenate(points), np.concatenate(colors), np.concatenate(views))


def fuse_depth_maps(
    depths: torch.Tensor,
    confidences: torch.Tensor | None,
    images: torch.Tensor | None,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    pairs: Sequence[tuple[int, Sequence[int]]],
    **options,
) -> FusedCloud:
    """Fuse depth maps held in memory (see :func:`fuse_views` for scenes too big for that).

    Args:
        depths: shape `(V, H, W)`: z-depth per view.
        confidences: shape `(V, H, W)`: photometric confidence, or ``None``.
        images: shape `(V, 3, H, W)`: RGB, uint8 or floating in ``[0, 1]``, or ``None`` (white).
        intrinsics: shape `(V, 3, 3)`.
        extrinsics: shape `(V, 4, 4)`: world-to-camera.
        pairs: ``(ref_view, [src_view, ...])`` entries with ids in ``[0, V)``.
        **options: the keyword options of :func:`iter_fused_views`.

    Returns:
        :class:`FusedCloud`.

    Raises:
        ValueError: on mismatched shapes or view ids out of range.

    >>> cams = torch.eye(3).repeat(2, 1, 1), torch.eye(4).repeat(2, 1, 1)
    >>> cloud = fuse_depth_maps(torch.ones(2, 4, 5), None, None, *cams, [(0, [1]), (1, [0])],
    ...                         min_views=1, progress=False)
    >>> cloud.points.shape, cloud.colors.dtype
    ((40, 3), dtype('uint8'))
    """
    specs = {
        "depths": (depths, "V H W"),
        "intrinsics": (intrinsics, "V 3 3"),
        "extrinsics": (extrinsics, "V 4 4"),
    }
    if confidences is not None:
        specs["confidences"] = (confidences, "V H W")
    if images is not None:
        specs["images"] = (images, "V 3 H W")
    num_views = check_shapes(specs)["V"]
    for entry in pairs:
        for view_id in (entry[0], *entry[1]):
            if not 0 <= int(view_id) < num_views:
                raise ValueError(f"pairs: view id {view_id} is out of range for {num_views} views")

    def load_view(view_id: int) -> FusionView:
        return FusionView(
            depths[view_id],
            intrinsics[view_id],
            extrinsics[view_id],
            None if images is None else images[view_id],
            None if confidences is None else confidences[view_id],
        )

    return fuse_views(load_view, pairs, **options)
