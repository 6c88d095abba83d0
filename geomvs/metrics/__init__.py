"""Evaluation metrics: depth-map errors over a mask, and point-cloud scores (DTU, Tanks and Temples).

Depth metrics take torch tensors and pool over every valid pixel of the batch; point-cloud
metrics take numpy arrays. Both return NamedTuples of Python floats.
"""

from geomvs.metrics.depth import (
    BlendedMVSMetrics,
    DepthMetrics,
    blendedmvs_metrics,
    blendedmvs_metrics_per_sample,
    depth_metrics,
    depth_metrics_per_sample,
)
from geomvs.metrics.pointcloud import (
    DTUScores,
    FScore,
    ObservationMask,
    downsample_mask,
    downsample_points,
    dtu_scores,
    fscore,
    nearest_distances,
)

__all__ = [
    "BlendedMVSMetrics",
    "DepthMetrics",
    "blendedmvs_metrics",
    "blendedmvs_metrics_per_sample",
    "depth_metrics",
    "depth_metrics_per_sample",
    "DTUScores",
    "FScore",
    "ObservationMask",
    "downsample_mask",
    "downsample_points",
    "dtu_scores",
    "fscore",
    "nearest_distances",
]
