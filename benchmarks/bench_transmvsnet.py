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
    python benchmarks/bench_transmvsnet.py --official /path/to/TransMVSNet --official-python /path/to/venv/bin/python

With ``--official`` (the official MegviiRobot/TransMVSNet checkout, unchanged; ``--official-python``: an interpreter
with torchvision, which its deformable convolution needs) each size runs the official forward beside geomvs's, CPU,
float32, ``torch.no_grad()``, in fresh processes alternating geomvs, official, geomvs, ... (``--repeats`` rounds,
each process ``--warmup`` forwards then one timed): the same synthetic images and cameras and one random state
dict, saved once and loaded strictly by both; the official constructor options are geomvs's default (official DTU)
configuration, and the official call is ``test.py``'s, ``model(imgs, proj_matrices, depth_values)``. The official
code runs unpatched (its ``models`` package makes no CUDA call; ``test.py``'s moves to CUDA are not imported). The
record (``results/transmvsnet_forward_vs_official.json``) has both models' wall and CPU times and added memory,
their ratios, the depth maps' agreement (share of pixels bit-identical, largest difference), the load average
before and after, and the commands.

Under autocast the geometry, the cost volumes, their 3D regularisation and the probabilities stay in float32
(geomvs.precision); the feature net, the transformer's projections and the view-weight net take the
reduced type.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]
DEPTH_RANGE = (460.0, 1170.0)
"""The synthetic scene's depth search range (mm), both models'."""
MODELS = ("geomvs", "official")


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


def _measure(forward, totals, sync, warmup: int, repeats: int):
    """Wall times of ``repeats`` forwards after ``warmup``, the resident memory they add, the last one's modules.

    Returns ``(times, cpu_times, peak_added_mb, modules_s, output)``: the CPU time is the whole process's (all
    threads, ``time.process_time``), which other jobs competing for the cores inflate far less than the wall
    time; the added memory is the peak resident set size minus the resident size before the first forward;
    ``modules_s`` splits the last forward as :func:`_timed_hooks` names it, with the cost volumes as the
    stages' remainder.
    """
    rss_before = _rss_mb()
    times, cpu_times = [], []
    for index in range(warmup + repeats):
        totals.clear()
        sync()
        cpu_start, start = time.process_time(), time.perf_counter()
        out = forward()
        sync()
        if index >= warmup:
            times.append(time.perf_counter() - start)
            cpu_times.append(time.process_time() - cpu_start)
            last = dict(totals)
    peak_added = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss_before
    stages = last.pop("stage (total)")
    regs = sum(v for k, v in last.items() if k.startswith("CostRegNet"))
    last["cost volumes (warp + correlate + aggregate)"] = stages - regs - last.get("view-weight net", 0.0)
    return times, cpu_times, peak_added, last, out


def run_one(args) -> dict:
    """One configuration, in this process."""
    from geomvs_models import TransMVSNet, TransMVSNetConfig

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    device = args.device
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    model = TransMVSNet(TransMVSNetConfig(depth_chunk=args.chunk or None)).eval().to(device)
    images, cameras = _inputs(args.views, args.height, args.width, device)
    depth_min = torch.tensor([DEPTH_RANGE[0]], device=device)
    depth_max = torch.tensor([DEPTH_RANGE[1]], device=device)
    dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[args.dtype]
    totals = _timed_hooks(model, sync)

    def forward():
        with torch.inference_mode(), torch.autocast(device.split(":")[0], dtype=dtype, enabled=dtype is not None):
            return model.estimate(images, cameras, depth_min, depth_max)

    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    times, _, peak_added, last, out = _measure(forward, totals, sync, args.warmup, args.repeats)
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


def _write_shared_inputs(work: Path, args, height: int, width: int) -> None:
    """The inputs both models' processes load: images, cameras in both layouts, one random state dict.

    The official call gets what its DTU loader would give for these cameras: per-stage ``proj_matrices`` (the
    cameras scaled by 1/4, 1/2, 1 as :meth:`TransMVSNet.estimate` scales them) and 192 ``depth_values`` from
    ``depth_min`` to ``depth_max``, whose base interval ``(last - first) / 192`` is ``estimate``'s.
    """
    from geomvs.cameras import STAGE_SCALES
    from geomvs_models import TransMVSNet, TransMVSNetConfig

    images, cameras = _inputs(args.views, height, width, "cpu")
    config = TransMVSNetConfig()
    depth_values = torch.linspace(*DEPTH_RANGE, config.base_depths)[None]
    torch.save({
        "images": images, "intrinsics": cameras.intrinsics, "extrinsics": cameras.extrinsics,
        "height": height, "width": width,
        "depth_min": depth_values[:, 0], "depth_max": depth_values[:, -1], "depth_values": depth_values,
        "proj_matrices": {stage: cameras.scaled(scale).proj_matrices() for stage, scale in STAGE_SCALES.items()},
        # the official constructor's options for geomvs's default (official DTU) configuration
        "official_options": {
            "refine": False, "ndepths": list(config.num_depths), "depth_interals_ratio": list(config.interval_ratios),
            "share_cr": False, "grad_method": "detach" if config.detach_depth else "undetach", "arch_mode": "fpn",
            "cr_base_chs": list(config.cost_channels),
        },
    }, work / "inputs.pt")
    torch.manual_seed(0)
    torch.save(TransMVSNet(config).state_dict(), work / "state_dict.pt")


def run_pair_child(args) -> dict:
    """One model's forward on the shared inputs, in this process; saves its depth and confidence beside them.

    The official model is imported from ``--official`` and called as its ``test.py`` calls it, without the
    ``nn.DataParallel`` wrapper and the moves to CUDA, which live in ``test.py`` (not imported): its ``models``
    package itself makes no CUDA call, so it runs unpatched.
    """
    name, work, round_index = args.pair_child[0], Path(args.pair_child[1]), int(args.pair_child[2])
    torch.set_num_threads(args.threads)
    inputs = torch.load(work / "inputs.pt")
    if name == "official":
        sys.path.insert(0, str(Path(args.official).resolve()))
        import models as package
        from models import TransMVSNet

        with contextlib.redirect_stdout(sys.stderr):  # its constructor prints its options; stdout is the record
            model = TransMVSNet(**inputs["official_options"])

        def call():
            out = model(inputs["images"], inputs["proj_matrices"], inputs["depth_values"])
            return out["depth"], out["photometric_confidence"]
    else:
        import geomvs as package
        from geomvs import MultiViewCameras
        from geomvs_models import TransMVSNet

        model = TransMVSNet()
        cameras = MultiViewCameras(inputs["intrinsics"], inputs["extrinsics"], inputs["height"], inputs["width"])

        def call():
            out = model.estimate(inputs["images"], cameras, inputs["depth_min"], inputs["depth_max"])
            return out.depth, out.confidence
    model.load_state_dict(torch.load(work / "state_dict.pt"), strict=True)
    model.eval()
    totals = _timed_hooks(model, lambda: None)

    def forward():
        with torch.no_grad():
            return call()

    load = os.getloadavg()[0]
    times, cpu_times, peak_added, modules, (depth, confidence) = _measure(forward, totals, lambda: None, args.warmup, 1)
    torch.save({"depth": depth, "confidence": confidence}, work / f"{name}_{round_index}.pt")
    return {"model": name, "round": round_index, "wall_s": times[0], "cpu_s": cpu_times[0],
            "load_average_1min_at_start": load, "cpu_rss_added_mb": peak_added,
            "modules_s": modules, "threads": torch.get_num_threads(), "torch": torch.__version__,
            "python": sys.executable, "package": package.__file__}


def _run_child(command: list[str], env: dict) -> dict:
    result = subprocess.run(command, capture_output=True, text=True, env=env)
    if result.returncode:
        raise SystemExit(f"{shlex.join(command)} failed:\n{result.stderr[-4000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def _summary(runs: list[dict]) -> dict:
    """Median, min and max of one model's processes (one timed forward each)."""
    times = [run["wall_s"] for run in runs]
    memory = [run["cpu_rss_added_mb"] for run in runs]
    return {
        "median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "repeats": len(runs),
        "cpu_median_s": statistics.median(run["cpu_s"] for run in runs),
        "cpu_rss_added_mb": statistics.median(memory), "cpu_rss_added_mb_min_max": [min(memory), max(memory)],
        "modules_s_median": {key: statistics.median(run["modules_s"][key] for run in runs)
                             for key in runs[0]["modules_s"]},
        "runs": runs,
    }


def _agreement(work: Path, rounds: int) -> dict:
    """How far the official depth and confidence are from geomvs's, and whether each model repeats itself."""
    saved = {name: [torch.load(work / f"{name}_{index}.pt") for index in range(rounds)] for name in MODELS}
    ours, theirs = saved["geomvs"][0], saved["official"][0]
    difference = (ours["depth"] - theirs["depth"]).abs()
    return {
        "depth_bit_identical_share": (ours["depth"] == theirs["depth"]).double().mean().item(),
        "depth_max_abs_diff_mm": difference.max().item(),
        "depth_pixels_over_1mm": int((difference > 1).sum()),
        "pixels": ours["depth"].numel(),
        "confidence_max_abs_diff": (ours["confidence"] - theirs["confidence"]).abs().max().item(),
        "each_model_bit_identical_across_processes": {
            name: all(torch.equal(run["depth"], runs[0]["depth"]) for run in runs) for name, runs in saved.items()
        },
    }


def compare_with_official(args) -> None:
    """Per size, geomvs's and the official forward in alternating fresh processes; the record beside today's."""
    load_before = os.getloadavg()
    python = {"geomvs": sys.executable, "official": args.official_python or sys.executable}
    # both children import this checkout's geomvs, whatever the interpreter's installed copy
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    records, children = [], []
    for size in args.sizes:
        height, width = map(int, size.split("x"))
        with tempfile.TemporaryDirectory(prefix="bench_transmvsnet_") as work:
            _write_shared_inputs(Path(work), args, height, width)
            runs: dict[str, list[dict]] = {name: [] for name in MODELS}
            for round_index in range(args.repeats):
                for name in MODELS:
                    command = [python[name], __file__, "--pair-child", name, work, str(round_index), "--official",
                               args.official, "--threads", str(args.threads), "--warmup", str(args.warmup)]
                    children.append(shlex.join(command))
                    runs[name].append(_run_child(command, env))
                    run = runs[name][-1]
                    print(f"V={args.views} {size} {name} round {round_index + 1}: {run['wall_s']:.2f} s "
                          f"(CPU {run['cpu_s']:.2f} s, load {run['load_average_1min_at_start']:.2f}), "
                          f"RSS added {run['cpu_rss_added_mb']:.0f} MB", flush=True)
            agreement = _agreement(Path(work), args.repeats)
        summary = {name: _summary(model_runs) for name, model_runs in runs.items()}
        ours, theirs = summary["geomvs"], summary["official"]
        record = {
            "views": args.views, "height": height, "width": width, "device": "cpu", "dtype": "fp32",
            "threads": args.threads, "warmup": args.warmup, **summary,
            "official_time_over_geomvs": theirs["median_s"] / ours["median_s"],
            "official_cpu_time_over_geomvs": theirs["cpu_median_s"] / ours["cpu_median_s"],
            "geomvs_memory_over_official": ours["cpu_rss_added_mb"] / theirs["cpu_rss_added_mb"],
            "agreement": agreement,
        }
        records.append(record)
        print(f"V={args.views} {size}: official / geomvs time {record['official_time_over_geomvs']:.2f}x "
              f"(CPU time {record['official_cpu_time_over_geomvs']:.2f}x), "
              f"geomvs / official memory {record['geomvs_memory_over_official']:.2f}; depth bit-identical on "
              f"{100 * agreement['depth_bit_identical_share']:.2f} % of pixels "
              f"(max |diff| {agreement['depth_max_abs_diff_mm']:.3g} mm)")
    meta = dict(_meta(args), official_code=str(Path(args.official).resolve()), official_python=python["official"])
    record = {"meta": meta, "load_average_before": load_before, "load_average_after": os.getloadavg(),
              "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "commands": {"benchmark": shlex.join([sys.executable, *sys.argv]), "children": children},
              "records": records}
    RESULTS.mkdir(exist_ok=True)
    name = "transmvsnet_forward_vs_official" + ("_quick" if args.quick else "") + ".json"
    (RESULTS / name).write_text(json.dumps(record, indent=2))


def _meta(args) -> dict:
    return {"machine": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "torch": torch.__version__, "threads": args.threads}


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
    parser.add_argument("--official", metavar="PATH",
                        help="the official TransMVSNet checkout (its models/ package): measure it beside geomvs")
    parser.add_argument("--official-python", metavar="EXE",
                        help="the interpreter that can import the official code (torchvision; default: this one)")
    parser.add_argument("--child", nargs=4, metavar=("H", "W", "DTYPE", "CHUNK"), help=argparse.SUPPRESS)
    parser.add_argument("--pair-child", nargs=3, metavar=("MODEL", "DIR", "ROUND"), help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.child:
        args.height, args.width, args.dtype = int(args.child[0]), int(args.child[1]), args.child[2]
        args.chunk = int(args.child[3])
        print(json.dumps(run_one(args)))
        return
    if args.pair_child:
        print(json.dumps(run_pair_child(args)))
        return
    if args.quick:
        args.sizes, args.repeats, args.warmup = ["128x160"], 1, 0
    if args.official:
        if args.device != "cpu" or args.dtype != ["fp32"] or args.depth_chunk != [0]:
            parser.error("--official compares the CPU float32 forward: leave --device, --dtype, --depth-chunk out")
        compare_with_official(args)
        return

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
    meta = _meta(args)
    name = "transmvsnet_forward" + ("" if args.device == "cpu" else f"_{args.device.split(':')[0]}")
    name += "" if args.depth_chunk == [0] else "_depth_chunk"
    name += "" if args.dtype == ["fp32"] else "_" + "_".join(args.dtype)
    name += ".json"
    (RESULTS / name).write_text(json.dumps({"meta": meta, "records": records}, indent=2))


if __name__ == "__main__":
    main()
