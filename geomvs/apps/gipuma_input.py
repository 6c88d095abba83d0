"""A predicted scan written as the input of the official ``fusibile`` binary, for those who run it themselves.

The layout ``gipuma.py`` (MVSNet / CasMVSNet / TransMVSNet) builds::

    {dir}/images/{view:08d}.jpg              the reference images
    {dir}/cams/{view:08d}.jpg.P              P = K [R | t], 3x4, a row per line
    {dir}/2333__{view:08d}/disp.dmb          the depth, zero where the confidence is below prob_threshold
    {dir}/2333__{view:08d}/normals.dmb       constant fake normals (1, 1, 1) / sqrt(3), zero where the depth is
    {dir}/fusibile.sh                        the official command line

``geomvs fuse --method gipuma`` computes the same fusion without the binary (:mod:`geomvs.fusibile`).
"""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np
import torch

from geomvs.fusibile import FUSIBILE_DEFAULTS, gipuma_depth
from geomvs.io import read_cam_txt, read_pair_txt, read_pfm
from geomvs.io.atomic import atomic_write_bytes
from geomvs.io.dmb import write_dmb

__all__ = ["GIPUMA_PREFIX", "write_gipuma_input"]

GIPUMA_PREFIX = "2333__"
"""The prefix ``gipuma.py`` gives each view's depth folder (fusibile reads the part after the second ``_``)."""


def write_gipuma_input(
    scan_dir: str | Path,
    out_dir: str | Path,
    *,
    prob_threshold: float = FUSIBILE_DEFAULTS["prob_threshold"],
    disp_threshold: float = FUSIBILE_DEFAULTS["disp_threshold"],
    num_consistent: int = FUSIBILE_DEFAULTS["num_consistent"],
) -> Path:
    """Write the views of a ``predict`` scan folder in fusibile's input layout (see the module docstring).

    Args:
        scan_dir: ``{out}/{scan}`` as ``predict`` writes it.
        out_dir: the folder to write (created).
        prob_threshold: depths of lower confidence are zeroed, as ``gipuma.py``'s probability filter does.
        disp_threshold: written into ``fusibile.sh``.
        num_consistent: written into ``fusibile.sh``.

    Returns:
        ``out_dir``.
    """
    scan, out = Path(scan_dir), Path(out_dir)
    for sub in ("images", "cams"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for view in sorted(entry.ref_view for entry in read_pair_txt(scan / "pair.txt")):
        name = f"{view:08d}"
        atomic_write_bytes(out / "images" / f"{name}.jpg", (scan / "images" / f"{name}.jpg").read_bytes())
        camera = read_cam_txt(scan / "cams" / f"{name}_cam.txt", depth_range=False)
        projection = camera.intrinsic @ camera.extrinsic[:3, :4]
        text = "".join(" ".join(str(value) for value in row) + " \n" for row in projection) + "\n"
        atomic_write_bytes(out / "cams" / f"{name}.jpg.P", text.encode())
        depth = torch.from_numpy(np.ascontiguousarray(read_pfm(scan / "depth_est" / f"{name}.pfm"), np.float32))
        confidence = torch.from_numpy(np.ascontiguousarray(read_pfm(scan / "confidence" / f"{name}.pfm")))
        depth = gipuma_depth(depth, confidence, prob_threshold).numpy()
        folder = out / f"{GIPUMA_PREFIX}{name}"
        folder.mkdir(exist_ok=True)
        write_dmb(folder / "disp.dmb", depth)
        normals = np.full(depth.shape + (3,), 1 / 1.732050808, np.float32) * (depth > 0)[..., None]
        write_dmb(folder / "normals.dmb", normals)
    command = ["fusibile", "-input_folder", f"{out}/", "-p_folder", f"{out / 'cams'}/", "-images_folder",
               f"{out / 'images'}/", "--depth_min=0.001", "--depth_max=100000", "--normal_thresh=360",
               f"--disp_thresh={disp_threshold}", f"--num_consistent={num_consistent}"]
    atomic_write_bytes(out / "fusibile.sh", ("#!/bin/sh\n" + shlex.join(command) + "\n").encode())
    return out
