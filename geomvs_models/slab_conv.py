"""3D convolutions computed over slabs of the output, so that PyTorch's CPU kernels keep their buffers small.

For small volumes PyTorch runs ``conv3d`` and ``conv_transpose3d`` on CPU on its own kernels
(``slow_conv3d``, ``slow_conv_transpose3d``; oneDNN takes over for a float32 batch, or for a convolution whose
batch x channels x depth x height is above 20480), which unfold the volume into a column buffer of
``channels x 27`` values per voxel: for CostRegNet 566 MB for the 8 -> 1 probability conv at 256x320 and
283 MB for the last transposed conv at 512x640. oneDNN in turn reorders the input and the output into its
blocked layouts and back: at 512x640 the 8 -> 1 probability conv copies its 84 MB input and an 84 MB output
padded to 8 channels, the stage-2 transposed conv its 84 MB output twice. :func:`conv3d_slabs` and
:func:`conv_transpose3d_slabs` compute such a convolution over slabs of the output, each from the input slab
and halo it reads, so the buffers are one slab's: for the unfolding kernels slabs of output depth (or of rows
within a depth), for oneDNN slabs of output columns (the width is not in PyTorch's choice, so every slab runs
on oneDNN too). Every output value is computed from the same values by the same kernel and summed in the same
order, so the output is the same: in float32 bit for bit (measured with MKL and oneDNN's AVX2 kernels, for
slabs of 18 columns and more; the default budget gives thousands), in float64 to the last bits (MKL splits a
slab's product differently from the whole's). Both are differentiable, the gradient being the sum over the
slabs (the convolution's up to that sum's order).

PyTorch's own choice of kernel reads batch x channels x depth x height only, so it unfolds one volume of few
channels, however wide: every CostRegNet convolution of one sample. :func:`conv3d_slabs` runs a float32 CPU
convolution on oneDNN instead (``onednn=True``, the default), 10-30x faster here, with its column slabs;
:func:`conv_transpose3d_slabs` likewise where no graph is recorded (2-2.5x).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.modules.utils import _triple

__all__ = [
    "MAX_COLUMN_BYTES",
    "MAX_REORDER_BYTES",
    "SlabConv3d",
    "SlabConvTranspose3d",
    "conv3d_slabs",
    "conv_transpose3d_slabs",
]

MAX_COLUMN_BYTES = 32 * 2**20
"""Column buffer of one slab of an unfolding kernel, at most (bytes), by default."""

MAX_REORDER_BYTES = 8 * 2**20
"""Input and output of one slab that oneDNN reorders, at most (bytes), by default. Small: with glibc's malloc,
slabs below its mmap threshold (32 MiB at most) reuse the heap's free blocks, and small ones fragment it less
(V=5 512x640 forward over four runs: 574-620 MB added with 8 MiB, 594-763 MB with 32 MiB)."""

_Triple = tuple[int, int, int]


def conv3d_slabs(
    volume: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    *,
    stride: int | _Triple = 1,
    padding: int | _Triple = 0,
    max_column_bytes: int = MAX_COLUMN_BYTES,
    max_reorder_bytes: int = MAX_REORDER_BYTES,
    onednn: bool = True,
) -> torch.Tensor:
    """``F.conv3d(volume, weight, bias, stride, padding)``, over output slabs where that bounds its memory.

    Only where PyTorch would run it on CPU on ``slow_conv3d`` with a column buffer above ``max_column_bytes``,
    or on oneDNN with an input and output above ``max_reorder_bytes``; elsewhere (CUDA, small volumes) it is
    ``F.conv3d`` itself.
    Each slab reads its input and the halo, zero-padded at the volume's border as the convolution pads.

    With ``onednn`` (the default) a float32 CPU convolution that PyTorch would unfold runs on oneDNN instead,
    where PyTorch has it (``torch.backends.mkldnn``, enabled), but for a 1x1x1 one, which PyTorch's kernel
    computes as a single GEMM. PyTorch's choice reads batch x channels x depth x height, so one volume of few
    channels unfolds, and here that is 10-30x slower (CostRegNet's 8 -> 8 conv at 8 x 256 x 320: 800 ms unfolded,
    58 ms on oneDNN; 2 threads). The values are then oneDNN's, which differ from the unfolding kernel's in the
    last bits (another summation order); ``onednn=False`` keeps PyTorch's kernel.

    Args:
        volume: shape `(B, C_in, D, H, W)`.
        weight: shape `(C_out, C_in, kD, kH, kW)`.
        bias: shape `(C_out,)` or None.
        stride: as in ``F.conv3d``.
        padding: as in ``F.conv3d`` (zeros).
        max_column_bytes: largest column buffer of one slab of an unfolding kernel.
        max_reorder_bytes: largest input and output of one slab on oneDNN.
        onednn: run on oneDNN where PyTorch would unfold a float32 CPU convolution.

    Returns:
        shape `(B, C_out, D', H', W')`: the convolution.

    >>> conv3d_slabs(torch.rand(1, 2, 4, 6, 8), torch.rand(3, 2, 3, 3, 3), padding=1, max_column_bytes=1).shape
    torch.Size([1, 3, 4, 6, 8])
    """
    stride, padding = _triple(stride), _triple(padding)
    kernel = tuple(weight.shape[2:])
    out_sizes = _conv_sizes(volume.shape[2:], kernel, stride, padding)
    backend = _backend(volume, weight, bias, stride, padding, False, (0, 0, 0))
    conv = F.conv3d
    # A 1x1x1 convolution is one GEMM on the unfolding kernel (nothing to unfold): faster than oneDNN's reorders.
    if backend == "unfolds" and onednn and math.prod(kernel) > 1 and _onednn_takes(volume, weight):
        backend, conv = "onednn", _onednn_conv3d
    batch, itemsize = volume.shape[0], volume.element_size()
    if backend == "unfolds":
        # the kernel unfolds every batch element at once: C_in x kD kH kW values per output voxel
        voxel_bytes = batch * weight.shape[1] * math.prod(kernel) * itemsize
        slab = _slab_shape(out_sizes, lambda depths, rows: voxel_bytes * depths * rows * out_sizes[2], max_column_bytes)
    elif backend == "onednn":
        # oneDNN copies the input (stride[2] columns of it per output column) and the output
        in_bytes = batch * weight.shape[1] * volume.shape[2] * volume.shape[3] * stride[2] * itemsize
        slab = _column_slab(out_sizes, in_bytes + batch * weight.shape[0] * out_sizes[0] * out_sizes[1] * itemsize,
                            max_reorder_bytes)
    else:
        slab = None
    if slab is None:
        return conv(volume, weight, bias, stride, padding)
    return _conv3d_by_slabs(volume, weight, bias, stride, padding, slab, conv)


def conv_transpose3d_slabs(
    volume: torch.Tensor,
    weight: torch.Tensor,
    *,
    stride: int | _Triple = 1,
    padding: int | _Triple = 0,
    output_padding: int | _Triple = 0,
    max_column_bytes: int = MAX_COLUMN_BYTES,
    max_reorder_bytes: int = MAX_REORDER_BYTES,
    onednn: bool = True,
) -> torch.Tensor:
    """``F.conv_transpose3d(volume, weight, None, stride, padding, output_padding)`` (no bias), over output slabs.

    Only where PyTorch would run it on CPU on ``slow_conv_transpose3d`` with a column buffer above
    ``max_column_bytes``, or on oneDNN with an input and output above ``max_reorder_bytes``; elsewhere it is
    ``F.conv_transpose3d`` itself. Each output slab is computed from every input voxel that reaches it (so no
    output value is summed across slabs), cropped from that piece's transposed convolution, padded as the
    whole one is.

    With ``onednn`` (the default) and no graph to record, a float32 CPU one that PyTorch would unfold runs on
    oneDNN's deconvolution instead, where PyTorch has it (its inference-only ``mkldnn`` op, as ``torch.compile``
    uses it): CostRegNet's 16 -> 8 at 4 x 128 x 160, 74 ms unfolded, 31 ms on oneDNN (2 threads). The values then
    differ from the unfolding kernel's in the last bits; ``onednn=False`` keeps PyTorch's kernel.

    Args:
        volume: shape `(B, C_in, D, H, W)`.
        weight: shape `(C_in, C_out, kD, kH, kW)`.
        stride: as in ``F.conv_transpose3d``.
        padding: as in ``F.conv_transpose3d``.
        output_padding: as in ``F.conv_transpose3d``.
        max_column_bytes: largest column buffer of one slab of an unfolding kernel.
        max_reorder_bytes: largest input and output of one slab on oneDNN.
        onednn: run on oneDNN where PyTorch would unfold a float32 CPU one and no graph is recorded.

    Returns:
        shape `(B, C_out, D', H', W')`: the transposed convolution.

    >>> kwargs = {"stride": 2, "padding": 1, "output_padding": 1, "max_column_bytes": 1}
    >>> conv_transpose3d_slabs(torch.rand(1, 4, 2, 3, 4), torch.rand(4, 2, 3, 3, 3), **kwargs).shape
    torch.Size([1, 2, 4, 6, 8])
    """
    stride, padding, output_padding = _triple(stride), _triple(padding), _triple(output_padding)
    kernel = tuple(weight.shape[2:])
    out_sizes = _transposed_sizes(volume.shape[2:], kernel, stride, padding, output_padding)
    backend = _backend(volume, weight, None, stride, padding, True, output_padding)
    conv = F.conv_transpose3d
    recorded = torch.is_grad_enabled() and (volume.requires_grad or weight.requires_grad)
    if backend == "unfolds" and onednn and not recorded and _onednn_transposed_takes(volume, weight):
        backend, conv = "onednn", _onednn_conv_transpose3d
    batch, itemsize = volume.shape[0], volume.element_size()
    if backend == "unfolds":
        # C_out x kD kH kW values per input voxel of every batch element
        voxel_bytes = batch * weight.shape[1] * math.prod(kernel) * itemsize

        def column_bytes(depths: int, rows: int) -> int:
            extent = [(n + kernel[dim] - 2) // stride[dim] + 1 for dim, n in ((0, depths), (1, rows))]
            return voxel_bytes * extent[0] * extent[1] * volume.shape[4]

        slab = _slab_shape(out_sizes, column_bytes, max_column_bytes)
    elif backend == "onednn":
        # oneDNN copies the output and the input (1 / stride[2] of an input column per output column)
        in_bytes = batch * weight.shape[0] * volume.shape[2] * volume.shape[3] * itemsize / stride[2]
        slab = _column_slab(out_sizes, in_bytes + batch * weight.shape[1] * out_sizes[0] * out_sizes[1] * itemsize,
                            max_reorder_bytes)
    else:
        slab = None
    if slab is None:
        return conv(volume, weight, None, stride, padding, output_padding)
    return _conv_transpose3d_by_slabs(volume, weight, stride, padding, output_padding, slab, conv)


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


def _conv_sizes(sizes, kernel, stride, padding) -> list[int]:
    """A convolution's output depth, height, width."""
    return [(n + 2 * p - k) // s + 1 for n, p, k, s in zip(sizes, padding, kernel, stride)]


def _transposed_sizes(sizes, kernel, stride, padding, output_padding) -> list[int]:
    """A transposed convolution's output depth, height, width."""
    return [(n - 1) * s - 2 * p + k + op for n, s, p, k, op in zip(sizes, stride, padding, kernel, output_padding)]


def _conv3d_by_slabs(
    volume: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride: _Triple,
    padding: _Triple,
    slab: _Triple,
    conv: Callable[..., torch.Tensor] = F.conv3d,
) -> torch.Tensor:
    """``conv(volume, weight, bias, stride, padding)`` over output slabs of ``slab`` depths, rows, columns.

    ``conv`` takes ``F.conv3d``'s positional arguments (``F.conv3d`` or ``_onednn_conv3d``).
    """
    kernel = weight.shape[2:]
    out_sizes = _conv_sizes(volume.shape[2:], kernel, stride, padding)

    def convolve(first: _Triple, last: _Triple) -> torch.Tensor:
        piece, pads, conv_padding = volume, [0] * 6, list(padding)
        for dim in _cut(slab, out_sizes):
            k, s, p, n = kernel[dim], stride[dim], padding[dim], volume.shape[dim + 2]
            start, stop = first[dim] * s - p, (last[dim] - 1) * s - p + k  # what the slab reads, padding included
            piece = piece.narrow(dim + 2, max(start, 0), min(stop, n) - max(start, 0))
            pads[4 - 2 * dim : 6 - 2 * dim] = [max(-start, 0), max(stop - n, 0)]  # F.pad lists the last dim first
            conv_padding[dim] = 0
        if any(pads):
            piece = F.pad(piece, pads)
        return conv(piece, weight, bias, stride, conv_padding)

    return _by_slabs(volume.new_empty(volume.shape[0], weight.shape[0], *out_sizes), slab, convolve)


def _conv_transpose3d_by_slabs(
    volume: torch.Tensor,
    weight: torch.Tensor,
    stride: _Triple,
    padding: _Triple,
    output_padding: _Triple,
    slab: _Triple,
    conv: Callable[..., torch.Tensor] = F.conv_transpose3d,
) -> torch.Tensor:
    """``conv(volume, weight, None, stride, padding, output_padding)`` over output slabs.

    ``conv`` takes ``F.conv_transpose3d``'s positional arguments (it or ``_onednn_conv_transpose3d``).
    """
    kernel = weight.shape[2:]
    out_sizes = _transposed_sizes(volume.shape[2:], kernel, stride, padding, output_padding)

    def reads(dim: int, first: int, last: int) -> tuple[int, int]:
        """Inputs [start, stop) whose transposed convolution, padded as the whole, covers outputs [first, last).

        An output ``o`` is ``i * stride - padding + tap``. The piece starts at an input with ``start * stride <=
        first`` and takes the whole's padding and output padding, so that its outputs are the whole's from
        ``start * stride`` on, in the same phase of the stride and of the same shape family (oneDNN picks its
        kernel, and the order it sums taps in, by those); it ends where its outputs reach ``last``. Inputs
        beyond those that reach [first, last) add nothing to it.
        """
        k, s, p, op, n = kernel[dim], stride[dim], padding[dim], output_padding[dim], volume.shape[dim + 2]
        start = min(first // s, max(0, -((k - 1 - first - p) // s)), n - 1)  # the 2nd: ceil((first + p - k + 1) / s)
        stop = min(n, (last - 1 + p) // s + 1)
        while stop < n and (stop - 1) * s - 2 * p + k + op < last:
            stop += 1
        return start, stop

    def convolve(first: _Triple, last: _Triple) -> torch.Tensor:
        piece, crops = volume, [0, 0, 0]
        for dim in _cut(slab, out_sizes):
            start, stop = reads(dim, first[dim], last[dim])
            piece = piece.narrow(dim + 2, start, stop - start)
            crops[dim] = first[dim] - start * stride[dim]  # where output `first` is in the piece's
        out = conv(piece, weight, None, stride, padding, output_padding)
        return out[(slice(None), slice(None), *(slice(c, c + b - a) for c, a, b in zip(crops, first, last)))]

    return _by_slabs(volume.new_empty(volume.shape[0], weight.shape[1], *out_sizes), slab, convolve)


def _onednn_takes(volume: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether oneDNN can compute this convolution: a float32 CPU one, with oneDNN built in and enabled."""
    return (
        volume.device.type == "cpu"
        and volume.layout == torch.strided
        and volume.dtype == weight.dtype == torch.float32
        and torch.backends.mkldnn.is_available()
        and torch.backends.mkldnn.enabled
    )


def _onednn_conv3d(volume, weight, bias, stride, padding) -> torch.Tensor:
    """``F.conv3d(volume, weight, bias, stride, padding)`` on oneDNN whatever PyTorch would pick (differentiable)."""
    return torch.ops.aten.mkldnn_convolution(volume, weight, bias, list(padding), list(stride), [1, 1, 1], 1)


def _onednn_transposed_takes(volume: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether oneDNN can compute this transposed convolution through PyTorch's inference-only op."""
    return _onednn_takes(volume, weight) and hasattr(torch.ops.mkldnn, "_convolution_transpose_pointwise")


def _onednn_conv_transpose3d(volume, weight, bias, stride, padding, output_padding) -> torch.Tensor:
    """``F.conv_transpose3d(volume, weight, bias, stride, padding, output_padding)`` on oneDNN (no autograd)."""
    return torch.ops.mkldnn._convolution_transpose_pointwise(
        volume, weight, bias, list(padding), list(output_padding), list(stride), [1, 1, 1], 1, "none", [], ""
    )


def _check_plain(conv: nn.modules.conv._ConvNd) -> None:
    if conv.padding_mode != "zeros" or conv.dilation != (1, 1, 1) or conv.groups != 1:
        raise ValueError(
            f"{type(conv).__name__}: expected padding_mode='zeros', dilation 1 and groups 1, got "
            f"{conv.padding_mode!r}, {conv.dilation}, {conv.groups}"
        )


def _cut(slab: _Triple, out_sizes: list[int]) -> list[int]:
    """The dimensions (0: depth, 1: rows, 2: columns) a slab cuts; the others the convolution pads itself."""
    return [dim for dim in range(3) if slab[dim] < out_sizes[dim]]


def _slab_shape(
    out_sizes: list[int], column_bytes: Callable[[int, int], int], max_column_bytes: int
) -> _Triple | None:
    """Output slab of an unfolding kernel: whole depths while they fit, else rows of one depth; None: no slabs."""
    depths, rows, columns = out_sizes
    if column_bytes(depths, rows) <= max_column_bytes:
        return None
    for slab_depths in range(depths - 1, 0, -1):
        if column_bytes(slab_depths, rows) <= max_column_bytes:
            return slab_depths, rows, columns
    slab_rows = next((n for n in range(rows - 1, 0, -1) if column_bytes(1, n) <= max_column_bytes), 1)
    return 1, slab_rows, columns


def _column_slab(out_sizes: list[int], column_bytes: float, max_reorder_bytes: int) -> _Triple | None:
    """Output slab of oneDNN: all depths and rows, as many columns as fit (in equal slabs); None: no slabs."""
    depths, rows, columns = out_sizes
    slabs = math.ceil(column_bytes * columns / max_reorder_bytes)
    if slabs <= 1:
        return None
    return depths, rows, math.ceil(columns / min(slabs, columns))


def _by_slabs(
    out: torch.Tensor, slab: _Triple, convolve: Callable[[_Triple, _Triple], torch.Tensor]
) -> torch.Tensor:
    """``out`` filled slab by slab: ``convolve(first, last)`` is ``out[:, :, d0:d1, h0:h1, w0:w1]``."""
    sizes = out.shape[2:]
    for first in itertools.product(*(range(0, n, step) for n, step in zip(sizes, slab))):
        last = tuple(min(start + step, n) for start, step, n in zip(first, slab, sizes))
        out[(slice(None), slice(None), *(slice(start, stop) for start, stop in zip(first, last)))] = convolve(
            first, last
        )
    return out


def _backend(
    volume: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride: _Triple,
    padding: _Triple,
    transposed: bool,
    output_padding: _Triple,
) -> str | None:
    """``"unfolds"`` or ``"onednn"``: the CPU kernel PyTorch runs this convolution on, if one of those two.

    Asked of PyTorch's own backend choice (``torch._C._select_conv_backend``, what ``F.conv3d`` consults), so
    that slabs are cut only where the whole convolution and its slabs run on the same kernel: those of an
    unfolding kernel are smaller, so below the same threshold; oneDNN's keep batch, channels, depth and height,
    all that choice reads of the volume. Without that function nothing is cut.
    """
    select = getattr(torch._C, "_select_conv_backend", None)
    if select is None:
        return None
    backend = select(
        volume, weight, bias, list(stride), list(padding), [1, 1, 1], transposed, list(output_padding), 1, None
    )
    backends = torch._C._ConvBackend
    if backend == (backends.SlowTranspose3d if transposed else backends.Slow3d):
        return "unfolds"
    # torch's binding leaves MkldnnTranspose unnamed: it follows Mkldnn in c10's ConvBackend
    onednn = getattr(backends, "MkldnnTranspose", None) if transposed else backends.Mkldnn
    if int(backend.value) == (backends.Mkldnn.value + 1 if onednn is None else int(onednn.value)):
        return "onednn"
    return None
