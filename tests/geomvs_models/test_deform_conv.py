"""Tests of geomvs_models.deform_conv against F.conv2d, closed forms and a naive per-pixel loop."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from geomvs_models import deform_conv
from geomvs_models.deform_conv import DeformConv2d, modulated_deform_conv2d

DTYPE = torch.float64


def naive_deform_conv(input, offset, mask, weight, bias, stride=1, padding=1, dilation=1):
    """Per-pixel, per-tap loop: bilinear sampling with per-corner zero padding. Autograd-friendly."""
    batch, channels, height, width = input.shape
    out_ch, _, kh, kw = weight.shape
    out_h = (height + 2 * padding - dilation * (kh - 1) - 1) // stride + 1
    out_w = (width + 2 * padding - dilation * (kw - 1) - 1) // stride + 1
    images = []
    for b in range(batch):
        pixels = []
        for y in range(out_h):
            for x in range(out_w):
                acc = torch.zeros(out_ch, dtype=input.dtype) if bias is None else bias.clone()
                for i in range(kh):
                    for j in range(kw):
                        k = i * kw + j
                        py = y * stride - padding + i * dilation + offset[b, 2 * k, y, x]
                        px = x * stride - padding + j * dilation + offset[b, 2 * k + 1, y, x]
                        y0, x0 = math.floor(py.item()), math.floor(px.item())
                        ly, lx = py - y0, px - x0
                        value = torch.zeros(channels, dtype=input.dtype)
                        for yy, wy in ((y0, 1 - ly), (y0 + 1, ly)):
                            for xx, wx in ((x0, 1 - lx), (x0 + 1, lx)):
                                if 0 <= yy < height and 0 <= xx < width:
                                    value = value + wy * wx * input[b, :, yy, xx]
                        acc = acc + weight[:, :, i, j] @ (mask[b, k, y, x] * value)
                pixels.append(acc)
        images.append(torch.stack(pixels, -1).view(out_ch, out_h, out_w))
    return torch.stack(images)


def random_case(batch=2, channels=3, height=5, width=6, out_ch=4, kernel=3, stride=1, padding=1, dilation=1,
                offset_scale=1.5, seed=0, dtype=DTYPE):
    generator = torch.Generator().manual_seed(seed)
    out_h = (height + 2 * padding - dilation * (kernel - 1) - 1) // stride + 1
    out_w = (width + 2 * padding - dilation * (kernel - 1) - 1) // stride + 1
    taps = kernel * kernel
    input = torch.randn(batch, channels, height, width, generator=generator, dtype=dtype)
    offset = offset_scale * torch.randn(batch, 2 * taps, out_h, out_w, generator=generator, dtype=dtype)
    mask = torch.rand(batch, taps, out_h, out_w, generator=generator, dtype=dtype)
    weight = torch.randn(out_ch, channels, kernel, kernel, generator=generator, dtype=dtype)
    bias = torch.randn(out_ch, generator=generator, dtype=dtype)
    return input, offset, mask, weight, bias


# --- smoke / cardinality -------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [1, 2, 3])
def test_cardinality(batch):
    input, offset, mask, weight, bias = random_case(batch=batch, channels=4, height=7, width=9, out_ch=5)
    out = modulated_deform_conv2d(input, offset, mask, weight, bias)
    assert out.shape == (batch, 5, 7, 9)
    assert out.dtype == DTYPE and out.is_contiguous()


def test_float32_and_no_bias():
    input, offset, mask, weight, _ = random_case(dtype=torch.float32)
    out = modulated_deform_conv2d(input, offset, mask, weight)
    ref = naive_deform_conv(input.double(), offset.double(), mask.double(), weight.double(), None)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=1e-5)


# --- reference: F.conv2d, closed forms, naive loop ---------------------------------------------


@pytest.mark.parametrize(
    "channels, out_ch, kernel, stride, padding, dilation",
    [(4, 4, 3, 1, 1, 1), (3, 5, 3, 2, 1, 1), (3, 6, 3, 1, 2, 2), (2, 3, 3, 2, 0, 2), (3, 2, 1, 1, 0, 1)],
)
def test_zero_offsets_unit_mask_is_conv2d(channels, out_ch, kernel, stride, padding, dilation):
    input, offset, mask, weight, bias = random_case(
        channels=channels, height=9, width=11, out_ch=out_ch, kernel=kernel,
        stride=stride, padding=padding, dilation=dilation,
    )
    out = modulated_deform_conv2d(
        input, torch.zeros_like(offset), torch.ones_like(mask), weight, bias,
        stride=stride, padding=padding, dilation=dilation,
    )
    ref = F.conv2d(input, weight, bias, stride=stride, padding=padding, dilation=dilation)
    torch.testing.assert_close(out, ref)


@pytest.mark.parametrize("stride, padding, dilation", [(1, 1, 1), (2, 1, 1), (1, 2, 2)])
def test_random_offsets_match_naive_loop(stride, padding, dilation):
    # offset_scale 2.5 on a 5x6 image: many samples fall partly or wholly outside it.
    case = random_case(stride=stride, padding=padding, dilation=dilation, offset_scale=2.5, seed=1)
    out = modulated_deform_conv2d(*case, stride=stride, padding=padding, dilation=dilation)
    ref = naive_deform_conv(*case, stride=stride, padding=padding, dilation=dilation)
    torch.testing.assert_close(out, ref)


def test_integer_offsets_match_naive_loop():
    input, offset, mask, weight, bias = random_case(seed=2)
    offset = torch.randint(-4, 5, offset.shape, generator=torch.Generator().manual_seed(3)).to(DTYPE)
    out = modulated_deform_conv2d(input, offset, mask, weight, bias)
    torch.testing.assert_close(out, naive_deform_conv(input, offset, mask, weight, bias))


def test_uniform_integer_shift_is_shifted_conv():
    # Every tap shifted by (dy, dx) = (1, -2): a crop of the conv of the zero-padded input.
    input, offset, mask, weight, bias = random_case(height=7, width=8, seed=4)
    dy, dx = 1, -2
    offset = torch.zeros_like(offset)
    offset[:, 0::2], offset[:, 1::2] = float(dy), float(dx)
    full = F.conv2d(F.pad(input, (4, 4, 4, 4)), weight, bias)  # full[y', x'] reads input[y' - 4 + i, x' - 4 + j]
    ref = full[:, :, 3 + dy : 3 + dy + 7, 3 + dx : 3 + dx + 8]
    out = modulated_deform_conv2d(input, offset, torch.ones_like(mask), weight, bias)
    torch.testing.assert_close(out, ref)


def test_half_pixel_shift_averages_neighbours():
    # dx = 0.5 everywhere: each sample is the mean of two horizontal neighbours (zero outside).
    input, offset, mask, weight, bias = random_case(height=6, width=7, seed=5)
    offset = torch.zeros_like(offset)
    offset[:, 1::2] = 0.5
    padded = F.pad(input, (1, 2))
    mean = 0.5 * (padded[..., :-1] + padded[..., 1:])  # column c holds x = c - 1 + 0.5, for x in [-1, W]
    out = modulated_deform_conv2d(input, offset, torch.ones_like(mask), weight, bias)
    torch.testing.assert_close(out, F.conv2d(mean, weight, bias, padding=(1, 0)))


def test_samples_far_outside_give_bias():
    input, offset, mask, weight, bias = random_case(seed=6)
    for far in (50.0, -50.0, 3.0e6):
        out = modulated_deform_conv2d(input, torch.full_like(offset, far), mask, weight, bias)
        torch.testing.assert_close(out, bias.view(1, -1, 1, 1).expand_as(out))


def test_mask_scales_linearly():
    input, offset, mask, weight, _ = random_case(seed=7)
    out = modulated_deform_conv2d(input, offset, mask, weight)
    torch.testing.assert_close(modulated_deform_conv2d(input, offset, 0.25 * mask, weight), 0.25 * out)


def test_non_contiguous_inputs():
    input, offset, mask, weight, bias = random_case(seed=8)
    ref = modulated_deform_conv2d(input, offset, mask, weight, bias)
    out = modulated_deform_conv2d(
        input.contiguous(memory_format=torch.channels_last),
        offset.transpose(2, 3).contiguous().transpose(2, 3),
        mask.contiguous(memory_format=torch.channels_last),
        weight,
        bias,
    )
    torch.testing.assert_close(out, ref)


def test_output_layout_follows_input_and_values_do_not():
    """Channels last in, channels last out (a view of the GEMM's pixel rows), like F.conv2d; planar stays planar."""
    input, offset, mask, weight, bias = random_case(seed=8)
    planar = modulated_deform_conv2d(input, offset, mask, weight, bias)
    assert planar.is_contiguous()
    last = modulated_deform_conv2d(input.contiguous(memory_format=torch.channels_last), offset, mask, weight, bias)
    assert last.is_contiguous(memory_format=torch.channels_last) and not last.is_contiguous()
    assert torch.equal(last, planar)
    expected = naive_deform_conv(input, offset, mask, weight, bias)
    torch.testing.assert_close(planar, expected)


def test_channels_last_backward_as_the_module_feeds_it():
    """Channels-last input, offsets and mask sliced out of one channels-last (B, 3K, H, W) tensor: the naive grads.

    That is how DeformConv2d slices its offset conv's output.
    """
    input, offset, mask, weight, bias = random_case(seed=16, offset_scale=2.0)
    grad_out = torch.randn(2, 4, 5, 6, generator=torch.Generator().manual_seed(17), dtype=DTYPE)
    packed = torch.cat([offset, mask], 1).contiguous(memory_format=torch.channels_last).requires_grad_()
    image = input.contiguous(memory_format=torch.channels_last).requires_grad_()
    ours = [image, packed[:, :18], packed[:, 18:], weight.clone().requires_grad_(), bias.clone().requires_grad_()]
    out = modulated_deform_conv2d(*ours)
    out.backward(grad_out.contiguous(memory_format=torch.channels_last))
    naive = [t.clone().requires_grad_() for t in (input, offset, mask, weight, bias)]
    naive_deform_conv(*naive).backward(grad_out)
    assert image.grad.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(image.grad, naive[0].grad)
    torch.testing.assert_close(packed.grad, torch.cat([naive[1].grad, naive[2].grad], 1))
    for name, a, b in zip(("weight", "bias"), ours[3:], naive[3:]):
        torch.testing.assert_close(a.grad, b.grad, msg=lambda m, name=name: f"{name}: {m}")


def test_channels_last_gradcheck():
    case = random_case(batch=1, channels=2, height=4, width=5, out_ch=2, offset_scale=1.0, seed=18)
    leaves = tuple(t.contiguous(memory_format=torch.channels_last).requires_grad_() if t.dim() == 4
                   else t.requires_grad_() for t in case)
    assert torch.autograd.gradcheck(lambda *args: modulated_deform_conv2d(*args, chunk_rows=2), leaves,
                                    eps=1e-6, atol=1e-6)


def test_module_takes_images_of_any_strides():
    """A permuted input (numpy's HWC images transposed, as the official loaders give them) once failed in a view."""
    torch.manual_seed(0)
    layer = DeformConv2d(8, 4)
    torch.nn.init.normal_(layer.conv_offset_mask.weight, std=0.1)
    x = torch.randn(2, 12, 14, 8).permute(0, 3, 1, 2)
    # conv_offset_mask may take another conv2d kernel for other strides: equal up to rounding.
    torch.testing.assert_close(layer(x), layer(x.contiguous()))


@pytest.mark.parametrize("chunk_rows", [1, 2, 1000])
def test_chunked_equals_unchunked(chunk_rows):
    leaves = [t.requires_grad_() for t in random_case(batch=2, height=7, width=5, seed=9)]
    outs, grads = [], []
    for rows in (None, chunk_rows):
        out = modulated_deform_conv2d(*leaves, chunk_rows=rows)
        grads.append(torch.autograd.grad((out * out).sum(), leaves))
        outs.append(out.detach())
    torch.testing.assert_close(outs[0], outs[1], atol=1e-12, rtol=1e-12)
    for g0, g1 in zip(*grads):
        torch.testing.assert_close(g0, g1, atol=1e-12, rtol=1e-12)


# --- gradients ---------------------------------------------------------------------------------


@pytest.mark.parametrize("stride, dilation", [(1, 1), (2, 2)])
def test_gradcheck(stride, dilation):
    case = random_case(batch=1, channels=2, height=4, width=5, out_ch=2, stride=stride, dilation=dilation,
                       offset_scale=1.0, seed=10)
    leaves = tuple(t.requires_grad_() for t in case)

    def fn(*args):
        return modulated_deform_conv2d(*args, stride=stride, padding=1, dilation=dilation, chunk_rows=2)

    assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-6)


def test_backward_matches_naive_loop():
    case = random_case(offset_scale=2.0, seed=11)
    grad_out = torch.randn(2, 4, 5, 6, generator=torch.Generator().manual_seed(12), dtype=DTYPE)
    ours = [t.clone().requires_grad_() for t in case]
    naive = [t.clone().requires_grad_() for t in case]
    modulated_deform_conv2d(*ours).backward(grad_out)
    naive_deform_conv(*naive).backward(grad_out)
    for name, a, b in zip(("input", "offset", "mask", "weight", "bias"), ours, naive):
        torch.testing.assert_close(a.grad, b.grad, msg=lambda m, name=name: f"{name}: {m}")


def test_backward_at_integer_positions_matches_naive_loop():
    # Integer sample positions: the offset gradient is the one-sided difference toward +1 (floor).
    input, offset, mask, weight, bias = random_case(seed=13)
    offset = torch.randint(-2, 3, offset.shape, generator=torch.Generator().manual_seed(14)).to(DTYPE)
    case = (input, offset, mask, weight, bias)
    ours = [t.clone().requires_grad_() for t in case]
    naive = [t.clone().requires_grad_() for t in case]
    modulated_deform_conv2d(*ours).sum().backward()
    naive_deform_conv(*naive).sum().backward()
    for a, b in zip(ours, naive):
        torch.testing.assert_close(a.grad, b.grad)


def test_partial_requires_grad():
    input, offset, mask, weight, bias = random_case(seed=15)
    offset.requires_grad_()
    out = modulated_deform_conv2d(input, offset, mask, weight, bias)
    (grad,) = torch.autograd.grad(out.sum(), offset)
    full = offset.detach().clone().requires_grad_()
    naive_deform_conv(input, full, mask, weight, bias).sum().backward()
    torch.testing.assert_close(grad, full.grad)


# --- module ------------------------------------------------------------------------------------


def test_module_state_dict_layout():
    layer = DeformConv2d(32, 16)
    shapes = {key: tuple(value.shape) for key, value in layer.state_dict().items()}
    assert shapes == {
        "weight": (16, 32, 3, 3),
        "bias": (16,),
        "conv_offset_mask.weight": (27, 32, 3, 3),
        "conv_offset_mask.bias": (27,),
    }


def test_module_at_init_is_half_weighted_conv():
    layer = DeformConv2d(3, 4).double()
    torch.nn.init.normal_(layer.bias)
    x = torch.randn(2, 3, 6, 7, dtype=DTYPE)
    torch.testing.assert_close(layer(x), F.conv2d(x, 0.5 * layer.weight, layer.bias, padding=1))


def test_module_splits_offsets_and_mask_like_official():
    torch.manual_seed(16)
    layer = DeformConv2d(3, 4, stride=2).double()
    torch.nn.init.normal_(layer.conv_offset_mask.weight, std=0.5)
    torch.nn.init.normal_(layer.conv_offset_mask.bias)
    x = torch.randn(1, 3, 7, 8, dtype=DTYPE)
    raw = F.conv2d(x, layer.conv_offset_mask.weight, layer.conv_offset_mask.bias, stride=2, padding=1)
    # Official: o1, o2, m = chunk(raw, 3); offset = cat(o1, o2); mask = sigmoid(m).
    o1, o2, logits = torch.chunk(raw, 3, dim=1)
    ref = naive_deform_conv(x, torch.cat([o1, o2], 1), torch.sigmoid(logits), layer.weight, layer.bias, stride=2)
    with torch.no_grad():
        torch.testing.assert_close(layer(x), ref)


def test_module_backward_reaches_offset_conv():
    torch.manual_seed(17)
    layer = DeformConv2d(3, 4)
    layer(torch.randn(1, 3, 8, 8)).square().sum().backward()
    assert layer.conv_offset_mask.weight.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in layer.parameters())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    case = random_case(batch=2, channels=8, height=12, width=14, out_ch=6, offset_scale=2.0, seed=18)
    leaves_cpu = [t.clone().requires_grad_() for t in case]
    leaves_gpu = [t.cuda().requires_grad_() for t in case]
    out_cpu = modulated_deform_conv2d(*leaves_cpu)
    out_gpu = modulated_deform_conv2d(*leaves_gpu)
    torch.testing.assert_close(out_gpu.cpu(), out_cpu)
    out_cpu.square().sum().backward()
    out_gpu.square().sum().backward()
    for a, b in zip(leaves_cpu, leaves_gpu):
        torch.testing.assert_close(b.grad.cpu(), a.grad)


def _spy_on_torchvision(monkeypatch):
    """Calls of torchvision's kernel from modulated_deform_conv2d, counted (so a test knows it ran)."""
    fused, calls = deform_conv._torchvision_deform_conv2d(), []

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return fused(*args, **kwargs)

    monkeypatch.setattr(deform_conv, "_torchvision_deform_conv2d", lambda: spy)
    return calls


def test_torchvision_path_only_on_cuda(monkeypatch):
    # Whether or not torchvision is installed: on the CPU the PyTorch implementation runs.
    calls = []
    monkeypatch.setattr(deform_conv, "_torchvision_deform_conv2d", lambda: lambda *args, **kwargs: calls.append(1))
    case = random_case(seed=22)
    out = modulated_deform_conv2d(*case)
    assert not calls
    torch.testing.assert_close(out, naive_deform_conv(*case))


needs_cuda_torchvision = pytest.mark.skipif(
    not torch.cuda.is_available() or deform_conv._torchvision_deform_conv2d() is None,
    reason="needs CUDA and torchvision",
)


@needs_cuda_torchvision
@pytest.mark.parametrize("stride, padding, dilation", [(1, 1, 1), (2, 1, 1), (1, 2, 2)])
def test_cuda_torchvision_path_matches_pytorch_path(monkeypatch, stride, padding, dilation):
    case = random_case(batch=2, channels=8, height=12, width=14, out_ch=6, stride=stride, padding=padding,
                       dilation=dilation, offset_scale=2.0, seed=20)
    options = {"stride": stride, "padding": padding, "dilation": dilation}
    fused_leaves = [t.cuda().requires_grad_() for t in case]
    torch_leaves = [t.cuda().requires_grad_() for t in case]
    calls = _spy_on_torchvision(monkeypatch)
    fused = modulated_deform_conv2d(*fused_leaves, **options)
    assert len(calls) == 1
    monkeypatch.setattr(deform_conv, "_torchvision_deform_conv2d", lambda: None)
    ours = modulated_deform_conv2d(*torch_leaves, **options)
    torch.testing.assert_close(fused, ours)
    grad = torch.randn_like(ours)
    fused.backward(grad)
    ours.backward(grad)
    for name, a, b in zip(("input", "offset", "mask", "weight", "bias"), fused_leaves, torch_leaves):
        torch.testing.assert_close(a.grad, b.grad, msg=lambda m, name=name: f"{name}: {m}")


@needs_cuda_torchvision
def test_cuda_torchvision_path_gradcheck(monkeypatch):
    case = random_case(batch=1, channels=2, height=4, width=5, out_ch=2, offset_scale=1.0, seed=21)
    leaves = tuple(t.cuda().requires_grad_() for t in case)
    calls = _spy_on_torchvision(monkeypatch)
    assert torch.autograd.gradcheck(modulated_deform_conv2d, leaves, eps=1e-6, atol=1e-6)
    assert calls


# --- exceptions --------------------------------------------------------------------------------


def test_exceptions():
    input, offset, mask, weight, bias = random_case()
    with pytest.raises(ValueError, match="offset"):
        modulated_deform_conv2d(input, offset[:, :9], mask, weight, bias)
    with pytest.raises(ValueError, match="mask"):
        modulated_deform_conv2d(input, offset, mask[..., :-1], weight, bias)
    with pytest.raises(ValueError, match="weight"):
        modulated_deform_conv2d(input, offset, mask, weight[:, :2], bias)
    with pytest.raises(ValueError, match="bias"):
        modulated_deform_conv2d(input, offset, mask, weight, bias[:2])
    with pytest.raises(ValueError, match="input"):
        modulated_deform_conv2d(input[0], offset, mask, weight, bias)
    with pytest.raises(ValueError, match="mask: expected torch.float64"):
        modulated_deform_conv2d(input, offset, mask.float(), weight, bias)
    with pytest.raises(ValueError, match="offset: expected finite"):
        modulated_deform_conv2d(input, offset.clone().fill_(float("nan")), mask, weight, bias)
    with pytest.raises(ValueError, match="stride"):
        modulated_deform_conv2d(input, offset, mask, weight, bias, stride=0)
    with pytest.raises(ValueError, match="chunk_rows"):
        modulated_deform_conv2d(input, offset, mask, weight, bias, chunk_rows=0)
    with pytest.raises(ValueError, match="too small"):
        modulated_deform_conv2d(input, offset, mask, torch.randn(4, 3, 9, 9, dtype=DTYPE), padding=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16])
def test_low_precision_dtypes(dtype):
    case = random_case(channels=4, height=8, width=9, out_ch=5, seed=19, dtype=torch.float32)
    out = modulated_deform_conv2d(*(t.to(dtype) for t in case))
    ref = modulated_deform_conv2d(*(t.double() for t in case))
    assert out.dtype == dtype
    scale = ref.abs().max()
    tolerance = {torch.float32: 1e-6, torch.bfloat16: 2e-2, torch.float16: 4e-3}[dtype]
    assert (out.double() - ref).abs().max() <= tolerance * scale
