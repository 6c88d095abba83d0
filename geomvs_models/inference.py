"""TransMVSNet as a depth estimator: for :func:`geomvs.pipeline.predict_dataset` and for ``geomvs demo``.

Without a checkpoint both load the model shipped with this package (:func:`shipped_checkpoint`), trained
here on procedural scenes; it is not the published DTU model (see ``geomvs_models/weights/MODEL_CARD.md``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from geomvs.cameras import MultiViewCameras
from geomvs.pipeline import DepthEstimator
from geomvs_models.training.checkpoint import read_checkpoint
from geomvs_models.transmvsnet import TransMVSNet, TransMVSNetConfig

__all__ = ["SHIPPED_CHECKPOINT", "shipped_checkpoint", "load_transmvsnet", "transmvsnet_estimator",
           "transmvsnet_method"]

_log = logging.getLogger(__name__)

SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "transmvsnet_synthetic.ckpt"


def shipped_checkpoint() -> Path:
    """The path of the shipped TransMVSNet weights (trained on synthetic scenes; see the model card).

    Raises:
        FileNotFoundError: the package was installed without its weights.
    """
    if not SHIPPED_CHECKPOINT.is_file():
        raise FileNotFoundError(f"{SHIPPED_CHECKPOINT}: the shipped TransMVSNet weights are missing from this "
                                "installation; pass a checkpoint explicitly")
    return SHIPPED_CHECKPOINT


def load_transmvsnet(checkpoint: str | Path | None = None, *, device: str | torch.device = "cpu",
                     depth_chunk: int | None = None, num_depths: tuple[int, ...] | None = None,
                     interval_ratios: tuple[float, ...] | None = None) -> TransMVSNet:
    """TransMVSNet in eval mode with the weights of ``checkpoint`` (``strict=True``; None: the shipped ones).

    The model options saved with the checkpoint by ``geomvs train`` are used; files without them (the
    official ones) get the official configuration. ``depth_chunk`` (hypotheses warped at a time while
    building each cost volume; None: all) bounds the cost volumes' memory without changing the
    result (the peak of a forward is the finest stage's cost regularisation, which it leaves as is).

    ``num_depths`` and ``interval_ratios`` (one value per stage; None: the checkpoint's) change the depth
    search at inference, as the official test script's ``--ndepths`` and ``--depth_inter_r`` do: the
    weights do not depend on them (the cost regularisation is convolutional along depth), the depths do.

    Raises:
        ValueError: options that :class:`TransMVSNetConfig` refuses, named.
    """
    if checkpoint is None:
        checkpoint = shipped_checkpoint()
        _log.info("TransMVSNet weights: %s (trained on synthetic scenes, not the published DTU model)", checkpoint)
    state_dict, options = read_checkpoint(checkpoint)
    options = dict(options or {})
    search = {"depth_chunk": None if depth_chunk is None else int(depth_chunk),
              "num_depths": None if num_depths is None else tuple(int(d) for d in num_depths),
              "interval_ratios": None if interval_ratios is None else tuple(float(r) for r in interval_ratios)}
    options.update({name: value for name, value in search.items() if value is not None})
    config = TransMVSNetConfig(**options)
    model = TransMVSNet(config)
    model.load_state_dict(state_dict, strict=True)
    return model.to(device).eval()


def transmvsnet_estimator(checkpoint: str | Path | None = None, *, device: str | torch.device = "cpu",
                          **options) -> DepthEstimator:
    """TransMVSNet (:func:`load_transmvsnet`) as a :data:`~geomvs.pipeline.DepthEstimator`.

    The returned callable takes a batched official-layout sample and returns the finest stage's
    ``(depth, photometric_confidence)``, each `(B, H, W)`, on ``device``. ``options``: the keyword
    options of :func:`load_transmvsnet` (``depth_chunk``, ``num_depths``, ``interval_ratios``).
    """
    model = load_transmvsnet(checkpoint, device=device, **options)

    def estimate(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        proj = {key: value.to(device) for key, value in batch["proj_matrices"].items()}
        out = model(batch["imgs"].to(device), proj, batch["depth_values"].to(device))
        return out["depth"], out["photometric_confidence"]

    return estimate


def transmvsnet_method(checkpoint: str | Path | None = None, *, device: str | torch.device = "cpu", **options):
    """TransMVSNet (:func:`load_transmvsnet`) as a :data:`geomvs.demo.DemoMethod`.

    The callable maps ``(images (1, V, 3, H, W), cameras, depth_min (1,), depth_max (1,))`` to the finest
    stage's ``(depth, confidence)``, each `(1, H, W)`, through :meth:`TransMVSNet.estimate`. ``options``: as
    for :func:`transmvsnet_estimator`.
    """
    model = load_transmvsnet(checkpoint, device=device, **options)

    def estimate(images: torch.Tensor, cameras: MultiViewCameras, depth_min: torch.Tensor, depth_max: torch.Tensor):
        out = model.estimate(images.to(device), cameras.to(device), depth_min.to(device), depth_max.to(device))
        return out.depth, out.confidence

    return estimate
