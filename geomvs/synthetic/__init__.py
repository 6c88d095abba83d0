"""Procedural multi-view-stereo scenes with exact ground truth.

Scenes are made of analytic primitives (planes, spheres, oriented boxes) and trimesh meshes,
textured with scikit-image's bundled photographs or procedural noise, lit by directional
Lambertian lights, and ray cast from camera rigs. Conventions are OpenCV's and geomvs's:
world-to-camera extrinsics ``(V, 4, 4)`` (``x_cam = R x_world + t``), pixel intrinsics
``(V, 3, 3)``, x right, y down, z forward, pixel centres at integer coordinates, z-depth in
millimetres; the world is z-up. Everything is deterministic given the seeds.

>>> from geomvs.synthetic import random_scene, ring_cameras, render
>>> rig = ring_cameras(3, height=16, width=20)
>>> render(random_scene(0), *rig).depths.shape
torch.Size([3, 16, 20])
"""

from .cameras import CameraRig, intrinsics_matrix, look_at, ring_cameras
from .generate import random_scene
from .mesh import MeshObject
from .render import Rendering, depth_range, pixel_rays, render
from .scene import T_MIN, Box, Lighting, Plane, Primitive, Scene, Sphere
from .textures import (
    SAMPLE_IMAGES,
    Texture,
    checker_texture,
    constant_texture,
    image_texture,
    noise_texture,
    random_texture,
)

__all__ = [
    "CameraRig",
    "look_at",
    "intrinsics_matrix",
    "ring_cameras",
    "Rendering",
    "pixel_rays",
    "render",
    "depth_range",
    "T_MIN",
    "Primitive",
    "Plane",
    "Sphere",
    "Box",
    "MeshObject",
    "Lighting",
    "Scene",
    "random_scene",
    "SAMPLE_IMAGES",
    "Texture",
    "image_texture",
    "noise_texture",
    "checker_texture",
    "constant_texture",
    "random_texture",
]
