"""Plane-sweep warping with per-pixel hypotheses: geomvs.warp_features against the official homo_warping.

Compared in the same run, on the same inputs:

* ``geomvs``: :func:`geomvs.warp_features` (which also returns the validity mask).
* ``official``: the reference that counts, TransMVSNet's (and CasMVSNet's) ``homo_warping`` written below
  as the official code has it: ``proj = src_proj @ inv(ref_proj)``, the pixel rays ``(u, v, 1)`` rotated
  once, repeated over the hypotheses and scaled by each depth, translated, divided by z, normalised with
  ``(W - 1) / 2``, ``(H - 1) / 2``, stacked, and one ``grid_sample`` over ``D x H`` rows.
* ``mvsnet_style``: an extra row, the straightforward formulation written below: the full homogeneous grid
  ``(u d, v d, d, 1)`` is materialised (meshgrid, repeat over depth), multiplied by the 4x4 pixel transform,
  points behind the camera are pushed out with boolean-mask writes, then divide, normalise, stack and
  ``grid_sample``.
* ``kornia_depthwarper``: ``kornia.geometry.depth.DepthWarper``, one call per hypothesis (it takes one depth
  map per call); its "src" frame is our reference, its "dst" image is our source.
* ``geomvs_grid`` and ``official_grid_sample``: the two halves, to say where the time goes:
  :func:`geomvs.sampling_grid` alone (grid and mask), and the official ``grid_sample`` call alone on a grid
  computed beforehand (the gather: bilinear reads of the source features, written as the output).
* ``floor``: the memory-bandwidth floor: bytes the warp must write (its output) and read (features and
  depths) divided by the copy bandwidth measured in this run (``dst.copy_(src)`` between preallocated
  buffers the size of the output, counting read + write bytes). A second floor uses ``src.clone()``, which
  also pays for a fresh output allocation (page faults), as the warp does.

Run ``python benchmarks/bench_warping.py`` (``--quick`` for a smoke run on small sizes). Prints a table and
writes a JSON record to ``benchmarks/results/bench_warping.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import kornia
import torch
import torch.nn.functional as F
from _common import machine_record, measure_interleaved
from kornia.geometry.depth import DepthWarper

import geomvs

FULL_CONFIGS = [
    {"B": 1, "C": 8, "D": 8, "H": 512, "W": 640},
    {"B": 1, "C": 32, "D": 48, "H": 128, "W": 160},
]
QUICK_CONFIGS = [
    {"B": 1, "C": 8, "D": 4, "H": 64, "W": 80},
    {"B": 1, "C": 16, "D": 8, "H": 32, "W": 40},
]


def rig(batch: int, height: int, width: int, dtype: torch.dtype = torch.float32) -> geomvs.MultiViewCameras:
    """A DTU-like two-view rig: both cameras look at a point 640 mm away, 10 degrees apart around the y axis."""
    focal = 1.8 * width
    intrinsics = torch.tensor(
        [[focal, 0.0, (width - 1) / 2 + 3.0], [0.0, focal, (height - 1) / 2 - 2.0], [0.0, 0.0, 1.0]], dtype=dtype
    )
    angle, distance = math.radians(10.0), 640.0
    rot = torch.tensor(
        [[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0], [-math.sin(angle), 0.0, math.cos(angle)]],
        dtype=dtype,
    )
    target = torch.tensor([0.0, 0.0, distance], dtype=dtype)
    centre = target - rot @ torch.tensor([0.0, 0.0, distance], dtype=dtype)
    src_from_world = torch.eye(4, dtype=dtype)
    src_from_world[:3, :3] = rot.T
    src_from_world[:3, 3] = -rot.T @ centre
    extrinsics = torch.stack((torch.eye(4, dtype=dtype), src_from_world))
    return geomvs.MultiViewCameras(
        intrinsics.expand(batch, 2, 3, 3).clone(), extrinsics.expand(batch, 2, 4, 4).clone(), height, width
    )


def per_pixel_hypotheses(batch: int, num_depths: int, height: int, width: int) -> torch.Tensor:
    """Cascade-style hypotheses `(B, D, H, W)` around a smooth surface at 550-750 mm."""
    rows = torch.linspace(-1.0, 1.0, height)[:, None]
    cols = torch.linspace(-1.0, 1.0, width)[None, :]
    surface = 640.0 + 80.0 * torch.sin(2.0 * cols) * torch.cos(1.5 * rows) + 30.0 * rows
    return geomvs.cascade_hypotheses(surface.expand(batch, height, width), num_depths, 2.65)


def official_homo_warping(
    src_fea: torch.Tensor, src_proj: torch.Tensor, ref_proj: torch.Tensor, depth_values: torch.Tensor
) -> torch.Tensor:
    """TransMVSNet's ``homo_warping`` (CasMVSNet's), as the official code has it. Returns `(B, C, D, H, W)`.

    ``src_proj`` and ``ref_proj`` are `(B, 4, 4)` ``K [R | t]`` matrices, ``depth_values`` `(B, D, H, W)`.
    """
    batch, channels = src_fea.shape[0], src_fea.shape[1]
    num_depth = depth_values.shape[1]
    height, width = src_fea.shape[2], src_fea.shape[3]
    with torch.no_grad():
        proj = torch.matmul(src_proj, torch.inverse(ref_proj))
        rot = proj[:, :3, :3]  # [B,3,3]
        trans = proj[:, :3, 3:4]  # [B,3,1]
        y, x = torch.meshgrid(
            [
                torch.arange(0, height, dtype=torch.float32, device=src_fea.device),
                torch.arange(0, width, dtype=torch.float32, device=src_fea.device),
            ],
            indexing="ij",
        )
        y, x = y.contiguous(), x.contiguous()
        y, x = y.view(height * width), x.view(height * width)
        xyz = torch.stack((x, y, torch.ones_like(x)))  # [3, H*W]
        xyz = torch.unsqueeze(xyz, 0).repeat(batch, 1, 1)  # [B, 3, H*W]
        rot_xyz = torch.matmul(rot, xyz)  # [B, 3, H*W]
        rot_depth_xyz = rot_xyz.unsqueeze(2).repeat(1, 1, num_depth, 1) * depth_values.view(
            batch, 1, num_depth, -1
        )  # [B, 3, Ndepth, H*W]
        proj_xyz = rot_depth_xyz + trans.view(batch, 3, 1, 1)  # [B, 3, Ndepth, H*W]
        proj_xy = proj_xyz[:, :2, :, :] / proj_xyz[:, 2:3, :, :]  # [B, 2, Ndepth, H*W]
        proj_x_normalized = proj_xy[:, 0, :, :] / ((width - 1) / 2) - 1
        proj_y_normalized = proj_xy[:, 1, :, :] / ((height - 1) / 2) - 1
        proj_xy = torch.stack((proj_x_normalized, proj_y_normalized), dim=3)  # [B, Ndepth, H*W, 2]
        grid = proj_xy
    warped_src_fea = F.grid_sample(
        src_fea,
        grid.view(batch, num_depth * height, width, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )
    return warped_src_fea.view(batch, channels, num_depth, height, width)


def mvsnet_style_warp(
    src_features: torch.Tensor, depths: torch.Tensor, src_pix_from_ref_pix: torch.Tensor
) -> torch.Tensor:
    """The straightforward formulation, with every intermediate materialised. Returns `(B, C, D, H, W)`."""
    batch, channels, src_height, src_width = src_features.shape
    num_depths, height, width = depths.shape[1:]
    rows, cols = torch.meshgrid(
        torch.arange(height, dtype=depths.dtype), torch.arange(width, dtype=depths.dtype), indexing="ij"
    )
    pixels = torch.stack((cols.reshape(-1), rows.reshape(-1), torch.ones(height * width, dtype=depths.dtype)))
    pixels = pixels[None, :, None, :].repeat(batch, 1, num_depths, 1)  # (B, 3, D, HW)
    flat_depths = depths.reshape(batch, 1, num_depths, height * width)
    homogeneous = torch.cat((pixels * flat_depths, torch.ones_like(flat_depths)), dim=1)  # (B, 4, D, HW)
    points = torch.matmul(src_pix_from_ref_pix, homogeneous.reshape(batch, 4, -1)).reshape(batch, 4, num_depths, -1)
    behind = points[:, 2] < 1e-6
    # Behind the camera: park the point far outside the source image, so zero padding reads 0.
    points_x, points_y, points_z = points[:, 0], points[:, 1], points[:, 2]
    points_x[behind] = -3.0 * src_width
    points_y[behind] = -3.0 * src_height
    points_z[behind] = 1.0
    pixel_x = points_x / points_z
    pixel_y = points_y / points_z
    grid_x = pixel_x / ((src_width - 1) / 2) - 1
    grid_y = pixel_y / ((src_height - 1) / 2) - 1
    grid = torch.stack((grid_x, grid_y), dim=3).reshape(batch, num_depths * height, width, 2)
    sampled = F.grid_sample(src_features, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return sampled.view(batch, channels, num_depths, height, width)


def kornia_warp(
    src_features: torch.Tensor, depths: torch.Tensor, cameras: geomvs.MultiViewCameras
) -> torch.Tensor:
    """DepthWarper, one call per hypothesis. Returns `(B, C, D, H, W)`."""
    height, width = depths.shape[2:]
    warper = DepthWarper(cameras.pinhole(1), height, width, mode="bilinear", padding_mode="zeros")
    warper.compute_projection_matrix(cameras.pinhole(0))
    return torch.stack([warper(depths[:, d : d + 1], src_features) for d in range(depths.shape[1])], dim=2)


def run_config(config: dict, repeats: int, threads: int) -> dict:
    batch, channels, num_depths, height, width = (config[k] for k in ("B", "C", "D", "H", "W"))
    torch.manual_seed(0)
    cameras = rig(batch, height, width)
    transform = cameras.pixel_transforms()[:, 1]
    ref_proj, src_proj = cameras.projection_matrices().unbind(1)
    src_features = torch.rand(batch, channels, height, width)
    depths = per_pixel_hypotheses(batch, num_depths, height, width)
    grid, _ = geomvs.sampling_grid(depths, transform, height, width)
    grid = grid.contiguous()
    out_bytes = batch * channels * num_depths * height * width * src_features.element_size()
    in_bytes = src_features.numel() * src_features.element_size() + depths.numel() * depths.element_size()
    # The copy that sets the floor moves a buffer as large as the warp's output.
    copy_src = torch.rand(out_bytes // 4)
    copy_dst = torch.empty_like(copy_src)

    with torch.no_grad():
        ours = geomvs.warp_features(src_features, depths, transform)
        official = official_homo_warping(src_features, src_proj, ref_proj, depths)
        reference = mvsnet_style_warp(src_features, depths, transform)
        theirs = kornia_warp(src_features, depths, cameras)
        variants = measure_interleaved(
            {
                "geomvs": lambda: geomvs.warp_features(src_features, depths, transform),
                "official": lambda: official_homo_warping(src_features, src_proj, ref_proj, depths),
                "geomvs_grid": lambda: geomvs.sampling_grid(depths, transform, height, width),
                "official_grid_sample": lambda: F.grid_sample(
                    src_features, grid, mode="bilinear", padding_mode="zeros", align_corners=True
                ),
                "mvsnet_style": lambda: mvsnet_style_warp(src_features, depths, transform),
                "kornia_depthwarper": lambda: kornia_warp(src_features, depths, cameras),
                "copy_": lambda: copy_dst.copy_(copy_src),
                "clone": lambda: copy_src.clone(),
            },
            repeats,
        )
    copy_stats, clone_stats = variants.pop("copy_"), variants.pop("clone")
    moved = 2 * copy_src.numel() * copy_src.element_size()
    bandwidth = {
        "what": "read + write bytes per second of copying a buffer the size of the warp output",
        "buffer_bytes": copy_src.numel() * copy_src.element_size(),
        "copy_bytes_per_s": moved / copy_stats["median_s"],
        "clone_bytes_per_s": moved / clone_stats["median_s"],
    }
    floor_s = (out_bytes + in_bytes) / bandwidth["copy_bytes_per_s"]
    floor_clone_s = (out_bytes + in_bytes) / bandwidth["clone_bytes_per_s"]
    ours_s = variants["geomvs"]["median_s"]
    return {
        "config": config,
        "valid_fraction": float(ours.valid.float().mean()),
        "max_abs_diff": {
            "official": float((ours.features - official).abs().max()),
            "mvsnet_style": float((ours.features - reference).abs().max()),
            "kornia_depthwarper": float((ours.features - theirs).abs().max()),
        },
        "variants": variants,
        "bytes": {"written": out_bytes, "read": in_bytes},
        "bandwidth": bandwidth,
        "floor_s": floor_s,
        "floor_clone_s": floor_clone_s,
        "ratios": {
            "official_over_geomvs": variants["official"]["median_s"] / ours_s,
            "official_grid_sample_over_floor": variants["official_grid_sample"]["median_s"] / floor_s,
            "geomvs_grid_share": variants["geomvs_grid"]["median_s"] / ours_s,
            "mvsnet_style_over_geomvs": variants["mvsnet_style"]["median_s"] / ours_s,
            "kornia_over_geomvs": variants["kornia_depthwarper"]["median_s"] / ours_s,
            "geomvs_over_floor": ours_s / floor_s,
            "geomvs_over_floor_clone": ours_s / floor_clone_s,
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and few repeats (smoke run)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=None, help="timed runs per variant (>= 7)")
    parser.add_argument("--output", type=Path, default=Path(__file__).parent / "results" / "bench_warping.json")
    args = parser.parse_args()
    repeats = args.repeats or (7 if args.quick else 11)
    if repeats < 7:
        parser.error("--repeats: at least 7 runs")
    torch.set_num_threads(args.threads)
    configs = QUICK_CONFIGS if args.quick else FULL_CONFIGS

    load_before = os.getloadavg()[0]
    results = [run_config(config, repeats, args.threads) for config in configs]
    record = {
        "benchmark": "warping",
        "quick": args.quick,
        "machine": machine_record(load_before),
        "kornia": kornia.__version__,
        "threads": args.threads,
        "env": {name: os.environ.get(name) for name in ("OMP_NUM_THREADS", "THP_MEM_ALLOC_ENABLE")},
        "timing": (
            f"{repeats} runs per variant after one warm-up call, the variants round-robin; wall-clock median "
            "(IQR) by time.perf_counter, process CPU time by time.process_time"
        ),
        "dtype": "float32",
        "grad": "torch.no_grad()",
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "results": results,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(record, indent=2) + "\n")

    print(f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    header = (
        f"{'B C D HxW':>18} | {'variant':>18} | {'median ms':>10} | {'IQR ms':>8} | {'/ geomvs':>8} | "
        f"{'CPU ms':>8} | max|diff|"
    )
    print(header)
    print("-" * len(header))
    for result in results:
        cfg = result["config"]
        name = f"{cfg['B']} {cfg['C']} {cfg['D']} {cfg['H']}x{cfg['W']}"
        ours = result["variants"]["geomvs"]["median_s"]
        for variant, stats in result["variants"].items():
            diff = result["max_abs_diff"].get(variant, 0.0)
            print(
                f"{name:>18} | {variant:>18} | {stats['median_s'] * 1e3:10.2f} | {stats['iqr_s'] * 1e3:8.2f} | "
                f"{stats['median_s'] / ours:8.2f} | {stats['cpu_median_s'] * 1e3:8.2f} | {diff:.2e}"
            )
        for label, key in (("floor (copy_)", "floor_s"), ("floor (clone)", "floor_clone_s")):
            print(f"{name:>18} | {label:>18} | {result[key] * 1e3:10.2f} | {'':>8} | {result[key] / ours:8.2f} |")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
