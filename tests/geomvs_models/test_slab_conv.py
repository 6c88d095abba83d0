"""conv3d_slabs / conv_transpose3d_slabs: convolutions over slabs of the output, against F.conv3d."""

import itertools

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd import gradcheck

from geomvs_models import slab_conv
from geomvs_models.slab_conv import (
    SlabConv3d,
    SlabConvTranspose3d,
    _conv3d_by_slabs,
    _conv_transpose3d_by_slabs,
    conv3d_slabs,
    conv_transpose3d_slabs,
)


def _column_bytes_of_rows(rows, batch, in_channels, width, kernel=3, itemsize=4):
    return rows * batch * in_channels * kernel**3 * width * itemsize


@pytest.mark.parametrize(
    "batch,in_channels,out_channels,size,stride,padding,rows,dtype",
    [
        (1, 8, 1, (8, 20, 24), 1, 1, 3, torch.float32),  # each depth's 20 rows in slabs of 3 (the last of 2)
        (1, 8, 1, (8, 20, 24), 1, 1, 45, torch.float32),  # room for two depths and a part: slabs of 2 depths
        (1, 8, 1, (8, 20, 24), 1, 1, 7, torch.float32),  # 20 rows = 7 + 7 + 6
        (1, 3, 4, (5, 17, 40), 2, 1, 4, torch.float32),  # stride 2, odd sizes
        # a batch (float32 batches run on oneDNN, float64 ones on the unfolding kernel, where MKL may split
        # the products of a slab differently from the whole's: equal to the last bits only)
        (2, 3, 4, (5, 17, 40), 2, 1, 4, torch.float64),
        (1, 4, 2, (6, 12, 34), 1, 0, 3, torch.float32),  # no padding
        (1, 1, 8, (4, 16, 16), 1, 1, 5, torch.float32),
    ],
)
@pytest.mark.parametrize("bias", [False, True])
def test_equals_conv3d(
    conv_calls, batch, in_channels, out_channels, size, stride, padding, rows, dtype, bias
):
    # Slabs of 64 columns or more: narrower ones (a dozen) may take another BLAS kernel, which rounds differently.
    gen = torch.Generator().manual_seed(0)
    volume = torch.randn(batch, in_channels, *size, generator=gen, dtype=dtype)
    weight = torch.randn(out_channels, in_channels, 3, 3, 3, generator=gen, dtype=dtype)
    b = torch.randn(out_channels, generator=gen, dtype=dtype) if bias else None
    expected = F.conv3d(volume, weight, b, stride, padding)
    out_width = expected.shape[-1]
    calls = conv_calls("conv3d")
    got = conv3d_slabs(
        volume, weight, b, stride=stride, padding=padding,
        max_column_bytes=_column_bytes_of_rows(rows, batch, in_channels, out_width, itemsize=volume.element_size()),
        onednn=False,
    )
    assert got.shape == expected.shape
    if dtype == torch.float32:
        assert torch.equal(got, expected)
    else:
        torch.testing.assert_close(got, expected, rtol=1e-13, atol=1e-13)
    # it was cut: one call per slab, each reading at most the rows it was given (plus the halo)
    out_depth, out_height = expected.shape[2:4]
    slabs_per_depth = -(-out_height // rows) if rows < out_height else 1
    depths_per_slab = max(1, rows // out_height)
    assert len(calls) == -(-out_depth // depths_per_slab) * slabs_per_depth > 1


def test_a_small_enough_convolution_is_one_call(conv_calls):
    volume, weight = torch.rand(1, 2, 4, 6, 8), torch.rand(3, 2, 3, 3, 3)
    calls = conv_calls("conv3d")
    out = conv3d_slabs(volume, weight, padding=1, onednn=False)
    assert len(calls) == 1 and torch.equal(out, F.conv3d(volume, weight, padding=1))


onednn_only = pytest.mark.skipif(not torch.backends.mkldnn.is_available(), reason="oneDNN")


@onednn_only
@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("stride", [1, 2])
def test_an_unfolded_float32_convolution_runs_on_onednn(conv_calls, onednn_calls, onednn_whole, bias, stride):
    """PyTorch unfolds one volume of few channels (batch x channels x depth x height <= 20480); oneDNN takes it."""
    gen = torch.Generator().manual_seed(11)
    volume = torch.randn(1, 8, 8, 40, 48, generator=gen)
    weight = torch.randn(8, 8, 3, 3, 3, generator=gen)
    b = torch.randn(8, generator=gen) if bias else None
    assert slab_conv._backend(volume, weight, b, (stride,) * 3, (1,) * 3, False, (0, 0, 0)) == "unfolds"
    plain = conv_calls("conv3d")
    got = conv3d_slabs(volume, weight, b, stride=stride, padding=1)
    assert not plain and len(onednn_calls) == 1
    assert torch.equal(got, onednn_whole(volume, weight, b, stride))
    # the same convolution as PyTorch's own kernel, to float32 rounding (another summation order)
    torch.testing.assert_close(got, F.conv3d(volume, weight, b, stride, 1), rtol=1e-5, atol=1e-4)


@onednn_only
@pytest.mark.parametrize("columns", [5, 18])
def test_forced_onednn_convolutions_are_cut_into_columns_bit_for_bit(onednn_calls, onednn_whole, columns):
    gen = torch.Generator().manual_seed(12)
    volume = torch.randn(1, 8, 8, 64, 40, generator=gen)
    weight = torch.randn(1, 8, 3, 3, 3, generator=gen)
    column_bytes = (8 * 8 * 64 + 1 * 8 * 64) * 4
    got = conv3d_slabs(volume, weight, padding=1, max_reorder_bytes=columns * column_bytes)
    assert torch.equal(got, onednn_whole(volume, weight))
    assert len(onednn_calls) == -(-40 // columns) > 1
    assert all(call[2:4] == volume.shape[2:4] for call in onednn_calls)


@onednn_only
def test_forced_onednn_backward_matches_conv3d():
    gen = torch.Generator().manual_seed(13)
    volume = torch.randn(1, 4, 4, 12, 10, generator=gen)
    weight = torch.randn(3, 4, 3, 3, 3, generator=gen)
    bias = torch.randn(3, generator=gen)
    upstream = torch.randn(1, 3, 4, 12, 10, generator=gen)
    grads = []
    for fn in (lambda v, w, b: F.conv3d(v, w, b, 1, 1), lambda v, w, b: conv3d_slabs(v, w, b, padding=1)):
        inputs = [t.clone().requires_grad_() for t in (volume, weight, bias)]
        (fn(*inputs) * upstream).sum().backward()
        grads.append([t.grad for t in inputs])
    for ours, theirs in zip(grads[1], grads[0], strict=True):
        torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-4)


def test_other_types_and_a_disabled_onednn_keep_pytorchs_kernel(conv_calls, onednn_calls):
    gen = torch.Generator().manual_seed(14)
    volume = torch.randn(1, 2, 4, 6, 8, generator=gen, dtype=torch.float64)
    weight = torch.randn(3, 2, 3, 3, 3, generator=gen, dtype=torch.float64)
    assert torch.equal(conv3d_slabs(volume, weight, padding=1), F.conv3d(volume, weight, padding=1))
    volume, weight = volume.float(), weight.float()
    with torch.backends.mkldnn.flags(enabled=False):
        assert torch.equal(conv3d_slabs(volume, weight, padding=1), F.conv3d(volume, weight, padding=1))
    assert not onednn_calls
    plain = conv_calls("conv3d")
    conv3d_slabs(volume, weight, padding=1, onednn=False)
    assert not onednn_calls and len(plain) == 1
    # a 1x1x1 convolution (the view-weight net's) is one GEMM on PyTorch's kernel: faster than on oneDNN
    volume, weight = torch.randn(1, 1, 8, 32, 40, generator=gen), torch.randn(16, 1, 1, 1, 1, generator=gen)
    assert slab_conv._backend(volume, weight, None, (1,) * 3, (0,) * 3, False, (0, 0, 0)) == "unfolds"
    assert torch.equal(conv3d_slabs(volume, weight), F.conv3d(volume, weight))
    assert not onednn_calls


@pytest.mark.skipif(not torch.backends.mkldnn.is_available(), reason="oneDNN")
@pytest.mark.parametrize(
    "in_channels,out_channels,size,stride,padding,columns",
    [
        (8, 1, (8, 384, 24), 1, 1, 7),  # the probability conv (batch x channels x depth x height above 20480)
        (8, 16, (8, 384, 24), 2, 1, 5),  # a strided one
        (16, 8, (48, 32, 20), 1, 0, 3),  # the view-weight net's 1x1x1
    ],
)
def test_onednn_convolutions_are_cut_into_columns_bit_for_bit(
    conv_calls, in_channels, out_channels, size, stride, padding, columns
):
    gen = torch.Generator().manual_seed(6)
    volume = torch.randn(1, in_channels, *size, generator=gen)
    weight = torch.randn(out_channels, in_channels, *(3 if padding else 1,) * 3, generator=gen)
    expected = F.conv3d(volume, weight, None, stride, padding)
    depth, height, width = expected.shape[2:]
    column_bytes = (in_channels * size[0] * size[1] * stride + out_channels * depth * height) * 4
    calls = conv_calls("conv3d")
    got = conv3d_slabs(volume, weight, stride=stride, padding=padding, max_reorder_bytes=columns * column_bytes)
    assert torch.equal(got, expected)
    # every slab keeps the depths and rows (so runs on oneDNN too) and reads its columns and the halo
    assert len(calls) == -(-width // columns) > 1
    assert all(call[2:4] == volume.shape[2:4] and call[4] <= (columns - 1) * stride + 3 for call in calls)


@pytest.mark.skipif(not torch.backends.mkldnn.is_available(), reason="oneDNN")
@pytest.mark.parametrize("columns", [1, 7, 16, 21])
def test_onednn_transposed_convolutions_are_cut_into_columns_bit_for_bit(conv_calls, columns):
    # CostRegNet's stage-2 conv11 (oneDNN's strided deconvolution), fewer rows and columns
    gen = torch.Generator().manual_seed(7)
    volume = torch.randn(1, 16, 16, 96, 20, generator=gen)
    weight = torch.randn(16, 8, 3, 3, 3, generator=gen)
    expected = F.conv_transpose3d(volume, weight, None, 2, 1, 1)
    column_bytes = (16 * 16 * 96 / 2 + 8 * 32 * 192) * 4
    calls = conv_calls("conv_transpose3d")
    got = conv_transpose3d_slabs(volume, weight, stride=2, padding=1, output_padding=1,
                                 max_reorder_bytes=columns * column_bytes)
    assert torch.equal(got, expected)
    assert len(calls) == -(-40 // columns) > 1
    assert all(call[2:4] == volume.shape[2:4] for call in calls)


@pytest.mark.parametrize("slab", [(2, 5, 3), (4, 9, 1), (1, 2, 7)])
@pytest.mark.parametrize("stride", [1, 2])
def test_slabs_of_every_dimension_equal_conv3d(slab, stride):
    """Slabs cut along any of depth, rows and columns (columns: oneDNN's; in float64, the unfolding kernel)."""
    gen = torch.Generator().manual_seed(8)
    volume = torch.randn(1, 3, 4, 9, 7, generator=gen, dtype=torch.float64)
    weight = torch.randn(2, 3, 3, 3, 3, generator=gen, dtype=torch.float64)
    bias = torch.randn(2, generator=gen, dtype=torch.float64)
    expected = F.conv3d(volume, weight, bias, stride, 1)
    got = _conv3d_by_slabs(volume, weight, bias, (stride,) * 3, (1, 1, 1), slab)
    torch.testing.assert_close(got, expected, rtol=1e-13, atol=1e-13)


def test_transposed_slabs_of_every_shape_equal_conv_transpose3d():
    """Every slab shape, for kernels, strides, paddings and output paddings (a naive reference: the whole op)."""
    gen = torch.Generator().manual_seed(9)
    volume = torch.randn(1, 2, 3, 4, 5, generator=gen, dtype=torch.float64)
    for kernel, stride, padding, output_padding in itertools.product((1, 2, 3), (1, 2, 3), (0, 1, 2), (0, 1, 2)):
        if output_padding >= stride or padding >= kernel:
            continue
        weight = torch.randn(2, 3, kernel, kernel, kernel, generator=gen, dtype=torch.float64)
        expected = F.conv_transpose3d(volume, weight, None, stride, padding, output_padding)
        for slab in itertools.product(*(sorted({1, 2, n // 2 or 1, n - 1 or 1}) for n in expected.shape[2:])):
            got = _conv_transpose3d_by_slabs(
                volume, weight, (stride,) * 3, (padding,) * 3, (output_padding,) * 3, slab
            )
            torch.testing.assert_close(got, expected, rtol=1e-13, atol=1e-13)


def test_column_slabs_gradcheck():
    gen = torch.Generator().manual_seed(10)
    volume = torch.randn(1, 2, 3, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(2, 2, 3, 3, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(2, generator=gen, dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda v, w, b: _conv3d_by_slabs(v, w, b, (1, 1, 2), (1, 1, 1), (3, 4, 1)), (volume, weight, bias))
    assert gradcheck(
        lambda v, w: _conv_transpose3d_by_slabs(v, w, (2, 2, 2), (1, 1, 1), (1, 1, 1), (6, 8, 3)), (volume, weight)
    )


def test_backward_matches_conv3d():
    gen = torch.Generator().manual_seed(1)
    volume = torch.randn(2, 3, 5, 9, 7, generator=gen, dtype=torch.float64)
    weight = torch.randn(4, 3, 3, 3, 3, generator=gen, dtype=torch.float64)
    bias = torch.randn(4, generator=gen, dtype=torch.float64)
    upstream = torch.randn(2, 4, 5, 9, 7, generator=gen, dtype=torch.float64)
    columns = _column_bytes_of_rows(4, 2, 3, 7, itemsize=8)  # slabs of 4 rows
    grads = []
    for fn in (
        lambda v, w, b: F.conv3d(v, w, b, 1, 1),
        lambda v, w, b: conv3d_slabs(v, w, b, padding=1, max_column_bytes=columns),
    ):
        inputs = [t.clone().requires_grad_() for t in (volume, weight, bias)]
        (fn(*inputs) * upstream).sum().backward()
        grads.append([t.grad for t in inputs])
    for ours, theirs in zip(grads[1], grads[0], strict=True):
        torch.testing.assert_close(ours, theirs, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("stride", [1, 2])
def test_gradcheck(stride):
    gen = torch.Generator().manual_seed(2)
    volume = torch.randn(1, 2, 4, 5, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(2, 2, 3, 3, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(2, generator=gen, dtype=torch.float64, requires_grad=True)
    columns = _column_bytes_of_rows(1, 1, 2, 3, itemsize=8)  # one output row per slab
    assert gradcheck(lambda v, w, b: conv3d_slabs(v, w, b, stride=stride, padding=1, max_column_bytes=columns),
                     (volume, weight, bias))


def test_slab_conv3d_is_a_conv3d(onednn_whole):
    conv = SlabConv3d(8, 1, 3, padding=1, bias=False)
    plain = nn.Conv3d(8, 1, 3, padding=1, bias=False)
    plain.load_state_dict(conv.state_dict(), strict=True)
    volume = torch.rand(1, 8, 8, 64, 80)
    with torch.no_grad():
        torch.testing.assert_close(conv(volume), plain(volume), rtol=1e-5, atol=1e-5)
        if torch.backends.mkldnn.is_available():
            assert torch.equal(conv(volume), onednn_whole(volume, conv.weight))
        else:
            assert torch.equal(conv(volume), plain(volume))
    with pytest.raises(ValueError, match="SlabConv3d: expected padding_mode='zeros'"):
        SlabConv3d(2, 2, 3, padding=1, padding_mode="reflect")
    with pytest.raises(ValueError, match="groups 1"):
        SlabConv3d(2, 2, 3, groups=2)


# ------------------------------------------------------------------------------------- transposed


@pytest.mark.parametrize(
    "in_channels,out_channels,size,stride,padding,output_padding,rows",
    [
        (16, 8, (4, 12, 40), 2, 1, 1, 1),  # CostRegNet's: one output row per slab
        (16, 8, (4, 12, 40), 2, 1, 1, 5),  # odd rows: slabs start on either parity
        (16, 8, (4, 12, 40), 2, 1, 1, 30),  # several output depths per slab
        (4, 3, (3, 7, 30), 1, 1, 0, 2),  # stride 1
        (4, 3, (3, 7, 30), 2, 0, 1, 3),  # no padding
    ],
)
def test_transposed_equals_conv_transpose3d_bit_for_bit(
    conv_calls, in_channels, out_channels, size, stride, padding, output_padding, rows
):
    gen = torch.Generator().manual_seed(3)
    volume = torch.randn(1, in_channels, *size, generator=gen)
    weight = torch.randn(in_channels, out_channels, 3, 3, 3, generator=gen)
    expected = F.conv_transpose3d(volume, weight, None, stride, padding, output_padding)
    calls = conv_calls("conv_transpose3d")
    got = conv_transpose3d_slabs(
        volume, weight, stride=stride, padding=padding, output_padding=output_padding,
        max_column_bytes=rows * out_channels * 27 * size[2] * 4, onednn=False,
    )
    assert got.shape == expected.shape
    assert torch.equal(got, expected)
    assert len(calls) > 1


def test_transposed_small_enough_is_one_call(conv_calls):
    volume, weight = torch.rand(1, 4, 2, 3, 4), torch.rand(4, 2, 3, 3, 3)
    calls = conv_calls("conv_transpose3d")
    out = conv_transpose3d_slabs(volume, weight, stride=2, padding=1, output_padding=1, onednn=False)
    assert len(calls) == 1 and torch.equal(out, F.conv_transpose3d(volume, weight, None, 2, 1, 1))


@onednn_only
@pytest.mark.parametrize("columns", [None, 7, 21])
def test_an_unfolded_transposed_convolution_without_a_graph_runs_on_onednn(
    conv_calls, onednn_transposed_calls, onednn_whole_transposed, columns
):
    """CostRegNet's stage-3 conv11 shape, fewer rows: on oneDNN's deconvolution, whole or in columns, bit for bit."""
    gen = torch.Generator().manual_seed(15)
    volume = torch.randn(1, 16, 4, 24, 40, generator=gen)
    weight = torch.randn(16, 8, 3, 3, 3, generator=gen)
    assert slab_conv._backend(volume, weight, None, (2,) * 3, (1,) * 3, True, (1,) * 3) == "unfolds"
    plain = conv_calls("conv_transpose3d")
    budget = {} if columns is None else {"max_reorder_bytes": columns * (16 * 4 * 24 / 2 + 8 * 8 * 48) * 4}
    got = conv_transpose3d_slabs(volume, weight, stride=2, padding=1, output_padding=1, **budget)
    assert not plain and len(onednn_transposed_calls) == (1 if columns is None else -(-80 // columns))
    assert torch.equal(got, onednn_whole_transposed(volume, weight, 2, 1, 1))
    torch.testing.assert_close(got, F.conv_transpose3d(volume, weight, None, 2, 1, 1), rtol=1e-5, atol=1e-4)


def test_a_transposed_convolution_recording_a_graph_keeps_pytorchs_kernel(conv_calls, onednn_transposed_calls):
    """With a graph PyTorch's kernel runs, differentiable: oneDNN's deconvolution op has no autograd."""
    gen = torch.Generator().manual_seed(16)
    volume = torch.randn(1, 4, 3, 6, 8, generator=gen, requires_grad=True)
    weight = torch.randn(4, 2, 3, 3, 3, generator=gen)
    calls = conv_calls("conv_transpose3d")
    out = conv_transpose3d_slabs(volume, weight, stride=2, padding=1, output_padding=1)
    assert len(calls) == 1 and not onednn_transposed_calls and out.requires_grad
    assert torch.equal(out, F.conv_transpose3d(volume, weight, None, 2, 1, 1))


@pytest.mark.parametrize("stride,padding,output_padding", [(2, 1, 1), (1, 1, 0), (2, 0, 0)])
def test_transposed_gradcheck(stride, padding, output_padding):
    gen = torch.Generator().manual_seed(4)
    volume = torch.randn(1, 3, 3, 4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(3, 2, 3, 3, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    assert gradcheck(
        lambda v, w: conv_transpose3d_slabs(
            v, w, stride=stride, padding=padding, output_padding=output_padding, max_column_bytes=1
        ),
        (volume, weight),
    )


def test_slab_conv_transpose3d_is_a_conv_transpose3d(onednn_whole_transposed):
    conv = SlabConvTranspose3d(16, 8, 3, stride=2, padding=1, output_padding=1, bias=False)
    plain = nn.ConvTranspose3d(16, 8, 3, stride=2, padding=1, output_padding=1, bias=False)
    plain.load_state_dict(conv.state_dict(), strict=True)
    volume = torch.rand(1, 16, 4, 64, 80)
    with torch.no_grad():
        torch.testing.assert_close(conv(volume), plain(volume), rtol=1e-5, atol=1e-4)
        if torch.backends.mkldnn.is_available():
            assert torch.equal(conv(volume), onednn_whole_transposed(volume, conv.weight, 2, 1, 1))
        else:
            assert torch.equal(conv(volume), plain(volume))
    with pytest.raises(ValueError, match="SlabConvTranspose3d: expected bias=False"):
        SlabConvTranspose3d(2, 2, 3)
    with pytest.raises(ValueError, match="SlabConvTranspose3d: expected padding_mode='zeros', dilation 1"):
        SlabConvTranspose3d(2, 2, 3, dilation=2, bias=False)
