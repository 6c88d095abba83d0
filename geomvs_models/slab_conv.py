"""3D convolutions computed over slabs of the output, so that PyTorch's unfolding CPU kernels stay small.

For small volumes PyTorch runs ``conv3d`` and ``conv_transpose3d`` on CPU on its own kernels
(``slow_conv3d``, ``slow_conv_transpose3d``; oneDNN takes over for a float32 batch, or for a conv3d whose
batch x channels x depth x height is above 20480), which unfold the volume into a column buffer of
``channels x 27`` values per voxel: for CostRegNet 566 MB for the 8 -> 1 probability conv at 256x320 and
283 MB for the last transposed conv at 512x640, most of the forward's peak. :func:`conv3d_slabs` and
:func:`conv_transpose3d_slabs` compute such a convolution over slabs of output depth (or of rows within a
depth), each from the input slab and halo it reads, so the buffer is one slab's. Every output value is
computed from the same columns by the same matrix product and summed in the same order, so the output is the
same: in float32 bit for bit (measured with MKL, for slabs of 18 columns and more; the default budget gives
thousands), in float64 to the last bits (MKL splits a slab's product differently from the whole's). Both are
differentiable, the gradient being the sum over the slabs (the convolution's up to that sum's order).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.modules.utils import _triple

__all__ = ["MAX_COLUMN_BYTES", "SlabConv3d", "SlabConvTranspose3d", "conv3d_slabs", "conv_transpose3d_slabs"]

MAX_COLUMN_BYTES = 32 * 2**20
"""Column buffer of one slab, at most (bytes), by default."""

_Triple = tuple[int, int, int]


def conv3d_slabs(
    volume: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    *,
    stride: int | _Triple = 1,
    padding: int | _Triple = 0,
    max_column_bytes: int = MAX_COLUMN_BYTES,
) -> torch.Tensor:
    """``F.conv3d(volume, weight, bias, stride, padding)``, over output slabs where that bounds its memory.

    Only where PyTorch would run it on ``slow_conv3d`` with a column buffer above ``max_column_bytes``;
    elsewhere (oneDNN, CUDA, small volumes) it is ``F.conv3d`` itself. Each slab reads its input rows and the
    halo, zero-padded at the volume's border as the convolution pads.

    Args:
        volume: shape `(B, C_in, D, H, W)`.
        weight: shape `(C_out, C_in, kD, kH, kW)`.
        bias: shape `(C_out,)` or None.
        stride: as in ``F.conv3d``.
        padding: as in ``F.conv3d`` (zeros).
        max_column_bytes: largest column buffer of one slab.

    Returns:
        shape `(B, C_out, D', H', W')`: the convolution.

    >>> conv3d_slabs(torch.rand(1, 2, 4, 6, 8), torch.rand(3, 2, 3, 3, 3), padding=1, max_column_bytes=1).shape
    torch.Size([1, 3, 4, 6, 8])
    """
    stride, padding = _triple(stride), _triple(padding)
    kernel = tuple(weight.shape[2:])
    out_sizes = [(n + 2 * p - k) // s + 1 for n, p, k, s in zip(volume.shape[2:], padding, kernel, stride)]
    # the kernel unfolds every batch element at once: C_in x kD kH kW values per output voxel
    voxel_bytes = volume.shape[0] * weight.shape[1] * math.prod(kernel) * volume.element_size()

    def column_bytes(depths: int, rows: int) -> int:
        return voxel_bytes * depths * rows * out_sizes[2]

    slab = _slab_shape(out_sizes[0], out_sizes[1], column_bytes, max_column_bytes)
    if slab is None or not _unfolds(volume, weight, bias, stride, padding, False, (0, 0, 0)):
        return F.conv3d(volume, weight, bias, stride, padding)

    def convolve(first: _Pair, last: _Pair) -> torch.Tensor:
        piece, pads = volume, []
        for dim in (0, 1):
            k, s, p, n = kernel[dim], stride[dim], padding[dim], volume.shape[dim + 2]
            start, stop = first[dim] * s - p, (last[dim] - 1) * s - p + k  # what the slab reads, padding included
            piece = piece.narrow(dim + 2, max(start, 0), min(stop, n) - max(start, 0))
            pads = [max(-start, 0), max(stop - n, 0), *pads]  # F.pad lists the last dimension first
        if any(pads):
            piece = F.pad(piece, (0, 0, *pads))
        return F.conv3d(piece, weight, bias, stride, (0, 0, padding[2]))

    return _by_slabs(volume.new_empty(volume.shape[0], weight.shape[0], *out_sizes), slab, convolve)


def conv_transpose3d_slabs(
    volume: torch.Tensor,
    weight: torch.Tensor,
    *,
    stride: int | _Triple = 1,
    padding: int | _Triple = 0,
    output_padding: int | _Triple = 0,
    max_column_bytes: int = MAX_COLUMN_BYTES,
) -> torch.Tensor:
    """``F.conv_transpose3d(volume, weight, None, stride, padding, output_padding)`` (no bias), over output slabs.

    Only where PyTorch would run it on ``slow_conv_transpose3d`` with a column buffer above
    ``max_column_bytes``; elsewhere it is ``F.conv_transpose3d`` itself. Each output slab is computed from every
    input voxel that reaches it (so no output value is summed across slabs) and cropped from that slab's
    uncropped transposed convolution; output voxels that no input reaches are zero, as in the whole one.

    Args:
        volume: shape `(B, C_in, D, H, W)`.
        weight: shape `(C_in, C_out, kD, kH, kW)`.
        stride: as in ``F.conv_transpose3d``.
        padding: as in ``F.conv_transpose3d``.
        output_padding: as in ``F.conv_transpose3d``.
        max_column_bytes: largest column buffer of one slab.

    Returns:
        shape `(B, C_out, D', H', W')`: the transposed convolution.

    >>> kwargs = {"stride": 2, "padding": 1, "output_padding": 1, "max_column_bytes": 1}
    >>> conv_transpose3d_slabs(torch.rand(1, 4, 2, 3, 4), torch.rand(4, 2, 3, 3, 3), **kwargs).shape
    torch.Size([1, 2, 4, 6, 8])
    """
    stride, padding, output_padding = _triple(stride), _triple(padding), _triple(output_padding)
    kernel = tuple(weight.shape[2:])
    out_sizes = [
        (n - 1) * s - 2 * p + k + op
        for n, s, p, k, op in zip(volume.shape[2:], stride, padding, kernel, output_padding)
    ]
    # C_out x kD kH kW values per input voxel of every batch element
    voxel_bytes = volume.shape[0] * weight.shape[1] * math.prod(kernel) * volume.element_size()

    def reads(dim: int, first: int, last: int) -> tuple[int, int]:
        """The inputs [start, stop) that reach outputs [first, last) along ``dim``: ``i s - p + tap`` in it."""
        k, s, p = kernel[dim], stride[dim], padding[dim]
        start = max(0, -((k - 1 - first - p) // s))  # ceil((first + p - k + 1) / s)
        return start, min(volume.shape[dim + 2], (last - 1 + p) // s + 1)

    def column_bytes(depths: int, rows: int) -> int:
        extent = [(n + kernel[dim] - 2) // stride[dim] + 1 for dim, n in ((0, depths), (1, rows))]
        return voxel_bytes * extent[0] * extent[1] * volume.shape[4]

    slab = _slab_shape(out_sizes[0], out_sizes[1], column_bytes, max_column_bytes)
    if slab is None or not _unfolds(volume, weight, None, stride, padding, True, output_padding):
        return F.conv_transpose3d(volume, weight, None, stride, padding, output_padding)

    def convolve(first: _Pair, last: _Pair) -> torch.Tensor:
        piece, crops = volume, []
        sizes = [last[dim] - first[dim] for dim in (0, 1)]
        for dim in (0, 1):
            start, stop = reads(dim, first[dim], last[dim])
            if stop <= start:  # no input reaches the slab (an output padding without padding to crop)
                return volume.new_zeros(volume.shape[0], weight.shape[1], *sizes, out_sizes[2])
            piece = piece.narrow(dim + 2, start, stop - start)
            crops.append(first[dim] - (start * stride[dim] - padding[dim]))  # where output `first` is in it
        out = F.conv_transpose3d(piece, weight, None, stride, (0, 0, padding[2]), (0, 0, output_padding[2]))
        # outputs before the slab's first input reaches or past its last one get nothing: zeros
        before = [max(0, -crop) for crop in crops]
        after = [max(0, crops[dim] + sizes[dim] - out.shape[dim + 2]) for dim in (0, 1)]
        if any(before) or any(after):
            out = F.pad(out, (0, 0, before[1], after[1], before[0], after[0]))
            crops = [crop + pad for crop, pad in zip(crops, before)]
        return out[:, :, crops[0] : crops[0] + sizes[0], crops[1] : crops[1] + sizes[1]]

    return _by_slabs(volume.new_empty(volume.shape[0], weight.shape[1], *out_sizes), slab, convolve)


class SlabConv3d(nn.Conv3d):
    """``nn.Conv3d`` (zero padding, no dilation or groups) computed by :func:`conv3d_slabs`; same parameters."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _check_plain(self)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """The convolution of `(B, C_in, D, H, W)`."""
        return conv3d_slabs(volume, self.weight, self.bias, stride=self.stride, padding=self.padding)


class SlabConvTranspose3d(nn.ConvTranspose3d):
    """``nn.ConvTranspose3d`` (no bias, dilation or groups) computed by :func:`conv_transpose3d_slabs`."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _check_plain(self)
        if self.bias is not None:
            raise ValueError("SlabConvTranspose3d: expected bias=False")

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """The transposed convolution of `(B, C_in, D, H, W)`."""
        return conv_transpose3d_slabs(
            volume, self.weight, stride=self.stride, padding=self.padding, output_padding=self.output_padding
        )


_Pair = tuple[int, int]


def _check_plain(conv: nn.modules.conv._ConvNd) -> None:
    if conv.padding_mode != "zeros" or conv.dilation != (1, 1, 1) or conv.groups != 1:
        raise ValueError(
            f"{type(conv).__name__}: expected padding_mode='zeros', dilation 1 and groups 1, got "
            f"{conv.padding_mode!r}, {conv.dilation}, {conv.groups}"
        )


def _slab_shape(
    depths: int, rows: int, column_bytes: Callable[[int, int], int], max_column_bytes: int
) -> _Pair | None:
    """Output slab `(depths, rows)`: whole depths while they fit, else rows of one depth; None: no slabs."""
    if column_bytes(depths, rows) <= max_column_bytes:
        return None
    for slab_depths in range(depths - 1, 0, -1):
        if column_bytes(slab_depths, rows) <= max_column_bytes:
            return slab_depths, rows
    slab_rows = next((n for n in range(rows - 1, 0, -1) if column_bytes(1, n) <= max_column_bytes), 1)
    return 1, slab_rows


def _by_slabs(
    out: torch.Tensor, slab: _Pair, convolve: Callable[[_Pair, _Pair], torch.Tensor]
) -> torch.Tensor:
    """``out`` filled slab by slab: ``convolve((d0, h0), (d1, h1))`` is ``out[:, :, d0:d1, h0:h1]``."""
    depths, rows = out.shape[2:4]
    for d0 in range(0, depths, slab[0]):
        for h0 in range(0, rows, slab[1]):
            d1, h1 = min(d0 + slab[0], depths), min(h0 + slab[1], rows)
            out[:, :, d0:d1, h0:h1] = convolve((d0, h0), (d1, h1))
    return out


def _unfolds(
    volume: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride: _Triple,
    padding: _Triple,
    transposed: bool,
    output_padding: _Triple,
) -> bool:
    """Whether PyTorch runs this convolution on its kernel that unfolds the whole volume.

    Asked of PyTorch's own backend choice (``torch._C._select_conv_backend``, what ``F.conv3d`` consults), so
    that slabs are cut only where the whole convolution and its slabs (smaller, so below the same threshold)
    run on that kernel; without that function nothing is cut.
    """
    select = getattr(torch._C, "_select_conv_backend", None)
    if select is None:
        return False
    backend = select(
        volume, weight, bias, list(stride), list(padding), [1, 1, 1], transposed, list(output_padding), 1, None
    )
    backends = torch._C._ConvBackend
    return backend == (backends.SlowTranspose3d if transposed else backends.Slow3d)
