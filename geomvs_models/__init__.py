"""geomvs_models: TransMVSNet built on the geomvs geometry layer.

Every part is its own module and usable alone: ``deform_conv`` (DCNv2 in PyTorch), ``feature_net``
(FPN + ARF), ``attention`` / ``fmt`` (linear attention, the Feature Matching Transformer and its
pathway), ``cost_regularization`` (CostRegNet, the per-pixel view-weight net), ``slab_conv`` (3D
convolutions over slabs of the volume: bounded CPU memory, the same output), ``losses`` (focal
loss), ``checkpoint`` (the official state_dict layout), ``transmvsnet`` (the model), ``training`` (the
train loop, checkpoint files read and written atomically, exact resume), ``inference`` (the
``geomvs predict`` estimator), ``plugin`` (what this package adds to the ``geomvs`` command: the
``transmvsnet`` estimator and ``geomvs train``, through the ``geomvs.plugins`` entry point).

>>> model = TransMVSNet()          # the official DTU configuration
>>> sorted(model.state_dict())[:1]
['DepthNet.pixel_wise_net.conv0.bn.bias']
"""

from geomvs_models.attention import ATTENTIONS, linear_attention, linear_attention_einsum, softmax_attention
from geomvs_models.checkpoint import convert_checkpoint
from geomvs_models.cost_regularization import CostRegNet, PixelwiseNet
from geomvs_models.deform_conv import DeformConv2d, modulated_deform_conv2d
from geomvs_models.feature_net import FeatureNet, FeaturePyramid
from geomvs_models.fmt import FMT, FMTFeatures, FMTWithPathway
from geomvs_models.losses import focal_loss, transmvsnet_loss
from geomvs_models.slab_conv import conv3d_slabs, conv_transpose3d_slabs
from geomvs_models.training import TrainConfig, TrainResult, load_checkpoint, train
from geomvs_models.transmvsnet import (
    StageOutput,
    TransMVSNet,
    TransMVSNetConfig,
    TransMVSNetOutput,
    transmvsnet_dtu,
    transmvsnet_paper,
)

__all__ = [
    "ATTENTIONS",
    "linear_attention",
    "linear_attention_einsum",
    "softmax_attention",
    "CostRegNet",
    "PixelwiseNet",
    "conv3d_slabs",
    "conv_transpose3d_slabs",
    "DeformConv2d",
    "modulated_deform_conv2d",
    "FeatureNet",
    "FeaturePyramid",
    "FMT",
    "FMTFeatures",
    "FMTWithPathway",
    "convert_checkpoint",
    "load_checkpoint",
    "focal_loss",
    "transmvsnet_loss",
    "TrainConfig",
    "TrainResult",
    "train",
    "StageOutput",
    "TransMVSNet",
    "TransMVSNetConfig",
    "TransMVSNetOutput",
    "transmvsnet_dtu",
    "transmvsnet_paper",
]
