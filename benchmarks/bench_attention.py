"""Benchmark the FMT's attention: linear attention vs its einsum formulation vs softmax SDPA.

Sizes are TransMVSNet's: 20480 tokens (the 128 x 160 stage-1 map of a 512 x 640 image), d_model 32,
8 heads of 4 channels, batch 1 and 4; then the whole FMT (and FMT + pathway) for V = 5 views at that
size, with the linear attention and with the einsum formulation swapped in. The dense formulation
(materialising `[N, L, S, H]`) is measured only where it fits in memory, and every method also at a
small token count where all of them fit.

Every case: pinned seed, inference mode, a warm-up call, then ``torch.utils.benchmark`` blocked
measurements in interleaved rounds (so a burst of load on a shared machine hits all methods alike),
merged; median, IQR and min over all repeats. Each case group also records the share of the CPUs
other processes used while it ran (``other_cpu_share``), and a group disturbed by more than 10% is
redone (``--retries``). Peak memory: the rise of the process's peak resident set (``VmHWM``, reset
through ``/proc/self/clear_refs``) during one call, above the inputs.

Usage: ``python benchmarks/bench_attention.py [--threads 2] [--rounds 5] [--quick] [--wait-idle 600]``;
writes ``benchmarks/results/attention.json``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils import benchmark

from geomvs_models.attention import (
    linear_attention,
    linear_attention_dense,
    linear_attention_einsum,
    softmax_attention,
)
from geomvs_models.fmt import FMTWithPathway

METHODS = {
    "linear": linear_attention,
    "linear_einsum": linear_attention_einsum,
    "linear_dense": linear_attention_dense,
    "softmax_sdpa": softmax_attention,
}
HEADS, HEAD_DIM = 8, 4
RESULTS = Path(__file__).resolve().parent / "results" / "attention.json"


def _proc_status_kib(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _release_free_heap() -> None:
    """Hand freed heap memory back to the OS (glibc), so it is not reused unseen by the next case."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def peak_memory_mib(fn: Callable[[], object]) -> float | None:
    """Rise of the peak resident set during one call of `fn`, in MiB (Linux only, else None)."""
    _release_free_heap()
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM to the current resident set
    except OSError:
        fn()
        return None
    before = _proc_status_kib("VmRSS")
    fn()
    peak = _proc_status_kib("VmHWM")
    if before is None or peak is None:
        return None
    return max(peak - before, 0) / 1024


def available_bytes() -> int:
    kib = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    kib = int(line.split()[1])
    except OSError:
        pass
    return kib * 1024 if kib is not None else os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def wait_until_idle(timeout: float) -> None:
    """Wait (up to `timeout` s) until this process is the only runnable one for 3 s in a row (Linux)."""
    deadline, quiet = time.time() + timeout, 0
    while time.time() < deadline and quiet < 3:
        try:
            with open("/proc/loadavg") as f:
                running = int(f.read().split()[3].split("/")[0])
        except (OSError, ValueError, IndexError):
            return
        quiet = quiet + 1 if running <= 1 else 0
        time.sleep(1.0)


def machine_info(threads: int) -> dict:
    model = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    return {
        "platform": platform.platform(),
        "cpu": model,
        "cpu_count": os.cpu_count(),
        "memory_gib": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mkl": torch.backends.mkl.is_available(),
        "threads": threads,
    }


def _cpu_seconds() -> tuple[float, float] | None:
    """(busy CPU seconds of the whole machine, CPU seconds of this process), or None off Linux."""
    try:
        with open("/proc/stat") as f:
            ticks = [int(t) for t in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    busy = sum(ticks) - ticks[3] - (ticks[4] if len(ticks) > 4 else 0)  # all but idle and iowait
    own = os.times()
    return busy / os.sysconf("SC_CLK_TCK"), own.user + own.system


def other_load(start: tuple[float, float] | None, wall_s: float) -> float | None:
    """Share of the machine's CPUs that other processes used since `start` (0 = had it to itself)."""
    end = _cpu_seconds()
    if start is None or end is None or wall_s <= 0:
        return None
    others = (end[0] - start[0]) - (end[1] - start[1])
    return max(others, 0.0) / (wall_s * (os.cpu_count() or 1))


def measure(cases: dict[str, Callable[[], object]], args, *, rounds: int, label: str, sub_label: str):
    """Time every case in interleaved rounds, after a warm-up call that also gives the peak memory.

    Where other processes took over 10% of the CPUs meanwhile, the rounds are redone (after waiting
    up to a minute, or ``args.wait_idle`` s, for the machine to go idle) up to ``args.retries``
    times, keeping the least disturbed attempt.

    Returns:
        {name: (merged Measurement, peak MiB or None, other processes' CPU share during the rounds)}.
    """
    peaks = {name: peak_memory_mib(fn) for name, fn in cases.items()}  # doubles as the warm-up
    timers = {
        name: benchmark.Timer(
            "fn()", globals={"fn": fn}, num_threads=args.threads, label=label, sub_label=sub_label, description=name
        )
        for name, fn in cases.items()
    }
    best = None
    for attempt in range(args.retries + 1):
        if attempt:
            wait_until_idle(max(args.wait_idle, 60.0))
        runs: dict[str, list] = {name: [] for name in cases}
        start, started = _cpu_seconds(), time.perf_counter()
        for _ in range(rounds):
            for name, timer in timers.items():
                runs[name].append(timer.blocked_autorange(min_run_time=args.min_run_time))
        load = other_load(start, time.perf_counter() - started)
        if best is None or (load is not None and load < best[1]):
            best = (runs, load if load is not None else 0.0)
        if load is None or load <= 0.1:
            break
    runs, load = best
    return {name: (benchmark.Measurement.merge(ms)[0], peaks[name], load) for name, ms in runs.items()}


def record(results: list, measurements: list, case: dict, measured) -> None:
    measurement, peak, load = measured
    times = torch.tensor(measurement.times, dtype=torch.float64)
    q25, q75 = times.quantile(torch.tensor([0.25, 0.75], dtype=torch.float64)).tolist()
    row = dict(case)
    row.update(
        median_ms=measurement.median * 1e3,
        iqr_ms=(q75 - q25) * 1e3,
        min_ms=float(times.min()) * 1e3,
        repeats=len(times),
        peak_mib=peak,
        other_cpu_share=load,
    )
    results.append(row)
    measurements.append(measurement)


def qkv(batch: int, tokens: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return tuple(torch.randn(batch, tokens, HEADS, HEAD_DIM, generator=g) for _ in range(3))


def dense_bytes(batch: int, tokens: int) -> int:
    return 2 * batch * tokens * tokens * HEADS * 4  # the [N, L, S, H] matrix and its normalised copy


def bench_attention(results: list, skipped: list, args, tokens: int, batch: int, methods: list[str]) -> None:
    q, k, v = qkv(batch, tokens)
    linear_time, quadratic = {}, {}
    for name in methods:
        if name == "linear_dense" and dense_bytes(batch, tokens) > 0.5 * available_bytes():
            need = dense_bytes(batch, tokens) / 2**30
            skipped.append({"impl": name, "tokens": tokens, "batch": batch,
                            "reason": f"needs ~{need:.1f} GiB, over half the available memory"})
            continue
        group = linear_time if name in ("linear", "linear_einsum") else quadratic
        group[name] = (lambda fn: lambda: fn(q, k, v))(METHODS[name])
    label = f"attention, {tokens} tokens"
    with torch.inference_mode():
        opts = dict(label=label, sub_label=f"batch {batch}")
        measured = measure(linear_time, args, rounds=args.rounds, **opts)
        if quadratic:
            # seconds a call at the full size: one round, its repeats within one measurement
            rounds = 1 if tokens > 4096 else args.rounds
            measured.update(measure(quadratic, args, rounds=rounds, **opts))
    for name in methods:
        if name in measured:
            row = {"case": "attention", "impl": name, "tokens": tokens, "batch": batch}
            record(results, args.measurements, row, measured[name])


def bench_fmt(results: list, args, views: int, height: int, width: int) -> None:
    g = torch.Generator().manual_seed(0)
    stage1 = torch.randn(1, views, 32, height, width, generator=g)
    stage2 = torch.randn(1, views, 16, 2 * height, 2 * width, generator=g)
    stage3 = torch.randn(1, views, 8, 4 * height, 4 * width, generator=g)
    models = {}
    for impl in ("linear", "linear_einsum"):
        torch.manual_seed(0)
        models[impl] = FMTWithPathway(attention=METHODS[impl]).eval()
    models["linear_einsum"].load_state_dict(models["linear"].state_dict())
    cases = {}
    for impl, model in models.items():
        cases[f"fmt[{impl}]"] = (lambda m: lambda: m.FMT(stage1))(model)
        cases[f"fmt_with_pathway[{impl}]"] = (lambda m: lambda: m(stage1, stage2, stage3))(model)
    label = f"FMT, V={views}, {height}x{width} tokens"
    with torch.inference_mode():
        # tenths of a second a call: fewer rounds
        measured = measure(cases, args, rounds=min(args.rounds, 3), label=label, sub_label="batch 1")
    for name, m in measured.items():
        module, impl = name.rstrip("]").split("[")
        row = {"case": module, "impl": impl, "tokens": height * width, "batch": 1, "views": views}
        record(results, args.measurements, row, m)


def _median(results, **match) -> float | None:
    rows = [r for r in results if all(r.get(k) == v for k, v in match.items())]
    return rows[0]["median_ms"] if rows else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=5, help="interleaved measurement rounds per case")
    parser.add_argument("--min-run-time", type=float, default=0.2, help="seconds per blocked measurement")
    parser.add_argument("--tokens", type=int, default=20480)
    parser.add_argument("--small-tokens", type=int, default=2048, help="where the dense formulation also runs")
    parser.add_argument("--quick", action="store_true", help="skip softmax at the full token count")
    parser.add_argument("--wait-idle", type=float, default=0.0, metavar="SECONDS",
                        help="first wait up to this long for no other runnable process (shared machines)")
    parser.add_argument("--retries", type=int, default=2,
                        help="redo a case group disturbed by other processes up to this many times")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    args.measurements = []
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    if args.wait_idle > 0:
        wait_until_idle(args.wait_idle)
    load_start = os.getloadavg()
    started = time.time()
    results: list[dict] = []
    skipped: list[dict] = []
    # the linear-time cases first: on a shared machine the short quiet spell goes to them
    for batch in (1, 4):
        bench_attention(results, skipped, args, args.tokens, batch, ["linear", "linear_einsum"])
    bench_fmt(results, args, 5, 128, 160)
    for batch in (1, 4):
        bench_attention(results, skipped, args, args.small_tokens, batch, list(METHODS))
    quadratic = ["linear_dense"] + ([] if args.quick else ["softmax_sdpa"])
    for batch in (1, 4):
        bench_attention(results, skipped, args, args.tokens, batch, quadratic)

    benchmark.Compare(args.measurements).print()
    speedups = {}
    for tokens in (args.tokens, args.small_tokens):
        for batch in (1, 4):
            fast = _median(results, case="attention", impl="linear", tokens=tokens, batch=batch)
            for other in ("linear_einsum", "linear_dense", "softmax_sdpa"):
                slow = _median(results, case="attention", impl=other, tokens=tokens, batch=batch)
                if fast and slow:
                    speedups[f"linear_vs_{other}_tokens{tokens}_batch{batch}"] = slow / fast
    for module in ("fmt", "fmt_with_pathway"):
        fast, slow = _median(results, case=module, impl="linear"), _median(results, case=module, impl="linear_einsum")
        speedups[f"{module}_linear_vs_linear_einsum_V5"] = slow / fast
    target = [speedups[f"linear_vs_linear_einsum_tokens{args.tokens}_batch{b}"] for b in (1, 4)]
    print("\nspeed-ups (median time of the other / median time of linear_attention):")
    for name, value in speedups.items():
        print(f"  {name:55s} {value:8.2f}x")
    for row in skipped:
        print(f"  skipped {row['impl']} at {row['tokens']} tokens, batch {row['batch']}: {row['reason']}")
    load_end = os.getloadavg()
    busy = sorted({f"{r['case']}/{r['impl']}" for r in results if (r["other_cpu_share"] or 0) > 0.1})
    contended = bool(busy)
    if contended:
        print(f"\nwarning: other processes used over 10% of the CPUs while timing {', '.join(busy)}: "
              "those times are inflated and noisy (see other_cpu_share in the JSON)")

    record_json = {
        "benchmark": "attention",
        "machine": machine_info(args.threads),
        "torch": torch.__version__,
        "threads": args.threads,
        "load_average": {"start": load_start, "end": load_end},
        "contended": contended,
        "wall_s": time.time() - started,
        "method": (
            "torch.utils.benchmark blocked_autorange in interleaved rounds, merged (median, IQR, min over all "
            "repeats); inference mode, float32, warm-up first; peak_mib = rise of VmHWM during one call "
            "above the resident inputs"
        ),
        "sizes": {"d_model": HEADS * HEAD_DIM, "heads": HEADS, "head_dim": HEAD_DIM, "tokens": args.tokens,
                  "small_tokens": args.small_tokens},
        "results": results,
        "skipped": skipped,
        "speedups": speedups,
        "target": {"linear_vs_linear_einsum_min": 1.5, "measured": target, "met": min(target) >= 1.5},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record_json, indent=1) + "\n")
    tmp.replace(args.out)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
