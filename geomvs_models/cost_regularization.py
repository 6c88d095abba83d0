"""3D regularisation of the cost volume: CasMVSNet's U-Net ``CostRegNet`` and the per-pixel view-weight net.

Parameter names follow the official TransMVSNet release so its checkpoints load with ``strict=True``. The
convolutions run through :mod:`geomvs_models.slab_conv`: on CPU in float32 on oneDNN (PyTorch would unfold one
volume on its 10-30x slower kernel), and over slabs of the volume where a kernel would reorder or unfold it
whole: the same output, a fraction of the memory.
"""

from __future__ import annotations

import torch
from torch import nn

from geomvs_models.slab_conv import SlabConv3d, SlabConvTranspose3d

__all__ = ["ConvBnReLU3d", "DeconvBnReLU3d", "CostRegNet", "PixelwiseNet"]


class ConvBnReLU3d(nn.Module):
    """Conv3d (no bias) -> BatchNorm3d -> ReLU; keys ``conv.*``, ``bn.*``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, padding: int = 1):
        super().__init__()
        self.conv = SlabConv3d(in_channels, out_channels, kernel_size, stride=stride, padding=padding, bias=False)
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``relu(bn(conv(x)))``: `(B, in_channels, D, H, W)` to `(B, out_channels, D', H', W')`."""
        # In place: BatchNorm's backward needs its input, not its output, so this saves a volume.
        return _batch_norm(self.bn, self.conv(x)).relu_()


class DeconvBnReLU3d(nn.Module):
    """ConvTranspose3d (stride 2, no bias) -> BatchNorm3d -> ReLU, doubling D, H and W."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = SlabConvTranspose3d(
            in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=False
        )
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``relu(bn(deconv(x)))``: `(B, in_channels, D, H, W)` to `(B, out_channels, 2D, 2H, 2W)`."""
        # In place: BatchNorm's backward needs its input, not its output, so this saves a volume.
        return _batch_norm(self.bn, self.conv(x)).relu_()


def _batch_norm(bn: nn.BatchNorm3d, volume: torch.Tensor) -> torch.Tensor:
    """``bn(volume)``; in place on CPU where it normalises with its running statistics and no graph records it.

    The same kernel writing into its input (it maps each value on its own), so the same floats, and the
    convolution's output and the normalised one are not both alive: one volume fewer at the peak.
    """
    recorded = torch.is_grad_enabled() and (volume.requires_grad or any(p.requires_grad for p in bn.parameters()))
    # CPU only (on CUDA ``bn`` runs cuDNN's kernel, whose floats this one need not reproduce), and in the
    # statistics' type (a reduced-precision volume under autocast goes through ``bn``'s mixed-type kernel).
    if (
        bn.training
        or bn.running_mean is None
        or recorded
        or volume.device.type != "cpu"
        or volume.dtype != bn.running_mean.dtype
    ):
        return bn(volume)
    torch.ops.aten.native_batch_norm.out(
        volume, bn.weight, bn.bias, bn.running_mean, bn.running_var, False, 0.0, bn.eps,
        out=volume, save_mean=volume.new_empty(0), save_invstd=volume.new_empty(0),
    )
    return volume


class CostRegNet(nn.Module):
    """Three-level 3D U-Net from a similarity volume to one logit per hypothesis.

    Args:
        in_channels: channels of the input volume (1 for TransMVSNet's correlation).
        base_channels: width of the first level (8 in the official configuration).

    Shapes:
        input `(B, in_channels, D, H, W)` with D, H, W divisible by 8; output `(B, 1, D, H, W)` logits.
    """

    def __init__(self, in_channels: int = 1, base_channels: int = 8):
        super().__init__()
        c = base_channels
        self.conv0 = ConvBnReLU3d(in_channels, c)
        self.conv1 = ConvBnReLU3d(c, 2 * c, stride=2)
        self.conv2 = ConvBnReLU3d(2 * c, 2 * c)
        self.conv3 = ConvBnReLU3d(2 * c, 4 * c, stride=2)
        self.conv4 = ConvBnReLU3d(4 * c, 4 * c)
        self.conv5 = ConvBnReLU3d(4 * c, 8 * c, stride=2)
        self.conv6 = ConvBnReLU3d(8 * c, 8 * c)
        self.conv7 = DeconvBnReLU3d(8 * c, 4 * c)
        self.conv9 = DeconvBnReLU3d(4 * c, 2 * c)
        self.conv11 = DeconvBnReLU3d(2 * c, c)
        self.prob = SlabConv3d(c, 1, 3, stride=1, padding=1, bias=False)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """Logits `(B, 1, D, H, W)` for a volume `(B, in_channels, D, H, W)`."""
        conv0 = self.conv0(volume)
        conv2 = self.conv2(self.conv1(conv0))
        conv4 = self.conv4(self.conv3(conv2))
        x = self.conv6(self.conv5(conv4))
        # Each skip is dropped once added, so (without a graph holding it) the finest one, a volume of the
        # input's size x base_channels, is freed before the probability conv.
        x, conv4 = _add_skip(self.conv7(x), conv4), None
        x, conv2 = _add_skip(self.conv9(x), conv2), None
        x, conv0 = _add_skip(self.conv11(x), conv0), None
        return self.prob(x)


def _add_skip(upsampled: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
    """``skip + upsampled``, into ``upsampled`` where no graph records it (one volume fewer allocated).

    The same floats either way (addition commutes). With a graph it is out of place: ``upsampled`` is the
    in-place ReLU's output, which its backward reads.
    """
    if upsampled.requires_grad or skip.requires_grad:
        return skip + upsampled
    return upsampled.add_(skip)


class PixelwiseNet(nn.Module):
    """Per-pixel view weight from one source view's similarity volume (official TransMVSNet).

    1x1x1 Conv3d-BN-ReLU 1 -> 16 -> 8, Conv3d 8 -> 1, sigmoid, max over depth.

    Shapes:
        input `(B, D, H, W)` similarity of one view; output `(B, H, W)` weight in (0, 1).
    """

    def __init__(self):
        super().__init__()
        self.conv0 = ConvBnReLU3d(1, 16, kernel_size=1, padding=0)
        self.conv1 = ConvBnReLU3d(16, 8, kernel_size=1, padding=0)
        self.conv2 = nn.Conv3d(8, 1, kernel_size=1, stride=1, padding=0)

    def forward(self, similarity: torch.Tensor) -> torch.Tensor:
        """View weight `(B, H, W)` in (0, 1) for a similarity volume `(B, D, H, W)`."""
        logits = self.conv2(self.conv1(self.conv0(similarity[:, None])))[:, 0]
        return torch.sigmoid(logits).amax(dim=1)
