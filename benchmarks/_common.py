"""Shared benchmark machinery: interleaved timing and the machine record every JSON result carries."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable

import torch

__all__ = ["measure_interleaved", "machine_record"]


def measure_interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, dict[str, float]]:
    """Median and spread of ``repeats`` single runs of each function, after one warm-up call each.

    The functions run round-robin (one run of each per round), so a change of load on the machine during the
    benchmark hits all of them alike. Wall time by ``time.perf_counter``; CPU time of the whole process (all
    threads) by ``time.process_time``, which other jobs competing for the cores do not inflate.
    """
    for fn in fns.values():
        fn()
    wall: dict[str, list[float]] = {name: [] for name in fns}
    cpu: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            cpu_start, wall_start = time.process_time(), time.perf_counter()
            fn()
            wall[name].append(time.perf_counter() - wall_start)
            cpu[name].append(time.process_time() - cpu_start)
    stats = {}
    for name, runs in wall.items():
        quartiles = statistics.quantiles(runs, n=4) if len(runs) >= 2 else [runs[0]] * 3
        stats[name] = {
            "median_s": statistics.median(runs),
            "iqr_s": quartiles[2] - quartiles[0],
            "min_s": min(runs),
            "runs": len(runs),
            "cpu_median_s": statistics.median(cpu[name]),
        }
    return stats


def machine_record(load_before: float) -> dict:
    """Machine, versions and load average (before and now) for a benchmark's JSON record."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average_1min_before_after": [load_before, os.getloadavg()[0]],
        "python": platform.python_version(),
        "torch": torch.__version__,
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
