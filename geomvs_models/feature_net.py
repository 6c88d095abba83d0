"""TransMVSNet's feature pyramid: a 3-stage FPN whose outputs pass the Adaptive Receptive Field module.

The ARF module (the ``out1``/``out2``/``out3`` heads) is a stack of three deformable convolutions, so
every stage can widen or shrink its receptive field before the features are matched. Parameter names
and order follow the official release, so its ``feature.*`` checkpoint entries load with ``strict=True``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from geomvs.checks import check_shapes
from geomvs.precision import at_least_float32, autocast_disabled
from geomvs_models.deform_conv import DeformConv2d

__all__ = ["ConvBnReLU", "FeaturePyramid", "FeatureNet"]


class ConvBnReLU(nn.Module):
    """Conv2d (no bias) -> BatchNorm2d -> ReLU; keys ``conv.weight``, ``bn.*`` (the official ``Conv2d``).

    The convolution starts Xavier-uniform, as in the official code.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, padding: int = 0):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=padding, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        nn.init.xavier_uniform_(self.conv.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, C_in, H, W)` -> `(B, C_out, H', W')`."""
        return torch.relu(self.bn(self.conv(x)))


class FeaturePyramid(NamedTuple):
    """FeatureNet outputs, coarse to fine.

    Attributes:
        stage1: `(B, 4 c, H/4, W/4)`.
        stage2: `(B, 2 c, H/2, W/2)`.
        stage3: `(B, c, H, W)`, with c the base channels (8).
    """

    stage1: torch.Tensor
    stage2: torch.Tensor
    stage3: torch.Tensor


def _arf_head(channels: int, out_channels: int, first_kernel: int) -> nn.Sequential:
    """Conv block, then three DCNs with BN + ReLU between them (indices 0-7, as in the official code)."""
    return nn.Sequential(
        ConvBnReLU(channels, channels, first_kernel, padding=first_kernel // 2),
        DeformConv2d(channels, channels),
        nn.BatchNorm2d(channels),
        nn.ReLU(inplace=True),
        DeformConv2d(channels, channels),
        nn.BatchNorm2d(channels),
        nn.ReLU(inplace=True),
        DeformConv2d(channels, out_channels),
    )


class FeatureNet(nn.Module):
    """FPN over 3 scales with ARF heads: images -> features at 1/4, 1/2 and 1 of the image size.

    Args:
        base_channels: c; the encoder has c, 2c, 4c channels and the stages 4c, 2c, c (official 8).

    >>> net = FeatureNet().eval()
    >>> [tuple(f.shape) for f in net(torch.rand(2, 3, 32, 48))]
    [(2, 32, 8, 12), (2, 16, 16, 24), (2, 8, 32, 48)]
    """

    def __init__(self, base_channels: int = 8):
        super().__init__()
        c = base_channels
        self.conv0 = nn.Sequential(ConvBnReLU(3, c, 3, padding=1), ConvBnReLU(c, c, 3, padding=1))
        self.conv1 = nn.Sequential(
            ConvBnReLU(c, 2 * c, 5, stride=2, padding=2),
            ConvBnReLU(2 * c, 2 * c, 3, padding=1),
            ConvBnReLU(2 * c, 2 * c, 3, padding=1),
        )
        self.conv2 = nn.Sequential(
            ConvBnReLU(2 * c, 4 * c, 5, stride=2, padding=2),
            ConvBnReLU(4 * c, 4 * c, 3, padding=1),
            ConvBnReLU(4 * c, 4 * c, 3, padding=1),
        )
        # Registration order matches the official state_dict: out1, inner1, inner2, out2, out3.
        self.out1 = _arf_head(4 * c, 4 * c, first_kernel=1)
        self.inner1 = nn.Conv2d(2 * c, 4 * c, 1, bias=True)
        self.inner2 = nn.Conv2d(c, 4 * c, 1, bias=True)
        self.out2 = _arf_head(4 * c, 2 * c, first_kernel=3)
        self.out3 = _arf_head(4 * c, c, first_kernel=3)

    def forward(self, images: torch.Tensor) -> FeaturePyramid:
        """Features of each image.

        Args:
            images: shape `(B, 3, H, W)`, H and W multiples of 4: RGB in [0, 1].

        Returns:
            FeaturePyramid of `(B, 4c, H/4, W/4)`, `(B, 2c, H/2, W/2)`, `(B, c, H, W)`.

        Raises:
            ValueError: if the shape is wrong or H, W are not multiples of 4.
        """
        check_shapes({"images": (images, "B 3 H W")})
        height, width = images.shape[-2:]
        if height % 4 or width % 4:
            raise ValueError(f"images: expected H and W to be multiples of 4, got {(height, width)}")
        # 1. Encoder at 1, 1/2 and 1/4 resolution. The images are measurements, read in float32 whatever the
        # autocast: k / 255 does not fit bfloat16's 8 bits, and that rounding alone moves the finest features
        # by 7 % (relative L2, shipped weights); the first block's output takes the caller's precision.
        # Without a graph the whole net runs channels last: oneDNN's convolutions take it without reordering
        # (about 2x faster here than planar tensors, 3-7x for the narrow ones) and the deformable convolutions
        # gather pixel rows. A recorded graph stays planar: channels-last BatchNorm sums a channel's pixels across
        # threads, so its gradients would depend on the thread count (by 3e-3 of conv0's BN weight gradient,
        # against 7e-7 planar), and one process would not reproduce a distributed run.
        recorded = torch.is_grad_enabled() and (images.requires_grad or any(p.requires_grad for p in self.parameters()))
        layout = torch.contiguous_format if recorded else torch.channels_last
        with autocast_disabled(images):
            conv0 = self.conv0(at_least_float32(images).contiguous(memory_format=layout))
        conv1 = self.conv1(conv0)
        conv2 = self.conv2(conv1)
        # 2. Top-down pathway (nearest x2 upsampling + lateral 1x1 convolutions); an ARF head per level.
        stage1 = self.out1(conv2)
        top_down = _upsample2(conv2) + self.inner1(conv1)
        stage2 = self.out2(top_down)
        top_down = _upsample2(top_down) + self.inner2(conv0)
        stage3 = self.out3(top_down)
        # Planar out, as every consumer (transformer, warping) expects.
        return FeaturePyramid(*(stage.contiguous() for stage in (stage1, stage2, stage3)))


def _upsample2(x: torch.Tensor) -> torch.Tensor:
    # Nearest, as in the official code: bilinear differs from the reference outputs by ~4.
    return F.interpolate(x, scale_factor=2.0, mode="nearest")
