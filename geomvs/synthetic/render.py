"""Ray-cast rendering of synthetic scenes: images, exact z-depth, masks and normals.

Each pixel ``(u, v)`` is rendered with the single ray through its centre, ``K^-1 [u, v, 1]``
(camera frame, ``z = 1``), so the ray parameter of the nearest hit *is* the z-depth: depth is
exact at the pixel centre, never anti-aliased. Images use the same ray; texture aliasing is
avoided instead by trilinear mip-mapping with an isotropic footprint of ``depth / f``
millimetres per pixel (surface tilt is ignored, so grazing views may still alias a little;
shading itself is evaluated at the centre ray). Shading is Lambertian without
shadows, so a surface point has the same colour in every view.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from geomvs.checks import check_finite, check_shapes

from .scene import Scene

__all__ = ["Rendering", "pixel_rays", "render", "depth_range"]


class Rendering(NamedTuple):
    """Rendered views.

    Attributes:
        images: shape `(V, 3, H, W)`: RGB in ``[0, 1]`` (background colour where nothing is hit).
        depths: shape `(V, H, W)`: z-depth in the camera frame (mm), 0 where nothing is hit.
        mask: shape `(V, H, W)` bool: where a surface is hit.
        normals: shape `(V, 3, H, W)` or ``None``: unit normals in the camera frame, facing the
            camera, 0 where nothing is hit.
    """

    images: torch.Tensor
    depths: torch.Tensor
    mask: torch.Tensor
    normals: torch.Tensor | None


def _check_cameras(intrinsics: torch.Tensor, extrinsics: torch.Tensor, height: int, width: int) -> None:
    check_shapes({"intrinsics": (intrinsics, "V 3 3"), "extrinsics": (extrinsics, "V 4 4")})
    check_finite("intrinsics", intrinsics)
    check_finite("extrinsics", extrinsics)
    if int(height) < 1 or int(width) < 1:
        raise ValueError(f"height, width: expected positive sizes, got {height}x{width}")
    k = intrinsics.detach().double().cpu()
    if not (bool((k[:, 1, 0] == 0).all()) and bool((k[:, 2] == k.new_tensor([0.0, 0.0, 1.0])).all())):
        raise ValueError("intrinsics: expected upper-triangular matrices with last row [0, 0, 1]")
    if bool((k[:, 0, 0] <= 0).any()) or bool((k[:, 1, 1] <= 0).any()):
        raise ValueError("intrinsics: expected positive focal lengths")
    e = extrinsics.detach().double().cpu()
    rot = e[:, :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand_as(rot)
    rigid = bool((e[:, 3] == e.new_tensor([0.0, 0.0, 0.0, 1.0])).all()) and torch.allclose(rot @ rot.mT, eye, atol=1e-6)
    if not rigid:
        raise ValueError("extrinsics: expected rigid transforms [[R, t], [0, 0, 0, 1]] with R a rotation")


def pixel_rays(
    intrinsics: torch.Tensor, extrinsics: torch.Tensor, height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """World-frame rays through every pixel centre, scaled so their camera-frame z is 1.

    Args:
        intrinsics: shape `(V, 3, 3)`: pixel intrinsics.
        extrinsics: shape `(V, 4, 4)`: world-to-camera transforms.
        height: image height H.
        width: image width W.

    Returns:
        Camera centres `(V, 3)` and directions `(V, 3, H, W)`, float64 numpy: pixel ``(u, v)``
        sees ``centre + t * directions[:, :, v, u]`` at z-depth ``t``.
    """
    _check_cameras(intrinsics, extrinsics, height, width)
    k = intrinsics.detach().double().cpu().numpy()
    e = extrinsics.detach().double().cpu().numpy()
    rot, trans = e[:, :3, :3], e[:, :3, 3]
    v = np.arange(height, dtype=np.float64)[None, :, None]
    u = np.arange(width, dtype=np.float64)[None, None, :]
    fx, fy, cx, cy, skew = (k[:, i, j, None, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2), (0, 1)))
    # Closed-form inverse of an upper-triangular K keeps the z component exactly 1.
    y_cam = np.broadcast_to((v - cy) / fy, (len(k), height, width))
    x_cam = (u - cx - skew * y_cam) / fx
    r = rot[:, :, :, None, None]
    directions = np.stack([r[:, 0, i] * x_cam + r[:, 1, i] * y_cam + r[:, 2, i] for i in range(3)], axis=1)
    centres = -np.einsum("vji,vj->vi", rot, trans)
    return centres, directions


def _window(primitive, k: np.ndarray, e: np.ndarray, height: int, width: int) -> tuple[int, int, int, int] | None:
    """Pixel rectangle ``(v0, v1, u0, u1)`` that contains the primitive's image, or None if empty.

    The cube around the bounding sphere projects to a convex region containing the image of
    everything inside it, as long as the cube lies in front of the camera.
    """
    centre, radius = primitive.bounding_sphere
    centre_cam = e[:3, :3] @ centre + e[:3, 3]
    if centre_cam[2] + radius * np.sqrt(3.0) <= 0.0:
        return None
    corners = centre + radius * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    cam = corners @ e[:3, :3].T + e[:3, 3]
    if cam[:, 2].min() <= 1e-9 * max(radius, 1.0):
        return 0, height, 0, width
    pix = cam @ k.T
    u = pix[:, 0] / pix[:, 2]
    v = pix[:, 1] / pix[:, 2]
    u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, width)
    v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, height)
    return (v0, v1, u0, u1) if u0 < u1 and v0 < v1 else None


def _cast_view(scene: Scene, centre: np.ndarray, directions: np.ndarray, k: np.ndarray, e: np.ndarray):
    """Nearest hit per pixel of one view: ``t``, object index (-1: none) and face, each `(H, W)`."""
    height, width = directions.shape[1:]
    best_t = np.full((height, width), np.inf)
    best_obj = np.full((height, width), -1, dtype=np.int64)
    best_face = np.zeros((height, width), dtype=np.int64)
    for index, primitive in enumerate(scene.objects):
        window = _window(primitive, k, e, height, width)
        if window is None:
            continue
        v0, v1, u0, u1 = window
        rays = directions[:, v0:v1, u0:u1].reshape(3, -1)
        t, face = primitive.intersect(centre, rays)
        t = t.reshape(v1 - v0, u1 - u0)
        closer = t < best_t[v0:v1, u0:u1]
        best_t[v0:v1, u0:u1][closer] = t[closer]
        best_obj[v0:v1, u0:u1][closer] = index
        best_face[v0:v1, u0:u1][closer] = face.reshape(t.shape)[closer]
    return best_t, best_obj, best_face


def _shade_view(scene: Scene, lighting, centre, directions, t, obj, face, focal: float, mipmap: bool):
    """Colour `(3, N)` and world normals `(3, N)` facing the camera for the flattened pixels of one view."""
    rays = directions.reshape(3, -1)
    t, obj, face = t.reshape(-1), obj.reshape(-1), face.reshape(-1)
    colour = np.repeat(scene.background[:, None], len(t), axis=1)
    normal = np.zeros((3, len(t)))
    for index, primitive in enumerate(scene.objects):
        sel = np.flatnonzero(obj == index)
        if len(sel) == 0:
            continue
        ray = rays[:, sel]
        points = centre[:, None] + t[sel] * ray
        n = primitive.normals(points, face[sel])
        # Surfaces are two-sided: shade the side the camera sees.
        n = np.where((n[0] * ray[0] + n[1] * ray[1] + n[2] * ray[2]) > 0, -n, n)
        tex = primitive.texture
        level = None
        if mipmap:
            level = np.log2(np.maximum(t[sel] / focal * primitive.uv_per_mm * tex.size, 1e-12))
        albedo = np.zeros((len(sel), 3))
        for uv, weight in primitive.texture_coords(points, n, face[sel]):
            sample = tex.sample(uv, level)
            albedo += sample if weight is None else weight[:, None] * sample
        colour[:, sel] = np.clip((albedo * primitive.albedo).T * lighting.shade(n), 0.0, 1.0)
        normal[:, sel] = n
    return colour, normal


def render(
    scene: Scene,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    height: int,
    width: int,
    *,
    light: int = 0,
    return_normals: bool = True,
    mipmap: bool = True,
    dtype: torch.dtype = torch.float32,
) -> Rendering:
    """Render every view of a scene by casting one ray per pixel centre.

    Each primitive is only tested against the pixels inside the projection of its bounding
    sphere's cube, so small objects cost little.

    Args:
        scene: the scene.
        intrinsics: shape `(V, 3, 3)`: pixel intrinsics (upper-triangular, last row ``[0, 0, 1]``).
        extrinsics: shape `(V, 4, 4)`: world-to-camera rigid transforms.
        height: image height H.
        width: image width W.
        light: index into ``scene.lights``.
        return_normals: also return camera-frame normals.
        mipmap: filter textures by pixel footprint (off: plain bilinear at the finest level).
        dtype: floating dtype of images, depths and normals (float64 keeps depths exact).

    Returns:
        The :class:`Rendering`, on the CPU.

    Raises:
        ValueError: for malformed cameras, sizes or an unknown light index.

    >>> from geomvs.synthetic import Plane, Scene, ring_cameras
    >>> rig = ring_cameras(2, height=8, width=10)
    >>> out = render(Scene([Plane((0, 0, 0), (1, 0, 0), (0, 1, 0), (500, 500))]), *rig)
    >>> out.images.shape, out.depths.shape
    (torch.Size([2, 3, 8, 10]), torch.Size([2, 8, 10]))
    """
    if not 0 <= int(light) < len(scene.lights):
        raise ValueError(f"light: expected an index in [0, {len(scene.lights)}), got {light}")
    centres, directions = pixel_rays(intrinsics, extrinsics, height, width)
    k = intrinsics.detach().double().cpu().numpy()
    e = extrinsics.detach().double().cpu().numpy()
    num_views = len(k)
    images = np.empty((num_views, 3, height, width))
    depths = np.zeros((num_views, height, width))
    normals = np.zeros((num_views, 3, height, width)) if return_normals else None
    lighting = scene.lights[int(light)]
    for view in range(num_views):
        t, obj, face = _cast_view(scene, centres[view], directions[view], k[view], e[view])
        focal = float(np.sqrt(k[view, 0, 0] * k[view, 1, 1]))
        colour, normal = _shade_view(scene, lighting, centres[view], directions[view], t, obj, face, focal, mipmap)
        images[view] = colour.reshape(3, height, width)
        depths[view] = np.where(obj >= 0, t, 0.0)
        if normals is not None:
            rot = e[view, :3, :3]
            for i in range(3):
                normals[view, i] = (rot[i, 0] * normal[0] + rot[i, 1] * normal[1] + rot[i, 2] * normal[2]).reshape(
                    height, width
                )
    mask = depths > 0
    return Rendering(
        torch.from_numpy(images).to(dtype),
        torch.from_numpy(depths).to(dtype),
        torch.from_numpy(mask),
        torch.from_numpy(normals).to(dtype) if normals is not None else None,
    )


def depth_range(
    scene: Scene,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    height: int,
    width: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest and farthest z-depth seen by each view (over the pixel-centre rays).

    Args:
        scene: the scene.
        intrinsics: shape `(V, 3, 3)`: pixel intrinsics.
        extrinsics: shape `(V, 4, 4)`: world-to-camera transforms.
        height: image height H.
        width: image width W.

    Returns:
        ``depth_min`` and ``depth_max``, each of shape `(V,)` float64 (0 for a view that sees nothing).
    """
    centres, directions = pixel_rays(intrinsics, extrinsics, height, width)
    k = intrinsics.detach().double().cpu().numpy()
    e = extrinsics.detach().double().cpu().numpy()
    lo = torch.zeros(len(k), dtype=torch.float64)
    hi = torch.zeros(len(k), dtype=torch.float64)
    for view in range(len(k)):
        t = _cast_view(scene, centres[view], directions[view], k[view], e[view])[0]
        seen = t[np.isfinite(t)]
        if len(seen):
            lo[view], hi[view] = float(seen.min()), float(seen.max())
    return lo, hi
