"""One process or several (``torch.distributed``): the device, the process group, DDP, and the training step.

Under ``torchrun`` (``WORLD_SIZE`` > 1) every process trains a ``DistributedDataParallel`` copy of the
model on its share of each batch order: gloo on CPU, NCCL on GPU (one GPU per process, ``LOCAL_RANK``).
DDP averages the gradients; the step agrees on the loss's finiteness and on the logged loss (the mean)
over all processes, so every process raises or steps together.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence

import torch
import torch.distributed as dist

from geomvs_models.losses import transmvsnet_loss
from geomvs_models.training.config import STAGES
from geomvs_models.transmvsnet import StageOutput, TransMVSNetOutput

__all__ = ["world_size", "rank", "select_device", "process_group", "distributed_model", "to_device",
           "from_official_dict", "training_step"]


def world_size() -> int:
    """The number of processes of the ``torch.distributed`` group (1 without one)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    """This process's rank in the ``torch.distributed`` group (0 without one)."""
    return dist.get_rank() if world_size() > 1 else 0


def select_device(device: str | None, world: int, *, precision: str = "fp32") -> torch.device:
    """The device a process trains on, made CUDA's current device when it is one.

    Args:
        device: ``"cpu"``, ``"cuda"``... (None: CUDA when available; with several processes,
            ``cuda:LOCAL_RANK``).
        world: the number of processes (``WORLD_SIZE``).
        precision: ``TrainConfig.precision``.

    Returns:
        The device.

    Raises:
        ValueError: ``"fp16"`` on a device other than CUDA, or CUDA asked for where there is none.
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
    if precision == "fp16" and chosen.type != "cuda":
        raise ValueError(f"precision: fp16 needs a CUDA device (got {chosen}); use bf16 on CPU")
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


def distributed_model(model: torch.nn.Module) -> torch.nn.Module:
    """``model`` wrapped in ``DistributedDataParallel`` under several processes, else ``model`` itself.

    Every process starts from rank 0's weights (DDP broadcasts them at construction).

    Args:
        model: the model, on this process's device.

    Returns:
        The module to call for training steps.
    """
    return torch.nn.parallel.DistributedDataParallel(model) if world_size() > 1 else model


def to_device(value, device: torch.device):
    """A batch (tensors in nested dicts; other values as they are) moved to ``device``.

    Args:
        value: a tensor, a dict of batch entries, or anything else (returned unchanged).
        device: the target device.

    Returns:
        The same structure on ``device``.
    """
    if isinstance(value, torch.Tensor):
        return value.to(device, non_blocking=True)
    if isinstance(value, dict):
        return {key: to_device(item, device) for key, item in value.items()}
    return value


def from_official_dict(outputs: dict) -> TransMVSNetOutput:
    """The typed output of the official call's dict (the inverse of ``TransMVSNetOutput.as_official_dict``).

    The official call ``model(imgs, proj_matrices, depth_values)`` is the one DDP wraps, and it returns the
    official dict; this reads the stages back into :class:`~geomvs_models.transmvsnet.StageOutput`.

    Args:
        outputs: ``outputs["stage1"]`` .. ``["stage3"]``, each with ``depth``, ``photometric_confidence``,
            ``prob_volume``, ``depth_values``, ``prob_volume_pre``, ``view_weights``.

    Returns:
        The stages, coarse to fine.
    """
    return TransMVSNetOutput(tuple(
        StageOutput(depth=stage["depth"], confidence=stage["photometric_confidence"],
                    prob_volume=stage["prob_volume"], hypotheses=stage["depth_values"],
                    logits=stage["prob_volume_pre"], view_weights=stage["view_weights"])
        for stage in (outputs[key] for key in STAGES)
    ))


def training_step(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: dict,
    *,
    stage_weights: Sequence[float] = (1.0, 1.0, 1.0),
    gamma: float = 0.0,
    autocast_dtype: torch.dtype | None = None,
    scaler: torch.amp.GradScaler | None = None,
) -> float:
    """One optimisation step of the official loss on a collated :class:`~geomvs.data.DTUTrainDataset` batch.

    Under ``torch.distributed`` (a DDP-wrapped ``model``) the finiteness check and the returned loss are
    agreed over all processes, so every process raises or steps together.

    Args:
        model: a :class:`~geomvs_models.transmvsnet.TransMVSNet` (or anything with its official call).
        optimizer: the optimiser of its parameters.
        batch: ``imgs`` `(B, V, 3, H, W)`, ``proj_matrices`` / ``depth`` / ``mask`` per stage, ``depth_values``
            `(B, N)`, on the model's device.
        stage_weights: loss weight per stage.
        gamma: focal parameter.
        autocast_dtype: run forward and loss under ``torch.autocast`` in this dtype (None: full precision).
        scaler: a gradient scaler (fp16), or None.

    Returns:
        The loss before the update (the mean over processes).

    Raises:
        ValueError: a non-finite loss (naming the samples), before any update.
    """
    device_type = batch["imgs"].device.type
    with torch.autocast(device_type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
        outputs = from_official_dict(model(batch["imgs"], batch["proj_matrices"], batch["depth_values"]))
        loss = transmvsnet_loss(outputs, [batch["depth"][key] for key in STAGES],
                                [batch["mask"][key] for key in STAGES], stage_weights=stage_weights, gamma=gamma)
    if not _finite_everywhere(loss):
        raise ValueError(f"non-finite loss {loss.item()} on this or another process (samples {batch.get('filename')})")
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    else:
        loss.backward()
        optimizer.step()
    return _mean_over_processes(loss.detach().float())


def _finite_everywhere(loss: torch.Tensor) -> bool:
    """Whether ``loss`` is finite on every process."""
    finite = bool(torch.isfinite(loss.detach()))
    if world_size() > 1:
        flag = torch.tensor([float(finite)], device=loss.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MIN)
        finite = bool(flag.item())
    return finite


def _mean_over_processes(value: torch.Tensor) -> float:
    """The mean of the scalar ``value`` over all processes."""
    world = world_size()
    if world > 1:
        value = value.reshape(1).clone()
        dist.all_reduce(value)
        value = value / world
    return float(value)
