"""Validation: depth metrics of the finest stage on a held-out training-layout data set."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch.utils.data import DataLoader

from geomvs.metrics import depth_metrics
from geomvs_models.training.distributed import to_device

__all__ = ["validate"]


@torch.no_grad()
def validate(
    model: torch.nn.Module,
    dataset: torch.utils.data.Dataset,
    *,
    device: torch.device | str = "cpu",
    max_samples: int | None = None,
    autocast_dtype: torch.dtype | None = None,
    thresholds: Sequence[float] = (2.0, 4.0, 8.0),
) -> dict:
    """Depth metrics of the finest stage over a training-layout data set (model in eval mode, then restored).

    Pixels are pooled over the samples (``mask`` of the finest stage); errors are in depth units (mm for
    DTU), thresholds too, like the official ``thres2mm`` / ``thres4mm`` / ``thres8mm`` scores.

    Args:
        model: a :class:`~geomvs_models.transmvsnet.TransMVSNet` (anything whose official call returns
            ``{"depth": (B, H, W), ...}``).
        dataset: a :class:`~geomvs.data.DTUTrainDataset` (or one with its samples).
        device: where the samples go.
        max_samples: score the first this many samples (None: all).
        autocast_dtype: run the forward pass under ``torch.autocast`` in this dtype (None: full precision).
        thresholds: the error thresholds, in depth units.

    Returns:
        ``{"mae", "rmse", "within_threshold": {t: percent}, "num_valid", "samples"}``.

    Raises:
        ValueError: no sample has a valid ground-truth pixel.
    """
    was_training = model.training
    model.eval()
    count = len(dataset) if max_samples is None else min(len(dataset), max_samples)
    loader = DataLoader(torch.utils.data.Subset(dataset, range(count)), batch_size=1)
    abs_sum = square_sum = 0.0
    within = {float(t): 0.0 for t in thresholds}
    valid = 0
    try:
        for batch in loader:
            batch = to_device(batch, torch.device(device))
            with torch.autocast(batch["imgs"].device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
                outputs = model(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
            mask = batch["mask"]["stage3"] > 0.5
            if not mask.any():
                continue
            scores = depth_metrics(outputs["depth"].float(), batch["depth"]["stage3"], mask, thresholds=thresholds)
            n = scores.num_valid
            valid += n
            abs_sum += scores.mae * n
            square_sum += scores.rmse**2 * n
            for t, percent in scores.within_threshold.items():
                within[float(t)] += percent * n
    finally:
        model.train(was_training)
    if valid == 0:
        raise ValueError(f"validation: none of the {count} samples has a valid ground-truth pixel")
    return {"mae": abs_sum / valid, "rmse": math.sqrt(square_sum / valid),
            "within_threshold": {t: value / valid for t, value in within.items()}, "num_valid": valid,
            "samples": count}
