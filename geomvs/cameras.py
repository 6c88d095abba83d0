"""Batched multi-view pinhole cameras on Kornia primitives.

Conventions (declared once for the package, see ``geomvs/__init__.py``): OpenCV camera frame (x right,
y down, z forward), intrinsics ``K`` in pixels, world-to-camera extrinsics ``cam_from_world``, depth is the
camera-frame z. Pixel centres sit at integer coordinates: pixel ``(u, v)`` (column, row) is the ray
through ``K^-1 [u, v, 1]``.

Resizing an image changes ``K`` in one of two ways, and which one is right depends on how the image was
resized:

* ``"corner"`` (the MVSNet-family convention and the default): ``fx, cx *= sx`` and ``fy, cy *= sy``. It is
  exact for strided subsampling that keeps pixel 0 (``img[::4, ::4]``, stride-2 convolutions with
  "same" padding, as feature pyramids do), so the official stage intrinsics (1/4, 1/2, 1) use it.
* ``"center"``: ``cx' = (cx + 0.5) sx - 0.5``; exact for area/bilinear resizes with
  ``align_corners=False`` (``F.interpolate``, ``skimage.transform.resize``), which align pixel edges.

Kornia cameras: every op of the package that takes a :class:`MultiViewCameras` takes Kornia's cameras through
:meth:`MultiViewCameras.from_kornia` (a sequence of V ``kornia.geometry.camera.PinholeCamera``, batch B each,
the reference first, one image size), and :meth:`MultiViewCameras.to_kornia` gives them back. The ops on bare
tensors take a ``PinholeCamera``'s ``intrinsics[:, :3, :3]`` and ``extrinsics`` as they are (Kornia's
extrinsics are world-to-camera as well, and its pixel centres are integers too).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.conversions import convert_points_to_homogeneous
from kornia.geometry.linalg import transform_points

from geomvs.checks import check_finite, check_shapes
from geomvs.precision import full_precision

__all__ = [
    "MultiViewCameras",
    "scale_intrinsics",
    "crop_intrinsics",
    "projection_matrix",
    "pixel_transform",
    "relative_transform",
    "camera_centers",
    "project",
    "unproject",
    "depth_to_points",
    "STAGE_SCALES",
]

ResizeConvention = Literal["corner", "center"]

STAGE_SCALES = {"stage1": 0.25, "stage2": 0.5, "stage3": 1.0}
"""Image scale of each stage of the official layout (``proj_matrices[stage]``), coarse to fine."""


@full_precision
def scale_intrinsics(
    intrinsics: torch.Tensor, scale_x: float, scale_y: float | None = None, *, convention: ResizeConvention = "corner"
) -> torch.Tensor:
    """Intrinsics of an image resized by ``(scale_x, scale_y)``.

    Args:
        intrinsics: shape `(..., 3, 3)`: pixel intrinsics.
        scale_x: new width / old width.
        scale_y: new height / old height (defaults to ``scale_x``).
        convention: ``"corner"`` (MVSNet family, strided subsampling) or ``"center"`` (area/bilinear resize
            with ``align_corners=False``); see the module docstring.

    Returns:
        shape `(..., 3, 3)`: the resized image's intrinsics.

    >>> scale_intrinsics(torch.eye(3), 0.25).diagonal().tolist()
    [0.25, 0.25, 1.0]
    """
    check_shapes({"intrinsics": (intrinsics, "... 3 3")})
    scale_y = scale_x if scale_y is None else scale_y
    if convention not in ("corner", "center"):
        raise ValueError(f"convention: expected 'corner' or 'center', got {convention!r}")
    scaled = intrinsics.clone()
    scaled[..., 0, :] = intrinsics[..., 0, :] * scale_x
    scaled[..., 1, :] = intrinsics[..., 1, :] * scale_y
    if convention == "center":
        scaled[..., 0, 2] = scaled[..., 0, 2] + 0.5 * scale_x - 0.5
        scaled[..., 1, 2] = scaled[..., 1, 2] + 0.5 * scale_y - 0.5
    return scaled


@full_precision
def crop_intrinsics(intrinsics: torch.Tensor, top: float, left: float) -> torch.Tensor:
    """Intrinsics of the crop whose pixel ``(0, 0)`` is pixel ``(left, top)`` of the original.

    Args:
        intrinsics: shape `(..., 3, 3)`.
        top: first kept row.
        left: first kept column.

    Returns:
        shape `(..., 3, 3)`.
    """
    check_shapes({"intrinsics": (intrinsics, "... 3 3")})
    cropped = intrinsics.clone()
    cropped[..., 0, 2] = intrinsics[..., 0, 2] - left
    cropped[..., 1, 2] = intrinsics[..., 1, 2] - top
    return cropped


@full_precision
def projection_matrix(intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """The 4x4 projection ``[K R | K t; 0 0 0 1]`` mapping world points to ``(u z, v z, z, 1)``.

    Args:
        intrinsics: shape `(..., 3, 3)`.
        extrinsics: shape `(..., 4, 4)`: world-to-camera.

    Returns:
        shape `(..., 4, 4)`.
    """
    check_shapes({"intrinsics": (intrinsics, "... 3 3"), "extrinsics": (extrinsics, "... 4 4")})
    _check_same_batch({"intrinsics": intrinsics.shape[:-2], "extrinsics": extrinsics.shape[:-2]})
    proj = extrinsics.clone()
    proj[..., :3, :4] = intrinsics @ extrinsics[..., :3, :4]
    return proj


def _check_same_batch(batch_shapes: dict[str, torch.Size]) -> None:
    """Leading (batch) dimensions must agree exactly: broadcasting cameras is a silent mistake here."""
    if len(set(batch_shapes.values())) > 1:
        found = ", ".join(f"{name} {tuple(shape)}" for name, shape in batch_shapes.items())
        raise ValueError(f"leading (batch) dimensions must match, got {found}")


@full_precision
def pixel_transform(
    ref_intrinsics: torch.Tensor,
    ref_extrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
) -> torch.Tensor:
    """The 4x4 map from reference ``(u d, v d, d, 1)`` to source ``(u' z, v' z, z, 1)``.

    It is ``P_src @ P_ref^-1`` with ``P`` from :func:`projection_matrix`, the form the MVSNet family warps
    with. Differentiable in all four inputs.

    Args:
        ref_intrinsics: shape `(B, 3, 3)`.
        ref_extrinsics: shape `(B, 4, 4)`.
        src_intrinsics: shape `(B, 3, 3)`.
        src_extrinsics: shape `(B, 4, 4)`.

    Returns:
        shape `(B, 4, 4)`: ``src_pix_from_ref_pix``.
    """
    check_shapes(
        {
            "ref_intrinsics": (ref_intrinsics, "... 3 3"),
            "ref_extrinsics": (ref_extrinsics, "... 4 4"),
            "src_intrinsics": (src_intrinsics, "... 3 3"),
            "src_extrinsics": (src_extrinsics, "... 4 4"),
        }
    )
    _check_same_batch(
        {
            "ref_intrinsics": ref_intrinsics.shape[:-2],
            "ref_extrinsics": ref_extrinsics.shape[:-2],
            "src_intrinsics": src_intrinsics.shape[:-2],
            "src_extrinsics": src_extrinsics.shape[:-2],
        }
    )
    ref_proj = projection_matrix(ref_intrinsics, ref_extrinsics)
    src_proj = projection_matrix(src_intrinsics, src_extrinsics)
    return src_proj @ torch.linalg.inv(ref_proj)


@full_precision
def relative_transform(dst_from_world: torch.Tensor, src_from_world: torch.Tensor) -> torch.Tensor:
    """The rigid transform ``dst_from_src = dst_from_world @ src_from_world^-1``.

    Args:
        dst_from_world: shape `(..., 4, 4)`.
        src_from_world: shape `(..., 4, 4)`.

    Returns:
        shape `(..., 4, 4)`.
    """
    check_shapes({"dst_from_world": (dst_from_world, "... 4 4"), "src_from_world": (src_from_world, "... 4 4")})
    return dst_from_world @ torch.linalg.inv(src_from_world)


@full_precision
def camera_centers(extrinsics: torch.Tensor) -> torch.Tensor:
    """World positions of the camera centres, ``-R^T t``.

    Args:
        extrinsics: shape `(..., 4, 4)` or `(..., 3, 4)`: world-to-camera ``[R | t]``.

    Returns:
        shape `(..., 3)`.
    """
    if extrinsics.ndim < 2 or extrinsics.shape[-2] not in (3, 4) or extrinsics.shape[-1] != 4:
        raise ValueError(f"extrinsics: expected shape (..., 4, 4) or (..., 3, 4), got {tuple(extrinsics.shape)}")
    rotation = extrinsics[..., :3, :3]
    translation = extrinsics[..., :3, 3:]
    return -(rotation.transpose(-1, -2) @ translation)[..., 0]


@full_precision
def project(
    points: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into a camera.

    Args:
        points: shape `(B, N, 3)`: world points.
        intrinsics: shape `(B, 3, 3)`.
        extrinsics: shape `(B, 4, 4)`: world-to-camera.

    Returns:
        ``(pixels, depth)``: shapes `(B, N, 2)` (u, v) and `(B, N)` (camera z). Points at z = 0 give
        non-finite pixels and points behind the camera (z < 0) mirrored ones; callers mask them by depth.

    >>> uv, z = project(torch.tensor([[[0.0, 0.0, 2.0]]]), torch.eye(3)[None], torch.eye(4)[None])
    >>> uv.tolist(), z.tolist()
    ([[[0.0, 0.0]]], [[2.0]])
    """
    check_shapes(
        {"points": (points, "B N 3"), "intrinsics": (intrinsics, "B 3 3"), "extrinsics": (extrinsics, "B 4 4")}
    )
    cam_points = transform_points(extrinsics, points)
    depth = cam_points[..., 2]
    # The full K (kornia's project_points ignores the skew K[0, 1], which pixel_transform honours) and a plain
    # divide (kornia's skips it for |z| <= 1e-8, returning a finite but meaningless pixel).
    homogeneous = cam_points @ intrinsics.transpose(-1, -2)
    pixels = homogeneous[..., :2] / homogeneous[..., 2:]
    return pixels, depth


@full_precision
def unproject(
    pixels: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor
) -> torch.Tensor:
    """Lift pixels with z-depth to world points (the inverse of :func:`project`).

    Args:
        pixels: shape `(B, N, 2)`: (u, v).
        depth: shape `(B, N)`: camera z.
        intrinsics: shape `(B, 3, 3)`.
        extrinsics: shape `(B, 4, 4)`: world-to-camera.

    Returns:
        shape `(B, N, 3)`: world points.
    """
    check_shapes(
        {
            "pixels": (pixels, "B N 2"),
            "depth": (depth, "B N"),
            "intrinsics": (intrinsics, "B 3 3"),
            "extrinsics": (extrinsics, "B 4 4"),
        }
    )
    # K^-1 in full: kornia's unproject_points ignores the skew, so it would not invert project().
    rays = convert_points_to_homogeneous(pixels) @ torch.linalg.inv(intrinsics).transpose(-1, -2)
    return transform_points(torch.linalg.inv(extrinsics), rays * depth[..., None])


@full_precision
def depth_to_points(depth: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """World points of every pixel of a depth map.

    Not Kornia's ``depth_to_3d_v2``: it drops the skew ``K[0, 1]``, so it equals this only for skew-free
    intrinsics (``tests/geomvs/test_kornia_interop.py`` compares the two there).

    Args:
        depth: shape `(B, H, W)`: camera z per pixel.
        intrinsics: shape `(B, 3, 3)`.
        extrinsics: shape `(B, 4, 4)`: world-to-camera.

    Returns:
        shape `(B, H, W, 3)`.
    """
    dims = check_shapes({"depth": (depth, "B H W")})
    height, width = dims["H"], dims["W"]
    pixels = _pixel_grid(height, width, depth).reshape(1, -1, 2).expand(dims["B"], -1, -1)
    points = unproject(pixels, depth.reshape(dims["B"], -1), intrinsics, extrinsics)
    return points.reshape(dims["B"], height, width, 3)


def _pixel_grid(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """Integer pixel centres ``(H, W, 2)`` as (u, v), in ``like``'s dtype and device.

    The values of ``kornia.geometry.create_meshgrid(H, W, normalized_coordinates=False)[0]``, built here because
    Kornia's is slower: it returns a transposed view of a ``(W, H, 2)`` stack, which the flattening in
    :func:`depth_to_points` then copies (0.78 vs 0.16 ms at 512x640, 6.1 vs 1.2 ms at 1152x1600, float32,
    median of ``torch.utils.benchmark`` on a 2-core CPU; ``tests/geomvs/test_kornia_interop.py`` checks the
    values are identical).
    """
    v, u = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack((u, v), dim=-1)


@dataclass(frozen=True)
class MultiViewCameras:
    """Cameras of V views per batch element; view 0 is the reference.

    Attributes:
        intrinsics: shape `(B, V, 3, 3)`: pixel intrinsics.
        extrinsics: shape `(B, V, 4, 4)`: world-to-camera.
        height: image height the intrinsics refer to.
        width: image width the intrinsics refer to.
    """

    intrinsics: torch.Tensor
    extrinsics: torch.Tensor
    height: int
    width: int

    def __post_init__(self) -> None:
        check_shapes({"intrinsics": (self.intrinsics, "B V 3 3"), "extrinsics": (self.extrinsics, "B V 4 4")})
        check_finite("intrinsics", self.intrinsics)
        check_finite("extrinsics", self.extrinsics)
        if int(self.height) < 1 or int(self.width) < 1:
            raise ValueError(f"height, width: expected positive sizes, got {self.height}x{self.width}")

    @classmethod
    def from_proj_matrices(cls, proj_matrices: torch.Tensor, height: int, width: int) -> MultiViewCameras:
        """From the official TransMVSNet layout.

        Args:
            proj_matrices: shape `(B, V, 2, 4, 4)`: ``[:, :, 0]`` world-to-camera, ``[:, :, 1, :3, :3]`` K.
            height: image height of that K.
            width: image width of that K.
        """
        check_shapes({"proj_matrices": (proj_matrices, "B V 2 4 4")})
        return cls(proj_matrices[:, :, 1, :3, :3], proj_matrices[:, :, 0], height, width)

    @classmethod
    def from_sample(cls, sample: Mapping, stage: str = "stage3") -> MultiViewCameras:
        """The cameras of one stage of a batched sample in the official layout (:mod:`geomvs.data`'s loaders).

        The image size is the stage's scale of the images' (:data:`STAGE_SCALES`: 1/4, 1/2, 1), rounded as
        :meth:`scaled` rounds, which is the size of that stage's features.

        Args:
            sample: ``sample["imgs"]`` of shape `(B, V, 3, H, W)` and ``sample["proj_matrices"][stage]`` of shape
                `(B, V, 2, 4, 4)` (see :meth:`from_proj_matrices`); a loader's sample batched by a ``DataLoader``.
            stage: ``"stage1"``, ``"stage2"`` or ``"stage3"``.

        Returns:
            The cameras of that stage, K at ``round(H * scale) x round(W * scale)``.

        Raises:
            ValueError: for a bad stage name, a missing key, or shapes that do not match (an unbatched sample
                among them).
        """
        if stage not in STAGE_SCALES:
            raise ValueError(f"stage: expected one of {', '.join(map(repr, STAGE_SCALES))}, got {stage!r}")
        for key in ("imgs", "proj_matrices"):
            if key not in sample:
                raise ValueError(f"sample: expected the key {key!r} of the official layout, found {sorted(sample)}")
        if stage not in sample["proj_matrices"]:
            raise ValueError(
                f"sample['proj_matrices']: expected the key {stage!r}, found {sorted(sample['proj_matrices'])}"
            )
        proj_matrices = sample["proj_matrices"][stage]
        dims = check_shapes(
            {
                "sample['imgs']": (sample["imgs"], "B V 3 H W"),
                f"sample['proj_matrices'][{stage!r}]": (proj_matrices, "B V 2 4 4"),
            }
        )
        scale = STAGE_SCALES[stage]
        return cls.from_proj_matrices(proj_matrices, round(dims["H"] * scale), round(dims["W"] * scale))

    @classmethod
    def from_kornia(cls, cameras: Sequence[PinholeCamera]) -> MultiViewCameras:
        """From V Kornia cameras (batch B each, one image size), the reference first; differentiable.

        Args:
            cameras: V ``PinholeCamera`` with intrinsics `(B, 4, 4)` (``K`` in the top-left, identity
                elsewhere), extrinsics `(B, 4, 4)` (world-to-camera) and height, width `(B,)`.

        Returns:
            ``MultiViewCameras`` with intrinsics `(B, V, 3, 3)` and extrinsics `(B, V, 4, 4)`.

        Raises:
            ValueError: for no camera, batches or image sizes that differ, or a 4x4 intrinsics that is not
                ``K`` padded with the identity.
        """
        cameras = list(cameras)
        if not cameras or not all(isinstance(c, PinholeCamera) for c in cameras):
            raise ValueError(f"cameras: expected a non-empty sequence of PinholeCamera, got {cameras!r}")
        shapes = {(tuple(c.intrinsics.shape), tuple(c.extrinsics.shape)) for c in cameras}
        if len(shapes) != 1:
            raise ValueError(
                f"cameras: expected one batch for every view, got (intrinsics, extrinsics) shapes {sorted(shapes)}"
            )
        intrinsics = torch.stack([c.intrinsics for c in cameras], dim=1)
        extrinsics = torch.stack([c.extrinsics for c in cameras], dim=1)
        check_shapes({"cameras' intrinsics": (intrinsics, "B V 4 4"), "cameras' extrinsics": (extrinsics, "B V 4 4")})
        padding = intrinsics.detach().clone()
        padding[..., :3, :3] = torch.eye(3, dtype=padding.dtype, device=padding.device)
        if not torch.equal(padding, torch.eye(4, dtype=padding.dtype, device=padding.device).expand_as(padding)):
            raise ValueError("cameras: expected intrinsics (B, 4, 4) with K in the top-left and the identity elsewhere")
        sizes = torch.stack([torch.stack((c.height, c.width), dim=-1) for c in cameras]).reshape(-1, 2)
        if not bool((sizes == sizes[:1]).all()):
            raise ValueError(
                "cameras: expected one image size for every view and batch element, got (height, width) "
                f"{sizes.unique(dim=0).tolist()}"
            )
        height, width = (int(x) for x in sizes[0])
        return cls(intrinsics[..., :3, :3], extrinsics, height, width)

    def proj_matrices(self) -> torch.Tensor:
        """The official layout `(B, V, 2, 4, 4)`: extrinsics, then K in the top-left of zeros."""
        batch, views = self.intrinsics.shape[:2]
        out = self.extrinsics.new_zeros(batch, views, 2, 4, 4)
        out[:, :, 0] = self.extrinsics
        out[:, :, 1, :3, :3] = self.intrinsics
        return out

    @property
    def batch_size(self) -> int:
        """B."""
        return self.intrinsics.shape[0]

    @property
    def num_views(self) -> int:
        """V, the reference included."""
        return self.intrinsics.shape[1]

    def scaled(self, scale: float, *, convention: ResizeConvention = "corner") -> MultiViewCameras:
        """Cameras of the images resized by ``scale`` (sizes rounded to the nearest pixel).

        ``K`` is scaled by ``scale`` itself, not by the rounded size ratio, as the official code does (and as
        ``img[::k, ::k]`` or ``F.interpolate(scale_factor=...)`` need) when a size is not divisible. The
        official stage cameras are ``scaled(1/4)``, ``scaled(1/2)``, ``scaled(1)`` with ``"corner"``.
        """
        height, width = round(self.height * scale), round(self.width * scale)
        intrinsics = scale_intrinsics(self.intrinsics, scale, convention=convention)
        return MultiViewCameras(intrinsics, self.extrinsics, height, width)

    def resized(self, height: int, width: int, *, convention: ResizeConvention = "corner") -> MultiViewCameras:
        """Cameras of the images resized to ``height x width`` (per-axis scales ``new / old``)."""
        intrinsics = scale_intrinsics(
            self.intrinsics, width / self.width, height / self.height, convention=convention
        )
        return MultiViewCameras(intrinsics, self.extrinsics, height, width)

    def cropped(self, top: int, left: int, height: int, width: int) -> MultiViewCameras:
        """Cameras of the crop ``[top:top + height, left:left + width]``."""
        return MultiViewCameras(crop_intrinsics(self.intrinsics, top, left), self.extrinsics, height, width)

    def select(self, views: list[int]) -> MultiViewCameras:
        """The cameras of the given views, in that order (the first becomes the reference)."""
        return MultiViewCameras(self.intrinsics[:, views], self.extrinsics[:, views], self.height, self.width)

    def projection_matrices(self) -> torch.Tensor:
        """Shape `(B, V, 4, 4)`: world to ``(u z, v z, z, 1)`` per view."""
        return projection_matrix(self.intrinsics, self.extrinsics)

    def pixel_transforms(self) -> torch.Tensor:
        """Shape `(B, V, 4, 4)`: ``src_pix_from_ref_pix`` for every view (identity for view 0)."""
        views = self.num_views
        ref_k = self.intrinsics[:, :1].expand(-1, views, -1, -1)
        ref_e = self.extrinsics[:, :1].expand(-1, views, -1, -1)
        return pixel_transform(ref_k, ref_e, self.intrinsics, self.extrinsics)

    def src_from_ref(self) -> torch.Tensor:
        """Shape `(B, V, 4, 4)`: rigid transforms from the reference camera frame to each view's."""
        return relative_transform(self.extrinsics, self.extrinsics[:, :1].expand_as(self.extrinsics))

    def centers(self) -> torch.Tensor:
        """Shape `(B, V, 3)`: camera centres in world coordinates."""
        return camera_centers(self.extrinsics)

    def to_kornia(self) -> list[PinholeCamera]:
        """Kornia's cameras of every view, the inverse of :meth:`from_kornia`: V ``PinholeCamera``, batch B each."""
        return [self.pinhole(view) for view in range(self.num_views)]

    def pinhole(self, view: int) -> PinholeCamera:
        """Kornia's ``PinholeCamera`` (batch B) of one view: intrinsics `(B, 4, 4)`, extrinsics `(B, 4, 4)`."""
        batch = self.batch_size
        intrinsics = torch.eye(4, dtype=self.intrinsics.dtype, device=self.intrinsics.device).repeat(batch, 1, 1)
        intrinsics[:, :3, :3] = self.intrinsics[:, view]
        size = torch.full((batch,), 1, dtype=self.intrinsics.dtype, device=self.intrinsics.device)
        return PinholeCamera(intrinsics, self.extrinsics[:, view].clone(), size * self.height, size * self.width)

    def to(self, *args, **kwargs) -> MultiViewCameras:
        """Move/cast both tensors (same arguments as ``Tensor.to``)."""
        intrinsics, extrinsics = self.intrinsics.to(*args, **kwargs), self.extrinsics.to(*args, **kwargs)
        return MultiViewCameras(intrinsics, extrinsics, self.height, self.width)


def homogeneous_pixels(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """Integer pixel centres as homogeneous ``(3, H * W)`` rows (u, v, 1), row-major, for warping.

    The values of Kornia's ``create_meshgrid(H, W, normalized_coordinates=False)`` made homogeneous
    (``convert_points_to_homogeneous``) and transposed, built here because that route is 5-10x slower: 1.94 vs
    0.18 ms at 512x640 and 10.9 vs 2.2 ms at 1152x1600 (float32, median of ``torch.utils.benchmark`` on a 2-core
    CPU; ``tests/geomvs/test_kornia_interop.py`` checks the values are identical).
    """
    v, u = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    # Stacked as rows: interleaving on the last dimension and transposing is several times slower.
    return torch.stack((u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)))
