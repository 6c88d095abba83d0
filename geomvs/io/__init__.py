"""File formats of the MVSNet family (MVSNet, CasMVSNet, TransMVSNet), byte-compatible.

- PFM depth / confidence maps (:mod:`geomvs.io.pfm`): rows bottom-up on disk, top-down in memory;
  the sign of the header scale is the byte order.
- ``cam.txt`` cameras (:mod:`geomvs.io.cam`): world-to-camera 4x4 extrinsic, 3x3 intrinsic in
  pixels (OpenCV convention: x right, y down, z forward), and a depth line of 2 to 4 numbers.
- ``pair.txt`` view selection (:mod:`geomvs.io.pair`; MVSNet's score that produces it is an algorithm,
  :mod:`geomvs.view_selection`).
- PLY point clouds (:mod:`geomvs.io.ply`): binary little-endian in the official fusion's layout, written by
  numpy atomically; read back through trimesh (``pip install geomvs[io]``), imported only when a PLY is read.

Readers return numpy arrays (float32 images, float64 cameras) and NamedTuples; writers accept
numpy arrays or torch tensors and write atomically (temporary file in the same folder, then
``os.replace``). Malformed files raise ``ValueError`` naming the file, the line and what was
expected; missing files raise ``FileNotFoundError``.
"""

from geomvs.io.cam import MVSCamera, read_cam_txt, write_cam_txt
from geomvs.io.pair import ViewPair, read_pair_txt, write_pair_txt
from geomvs.io.pfm import PFMImage, read_pfm, read_pfm_with_scale, write_pfm
from geomvs.io.ply import read_ply_points, write_ply

__all__ = [
    "MVSCamera",
    "read_cam_txt",
    "write_cam_txt",
    "ViewPair",
    "read_pair_txt",
    "write_pair_txt",
    "PFMImage",
    "read_pfm",
    "read_pfm_with_scale",
    "write_pfm",
    "read_ply_points",
    "write_ply",
]
