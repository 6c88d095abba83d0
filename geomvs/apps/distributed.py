"""One process or several (``torch.distributed``): the device, the process group, and agreeing across processes.

Under ``torchrun`` (``WORLD_SIZE`` > 1) every process of a command takes its share of the work: gloo on CPU,
NCCL on GPU (one GPU per process, ``cuda:LOCAL_RANK``). Decisions that must be taken once (checking earlier
output, holding the output lock, writing a record) are taken by rank 0 and shared with :func:`lead_decides`,
so every process goes on, or stops with the same error, together. Without a process group every function
here is the single-process one: ``world_size() == 1``, ``rank() == 0``, ``lead_decides(f) == f()``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from typing import TypeVar

import torch
import torch.distributed as dist

__all__ = ["world_size", "rank", "select_device", "process_group", "torchrun_processes", "lead_decides",
           "gather"]

T = TypeVar("T")


def world_size() -> int:
    """The number of processes of the ``torch.distributed`` group (1 without one)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    """This process's rank in the ``torch.distributed`` group (0 without one)."""
    return dist.get_rank() if world_size() > 1 else 0


def select_device(device: str | None, world: int) -> torch.device:
    """The device a process runs on, made CUDA's current device when it is one.

    Args:
        device: ``"cpu"``, ``"cuda"``... (None: CUDA when available; with several processes,
            ``cuda:LOCAL_RANK``, as a ``"cuda"`` without an index is too).
        world: the number of processes (``WORLD_SIZE``).

    Returns:
        The device.

    Raises:
        ValueError: CUDA asked for where there is none.
    """
    if device is not None:
        chosen = torch.device(device)
    elif torch.cuda.is_available():
        chosen = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")) if world > 1 else 0)
    else:
        chosen = torch.device("cpu")
    if chosen.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device: {device}: CUDA is not available on this machine; use cpu")
        if chosen.index is None:
            # set_device needs an index: each process takes its own GPU under torchrun, else the current one.
            index = int(os.environ.get("LOCAL_RANK", "0")) if world > 1 else torch.cuda.current_device()
            chosen = torch.device("cuda", index)
        torch.cuda.set_device(chosen)
    return chosen


@contextlib.contextmanager
def process_group(world: int, device: torch.device, *, backend: str | None = None) -> Iterator[None]:
    """Join the process group for the duration of the block when ``world`` > 1 and none is set up yet.

    The group is left as it was found: one joined here is destroyed on exit, one set up by the caller kept.

    Args:
        world: the number of processes (``WORLD_SIZE``).
        device: this process's device.
        backend: the ``torch.distributed`` backend (None: NCCL on CUDA, gloo otherwise).
    """
    joined = world > 1 and not dist.is_initialized()
    if joined:
        dist.init_process_group(backend or ("nccl" if device.type == "cuda" else "gloo"))
    try:
        yield
    finally:
        if joined:
            dist.destroy_process_group()


@contextlib.contextmanager
def torchrun_processes(device: str | None, *, backend: str | None = None) -> Iterator[torch.device]:
    """This process's device, in the process group ``torchrun`` launched it into (joined for the block).

    Without ``torchrun`` (``WORLD_SIZE`` unset or 1) it is :func:`select_device` alone.

    Args:
        device: as :func:`select_device`.
        backend: as :func:`process_group`.

    Yields:
        The device.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    chosen = select_device(device, world)
    with process_group(world, chosen, backend=backend):
        yield chosen


def lead_decides(decide: Callable[[], T]) -> T:
    """``decide()`` run by rank 0 alone, its result (or the exception it raised) shared with every process.

    Every process returns rank 0's result, or raises its exception (a copy of the same type and message), so
    that a refusal ends every process with the same error instead of leaving the others waiting. It is also a
    barrier both ways: rank 0 decides once every process has called it (so it sees their files), and no
    process returns before rank 0 has decided.

    Args:
        decide: what rank 0 does; its result and exceptions must pickle.

    Returns:
        Rank 0's result.
    """
    if world_size() == 1:
        return decide()
    dist.barrier()
    outcome: list = [None, None]
    if rank() == 0:
        try:
            outcome[0] = decide()
        except Exception as error:
            outcome[1] = error
            dist.broadcast_object_list(outcome, src=0)
            raise
    dist.broadcast_object_list(outcome, src=0)
    if outcome[1] is not None:
        raise outcome[1]
    return outcome[0]


def gather(value: T) -> list[T]:
    """Every process's ``value``, in rank order, on every process (``[value]`` alone without a group).

    Args:
        value: anything that pickles.
    """
    if world_size() == 1:
        return [value]
    values: list = [None] * world_size()
    dist.all_gather_object(values, value)
    return values
