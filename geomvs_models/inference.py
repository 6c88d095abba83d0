"""TransMVSNet as a depth estimator for :func:`geomvs.pipeline.predict_dataset`."""

from __future__ import annotations

from pathlib import Path

import torch

from geomvs.pipeline import DepthEstimator
from geomvs_models.checkpoint import load_checkpoint
from geomvs_models.transmvsnet import TransMVSNet

__all__ = ["transmvsnet_estimator"]


def transmvsnet_estimator(checkpoint: str | Path | None = None, *, device: str = "cpu") -> DepthEstimator:
    """The official DTU TransMVSNet, optionally loaded from a checkpoint (``strict=True``), in eval mode.

    The returned callable takes a batched official-layout sample and returns the finest stage's
    ``(depth, photometric_confidence)``, each `(B, H, W)`.
    """
    model = TransMVSNet()
    if checkpoint is not None:
        model.load_state_dict(load_checkpoint(checkpoint), strict=True)
    model = model.to(device).eval()

    def estimate(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        proj = {key: value.to(device) for key, value in batch["proj_matrices"].items()}
        out = model(batch["imgs"].to(device), proj, batch["depth_values"].to(device))
        return out["depth"], out["photometric_confidence"]

    return estimate
