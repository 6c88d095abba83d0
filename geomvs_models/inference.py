"""TransMVSNet as a depth estimator (:class:`geomvs.apps.estimators.Estimator`) for ``geomvs predict``, ``demo``.

Without a checkpoint both load the model shipped with this package (:func:`shipped_checkpoint`), trained
here on procedural scenes; it is not the published DTU model (see ``geomvs_models/weights/MODEL_CARD.md``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from geomvs.apps.estimators import DepthEstimate, Estimator
from geomvs.cameras import MultiViewCameras
from geomvs_models.training.checkpoint import read_checkpoint
from geomvs_models.transmvsnet import TransMVSNet, TransMVSNetConfig

__all__ = ["SHIPPED_CHECKPOINT", "CONFIDENCES", "shipped_checkpoint", "load_transmvsnet", "transmvsnet_estimator",
           "add_transmvsnet_arguments"]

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


def transmvsnet_estimator(
    checkpoint: str | Path | None = None,
    *,
    device: str | torch.device = "cpu",
    depth_chunk: int | None = None,
    stage_depths: tuple[int, ...] | None = None,
    interval_ratios: tuple[float, ...] | None = None,
    confidence: str = "official",
) -> Estimator:
    """TransMVSNet (:func:`load_transmvsnet`) as a :class:`geomvs.apps.estimators.Estimator`.

    The estimator maps ``(images (B, V, 3, H, W), cameras, depth_min (B,), depth_max (B,))`` to the finest
    stage's depth and a confidence, ``DepthEstimate(depth, confidence, stage_confidences)``, each `(B, H, W)` on
    ``device`` (the stages' own confidences at 1/4, 1/2 and full resolution), through
    :meth:`TransMVSNet.estimate`: stage cameras are the full-resolution ones scaled by 1/4, 1/2, 1, and the
    base interval is ``(depth_max - depth_min) / base_depths`` (192), which is exactly what the official call
    computes from a loader's 192 ``depth_values`` and its per-stage ``proj_matrices``.

    Args:
        checkpoint: weights (None: the shipped ones).
        device: where the model runs.
        depth_chunk: hypotheses warped at a time per cost volume (None: all); the same depth.
        stage_depths: hypotheses per stage (None: the checkpoint's; officially 48, 32, 8).
        interval_ratios: each stage's hypothesis spacing in base intervals (None: the checkpoint's).
        confidence: ``"official"``: the product of the stages' confidences that the official ``test.py`` saves
            (:attr:`TransMVSNetOutput.official_confidence`), which the official fusion thresholds expect;
            ``"finest"``: the finest stage's alone.

    Raises:
        ValueError: options that :class:`TransMVSNetConfig` refuses, named (before any file is read).
    """
    search = {"depth_chunk": depth_chunk, "num_depths": stage_depths, "interval_ratios": interval_ratios}
    search = {name: tuple(value) if isinstance(value, (list, tuple)) else value
              for name, value in search.items() if value is not None}
    _check_search(search)
    if confidence not in CONFIDENCES:
        raise ValueError(f"--confidence (confidence): expected one of {', '.join(CONFIDENCES)}, got {confidence!r}")
    model = load_transmvsnet(checkpoint, device=device, **search)

    def estimate(images: torch.Tensor, cameras: MultiViewCameras, depth_min: torch.Tensor,
                 depth_max: torch.Tensor) -> DepthEstimate:
        out = model.estimate(images.to(device), cameras.to(device), depth_min.to(device), depth_max.to(device))
        return DepthEstimate(out.depth, out.official_confidence if confidence == "official" else out.confidence,
                             tuple(stage.confidence for stage in out.stages))

    return estimate


CONFIDENCES = ("official", "finest")
"""The confidences the TransMVSNet estimator can give (see :func:`transmvsnet_estimator`)."""

_FLAG_OF = {"depth_chunk": "--depth-chunk", "num_depths": "--stage-depths", "interval_ratios": "--interval-ratios"}


def _check_search(search: dict) -> None:
    """The search options alone, so that only their own errors are blamed on them (named as flag and option)."""
    if search.get("depth_chunk") is not None and search["depth_chunk"] < 1:
        raise ValueError(f"--depth-chunk (depth_chunk): expected a positive integer, got {search['depth_chunk']}")
    stage_options = {name: value for name, value in search.items() if name != "depth_chunk"}
    try:
        TransMVSNetConfig(**stage_options)
    except ValueError as error:
        names = " / ".join(_FLAG_OF[name] for name in stage_options)
        raise ValueError(f"{names}: {error}") from error


def add_transmvsnet_arguments(parser) -> None:
    """The flags of :func:`transmvsnet_estimator` (each ``dest`` is its option's name)."""
    parser.add_argument("--checkpoint", help="TransMVSNet weights (default: the shipped ones, trained on synthetic "
                        "scenes)")
    parser.add_argument("--depth-chunk", type=int, help="hypotheses warped at a time per cost volume; bounds the "
                        "cost volume's memory, same depth (default: all at once)")
    parser.add_argument("--stage-depths", type=int, nargs=3, metavar="D",
                        help="hypotheses per stage, coarse to fine (default: the checkpoint's, officially 48 32 8)")
    parser.add_argument("--interval-ratios", type=float, nargs=3, metavar="R",
                        help="each stage's hypothesis spacing in base intervals (default: the checkpoint's, "
                        "officially 4 1 0.5)")
    parser.add_argument("--confidence", choices=CONFIDENCES,
                        help="official: the product of the three stages' confidences, as the official test.py "
                        "saves it and its fusion thresholds expect; finest: the finest stage's alone (default: "
                        "official)")
