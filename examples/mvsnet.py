"""An MVSNet (Yao et al., ECCV 2018) written on geomvs's public ops, as a third ``geomvs`` estimator.

The geometry is geomvs's: stage cameras, uniform hypotheses, the masked variance volume built view by view,
the expectation and MVSNet's confidence. What is left is the learned part: a feature CNN at 1/4 resolution
and a 3D CNN over the cost. ``register`` adds it to a :class:`geomvs.apps.estimators.Registry`
(``geomvs demo --methods mvsnet`` once it is registered, e.g. as a ``geomvs.plugins`` entry point).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

import geomvs
from geomvs.apps.estimators import DepthEstimate, Registry


def _conv(cin: int, cout: int, *, stride: int = 1, dims: int = 2) -> nn.Sequential:
    conv, norm = (nn.Conv2d, nn.BatchNorm2d) if dims == 2 else (nn.Conv3d, nn.BatchNorm3d)
    return nn.Sequential(conv(cin, cout, 3, stride, 1, bias=False), norm(cout), nn.ReLU(inplace=True))


class MVSNet(nn.Module):
    """Features at 1/4 resolution -> masked variance volume -> 3D CNN -> soft-argmin depth."""

    def __init__(self, channels: int = 8, num_depths: int = 48):
        super().__init__()
        self.num_depths = num_depths
        self.features = nn.Sequential(_conv(3, channels), _conv(channels, channels, stride=2),
                                      _conv(channels, channels, stride=2), nn.Conv2d(channels, channels, 3, 1, 1))
        self.regularize = nn.Sequential(_conv(channels, channels, dims=3), _conv(channels, channels, dims=3),
                                        nn.Conv3d(channels, 1, 3, 1, 1))

    def forward(self, images, cameras, depth_min, depth_max) -> DepthEstimate:
        """Images `(B, V, 3, H, W)`, cameras B x V at H x W, depth range `(B,)` -> depth, confidence `(B, H, W)`."""
        batch, views, _, height, width = images.shape
        features = self.features(images.flatten(0, 1)).unflatten(0, (batch, views))  # (B, V, C, H/4, W/4)
        stage = cameras.scaled(0.25)
        hypotheses = geomvs.uniform_hypotheses(depth_min, depth_max, self.num_depths,
                                               height=stage.height, width=stage.width)
        cost = geomvs.variance_volume(features[:, 0], features[:, 1:], hypotheses, stage.pixel_transforms()[:, 1:])
        prob = F.softmax(self.regularize(cost.volume)[:, 0], dim=1)  # (B, D, H/4, W/4)
        depth = geomvs.soft_argmin(prob, hypotheses)
        confidence = geomvs.mvsnet_confidence(prob)
        full = (height, width)
        return DepthEstimate(geomvs.upsample_depth(depth, *full, convention="corner"),
                             geomvs.upsample_depth(confidence, *full, convention="corner"))


def mvsnet_estimator(*, checkpoint: str | None = None, device: str = "cpu"):
    """An :class:`~geomvs.apps.estimators.Estimator`: a trained ``MVSNet`` (``checkpoint``: its state dict)."""
    model = MVSNet()
    if checkpoint is not None:
        model.load_state_dict(torch.load(checkpoint, map_location="cpu", weights_only=True))
    model = model.to(device).eval()

    def estimate(images, cameras, depth_min, depth_max) -> DepthEstimate:
        return model(images.to(device), cameras.to(device), depth_min.to(device), depth_max.to(device))

    return estimate


def register(registry: Registry) -> None:
    """Add ``mvsnet`` and its flag ``--checkpoint``."""

    def flags(parser):
        parser.add_argument("--checkpoint", help="MVSNet weights (a state dict saved with torch.save)")

    registry.add_estimator("mvsnet", mvsnet_estimator, add_arguments=flags, summary="MVSNet on geomvs ops")
