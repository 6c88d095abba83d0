"""Shared fixtures: dtypes, a tiny multi-view rig with known cameras, and torchrun with gloo processes."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from geomvs.cameras import MultiViewCameras


@pytest.fixture(params=[torch.float32, torch.float64], ids=["float32", "float64"])
def dtype(request) -> torch.dtype:
    return request.param


def rotation_y(angle: float, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The 3x3 rotation by ``angle`` radians about the y axis."""
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=dtype)


def cam_from_world(rotation: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """World-to-camera 4x4 of a camera at ``centre`` whose axes are the columns of ``rotation`` (world frame)."""
    extrinsics = torch.eye(4, dtype=rotation.dtype)
    extrinsics[:3, :3] = rotation.T
    extrinsics[:3, 3] = -rotation.T @ centre
    return extrinsics


def make_rig(
    batch: int = 1,
    views: int = 3,
    height: int = 12,
    width: int = 16,
    *,
    dtype: torch.dtype = torch.float64,
    skew: float = 0.0,
) -> MultiViewCameras:
    """A tiny rig looking at a scene ~4 units in front of the reference camera (the world frame).

    View 0 is the identity; view 1 sits 0.5 to the right (pure sideways baseline); view 2 is rotated by 8
    degrees about y and moved left and forward; further views continue the arc. Each view has its own
    intrinsics and each batch element a slightly different baseline, so a mixed-up view or batch index shows.
    """
    intrinsics, extrinsics = [], []
    for b in range(batch):
        per_view_k, per_view_e = [], []
        for v in range(views):
            focal = 1.2 * width + 0.7 * v
            cx, cy = (width - 1) / 2 + 0.3 * v, (height - 1) / 2 - 0.2 * v
            per_view_k.append(
                torch.tensor([[focal, skew, cx], [0.0, focal * 1.05, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
            )
            spread = 1.0 + 0.1 * b
            if v == 0:
                per_view_e.append(torch.eye(4, dtype=torch.float64))
            elif v == 1:
                centre = torch.tensor([0.5 * spread, 0.0, 0.0], dtype=torch.float64)
                per_view_e.append(cam_from_world(torch.eye(3, dtype=torch.float64), centre))
            else:
                angle = math.radians(8.0 * (v - 1)) * (-1) ** v
                centre = torch.tensor([-0.4 * spread * (v - 1), 0.05 * v, 0.1], dtype=torch.float64)
                per_view_e.append(cam_from_world(rotation_y(angle), centre))
        intrinsics.append(torch.stack(per_view_k))
        extrinsics.append(torch.stack(per_view_e))
    return MultiViewCameras(
        torch.stack(intrinsics).to(dtype), torch.stack(extrinsics).to(dtype), height, width
    )


@pytest.fixture
def rig():
    """Factory: ``rig(batch=1, views=3, height=12, width=16, dtype=float64, skew=0.0)`` -> MultiViewCameras."""
    return make_rig


@pytest.fixture
def rng():
    """A seeded generator, so every test draws the same data whatever runs before it."""
    return torch.Generator().manual_seed(0)


_AUTOCASTS = [
    pytest.param(("cpu", torch.bfloat16), id="cpu-bf16"),
    pytest.param(
        ("cuda", torch.float16), id="cuda-fp16",
        marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
    ),
    pytest.param(
        ("cuda", torch.bfloat16), id="cuda-bf16",
        marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
    ),
]


@pytest.fixture(params=_AUTOCASTS)
def autocast(request) -> tuple[str, torch.dtype]:
    """``(device, dtype)`` of a mixed-precision setting: bfloat16 on the CPU, float16 / bfloat16 on CUDA."""
    return request.param


@pytest.fixture
def dtu_cameras():
    """Factory ``dtu_cameras(views=3, height=512, width=640, device="cpu")``: float32 cameras.

    They have DTU's magnitudes (about 600 mm away, focal 2.25 x width), at a size whose pixel coordinates
    bfloat16 cannot hold (above 256 its spacing is 2 px and more).
    """
    from geomvs.synthetic import ring_cameras

    def make(views: int = 3, height: int = 512, width: int = 640, *, device: str = "cpu") -> MultiViewCameras:
        rig = ring_cameras(views, height=height, width=width, seed=0)
        return MultiViewCameras(rig.intrinsics[None].float(), rig.extrinsics[None].float(), height, width).to(device)

    return make


# The official saving rule of the confidence, written here: -----------------------------------------------


def _cv2_linear_resize(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """``cv2.resize(image, (width, height))`` (INTER_LINEAR) by its rule, pixel by pixel.

    Source coordinate ``(d + 0.5) * src / dst - 0.5``; below 0 it is clamped to the first pixel, at or beyond
    the last pixel it is the last pixel (weight 0 on the neighbour); horizontal, then vertical interpolation.
    """
    src_h, src_w = image.shape

    def taps(dst: int, size: int, count: int):
        out = []
        for d in range(count):
            f = (d + 0.5) * size / count - 0.5
            s = math.floor(f)
            f -= s
            if s < 0:
                s, f = 0, 0.0
            if s >= size - 1:
                s, f = size - 1, 0.0
            out.append((s, min(s + 1, size - 1), f))
        return out

    rows, cols = taps(0, src_h, height), taps(0, src_w, width)
    result = np.zeros((height, width), np.float64)
    for y, (y0, y1, fy) in enumerate(rows):
        for x, (x0, x1, fx) in enumerate(cols):
            top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
            bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
            result[y, x] = top * (1 - fy) + bottom * fy
    return result


def _official_confidence(conf1: np.ndarray, conf2: np.ndarray, conf3: np.ndarray) -> np.ndarray:
    """The official test.py saving rule: ``conf3 * cv2.resize(conf1, (W, H)) * cv2.resize(conf2, (W, H))``."""
    height, width = conf3.shape
    return conf3 * _cv2_linear_resize(conf1, height, width) * _cv2_linear_resize(conf2, height, width)


@pytest.fixture
def cv2_linear_resize():
    """``cv2_linear_resize(image (h, w), height, width)``: ``cv2.resize``'s INTER_LINEAR rule, pixel by pixel."""
    return _cv2_linear_resize


@pytest.fixture
def official_confidence():
    """``official_confidence(conf1, conf2, conf3)``: the confidence the official ``test.py`` saves (numpy maps)."""
    return _official_confidence


REPO = Path(__file__).resolve().parents[1]


def _torchrun(*args: str, processes: int = 2, check: bool = True) -> subprocess.CompletedProcess:
    """``torchrun --standalone --nproc_per_node {processes} {args}`` on this checkout: CPU processes, one thread each.

    Args:
        args: what torchrun runs, e.g. ``"-m", "geomvs", "train", ...`` or a script and its arguments.
        processes: the processes (gloo on the CPU unless the command picks a GPU).
        check: fail the test, with the end of both outputs, unless every process ends with status 0.

    Returns:
        The finished run (text stdout and stderr, every process's together).
    """
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(processes),
               *args]
    # the checkout first: a script's own folder, not the working directory, starts its sys.path
    path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path}
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    if check:
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


@pytest.fixture
def torchrun():
    """:func:`_torchrun`: run a command under torchrun, as several processes of one machine."""
    return _torchrun
