"""Training in one process or several (``torch.distributed``): DDP, batches on the device, and the training step.

Under ``torchrun`` (``WORLD_SIZE`` > 1) every process trains a ``DistributedDataParallel`` copy of the
model on its share of each batch order: gloo on CPU, NCCL on GPU (one GPU per process, ``LOCAL_RANK``;
the device and the process group are :mod:`geomvs.apps.distributed`'s, which ``predict`` and ``fuse`` share).
DDP averages the gradients; the step agrees on the loss's finiteness and on the logged loss (the mean)
over all processes, so every process raises or steps together.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.distributed as dist

from geomvs.apps.distributed import world_size
from geomvs_models.losses import transmvsnet_loss
from geomvs_models.training.config import STAGES
from geomvs_models.transmvsnet import StageOutput, TransMVSNetOutput

__all__ = ["distributed_model", "to_device", "from_official_dict", "training_step"]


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
