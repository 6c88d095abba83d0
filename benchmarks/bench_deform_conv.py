"""Micro-benchmark of the modulated deformable convolution (geomvs_models.deform_conv).

One DCN with C = O = 32 and a 3x3 kernel on 128x160, 256x320 and 512x640 inputs (the three FeatureNet
stages of a 512x640 image), against:

- ``conv2d``: ``F.conv2d`` of the same size (oneDNN direct convolution), the floor of any DCN;
- ``im2col``: ``F.unfold`` + one GEMM, the same convolution done the way a columns-based DCN has to;
- ``grid_sample``: the naive-but-vectorised DCN, one ``F.grid_sample`` over all taps per chunk, times
  the mask, then the GEMM (written here, as the alternative to beat);
- ``ours, 1 chunk``: ``modulated_deform_conv2d`` with every output row in one chunk (no memory bound);
- ``ours, channels last`` / ``conv2d, channels last``: both on channels-last tensors, as TransMVSNet's feature
  net runs without a graph (the offsets and masks sliced out of one channels-last offset-conv output, as
  ``DeformConv2d`` hands them over).

It also times (median of 5 runs) the 45 DCN calls of a V = 5, 512x640 TransMVSNet forward (3 per stage
per view, the last of each stage with 32 / 16 / 8 output channels), to compare with the official
torchvision CPU kernel, which takes about 33 s for them on the 2-core development machine (quoted, not
measured here: torchvision is no dependency). Forward + backward is timed for ``ours`` and ``conv2d``.

Times are medians over ``torch.utils.benchmark`` blocks after warm-up, retaken (up to ``--max-tries`` times, 8 by
default, after waiting for the machine to go idle) while other processes used more than 10% of the CPUs meanwhile;
the record keeps that foreign share, so a run on a busy shared machine says so; the peak memory
is the peak RSS of a fresh subprocess during one call above its RSS before it. Writes
``benchmarks/results/deform_conv.json``::

    python benchmarks/bench_deform_conv.py            # about 2 minutes on 2 idle cores
    python benchmarks/bench_deform_conv.py --quick    # smaller sizes, no subprocess memory runs
    python benchmarks/bench_deform_conv.py --max-tries 1   # a machine that never goes idle: no waiting
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils import benchmark

from geomvs_models.deform_conv import modulated_deform_conv2d

SIZES = [(128, 160), (256, 320), (512, 640)]
CHANNELS = 32
TAPS = 9
OFFICIAL_45_CALLS_S = 33.0  # torchvision deform_conv2d, CPU, 2 threads, as measured for the brief
RESULTS = Path(__file__).resolve().parent / "results" / "deform_conv.json"
METHODS = ["ours", "ours, 1 chunk", "grid_sample", "im2col", "conv2d", "ours, channels last", "conv2d, channels last"]
CHANNELS_LAST = ", channels last"


def grid_sample_deform_conv2d(input, offset, mask, weight, bias, chunk_rows):
    """DCNv2 (3x3, stride 1, pad 1) with one grid_sample over all taps per chunk of output rows."""
    batch, channels, height, width = input.shape
    out_ch = weight.shape[0]
    out_h, out_w = offset.shape[-2:]
    kernel = weight.reshape(out_ch, channels * TAPS)
    tap = torch.arange(3, dtype=input.dtype)
    tap_y, tap_x = tap.repeat_interleave(3) - 1, tap.repeat(3) - 1
    base_x = torch.arange(out_w, dtype=input.dtype) + tap_x[:, None, None]  # (K, 1, Wo)
    out = input.new_empty(batch, out_ch, out_h * out_w)
    for start in range(0, out_h, chunk_rows):
        rows = slice(start, min(out_h, start + chunk_rows))
        count = rows.stop - rows.start
        off = offset[:, :, rows].reshape(batch, TAPS, 2, count, out_w)
        base_y = torch.arange(rows.start, rows.stop, dtype=input.dtype)[:, None] + tap_y[:, None, None]
        grid_y = (off[:, :, 0] + base_y) * (2 / (height - 1)) - 1
        grid_x = (off[:, :, 1] + base_x) * (2 / (width - 1)) - 1
        grid = torch.stack([grid_x, grid_y], -1).view(batch, TAPS * count, out_w, 2)
        samples = F.grid_sample(input, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        samples = samples.view(batch, channels, TAPS, count, out_w) * mask[:, None, :, rows]
        out[:, :, rows.start * out_w : rows.stop * out_w] = kernel @ samples.view(batch, channels * TAPS, -1)
    return out.view(batch, out_ch, out_h, out_w) + bias.view(1, -1, 1, 1)


def make_inputs(height, width, out_ch=CHANNELS, seed=0):
    """Features, realistic offsets (std 0.6 px, as in the official reference) and masks."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(1, CHANNELS, height, width, generator=gen)
    offset = torch.randn(1, 2 * TAPS, height, width, generator=gen).mul_(0.6)
    mask = torch.rand(1, TAPS, height, width, generator=gen)
    weight = torch.randn(out_ch, CHANNELS, 3, 3, generator=gen).mul_(1 / 17)
    bias = torch.randn(out_ch, generator=gen)
    return x, offset, mask, weight, bias


def make_call(method, inputs):
    x, offset, mask, weight, bias = inputs
    if method.endswith(CHANNELS_LAST):
        x = x.contiguous(memory_format=torch.channels_last)
        packed = torch.cat([offset, mask], 1).contiguous(memory_format=torch.channels_last)
        offset, mask = packed[:, : 2 * TAPS], packed[:, 2 * TAPS :]
        method = method.removesuffix(CHANNELS_LAST)
    height = x.shape[-2]
    default_rows = max(1, (64 << 20) // (CHANNELS * TAPS * x.shape[-1] * x.element_size()))
    if method == "ours":
        return lambda: modulated_deform_conv2d(x, offset, mask, weight, bias)
    if method == "ours, 1 chunk":
        return lambda: modulated_deform_conv2d(x, offset, mask, weight, bias, chunk_rows=height)
    if method == "grid_sample":
        return lambda: grid_sample_deform_conv2d(x, offset, mask, weight, bias, default_rows)
    if method == "im2col":
        kernel = weight.reshape(weight.shape[0], -1)
        return lambda: (kernel @ F.unfold(x, 3, padding=1)).view(1, -1, *x.shape[-2:]) + bias.view(1, -1, 1, 1)
    if method == "conv2d":
        return lambda: F.conv2d(x, weight, bias, padding=1)
    raise ValueError(f"method: unknown {method!r}")


def backward_calls(x, offset, mask, weight, bias, grad):
    """The forward + backward statements timed per method, bound to one size's inputs."""
    return {
        "ours": lambda: modulated_deform_conv2d(x, offset, mask, weight, bias).backward(grad),
        "conv2d": lambda: F.conv2d(x, weight, bias, padding=1).backward(grad),
    }


def _cpu_seconds():
    """(CPU seconds busy on the whole machine, CPU seconds of this process), from /proc and os.times."""
    with open("/proc/stat") as f:
        ticks = [int(v) for v in f.readline().split()[1:9]]
    busy = (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")
    own = os.times()
    return busy, own.user + own.system


def _wait_until_idle(max_wait_s=300.0, quiet_s=3):
    """Sleep until the CPUs have been idle for ``quiet_s`` consecutive seconds (or give up)."""
    deadline, quiet = time.monotonic() + max_wait_s, 0
    while quiet < quiet_s and time.monotonic() < deadline:
        busy0, _ = _cpu_seconds()
        time.sleep(1.0)
        busy1, _ = _cpu_seconds()
        quiet = quiet + 1 if (busy1 - busy0) / os.cpu_count() < 0.05 else 0


MAX_TRIES = 8  # set from --max-tries


def guarded(run, max_foreign=0.1):
    """Repeat ``run()`` while other processes took more than ``max_foreign`` of the CPUs meanwhile.

    On a shared machine a busy neighbour slows every OpenMP barrier by a scheduler time slice, which
    would otherwise be measured as our cost. Between tries it waits for the machine to go idle. The
    record keeps the foreign share of the kept try.
    """
    for attempt in range(MAX_TRIES):
        busy0, own0 = _cpu_seconds()
        start = time.perf_counter()
        result = run()
        wall = time.perf_counter() - start
        busy1, own1 = _cpu_seconds()
        foreign = max(0.0, (busy1 - busy0) - (own1 - own0)) / (wall * os.cpu_count())
        if foreign <= max_foreign or attempt == MAX_TRIES - 1:
            break
        _wait_until_idle()
    return result | {"foreign_cpu_share": round(foreign, 3)}


def measure(fn, threads, min_run_time, warmup=2):
    """Median over torch.utils.benchmark blocks after warm-up."""
    for _ in range(warmup):
        fn()
    timer = benchmark.Timer(stmt="fn()", globals={"fn": fn}, num_threads=threads)

    def run():
        m = timer.blocked_autorange(min_run_time=min_run_time)
        return {"median_s": m.median, "iqr_s": m.iqr, "min_s": min(m.times), "blocks": len(m.times)}

    return guarded(run)


def measure_repeats(fn, threads, repeats):
    """Median of single runs (for statements of seconds), after one warm-up run."""
    fn()
    timer = benchmark.Timer(stmt="fn()", globals={"fn": fn}, num_threads=threads)

    def run():
        times = sorted(timer.timeit(number=1).mean for _ in range(repeats))
        return {"median_s": times[len(times) // 2], "min_s": times[0], "max_s": times[-1], "repeats": repeats}

    return guarded(run)


def peak_rss_delta_mb(method, height, width, threads):
    """Peak RSS of a second call in a fresh interpreter above its RSS before that call (MB, Linux)."""
    cmd = [sys.executable, __file__, "--_peak", method, str(height), str(width), "--threads", str(threads)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])["peak_rss_delta_mb"]


def _rss_kib(field):
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":"))


def _peak_child(method, height, width):
    with torch.no_grad():
        fn = make_call(method, make_inputs(height, width))
        fn()  # warm-up: one-time allocations (thread pools, BLAS buffers) are not the op's
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset the peak RSS (VmHWM) to the current RSS
        before = _rss_kib("VmRSS")
        fn()
        after = _rss_kib("VmHWM")
    print(json.dumps({"peak_rss_delta_mb": (after - before) / 1024}))


def stage_calls(method, views=5):
    """The 45 DCN calls of a V-view 512x640 forward: per view and stage, 32->32, 32->32, 32->last."""
    calls = []
    for (height, width), last in zip(SIZES, (32, 16, 8)):
        for out_ch in (CHANNELS, CHANNELS, last):
            calls.append(make_call(method, make_inputs(height, width, out_ch)))
    return lambda: [call() for _ in range(views) for call in calls]


def machine():
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "cpu": cpu,
        "logical_cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "load_average_1_5_15": list(os.getloadavg()),
        # Allocator settings change the page-fault share of fresh large tensors (see the report).
        "env": {k: os.environ[k] for k in ("THP_MEM_ALLOC_ENABLE", "LD_PRELOAD", "OMP_NUM_THREADS", "OMP_WAIT_POLICY")
                if k in os.environ},
    }


def main():
    global MAX_TRIES
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--min-run-time", type=float, default=1.0, help="seconds per measurement")
    parser.add_argument("--repeats", type=int, default=5, help="runs of the 45-call sequence")
    parser.add_argument("--quick", action="store_true", help="two small sizes, no memory or 45-call runs")
    parser.add_argument("--max-tries", type=int, default=MAX_TRIES,
                        help="measurements per statement while other processes load the CPUs (then the last is kept)")
    parser.add_argument("--output", type=Path, default=RESULTS)
    parser.add_argument("--_peak", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    MAX_TRIES = max(1, args.max_tries)
    if args._peak:
        method, height, width = args._peak
        _peak_child(method, int(height), int(width))
        return

    torch.manual_seed(0)
    sizes = [(64, 80), (128, 160)] if args.quick else SIZES
    record = {"machine": machine(), "threads": args.threads, "max_tries": MAX_TRIES, "channels": CHANNELS,
              "kernel": 3, "batch": 1,
              "offset_std_px": 0.6, "forward": [], "forward_backward": []}
    with torch.no_grad():
        x, offset, mask, weight, bias = make_inputs(*sizes[0])
        ours = modulated_deform_conv2d(x, offset, mask, weight, bias)
        alt = grid_sample_deform_conv2d(x, offset, mask, weight, bias, 7)
        record["ours_vs_grid_sample_max_abs_diff"] = float((ours - alt).abs().max())
        for height, width in sizes:
            inputs = make_inputs(height, width)
            for method in METHODS:
                row = {"method": method, "size": [height, width]}
                row |= measure(make_call(method, inputs), args.threads, args.min_run_time)
                if not args.quick:
                    row["peak_rss_delta_mb"] = peak_rss_delta_mb(method, height, width, args.threads)
                record["forward"].append(row)
    for height, width in sizes:
        x, offset, mask, weight, bias = (t.requires_grad_() for t in make_inputs(height, width))
        grad = torch.randn(1, CHANNELS, height, width)
        calls = backward_calls(x, offset, mask, weight, bias, grad)
        for method, fn in calls.items():
            row = {"method": method, "size": [height, width]}
            record["forward_backward"].append(row | measure(fn, args.threads, args.min_run_time, warmup=1))
    if not args.quick:
        with torch.no_grad():
            totals = {method: measure_repeats(stage_calls(method), args.threads, args.repeats)
                      for method in ("ours", "conv2d", "ours" + CHANNELS_LAST, "conv2d" + CHANNELS_LAST)}
        record["transmvsnet_45_calls_v5_512x640"] = {
            "official_torchvision_quoted_s": OFFICIAL_45_CALLS_S,
            **{method: value for method, value in totals.items()},
            "speedup_vs_official": OFFICIAL_45_CALLS_S / totals["ours"]["median_s"],
        }
    record["load_average_after"] = list(os.getloadavg())
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(record, indent=1))
    print_table(record)
    print(f"\nwrote {args.output}")


def print_table(record):
    print(f"DCN 3x3, C = O = {CHANNELS}, B = 1, {record['threads']} threads, torch {record['machine']['torch']}, "
          f"{record['machine']['cpu']}")
    print(f"ours vs grid_sample max |diff|: {record['ours_vs_grid_sample_max_abs_diff']:.2e}\n")
    print(f"{'forward':<22}{'size':>10}{'median ms':>12}{'IQR ms':>10}{'x conv2d':>10}{'peak MB':>10}{'foreign':>9}")
    floor = {tuple(r["size"]): r["median_s"] for r in record["forward"] if r["method"] == "conv2d"}
    for row in record["forward"]:
        size = tuple(row["size"])
        peak = f"{row['peak_rss_delta_mb']:.0f}" if "peak_rss_delta_mb" in row else "-"
        print(f"{row['method']:<22}{size[0]:>5}x{size[1]:<4}{row['median_s'] * 1e3:>12.1f}"
              f"{row['iqr_s'] * 1e3:>10.1f}{row['median_s'] / floor[size]:>10.2f}{peak:>10}"
              f"{row['foreign_cpu_share']:>9.2f}")
    print(f"\n{'fwd + bwd':<16}{'size':>10}{'median ms':>12}{'IQR ms':>10}{'foreign':>9}")
    for row in record["forward_backward"]:
        size = tuple(row["size"])
        print(f"{row['method']:<16}{size[0]:>5}x{size[1]:<4}{row['median_s'] * 1e3:>12.1f}{row['iqr_s'] * 1e3:>10.1f}"
              f"{row['foreign_cpu_share']:>9.2f}")
    total = record.get("transmvsnet_45_calls_v5_512x640")
    if total:
        ours, conv = total["ours"], total["conv2d"]
        print(f"\n45 DCN calls of a V=5 512x640 forward (median of {ours['repeats']}): ours {ours['median_s']:.2f} s "
              f"(min {ours['min_s']:.2f}), the same 45 F.conv2d {conv['median_s']:.2f} s; official torchvision "
              f"~{total['official_torchvision_quoted_s']:.0f} s (quoted) -> x{total['speedup_vs_official']:.1f}")
        last, last_conv = total["ours" + CHANNELS_LAST], total["conv2d" + CHANNELS_LAST]
        print(f"channels last: ours {last['median_s']:.2f} s, conv2d {last_conv['median_s']:.2f} s "
              f"({last['median_s'] / last_conv['median_s']:.1f}x; {last['median_s'] / conv['median_s']:.1f}x the "
              f"planar conv2d)")
    print("foreign: share of the CPUs other processes used during the kept measurement")


if __name__ == "__main__":
    main()
