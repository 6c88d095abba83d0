"""A test's helper: several ``geomvs`` command lines, one after another, in one torchrun process group.

``torchrun ... torchrun_commands.py PLAN``: PLAN is a JSON file listing ``{"argv": [...], "stop_at": N,
"slow_rank": R, "copy_to": DIR}`` (all but argv optional). Each entry runs as ``geomvs ARGV`` would, on the plane
sweep, whose every process is interrupted (Ctrl-C) at its ``stop_at``-th view (counted from 0) when given, and
whose process ``slow_rank`` waits half a second before each view (the others finish first); then rank 0 copies
the command's ``--out`` to ``copy_to``. Each process writes, per command, its exit status and the views it
estimated to ``PLAN.rank{R}.json``.

The group is set up once for all the commands (they keep a group they find): processes start once for a whole
test, and torchrun's rendezvous cannot be joined a second time by the same processes.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import torch.distributed as dist

from geomvs.apps.cli import main
from geomvs.apps.estimators import load_registry


def _registry(calls: list, stop_at: int | None, slow: bool):
    """The built-in registry, whose plane sweep appends to ``calls`` and raises Ctrl-C at the ``stop_at``-th view."""
    registry = load_registry(plugins=False)
    spec = registry.estimators["plane-sweep"]

    def build(**options):
        estimate = spec.build(**options)

        def run(*inputs):
            if len(calls) == stop_at:
                raise KeyboardInterrupt
            if slow:
                time.sleep(0.5)
            calls.append(1)
            return estimate(*inputs)

        return run

    registry.estimators["plane-sweep"] = dataclasses.replace(spec, build=build)
    return registry


def run_plan(plan: Path) -> None:
    dist.init_process_group("gloo")
    results = []
    for entry in json.loads(plan.read_text()):
        calls: list = []
        slow = entry.get("slow_rank") == dist.get_rank()
        status = main(entry["argv"], registry=_registry(calls, entry.get("stop_at"), slow))
        results.append({"status": status, "views": len(calls)})
        dist.barrier()  # every process's files are written
        if entry.get("copy_to") and dist.get_rank() == 0:
            out = entry["argv"][entry["argv"].index("--out") + 1]
            shutil.copytree(out, entry["copy_to"])
        dist.barrier()
    Path(f"{plan}.rank{dist.get_rank()}.json").write_text(json.dumps(results))
    dist.destroy_process_group()


if __name__ == "__main__":
    run_plan(Path(sys.argv[1]))
