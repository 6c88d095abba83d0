"""Modulated deformable convolution (DCNv2, Zhu et al., CVPR 2019) in plain PyTorch.

For output pixel ``(y, x)`` and kernel tap ``k = (i, j)`` (row-major, ``k = i * kw + j``) the input is read
at ``(y * stride - pad + i * dil + dy_k, x * stride - pad + j * dil + dx_k)`` by bilinear interpolation
with zero padding (each corner outside the image contributes 0), scaled by the modulation ``mask_k``,
and the samples are summed with the kernel weights over channels and taps. Offsets are interleaved per
tap, ``offset[:, 2k] = dy_k`` and ``offset[:, 2k + 1] = dx_k``: torchvision's ``deform_conv2d`` layout,
which the official TransMVSNet uses.

How it runs fast without a custom kernel: the input is laid out once as a table of pixel rows
``(H + 4) * (W + 4) x C`` (channels last, a zero border of 2). One ``F.embedding_bag`` call per chunk
of output rows gathers the 4 bilinear corners of every (pixel, tap) and sums them with their
bilinear-times-mask weights (``per_sample_weights``), so the interpolated, modulated columns
``(pixels, K * C)`` come out in one pass; one GEMM with the ``(O, K * C)`` kernel finishes the chunk,
writing its pixel rows of the output. Everything is pixel-major: channels-last inputs, offsets and masks
(what a channels-last network hands over) are read in place, and the output is channels last where the
input is, as ``F.conv2d``'s is; planar tensors cost one transposing copy each way.
Corner positions are computed exactly as torchvision does (no normalised ``grid_sample`` coordinates, so
integer sample positions stay integer and the offset gradient there is the same one-sided difference).
Chunks bound the temporaries; the backward pass recomputes each chunk instead of storing the columns.

On CUDA, where torchvision happens to be installed (it is no dependency), its fused ``deform_conv2d``
kernel runs instead: the same sampling rule and offset layout, forward and backward, tested against
this implementation for the same result.
"""

from __future__ import annotations

import functools
import importlib.util
import logging
import math
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

from geomvs.checks import check_finite, check_shapes

__all__ = ["modulated_deform_conv2d", "DeformConv2d"]

_LOG = logging.getLogger(__name__)

# Sampled values (K * C per output pixel) gathered per chunk: 2**21 is 8 MB in float32, about the
# fastest on a 2-core CPU (the working set stays in cache; larger chunks also pay page faults).
_CHUNK_ELEMENTS = 1 << 21
_BORDER = 2  # zero rows/columns around the table: a sample fully outside reads two zero pixels
# torchvision computes sample positions in the input dtype: half precision would move them (see _position_dtype).
_TORCHVISION_DTYPES = (torch.float32, torch.float64)


class _Layout(NamedTuple):
    """Static sizes of one call (ints only, so the autograd function can keep it on ``ctx``)."""

    stride: tuple[int, int]
    padding: tuple[int, int]
    dilation: tuple[int, int]
    kernel: tuple[int, int]
    out_size: tuple[int, int]
    chunk_rows: int


def _pair(value: int | tuple[int, int], name: str, minimum: int) -> tuple[int, int]:
    pair = (value, value) if isinstance(value, int) else tuple(value)
    if len(pair) != 2 or not all(isinstance(v, int) and v >= minimum for v in pair):
        raise ValueError(f"{name}: expected an int or a pair of ints >= {minimum}, got {value!r}")
    return pair  # type: ignore[return-value]


def _padded_table(input: torch.Tensor) -> torch.Tensor:
    """`(B, C, H, W)` -> `(B, (H + 4) * (W + 4), C)`: channels-last pixel rows with a zero border."""
    batch, channels, height, width = input.shape
    b = _BORDER
    table = input.new_empty(batch, height + 2 * b, width + 2 * b, channels)
    table[:, :b].zero_()
    table[:, -b:].zero_()
    table[:, b:-b, :b].zero_()
    table[:, b:-b, -b:].zero_()
    table[:, b:-b, b:-b].copy_(input.permute(0, 2, 3, 1))
    return table.view(batch, -1, channels)


def _tap_origins(layout: _Layout, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Undeformed sample positions in input pixels: y `(Ho, 1, K)` and x `(1, Wo, K)`."""
    (sh, sw), (ph, pw), (dh, dw), (kh, kw) = layout.stride, layout.padding, layout.dilation, layout.kernel
    out_h, out_w = layout.out_size
    tap_i = torch.arange(kh, dtype=dtype, device=device).repeat_interleave(kw) * dh
    tap_j = torch.arange(kw, dtype=dtype, device=device).repeat(kh) * dw
    out_y = torch.arange(out_h, dtype=dtype, device=device) * sh - ph
    out_x = torch.arange(out_w, dtype=dtype, device=device) * sw - pw
    return (out_y[:, None] + tap_i)[:, None, :], (out_x[:, None] + tap_j)[None]


class _Sampler(NamedTuple):
    """Per-call constants of ``_corners``."""

    origin_y: torch.Tensor  # (Ho, 1, K)
    origin_x: torch.Tensor  # (1, Wo, K)
    upper: tuple[int, int]  # H, W: the largest top-left corner kept (a wholly outside one)
    steps: torch.Tensor  # (4,): table rows of the 4 corners from the top-left, border included
    table_w: int


def _sampler(layout: _Layout, in_size: tuple[int, int], dtype, index_dtype, device) -> _Sampler:
    height, width = in_size
    table_w = width + 2 * _BORDER
    shift = _BORDER * table_w + _BORDER
    steps = [shift, shift + 1, shift + table_w, shift + table_w + 1]
    return _Sampler(
        *_tap_origins(layout, dtype, device),
        upper=(height, width),
        steps=torch.tensor(steps, dtype=index_dtype, device=device),
        table_w=table_w,
    )


def _corners(
    offset: torch.Tensor, mask: torch.Tensor, rows: slice, sampler: _Sampler
) -> tuple[torch.Tensor, torch.Tensor]:
    """Table rows and weights of the 4 bilinear corners of every (pixel, tap) of one chunk.

    Everything is pixel-major, (row, column, tap), the order of the bags, so no transpose is needed.

    Args:
        offset: shape `(R, Wo, K, 2)`: (dy, dx) per tap of the chunk's R output rows (any strides).
        mask: shape `(R, Wo, K)`: their modulation.
        rows: the chunk's output rows.
        sampler: per-call constants; ``sampler.steps.dtype`` is the index dtype.

    Returns:
        index `(R * Wo * K, 4)` and weight `(R * Wo * K, 4)`: one bag per (pixel, tap) in that order,
        corners top-left, top-right, bottom-left, bottom-right. Differentiable in offset and mask.
    """
    height, width = sampler.upper
    position_y = offset[..., 0] + sampler.origin_y[rows]  # (R, Wo, K)
    position_x = offset[..., 1] + sampler.origin_x
    corner_y, corner_x = position_y.detach().floor(), position_x.detach().floor()
    frac_y, frac_x = position_y - corner_y, position_x - corner_x
    # Clamping to [-2, H] keeps both corners of a wholly outside sample inside the zero border.
    index_dtype = sampler.steps.dtype
    corner_y = corner_y.clamp_(-_BORDER, height).to(index_dtype)
    corner_x = corner_x.clamp_(-_BORDER, width).to(index_dtype)
    top_left = torch.add(corner_x, corner_y, alpha=sampler.table_w)
    index = (top_left[..., None] + sampler.steps).view(-1, 4)
    weight_y = ((1 - frac_y) * mask, frac_y * mask)
    weight_x = (1 - frac_x, frac_x)
    weight = torch.stack([wy * wx for wy in weight_y for wx in weight_x], -1).view(-1, 4)
    return index, weight


def _chunks(batch: int, out_h: int, chunk_rows: int):
    for b in range(batch):
        for start in range(0, out_h, chunk_rows):
            yield b, slice(start, min(out_h, start + chunk_rows))


def _position_dtype(dtype: torch.dtype) -> torch.dtype:
    # Half-precision positions would be off by up to a quarter pixel at 512 px.
    return torch.promote_types(dtype, torch.float32)


def _is_channels_last(tensor: torch.Tensor) -> bool:
    """Whether ``tensor`` `(B, C, H, W)` is laid out channels last (PyTorch's choice for a conv's output)."""
    return tensor.is_contiguous(memory_format=torch.channels_last) and not tensor.is_contiguous()


def _pixel_major(tensor: torch.Tensor) -> torch.Tensor:
    """`(B, C, H, W)` -> `(B, H, W, C)`: a view where channels are already innermost (channels last), else a copy."""
    rows = tensor.permute(0, 2, 3, 1)
    return rows if rows.stride(-1) == 1 else rows.contiguous()


def _in_layout_of(rows: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Pixel rows `(B, H, W, C)` as `(B, C, H, W)` in ``like``'s memory format (a view where channels last)."""
    planes = rows.permute(0, 3, 1, 2)
    return planes.contiguous(memory_format=torch.channels_last if _is_channels_last(like) else torch.contiguous_format)


def _forward(input, offset, mask, weight, bias, layout: _Layout) -> torch.Tensor:
    batch, channels, height, width = input.shape
    out_ch = weight.shape[0]
    taps = layout.kernel[0] * layout.kernel[1]
    out_h, out_w = layout.out_size
    pos_dtype = _position_dtype(offset.dtype)
    table = _padded_table(input)
    # (K * C, O) as the transpose of a contiguous (O, K * C): BLAS multiplies by it up to 2x faster for few
    # outputs (O = 8: 0.6 ms against 1.4 ms a 7040-pixel chunk; the same for O = 32).
    kernel_t = weight.permute(0, 2, 3, 1).reshape(out_ch, taps * channels).t()
    offset = _pixel_major(offset).unflatten(-1, (taps, 2))  # (B, Ho, Wo, K, 2)
    mask = _pixel_major(mask)
    # int32 indices make embedding_bag faster; int64 only for tables past 2**31 rows.
    fits_int32 = (height + 2 * _BORDER) * (width + 2 * _BORDER) < 2**31
    index_dtype = torch.int32 if fits_int32 else torch.int64
    sampler = _sampler(layout, (height, width), pos_dtype, index_dtype, input.device)
    # Pixel rows (B, Ho * Wo, O): each chunk's GEMM writes its contiguous slice, channels last.
    out = input.new_empty(batch, out_h * out_w, out_ch)
    for b, rows in _chunks(batch, out_h, layout.chunk_rows):
        index, sample_weight = _corners(offset[b, rows].to(pos_dtype), mask[b, rows].to(pos_dtype), rows, sampler)
        columns = F.embedding_bag(index, table[b], mode="sum", per_sample_weights=sample_weight.to(table.dtype))
        torch.mm(columns.view(-1, taps * channels), kernel_t, out=out[b, rows.start * out_w : rows.stop * out_w])
    if bias is not None:
        out.add_(bias)
    return _in_layout_of(out.view(batch, out_h, out_w, out_ch), input)


class _ModulatedDeformConv2d(torch.autograd.Function):
    """Chunked forward; the backward recomputes each chunk's columns rather than storing them."""

    @staticmethod
    def forward(ctx, input, offset, mask, weight, bias, layout: _Layout):
        ctx.save_for_backward(input, offset, mask, weight)
        ctx.layout = layout
        ctx.has_bias = bias is not None
        return _forward(input, offset, mask, weight, bias, layout)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        input, offset, mask, weight = ctx.saved_tensors
        layout: _Layout = ctx.layout
        need_input, need_offset, need_mask, need_weight, need_bias = ctx.needs_input_grad[:5]
        batch, channels, height, width = input.shape
        out_ch = weight.shape[0]
        taps = layout.kernel[0] * layout.kernel[1]
        out_h, out_w = layout.out_size
        pos_dtype = _position_dtype(offset.dtype)
        need_geometry = need_offset or need_mask

        table = _padded_table(input)
        kernel = weight.permute(0, 2, 3, 1).reshape(out_ch, taps * channels)
        grad_rows = _pixel_major(grad_out).reshape(batch, out_h * out_w, out_ch)
        offset = _pixel_major(offset).unflatten(-1, (taps, 2))  # (B, Ho, Wo, K, 2)
        mask = _pixel_major(mask)
        grad_table = torch.zeros_like(table) if need_input else None
        grad_kernel = torch.zeros_like(kernel) if need_weight else None
        grad_offset = torch.zeros_like(offset, memory_format=torch.contiguous_format) if need_offset else None
        grad_mask = torch.zeros_like(mask, memory_format=torch.contiguous_format) if need_mask else None

        # int64 indices: index_add_ is 2x faster with them than with int32.
        sampler = _sampler(layout, (height, width), pos_dtype, torch.int64, input.device)
        for b, rows in _chunks(batch, out_h, layout.chunk_rows):
            grad_chunk = grad_rows[b, rows.start * out_w : rows.stop * out_w]  # (R*Wo, O)
            leaves = [
                offset[b, rows].detach().to(pos_dtype).requires_grad_(need_offset),
                mask[b, rows].detach().to(pos_dtype).requires_grad_(need_mask),
            ]
            with torch.set_grad_enabled(need_geometry):
                index, sample_weight = _corners(*leaves, rows, sampler)
                sample_weight = sample_weight.to(table.dtype)
                columns = None
                if need_weight or need_geometry:
                    columns = F.embedding_bag(index, table[b], mode="sum", per_sample_weights=sample_weight)
            if need_weight:
                grad_kernel.addmm_(grad_chunk.t(), columns.detach().view(-1, taps * channels))
            if not (need_input or need_geometry):
                continue
            grad_columns = torch.mm(grad_chunk, kernel).view(-1, channels)  # (R*Wo*K, C)
            if need_geometry:
                # Through embedding_bag's per-sample-weight gradient and the bilinear weights.
                wanted = [leaf for leaf in leaves if leaf.requires_grad]
                grads = iter(torch.autograd.grad(columns, wanted, grad_columns))
                if need_offset:
                    grad_offset[b, rows] = next(grads)
                if need_mask:
                    grad_mask[b, rows] = next(grads)
            if need_input:
                # The transpose of the gather. (embedding_bag's own table gradient would be dense and
                # table-sized per chunk, and sorts its indices: slower.)
                sample_weight = sample_weight.detach()
                for corner in range(4):
                    grad_table[b].index_add_(0, index[:, corner], grad_columns * sample_weight[:, corner, None])

        grad_input = grad_weight = grad_bias = None
        if need_input:
            b = _BORDER
            interior = grad_table.view(batch, height + 2 * b, width + 2 * b, channels)[:, b:-b, b:-b]
            grad_input = _in_layout_of(interior, input)
        if need_weight:
            grad_weight = grad_kernel.view(out_ch, *layout.kernel, channels).permute(0, 3, 1, 2).contiguous()
        if need_bias and ctx.has_bias:
            grad_bias = grad_rows.sum((0, 1))
        # Pixel-major buffers seen as (B, 2K, Ho, Wo) / (B, K, Ho, Wo): autograd takes any strides.
        if need_offset:
            grad_offset = grad_offset.flatten(-2).permute(0, 3, 1, 2)
        if need_mask:
            grad_mask = grad_mask.permute(0, 3, 1, 2)
        return grad_input, grad_offset, grad_mask, grad_weight, grad_bias, None


@functools.cache
def _torchvision_deform_conv2d() -> Callable[..., torch.Tensor] | None:
    """``torchvision.ops.deform_conv2d`` where torchvision is installed and loads, else None."""
    if importlib.util.find_spec("torchvision") is None:
        return None
    try:
        from torchvision.ops import deform_conv2d
    except (ImportError, RuntimeError) as error:  # RuntimeError: a torchvision built for another torch
        _LOG.info("torchvision does not load (%s); deformable convolution stays in PyTorch", error)
        return None
    return deform_conv2d


def _autocast_dtype(device_type: str) -> torch.dtype | None:
    """The dtype ``torch.autocast`` casts convolutions to on this device type, or None outside autocast."""
    if hasattr(torch, "get_autocast_dtype"):  # torch >= 2.4
        enabled = torch.is_autocast_enabled(device_type)
        return torch.get_autocast_dtype(device_type) if enabled else None
    if device_type == "cpu":
        return torch.get_autocast_cpu_dtype() if torch.is_autocast_cpu_enabled() else None
    return torch.get_autocast_gpu_dtype() if torch.is_autocast_enabled() else None


def modulated_deform_conv2d(
    input: torch.Tensor,
    offset: torch.Tensor,
    mask: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    *,
    stride: int | tuple[int, int] = 1,
    padding: int | tuple[int, int] = 1,
    dilation: int | tuple[int, int] = 1,
    chunk_rows: int | None = None,
) -> torch.Tensor:
    """Modulated deformable 2-D convolution (DCNv2), torchvision's ``deform_conv2d`` with a mask.

    Differentiable in input, offset, mask, weight and bias (first order). Runs on any device and
    floating dtype of the inputs; sample positions are computed in at least float32. On CUDA with
    torchvision installed (float32/64), torchvision's kernel computes it; ``chunk_rows`` then has no effect.

    Args:
        input: shape `(B, C, H, W)`: features.
        offset: shape `(B, 2K, Ho, Wo)`: per tap ``k = i * kw + j`` the sample shift in pixels,
            channel ``2k`` along y (rows) and ``2k + 1`` along x; must be finite.
        mask: shape `(B, K, Ho, Wo)`: modulation of each tap's sample (a sigmoid output in DCNv2).
        weight: shape `(O, C, kh, kw)`: kernel, ``K = kh * kw``.
        bias: shape `(O,)` or None.
        stride: as in ``F.conv2d`` (an int or a (y, x) pair).
        padding: as in ``F.conv2d`` (an int or a (y, x) pair).
        dilation: as in ``F.conv2d`` (an int or a (y, x) pair).
        chunk_rows: output rows processed at a time (None: about 8 MB of sampled values per chunk).
            Bounds the temporaries; the result does not depend on it beyond float rounding.

    Returns:
        shape `(B, O, Ho, Wo)`, ``Ho = (H + 2 pad - dil (kh - 1) - 1) // stride + 1`` (likewise Wo).

    Raises:
        ValueError: on mismatched shapes, dtypes or devices, or non-finite offsets.

    >>> x = torch.randn(1, 4, 6, 7)
    >>> w = torch.randn(5, 4, 3, 3)
    >>> out = modulated_deform_conv2d(x, torch.zeros(1, 18, 6, 7), torch.ones(1, 9, 6, 7), w)
    >>> torch.allclose(out, F.conv2d(x, w, padding=1), atol=1e-5)
    True
    """
    stride = _pair(stride, "stride", 1)
    padding = _pair(padding, "padding", 0)
    dilation = _pair(dilation, "dilation", 1)
    check_shapes({"input": (input, "B C H W"), "weight": (weight, "O C kh kw")})
    height, width = input.shape[-2:]
    kh, kw = weight.shape[-2:]
    out_h = (height + 2 * padding[0] - dilation[0] * (kh - 1) - 1) // stride[0] + 1
    out_w = (width + 2 * padding[1] - dilation[1] * (kw - 1) - 1) // stride[1] + 1
    if out_h < 1 or out_w < 1:
        raise ValueError(
            f"input: spatial size {(height, width)} is too small for a {(kh, kw)} kernel with "
            f"padding {padding} and dilation {dilation}"
        )
    dims = {"K2": 2 * kh * kw, "K": kh * kw, "Ho": out_h, "Wo": out_w}
    specs = {"offset": (offset, "B K2 Ho Wo"), "mask": (mask, "B K Ho Wo")}
    if bias is not None:
        specs["bias"] = (bias, "O")
    check_shapes(specs | {"input": (input, "B C H W"), "weight": (weight, "O C kh kw")}, dims)
    tensors = {"input": input, "offset": offset, "mask": mask, "weight": weight}
    if bias is not None:
        tensors["bias"] = bias
    for name, tensor in tensors.items():
        if not tensor.is_floating_point() or tensor.dtype != input.dtype or tensor.device != input.device:
            raise ValueError(
                f"{name}: expected {input.dtype} on {input.device} like input, got {tensor.dtype} on {tensor.device}"
            )
    # One pass over any strides (aminmax copies a channels-last slice first): a NaN or inf makes the sum
    # non-finite; so may an overflow, which the exact check then clears.
    if not bool(torch.isfinite(offset.sum())):
        check_finite("offset", offset)
    if chunk_rows is None:
        chunk_rows = max(1, _CHUNK_ELEMENTS // (out_w * kh * kw * input.shape[1]))
    elif not isinstance(chunk_rows, int) or chunk_rows < 1:
        raise ValueError(f"chunk_rows: expected a positive int or None, got {chunk_rows!r}")
    if input.is_cuda and input.dtype in _TORCHVISION_DTYPES:
        fused = _torchvision_deform_conv2d()
        if fused is not None:
            return fused(input, offset, weight, bias, stride=stride, padding=padding, dilation=dilation, mask=mask)
    layout = _Layout(stride, padding, dilation, (kh, kw), (out_h, out_w), chunk_rows)
    # Any strides in; the output is channels last where the input is (like a convolution's), else contiguous.
    return _ModulatedDeformConv2d.apply(input, offset, mask, weight, bias, layout)


class DeformConv2d(nn.Module):
    """DCNv2 layer in the official TransMVSNet layout (``weight``, ``bias``, ``conv_offset_mask``).

    ``conv_offset_mask`` (a ``nn.Conv2d`` with the layer's kernel, stride, padding and dilation) predicts
    ``3 K`` channels: the first ``2K`` are the offsets (interleaved dy, dx per tap), the last ``K`` the
    mask logits (through a sigmoid). It starts at zero, so the layer starts as a plain convolution with
    every tap weighted 0.5.

    Args:
        in_channels: C.
        out_channels: O.
        kernel_size, stride, padding, dilation: as in ``nn.Conv2d``.
        bias: learn a bias `(O,)`.
        chunk_rows: passed to ``modulated_deform_conv2d``.

    >>> layer = DeformConv2d(8, 4)
    >>> layer(torch.randn(2, 8, 10, 12)).shape
    torch.Size([2, 4, 10, 12])
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int] = 3,
        *,
        stride: int | tuple[int, int] = 1,
        padding: int | tuple[int, int] = 1,
        dilation: int | tuple[int, int] = 1,
        bias: bool = True,
        chunk_rows: int | None = None,
    ) -> None:
        super().__init__()
        kh, kw = _pair(kernel_size, "kernel_size", 1)
        self.stride = _pair(stride, "stride", 1)
        self.padding = _pair(padding, "padding", 0)
        self.dilation = _pair(dilation, "dilation", 1)
        self.chunk_rows = chunk_rows
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kh, kw))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.conv_offset_mask = nn.Conv2d(
            in_channels,
            3 * kh * kw,
            (kh, kw),
            stride=self.stride,
            padding=self.padding,
            dilation=self.dilation,
            bias=True,
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """DCNv2's init: weight ~ U(-1/sqrt(n), 1/sqrt(n)) with n = C kh kw, zero bias and offset/mask conv."""
        bound = 1.0 / math.sqrt(self.weight[0].numel())
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.zeros_(self.bias)
        nn.init.zeros_(self.conv_offset_mask.weight)
        nn.init.zeros_(self.conv_offset_mask.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, C, H, W)` -> `(B, O, Ho, Wo)`; under ``torch.autocast`` in the autocast dtype, like ``nn.Conv2d``."""
        offset_mask = self.conv_offset_mask(x)
        num_offsets = 2 * self.weight.shape[-2] * self.weight.shape[-1]
        weight, bias = self.weight, self.bias
        dtype = _autocast_dtype(x.device.type)
        if dtype is not None:
            x, offset_mask, weight = x.to(dtype), offset_mask.to(dtype), weight.to(dtype)
            bias = bias.to(dtype) if bias is not None else None
        return modulated_deform_conv2d(
            x,
            offset_mask[:, :num_offsets],
            torch.sigmoid(offset_mask[:, num_offsets:]),
            weight,
            bias,
            stride=self.stride,
            padding=self.padding,
            dilation=self.dilation,
            chunk_rows=self.chunk_rows,
        )

    def extra_repr(self) -> str:
        """The module's repr arguments: channels, kernel size, stride, padding, dilation and bias."""
        out_ch, in_ch, kh, kw = self.weight.shape
        return (
            f"{in_ch}, {out_ch}, kernel_size={(kh, kw)}, stride={self.stride}, padding={self.padding}, "
            f"dilation={self.dilation}, bias={self.bias is not None}"
        )
