"""The view-aggregated correlation volume: fused geomvs.correlation_volume vs view-by-view materialised.

For V views (one reference, V - 1 sources), both variants compute the pairwise correlation of every source
with the reference at D per-pixel hypotheses and average it over the sources with per-pixel view weights
(``"max"``: each view's best correlation over depth, clamped at 0):

* ``fused``: :func:`geomvs.correlation_volume` with ``depth_chunk``: per view it warps a chunk of
  hypotheses at a time and keeps only their correlation.
* ``materialised``: as the official TransMVSNet code does: the reference volume is repeated over depth, and
  for each source one full warped volume ``(B, C, D, H, W)`` (:func:`geomvs.warp_features`) is built,
  multiplied by it, averaged over channels and accumulated, then freed.

Both run under ``torch.no_grad()`` (inference). Time: in this process, round-robin. Peak memory: each
variant runs once in a fresh subprocess and reports two numbers (see ``"memory_method"`` in the JSON).

Run ``python benchmarks/bench_cost_volume.py`` (``--quick`` for a smoke run). Prints a table and writes
``benchmarks/results/bench_cost_volume.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import torch
from _common import machine_record, measure_interleaved
from torch.profiler import ProfilerActivity, profile

import geomvs

VIEWS = 5
# Chunks of 10.5 MB and 21 MB of warped features: below glibc's largest mmap threshold (32 MB), so each chunk
# reuses heap pages instead of faulting in fresh ones; a 42 MB chunk (C=32, D=16 at 128x160) ran 2x slower.
FULL_CONFIGS = [
    {"B": 1, "C": 8, "D": 8, "H": 512, "W": 640, "depth_chunk": 1},
    {"B": 1, "C": 32, "D": 48, "H": 128, "W": 160, "depth_chunk": 8},
]
QUICK_CONFIGS = [
    {"B": 1, "C": 8, "D": 8, "H": 64, "W": 80, "depth_chunk": 2},
    {"B": 1, "C": 16, "D": 12, "H": 32, "W": 40, "depth_chunk": 4},
]
MEMORY_METHOD = (
    "Each variant runs once in a fresh Python process after its inputs are built. "
    "'allocator_peak_bytes': the highest running sum of the CPU allocations and frees that "
    "torch.profiler(profile_memory=True) records during the call (what torch's allocator held above the "
    "inputs; deterministic). 'rss_peak_delta_bytes': the kernel's peak resident set size during the call "
    "(VmHWM of /proc/self/status, reset through /proc/self/clear_refs just before it; ru_maxrss is not used "
    "because it survives exec and starts at the parent's peak) minus the RSS just before it, i.e. what the "
    "operating system saw, allocator slack included; measured on the first full-size call (after a warm-up on "
    "tiny inputs), before the profiled one."
)


def rig(batch: int, views: int, height: int, width: int) -> geomvs.MultiViewCameras:
    """DTU-like cameras on an arc around a point 640 mm in front of the reference, 5 degrees apart."""
    focal = 1.8 * width
    intrinsics = torch.tensor(
        [[focal, 0.0, (width - 1) / 2 + 3.0], [0.0, focal, (height - 1) / 2 - 2.0], [0.0, 0.0, 1.0]]
    )
    distance = 640.0
    target = torch.tensor([0.0, 0.0, distance])
    extrinsics = []
    for view in range(views):
        angle = math.radians(5.0 * ((view + 1) // 2) * (-1) ** view)
        rot = torch.tensor(
            [[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0], [-math.sin(angle), 0.0, math.cos(angle)]]
        )
        centre = target - rot @ torch.tensor([0.0, 0.0, distance])
        cam_from_world = torch.eye(4)
        cam_from_world[:3, :3] = rot.T
        cam_from_world[:3, 3] = -rot.T @ centre
        extrinsics.append(cam_from_world)
    return geomvs.MultiViewCameras(
        intrinsics.expand(batch, views, 3, 3).clone(),
        torch.stack(extrinsics).expand(batch, views, 4, 4).clone(),
        height,
        width,
    )


def make_inputs(config: dict) -> dict:
    batch, channels, num_depths, height, width = (config[k] for k in ("B", "C", "D", "H", "W"))
    torch.manual_seed(0)
    cameras = rig(batch, VIEWS, height, width)
    rows = torch.linspace(-1.0, 1.0, height)[:, None]
    cols = torch.linspace(-1.0, 1.0, width)[None, :]
    surface = 640.0 + 80.0 * torch.sin(2.0 * cols) * torch.cos(1.5 * rows) + 30.0 * rows
    return {
        "ref": torch.rand(batch, channels, height, width),
        "src": torch.rand(batch, VIEWS - 1, channels, height, width),
        "hypotheses": geomvs.cascade_hypotheses(surface.expand(batch, height, width), num_depths, 2.65),
        "transforms": cameras.pixel_transforms()[:, 1:],
        "depth_chunk": config["depth_chunk"],
    }


def fused(inputs: dict) -> torch.Tensor:
    return geomvs.correlation_volume(
        inputs["ref"],
        inputs["src"],
        inputs["hypotheses"],
        inputs["transforms"],
        view_weights="max",
        depth_chunk=inputs["depth_chunk"],
    ).volume


def materialised(inputs: dict, eps: float = 1e-5) -> torch.Tensor:
    ref, src, hypotheses, transforms = inputs["ref"], inputs["src"], inputs["hypotheses"], inputs["transforms"]
    ref_volume = ref[:, :, None].repeat(1, 1, hypotheses.shape[1], 1, 1)
    weighted_sum, weight_sum = 0, eps
    for view in range(src.shape[1]):
        warped = geomvs.warp_features(src[:, view], hypotheses, transforms[:, view]).features
        similarity = (warped * ref_volume).mean(1)
        del warped
        weight = similarity.amax(dim=1).clamp_min(0)
        weighted_sum = weighted_sum + similarity * weight[:, None]
        weight_sum = weight_sum + weight[:, None]
    return weighted_sum / weight_sum


VARIANTS = {"fused": fused, "materialised": materialised}


def _rss_bytes() -> int:
    """Resident set size now."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _reset_peak_rss() -> None:
    """Reset the kernel's peak-RSS mark (VmHWM) to the current RSS (Linux >= 4.0).

    Needed because ru_maxrss survives exec: a fresh subprocess starts with its parent's peak.
    """
    with open("/proc/self/clear_refs", "w") as clear_refs:
        clear_refs.write("5")


def _peak_rss_bytes() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def allocator_peak(fn) -> int:
    """Highest running total of the CPU allocations torch's profiler records while ``fn`` runs."""
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = sorted(
        (event.start_ns(), event.nbytes())
        for event in prof.profiler.kineto_results.events()
        if event.name() == "[memory]"
    )
    running = peak = 0
    for _, nbytes in events:
        running += nbytes
        peak = max(peak, running)
    return peak


def child(variant: str, config: dict, threads: int) -> None:
    """Run one variant once in this fresh process and print its memory figures as JSON."""
    torch.set_num_threads(threads)
    inputs = make_inputs(config)
    fn = VARIANTS[variant]
    with torch.no_grad():
        # A first call on tiny inputs pays the one-off costs (thread pool, lazy initialisation) outside the peak.
        fn(make_inputs({**config, "H": 16, "W": 20}))
        _reset_peak_rss()
        before = _rss_bytes()
        fn(inputs)
        rss_peak = _peak_rss_bytes()
        peak = allocator_peak(lambda: fn(inputs))
    print(
        json.dumps(
            {
                "allocator_peak_bytes": peak,
                "rss_peak_delta_bytes": max(0, rss_peak - before),
                "rss_before_bytes": before,
            }
        )
    )


def memory_in_subprocess(variant: str, config: dict, threads: int) -> dict:
    command = [sys.executable, os.path.abspath(__file__), "--child", variant, "--child-config", json.dumps(config)]
    command += ["--threads", str(threads)]
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def run_config(config: dict, repeats: int, threads: int) -> dict:
    inputs = make_inputs(config)
    with torch.no_grad():
        ours, theirs = fused(inputs), materialised(inputs)
        timings = measure_interleaved(
            {name: (lambda fn=fn: fn(inputs)) for name, fn in VARIANTS.items()}, repeats
        )
    memory = {name: memory_in_subprocess(name, config, threads) for name in VARIANTS}
    return {
        "config": {**config, "V": VIEWS, "view_weights": "max"},
        "max_abs_diff": float((ours - theirs).abs().max()),
        "max_abs_value": float(theirs.abs().max()),
        "time": timings,
        "memory": memory,
        "ratios": {
            "speedup_fused": timings["materialised"]["median_s"] / timings["fused"]["median_s"],
            "allocator_peak_fused_over_materialised": memory["fused"]["allocator_peak_bytes"]
            / memory["materialised"]["allocator_peak_bytes"],
            "rss_peak_fused_over_materialised": memory["fused"]["rss_peak_delta_bytes"]
            / max(memory["materialised"]["rss_peak_delta_bytes"], 1),
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and few repeats (smoke run)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=None, help="timed runs per variant (>= 7)")
    parser.add_argument("--output", type=Path, default=Path(__file__).parent / "results" / "bench_cost_volume.json")
    parser.add_argument("--child", choices=sorted(VARIANTS), help=argparse.SUPPRESS)
    parser.add_argument("--child-config", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child, json.loads(args.child_config), args.threads)
        return
    repeats = args.repeats or (7 if args.quick else 9)
    if repeats < 7:
        parser.error("--repeats: at least 7 runs")
    torch.set_num_threads(args.threads)
    configs = QUICK_CONFIGS if args.quick else FULL_CONFIGS

    load_before = os.getloadavg()[0]
    results = [run_config(config, repeats, args.threads) for config in configs]
    record = {
        "benchmark": "cost_volume",
        "quick": args.quick,
        "machine": machine_record(load_before),
        "threads": args.threads,
        "env": {name: os.environ.get(name) for name in ("OMP_NUM_THREADS", "THP_MEM_ALLOC_ENABLE")},
        "timing": (
            f"{repeats} runs per variant after one warm-up call, the variants round-robin; wall-clock median "
            "(IQR) by time.perf_counter, process CPU time by time.process_time"
        ),
        "memory_method": MEMORY_METHOD,
        "dtype": "float32",
        "grad": "torch.no_grad()",
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "results": results,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(record, indent=2) + "\n")

    print(f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    header = (
        f"{'V C D HxW chunk':>22} | {'variant':>12} | {'median ms':>10} | {'IQR ms':>8} | {'CPU ms':>8} | "
        f"{'alloc peak MB':>13} | {'RSS peak MB':>11}"
    )
    print(header)
    print("-" * len(header))
    for result in results:
        cfg = result["config"]
        name = f"{cfg['V']} {cfg['C']} {cfg['D']} {cfg['H']}x{cfg['W']} {cfg['depth_chunk']}"
        for variant in VARIANTS:
            stats, mem = result["time"][variant], result["memory"][variant]
            print(
                f"{name:>22} | {variant:>12} | {stats['median_s'] * 1e3:10.2f} | {stats['iqr_s'] * 1e3:8.2f} | "
                f"{stats['cpu_median_s'] * 1e3:8.2f} | {mem['allocator_peak_bytes'] / 2**20:13.1f} | "
                f"{mem['rss_peak_delta_bytes'] / 2**20:11.1f}"
            )
        ratios = result["ratios"]
        print(
            f"{name:>22} | fused: {ratios['speedup_fused']:.2f}x faster, allocator peak "
            f"{ratios['allocator_peak_fused_over_materialised']:.2f}, RSS peak "
            f"{ratios['rss_peak_fused_over_materialised']:.2f} of materialised; max|diff| {result['max_abs_diff']:.2e}"
        )
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
