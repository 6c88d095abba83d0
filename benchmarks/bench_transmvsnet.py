"""Full TransMVSNet forward: time per module, median over repeats, and the resident memory it adds.

Each configuration runs in a fresh subprocess, so the peak resident set size (``ru_maxrss``) minus the
resident size just before the first forward is the memory the forward adds, as a user's process sees
it. Per-module times come from forward hooks (device-synchronised) on the feature net, the FMT, the
view-weight net and each stage's CostRegNet; "cost volume" is the rest of each stage (warping,
correlation, aggregation).

    python benchmarks/bench_transmvsnet.py                 # CPU, 2 threads, V=5, 256x320 and 512x640
    python benchmarks/bench_transmvsnet.py --device cuda --dtype bf16 fp16 fp32   # on a GPU
    python benchmarks/bench_transmvsnet.py --depth-chunk 0 4 --sizes 512x640  # predict's --depth-chunk
    python benchmarks/bench_transmvsnet.py --dtype fp32 bf16 --sizes 256x320   # bf16 autocast beside float32

Under autocast the geometry, the cost volumes, their 3D regularisation and the probabilities stay in float32
(geomvs.precision); the feature net, the transformer's projections and the view-weight net take the
reduced type.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results"


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _inputs(views: int, height: int, width: int, device: str):
    from geomvs import MultiViewCameras
    from geomvs.synthetic import random_scene, render, ring_cameras

    rig = ring_cameras(views, height=height, width=width, seed=0)
    images = render(random_scene(0), *rig, return_normals=False).images[None].to(device)
    cameras = MultiViewCameras(rig.intrinsics[None].float(), rig.extrinsics[None].float(), height, width).to(device)
    return images, cameras


def _timed_hooks(model, sync):
    totals: dict[str, float] = defaultdict(float)
    starts: dict[str, float] = {}
    named = {"feature net (FPN + ARF)": model.feature, "FMT + pathway": model.FMT_with_pathway}
    if hasattr(model.DepthNet, "pixel_wise_net"):
        named["view-weight net"] = model.DepthNet.pixel_wise_net
    for i, reg in enumerate(model.cost_regularization):
        named[f"CostRegNet stage {i + 1}"] = reg
    named["stage (total)"] = model.DepthNet

    for name, module in named.items():
        def pre(_m, _i, name=name):
            sync()
            starts[name] = time.perf_counter()

        def post(_m, _i, _o, name=name):
            sync()
            totals[name] += time.perf_counter() - starts[name]

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)
    return totals


def run_one(args) -> dict:
    """One configuration, in this process."""
    from geomvs_models import TransMVSNet, TransMVSNetConfig

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    device = args.device
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    model = TransMVSNet(TransMVSNetConfig(depth_chunk=args.chunk or None)).eval().to(device)
    images, cameras = _inputs(args.views, args.height, args.width, device)
    depth_min = torch.tensor([460.0], device=device)
    depth_max = torch.tensor([1170.0], device=device)
    dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[args.dtype]
    totals = _timed_hooks(model, sync)

    def forward():
        with torch.inference_mode(), torch.autocast(device.split(":")[0], dtype=dtype, enabled=dtype is not None):
            return model.estimate(images, cameras, depth_min, depth_max)

    rss_before = _rss_mb()
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    times = []
    for index in range(args.warmup + args.repeats):
        totals.clear()
        sync()
        start = time.perf_counter()
        out = forward()
        sync()
        if index >= args.warmup:
            times.append(time.perf_counter() - start)
            last = dict(totals)
    peak_added = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss_before
    stages = last.pop("stage (total)")
    regs = sum(v for k, v in last.items() if k.startswith("CostRegNet"))
    last["cost volumes (warp + correlate + aggregate)"] = stages - regs - last.get("view-weight net", 0.0)
    return {
        "views": args.views,
        "height": args.height,
        "width": args.width,
        "device": device,
        "dtype": args.dtype,
        "depth_chunk": args.chunk or None,
        "threads": args.threads,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "repeats": len(times),
        "modules_s_last_run": last,
        "cpu_rss_added_mb": peak_added,
        "cuda_peak_mb": torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda") else None,
        "depth_finite": bool(torch.isfinite(out.depth).all()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", nargs="+", default=["fp32"], choices=["fp32", "bf16", "fp16"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--sizes", nargs="+", default=["256x320", "512x640"])
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--depth-chunk", type=int, nargs="+", default=[0],
                        help="TransMVSNetConfig.depth_chunk values to compare (0: all hypotheses at once)")
    parser.add_argument("--quick", action="store_true", help="one small size, one repeat (smoke test)")
    parser.add_argument("--child", nargs=4, metavar=("H", "W", "DTYPE", "CHUNK"), help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.child:
        args.height, args.width, args.dtype = int(args.child[0]), int(args.child[1]), args.child[2]
        args.chunk = int(args.child[3])
        print(json.dumps(run_one(args)))
        return
    if args.quick:
        args.sizes, args.repeats, args.warmup = ["128x160"], 1, 0

    records = []
    for size in args.sizes:
        height, width = map(int, size.split("x"))
        for dtype, chunk in [(dtype, chunk) for dtype in args.dtype for chunk in args.depth_chunk]:
            command = [sys.executable, __file__, "--child", str(height), str(width), dtype, str(chunk),
                       "--device", args.device, "--threads", str(args.threads), "--views", str(args.views),
                       "--warmup", str(args.warmup), "--repeats", str(args.repeats)]
            result = subprocess.run(command, check=True, capture_output=True, text=True)
            record = json.loads(result.stdout.strip().splitlines()[-1])
            records.append(record)
            chunked = f" depth_chunk {chunk}" if chunk else ""
            print(f"\nV={record['views']} {size} {args.device} {dtype}{chunked}: median {record['median_s']:.2f} s "
                  f"(min {record['min_s']:.2f}, max {record['max_s']:.2f}, n={record['repeats']}), "
                  f"RSS added {record['cpu_rss_added_mb']:.0f} MB"
                  + (f", CUDA peak {record['cuda_peak_mb']:.0f} MB" if record["cuda_peak_mb"] else ""))
            for name, seconds in record["modules_s_last_run"].items():
                print(f"    {name:<45s} {seconds:7.3f} s")
    RESULTS.mkdir(exist_ok=True)
    meta = {"machine": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "torch": torch.__version__, "threads": args.threads}
    name = "transmvsnet_forward" + ("" if args.device == "cpu" else f"_{args.device.split(':')[0]}")
    name += "" if args.depth_chunk == [0] else "_depth_chunk"
    name += "" if args.dtype == ["fp32"] else "_" + "_".join(args.dtype)
    name += ".json"
    (RESULTS / name).write_text(json.dumps({"meta": meta, "records": records}, indent=2))


if __name__ == "__main__":
    main()
