"""geomvs_models: TransMVSNet built on the geomvs geometry layer.

>>> model = TransMVSNet()          # the official DTU configuration
>>> sorted(model.state_dict())[:1]
['DepthNet.pixel_wise_net.conv0.bn.bias']
"""

from geomvs_models.checkpoint import convert_checkpoint, load_checkpoint
from geomvs_models.losses import focal_loss, transmvsnet_loss
from geomvs_models.transmvsnet import (
    StageOutput,
    TransMVSNet,
    TransMVSNetConfig,
    TransMVSNetOutput,
    transmvsnet_dtu,
    transmvsnet_paper,
)

__all__ = [
    "convert_checkpoint",
    "load_checkpoint",
    "focal_loss",
    "transmvsnet_loss",
    "StageOutput",
    "TransMVSNet",
    "TransMVSNetConfig",
    "TransMVSNetOutput",
    "transmvsnet_dtu",
    "transmvsnet_paper",
]
