"""TransMVSNet (Ding et al., CVPR 2022), composed of geomvs ops.

The default configuration is the official DTU release (``transmvsnet_dtu``): its ``state_dict`` has the
official keys, so a published checkpoint loads with ``strict=True`` and gives the official outputs.

Forward, in the paper's steps:

1. FPN features of every view at 1/4, 1/2 and 1 of the image (with the deformable ARF module).
2. The Feature Matching Transformer on the 1/4 features; the pathway carries them to the finer stages.
3. Per stage: depth hypotheses (uniform at stage 1, around the upsampled previous depth later), source
   features warped onto the reference view, pairwise correlation, aggregated over views with per-pixel
   view weights (learned at stage 1 and reused), 3D regularisation, softmax, winner-take-all depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from geomvs.cameras import MultiViewCameras
from geomvs.checks import check_shapes
from geomvs.cost import correlation_volume
from geomvs.hypotheses import cascade_hypotheses, resize_hypotheses, uniform_hypotheses, upsample_depth
from geomvs.precision import autocast_disabled
from geomvs.regression import cascade_confidence, max_probability, winner_take_all
from geomvs_models.cost_regularization import CostRegNet, PixelwiseNet
from geomvs_models.feature_net import FeatureNet
from geomvs_models.fmt import FMTWithPathway

__all__ = [
    "TransMVSNetConfig",
    "StageOutput",
    "TransMVSNetOutput",
    "TransMVSNet",
    "transmvsnet_dtu",
    "transmvsnet_paper",
]

STAGE_SCALES = (0.25, 0.5, 1.0)


@dataclass(frozen=True)
class TransMVSNetConfig:
    """TransMVSNet hyper-parameters.

    Attributes:
        num_depths: hypotheses per stage (48, 32, 8).
        interval_ratios: stage interval as a multiple of the base interval
            (official DTU scripts 4, 1, 0.5; the paper 4, 2, 1).
        base_depths: the base interval is ``(depth_max - depth_min) / base_depths`` (192, the length of the
            official ``depth_values``).
        cost_channels: CostRegNet base channels per stage (not shared).
        view_weighting: ``"learned"`` (the official per-pixel network at stage 1, reused at stages 2 and 3)
            or ``"max"`` (the paper: each view weighted by its maximum correlation, at every stage).
        detach_depth: stop gradients through the depth passed to the next stage (official "detach").
        clamp_hypotheses: clamp cascade hypotheses to the depth range (the official code does not).
        depth_chunk: hypotheses warped at a time when building cost volumes (bounds memory; same result).
    """

    num_depths: tuple[int, ...] = (48, 32, 8)
    interval_ratios: tuple[float, ...] = (4.0, 1.0, 0.5)
    base_depths: int = 192
    cost_channels: tuple[int, ...] = (8, 8, 8)
    view_weighting: Literal["learned", "max"] = "learned"
    detach_depth: bool = True
    clamp_hypotheses: bool = False
    depth_chunk: int | None = None

    def __post_init__(self) -> None:
        stages = len(STAGE_SCALES)
        for name in ("num_depths", "interval_ratios", "cost_channels"):
            if len(getattr(self, name)) != stages:
                raise ValueError(f"{name}: expected {stages} values (one per stage), got {getattr(self, name)}")
        if any(d < 2 or d % 8 for d in self.num_depths):
            raise ValueError(
                f"num_depths: expected multiples of 8 (the 3D U-Net halves D three times), got {self.num_depths}"
            )
        if self.view_weighting not in ("learned", "max"):
            raise ValueError(f"view_weighting: expected 'learned' or 'max', got {self.view_weighting!r}")


class StageOutput(NamedTuple):
    """One stage's result (h, w: the stage resolution; S = V - 1 source views).

    Attributes:
        depth: `(B, h, w)` winner-take-all depth.
        confidence: `(B, h, w)` maximum probability.
        prob_volume: `(B, D, h, w)` softmax over hypotheses.
        hypotheses: `(B, D, h, w)` per-pixel depth hypotheses.
        logits: `(B, D, h, w)` CostRegNet output before the softmax.
        view_weights: `(B, S, h, w)` per-pixel source-view weights used.
    """

    depth: torch.Tensor
    confidence: torch.Tensor
    prob_volume: torch.Tensor
    hypotheses: torch.Tensor
    logits: torch.Tensor
    view_weights: torch.Tensor


class TransMVSNetOutput(NamedTuple):
    """All stages, coarse to fine; ``depth`` and ``confidence`` are the finest stage's."""

    stages: tuple[StageOutput, ...]

    @property
    def depth(self) -> torch.Tensor:
        """The finest stage's winner-take-all depth, `(B, h, w)`."""
        return self.stages[-1].depth

    @property
    def confidence(self) -> torch.Tensor:
        """The finest stage's maximum probability, `(B, h, w)`."""
        return self.stages[-1].confidence

    @property
    def official_confidence(self) -> torch.Tensor:
        """The confidence the official ``test.py`` saves, `(B, h, w)`: every stage's, resized and multiplied.

        ``conf3 * resize(conf1) * resize(conf2)`` (:func:`geomvs.regression.cascade_confidence`), the quantity the
        official fusion thresholds are set for.
        """
        return cascade_confidence([stage.confidence for stage in self.stages])

    def as_official_dict(self) -> dict:
        """The official output layout: ``out['stage1']...`` dicts and the last stage at the top level."""
        outputs: dict = {}
        for index, stage in enumerate(self.stages):
            entry = {
                "depth": stage.depth,
                "photometric_confidence": stage.confidence,
                "prob_volume": stage.prob_volume,
                "depth_values": stage.hypotheses,
                "prob_volume_pre": stage.logits,
                "view_weights": stage.view_weights,
            }
            outputs[f"stage{index + 1}"] = entry
            outputs.update(entry)
        return outputs


class DepthNet(nn.Module):
    """One stage's depth estimation; holds the learned view-weight network (official name and keys)."""

    def __init__(self, view_weighting: str):
        super().__init__()
        self.view_weighting = view_weighting
        if view_weighting == "learned":
            self.pixel_wise_net = PixelwiseNet()

    def forward(
        self,
        features: torch.Tensor,
        cameras: MultiViewCameras,
        hypotheses: torch.Tensor,
        regularization: nn.Module,
        view_weights: torch.Tensor | None,
        depth_chunk: int | None,
    ) -> StageOutput:
        """One stage's :class:`StageOutput`, from the regularised correlation volume over ``hypotheses``.

        Features `(B, V, C, h, w)`, cameras at (h, w), hypotheses `(B, D, h, w)`; view_weights
        `(B, S, h, w)` to reuse, or None to compute them.
        """
        if view_weights is None:
            view_weights = self.pixel_wise_net if self.view_weighting == "learned" else "max"
        transforms = cameras.pixel_transforms()[:, 1:]
        cost = correlation_volume(
            features[:, 0], features[:, 1:], hypotheses, transforms, view_weights=view_weights, depth_chunk=depth_chunk
        )
        # The regularisation and the softmax in float32 whatever the autocast: the volume's signal is the small
        # difference between neighbouring hypotheses, which bfloat16's 8 bits round away, and bfloat16
        # probabilities tie, which flips the winner (see geomvs.precision).
        with autocast_disabled(cost.volume):
            logits = regularization(cost.volume[:, None])[:, 0]
            prob_volume = torch.softmax(logits, dim=1)
        depth = winner_take_all(prob_volume, hypotheses)
        confidence = max_probability(prob_volume.detach())
        return StageOutput(depth, confidence, prob_volume, hypotheses, logits, cost.view_weights)


class TransMVSNet(nn.Module):
    """TransMVSNet; ``TransMVSNet()`` is the official DTU configuration.

    Two calls:

    * ``model(imgs, proj_matrices, depth_values)``: the official call and output dict (see :meth:`forward`).
    * ``model.estimate(images, cameras, depth_min, depth_max)``: geomvs types in, :class:`TransMVSNetOutput` out.

    Image height and width must be multiples of 32.
    """

    def __init__(self, config: TransMVSNetConfig | None = None):
        super().__init__()
        self.config = config or TransMVSNetConfig()
        self.feature = FeatureNet()
        self.FMT_with_pathway = FMTWithPathway()
        self.cost_regularization = nn.ModuleList(CostRegNet(1, c) for c in self.config.cost_channels)
        self.DepthNet = DepthNet(self.config.view_weighting)

    def forward(self, imgs: torch.Tensor, proj_matrices: dict, depth_values: torch.Tensor) -> dict:
        """The official call.

        Args:
            imgs: shape `(B, V, 3, H, W)`: RGB in [0, 1], view 0 the reference.
            proj_matrices: ``{"stage1": (B, V, 2, 4, 4), "stage2": ..., "stage3": ...}``, the official layout
                with each stage's intrinsics (1/4, 1/2, 1 of the image).
            depth_values: shape `(B, N)`: the official depth samples; only the first, the last and N are used
                (range ``[first, last]``, base interval ``(last - first) / N``).

        Returns:
            The official dict: ``out["stage1"]`` .. ``out["stage3"]``, each with ``depth``,
            ``photometric_confidence``, ``prob_volume``, ``depth_values``, ``prob_volume_pre``,
            ``view_weights``, and the finest stage's entries at the top level.
        """
        dims = check_shapes({"imgs": (imgs, "B V 3 H W"), "depth_values": (depth_values, "B N")})
        height, width = dims["H"], dims["W"]
        stage_cameras = []
        for index, scale in enumerate(STAGE_SCALES):
            key = f"stage{index + 1}"
            if key not in proj_matrices:
                raise ValueError(f"proj_matrices: expected keys stage1..stage{len(STAGE_SCALES)}, missing {key!r}")
            check_shapes({f"proj_matrices[{key!r}]": (proj_matrices[key], "B V 2 4 4")}, dims)
            size = (round(height * scale), round(width * scale))
            stage_cameras.append(MultiViewCameras.from_proj_matrices(proj_matrices[key], *size))
        depth_min, depth_max = depth_values[:, 0], depth_values[:, -1]
        return self._run(imgs, stage_cameras, depth_min, depth_max, dims["N"]).as_official_dict()

    def estimate(
        self,
        images: torch.Tensor,
        cameras: MultiViewCameras,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
    ) -> TransMVSNetOutput:
        """Depth of the reference view (view 0) from geomvs types.

        Args:
            images: shape `(B, V, 3, H, W)`: RGB in [0, 1].
            cameras: cameras of those images (H x W intrinsics); stage cameras are derived with the
                MVSNet "corner" scaling.
            depth_min: shape `(B,)`.
            depth_max: shape `(B,)`.

        Returns:
            :class:`TransMVSNetOutput`.
        """
        dims = check_shapes(
            {"images": (images, "B V 3 H W"), "depth_min": (depth_min, "B"), "depth_max": (depth_max, "B")},
            {"B": cameras.batch_size, "V": cameras.num_views},
        )
        if (cameras.height, cameras.width) != (dims["H"], dims["W"]):
            raise ValueError(
                f"cameras: intrinsics are for {cameras.height}x{cameras.width} but images are {dims['H']}x{dims['W']}"
            )
        stage_cameras = [cameras.scaled(scale) for scale in STAGE_SCALES]
        return self._run(images, stage_cameras, depth_min, depth_max, self.config.base_depths)

    def _run(
        self,
        images: torch.Tensor,
        stage_cameras: list[MultiViewCameras],
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        base_depths: int,
    ) -> TransMVSNetOutput:
        batch, views, _, height, width = images.shape
        if height % 32 or width % 32:
            raise ValueError(f"images: height and width must be multiples of 32, got {height}x{width}")
        if views < 2:
            raise ValueError(f"images: expected a reference and at least one source view, got V={views}")
        config = self.config

        # 1-2. features of every view, transformed by the FMT and carried down the pathway.
        features = list(self.FMT_with_pathway(*self._features(images)))

        # The official code takes the base interval from batch element 0 in double precision; a shared
        # range keeps that arithmetic exactly, a per-sample range uses each sample's own interval.
        intervals = (depth_max.double() - depth_min.double()) / base_depths
        base_interval: torch.Tensor | float = (
            float(intervals[0]) if bool((intervals == intervals[0]).all()) else intervals.to(depth_min.dtype)
        )

        stages = []
        depth, view_weights = None, None
        for index, cameras in enumerate(stage_cameras):
            # Each stage's features are dropped as its stage starts (the stage holds them till its end), so the
            # finished stages' are freed before the finer stages' peaks.
            stage_features, features[index] = features[index], None
            stage_height, stage_width = stage_features.shape[-2:]
            num_depths = config.num_depths[index]
            # 3. hypotheses: uniform at stage 1, then around the previous depth upsampled to the image size
            # and resized to this stage, as the official code orders it.
            if depth is None:
                hypotheses = uniform_hypotheses(
                    depth_min, depth_max, num_depths, height=stage_height, width=stage_width
                )
            else:
                previous = depth.detach() if config.detach_depth else depth
                previous = upsample_depth(previous, height, width)
                clamp = (depth_min, depth_max) if config.clamp_hypotheses else None
                interval = config.interval_ratios[index] * base_interval
                hypotheses = cascade_hypotheses(previous, num_depths, interval, clamp=clamp)
                hypotheses = resize_hypotheses(hypotheses, stage_height, stage_width)
            if view_weights is not None:
                view_weights = F.interpolate(view_weights, size=(stage_height, stage_width), mode="nearest")
            stage = self.DepthNet(
                stage_features, cameras, hypotheses, self.cost_regularization[index], view_weights, config.depth_chunk
            )
            stages.append(stage)
            depth = stage.depth
            if config.view_weighting == "learned":
                view_weights = stage.view_weights
        return TransMVSNetOutput(tuple(stages))

    def _features(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """FPN features of every view, each `(B, V, C_s, h_s, w_s)`.

        Views run one at a time, as in the official code: BatchNorm sees the batches it was trained with,
        and only one view's full-resolution intermediates are alive at once (a batch of all views would
        hold V times as much memory at 512x640 for no speed gain on CPU).
        """
        per_view = [self.feature(images[:, view]) for view in range(images.shape[1])]
        return tuple(torch.stack(level, dim=1) for level in zip(*per_view))


def transmvsnet_dtu(**overrides) -> TransMVSNet:
    """The official DTU configuration (interval ratios 4, 1, 0.5; learned view weights)."""
    return TransMVSNet(TransMVSNetConfig(**overrides))


def transmvsnet_paper(**overrides) -> TransMVSNet:
    """The paper's variant: interval ratios 4, 2, 1 and max-correlation view weights."""
    options = {"interval_ratios": (4.0, 2.0, 1.0), "view_weighting": "max"} | overrides
    return TransMVSNet(TransMVSNetConfig(**options))
