import math

import pytest
import torch
import torch.nn.functional as F
from torch.autograd import gradcheck

from geomvs.hypotheses import (
    cascade_hypotheses,
    inverse_cascade_hypotheses,
    inverse_depth_hypotheses,
    per_pixel_hypotheses,
    resize_hypotheses,
    uniform_hypotheses,
    upsample_depth,
)


def _tol(dtype):
    return {"atol": 1e-4, "rtol": 1e-6} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-12}


# ------------------------------------------------------------------------------------------- uniform


@pytest.mark.parametrize("batch,num_depths", [(1, 2), (2, 5), (3, 48)])
def test_uniform_closed_form(dtype, batch, num_depths):
    depth_min = torch.tensor([425.0, 1.0, 0.5][:batch], dtype=dtype)
    depth_max = torch.tensor([935.0, 2.0, 100.0][:batch], dtype=dtype)
    hyp = uniform_hypotheses(depth_min, depth_max, num_depths, height=3, width=4)
    assert hyp.shape == (batch, num_depths, 3, 4) and hyp.dtype == dtype
    for b in range(batch):
        lo, hi = float(depth_min[b]), float(depth_max[b])
        for i in range(num_depths):
            expected = lo + i * (hi - lo) / (num_depths - 1)
            assert torch.allclose(hyp[b, i], torch.full((3, 4), expected, dtype=dtype), **_tol(dtype))
    # Both endpoints are included.
    torch.testing.assert_close(hyp[:, 0, 0, 0], depth_min, **_tol(dtype))
    torch.testing.assert_close(hyp[:, -1, 0, 0], depth_max, **_tol(dtype))


def test_uniform_official_stage1_values():
    # The official stage 1 of the reference inputs: 425 .. 931.1488 in 48 samples, float32.
    depth_min, depth_max = torch.tensor([425.0]), torch.tensor([931.1488037109375])
    hyp = uniform_hypotheses(depth_min, depth_max, 48, height=1, width=1)[0, :, 0, 0]
    interval = (depth_max - depth_min) / 47
    expected = depth_min + torch.arange(48, dtype=torch.float32) * interval
    assert torch.equal(hyp, expected)


def test_uniform_gradcheck():
    depth_min = torch.tensor([1.0, 2.0], dtype=torch.float64, requires_grad=True)
    depth_max = torch.tensor([3.0, 5.0], dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda a, b: uniform_hypotheses(a, b, 4, height=2, width=2), (depth_min, depth_max))


def test_uniform_rejects_bad_input():
    lo, hi = torch.tensor([1.0]), torch.tensor([2.0])
    with pytest.raises(ValueError, match="num_depths"):
        uniform_hypotheses(lo, hi, 1, height=2, width=2)
    with pytest.raises(ValueError, match="depth_min must be < depth_max"):
        uniform_hypotheses(hi, lo, 4, height=2, width=2)
    with pytest.raises(ValueError, match="depth_min must be < depth_max"):
        uniform_hypotheses(lo, lo, 4, height=2, width=2)
    with pytest.raises(ValueError, match="depth_max: expected finite"):
        uniform_hypotheses(lo, torch.tensor([float("inf")]), 4, height=2, width=2)
    with pytest.raises(ValueError, match="depth_min: expected finite"):
        uniform_hypotheses(torch.tensor([float("nan")]), hi, 4, height=2, width=2)
    with pytest.raises(ValueError, match="depth_max: dimension B"):
        uniform_hypotheses(lo, torch.tensor([2.0, 3.0]), 4, height=2, width=2)


# ------------------------------------------------------------------------------------- inverse depth


@pytest.mark.parametrize("batch,num_depths", [(1, 2), (2, 7)])
def test_inverse_depth_evenly_spaced_in_inverse(dtype, batch, num_depths):
    depth_min = torch.tensor([0.5, 425.0][:batch], dtype=dtype)
    depth_max = torch.tensor([50.0, 935.0][:batch], dtype=dtype)
    hyp = inverse_depth_hypotheses(depth_min, depth_max, num_depths, height=2, width=3)
    assert hyp.shape == (batch, num_depths, 2, 3)
    assert bool((hyp[:, 1:] > hyp[:, :-1]).all())
    inverse = 1.0 / hyp[:, :, 0, 0].double()
    for b in range(batch):
        step = (1 / float(depth_max[b]) - 1 / float(depth_min[b])) / (num_depths - 1)
        expected = 1 / float(depth_min[b]) + step * torch.arange(num_depths, dtype=torch.float64)
        torch.testing.assert_close(inverse[b], expected, atol=1e-6 if dtype == torch.float32 else 1e-12, rtol=1e-5)
    torch.testing.assert_close(hyp[:, 0, 1, 2], depth_min, **_tol(dtype))
    torch.testing.assert_close(hyp[:, -1, 1, 2], depth_max, atol=1e-3, rtol=1e-5)


def test_inverse_depth_rejects_bad_input():
    with pytest.raises(ValueError, match="depth_min: inverse-depth sampling needs depth_min > 0"):
        inverse_depth_hypotheses(torch.tensor([0.0]), torch.tensor([2.0]), 4, height=2, width=2)
    with pytest.raises(ValueError, match="num_depths"):
        inverse_depth_hypotheses(torch.tensor([1.0]), torch.tensor([2.0]), 0, height=2, width=2)
    with pytest.raises(ValueError, match="depth_min must be < depth_max"):
        inverse_depth_hypotheses(torch.tensor([3.0]), torch.tensor([2.0]), 4, height=2, width=2)


# ------------------------------------------------------------------------------------------- cascade


def _naive_cascade(depth, num_depths, interval, clamp=None, *, inverse=False):
    """The cascade window around each depth (or, ``inverse``, its inverse), sampled in order of depth."""
    out = torch.empty(depth.shape[0], num_depths, *depth.shape[1:], dtype=torch.float64)
    if inverse and clamp is not None:
        clamp = (1 / clamp[1], 1 / clamp[0])
    for b in range(depth.shape[0]):
        step = interval if isinstance(interval, float) else float(interval[b])
        for y in range(depth.shape[1]):
            for x in range(depth.shape[2]):
                centre = 1 / float(depth[b, y, x]) if inverse else float(depth[b, y, x])
                low, high = centre - num_depths / 2 * step, centre + num_depths / 2 * step
                if clamp is not None:
                    low = min(max(low, clamp[0]), clamp[1])
                    high = min(max(high, clamp[0]), clamp[1])
                for i in range(num_depths):
                    if inverse:
                        out[b, i, y, x] = 1 / (high - i * (high - low) / (num_depths - 1))
                    else:
                        out[b, i, y, x] = low + i * (high - low) / (num_depths - 1)
    return out


@pytest.mark.parametrize("batch,num_depths", [(1, 8), (2, 32), (3, 3)])
def test_cascade_official_semantics(dtype, rng, batch, num_depths):
    depth = (430.0 + 500.0 * torch.rand(batch, 3, 4, generator=rng, dtype=torch.float64)).to(dtype)
    hyp = cascade_hypotheses(depth, num_depths, 2.5)
    assert hyp.shape == (batch, num_depths, 3, 4) and hyp.dtype == dtype
    torch.testing.assert_close(hyp.double(), _naive_cascade(depth, num_depths, 2.5), **_tol(dtype))
    # Centred on the previous depth, spanning D * interval, spacing D * interval / (D - 1).
    torch.testing.assert_close(hyp.mean(1), depth, **_tol(dtype))
    torch.testing.assert_close(hyp[:, -1] - hyp[:, 0], torch.full_like(depth, num_depths * 2.5), **_tol(dtype))
    spacing = num_depths * 2.5 / (num_depths - 1)
    torch.testing.assert_close(hyp.diff(dim=1), torch.full_like(hyp[:, 1:], spacing), **_tol(dtype))


def test_cascade_is_not_clamped_by_default():
    depth = torch.tensor([[[426.0, 930.0]]], dtype=torch.float64)
    hyp = cascade_hypotheses(depth, 8, 2.0)
    assert hyp[0, 0, 0, 0] == 426.0 - 8.0 and hyp[0, -1, 0, 1] == 930.0 + 8.0


def test_cascade_clamp_option(rng):
    depth = torch.tensor([[[426.0, 700.0, 934.0]], [[500.0, 500.0, 500.0]]], dtype=torch.float64)
    hyp = cascade_hypotheses(depth, 8, 2.0, clamp=(425.0, 935.0))
    torch.testing.assert_close(hyp, _naive_cascade(depth, 8, 2.0, clamp=(425.0, 935.0)))
    assert bool((hyp >= 425.0).all() and (hyp <= 935.0).all())
    assert hyp[0, 0, 0, 0] == 425.0 and hyp[0, -1, 0, 0] == 434.0
    assert hyp[0, 0, 0, 2] == 926.0 and hyp[0, -1, 0, 2] == 935.0
    torch.testing.assert_close(hyp[0, :, 0, 1], cascade_hypotheses(depth, 8, 2.0)[0, :, 0, 1])
    # Per-batch bounds as tensors.
    per_batch = cascade_hypotheses(depth, 8, 2.0, clamp=(torch.tensor([425.0, 499.0]), torch.tensor([935.0, 501.0])))
    assert bool((per_batch[1] >= 499.0).all() and (per_batch[1] <= 501.0).all())


def test_cascade_tensor_interval(rng):
    depth = 500.0 + torch.rand(2, 3, 3, generator=rng, dtype=torch.float64)
    interval = torch.tensor([1.0, 4.0], dtype=torch.float64)
    hyp = cascade_hypotheses(depth, 4, interval)
    torch.testing.assert_close(hyp, _naive_cascade(depth, 4, interval))
    # A 0-d tensor (the official code's depth interval) is one interval for the whole batch.
    torch.testing.assert_close(cascade_hypotheses(depth, 4, torch.tensor(2.0, dtype=torch.float64)),
                               _naive_cascade(depth, 4, 2.0))


@pytest.mark.parametrize("sampler,scale", [(cascade_hypotheses, 1.0), (inverse_cascade_hypotheses, 0.01)])
def test_cascade_gradcheck(rng, sampler, scale):
    depth = (5.0 + torch.rand(2, 2, 3, generator=rng, dtype=torch.float64)).requires_grad_()
    interval = (scale * torch.tensor([0.1, 0.2], dtype=torch.float64)).requires_grad_()
    assert gradcheck(lambda d, i: sampler(d, 4, i), (depth, interval))


@pytest.mark.parametrize("sampler,name", [(cascade_hypotheses, "interval"),
                                          (inverse_cascade_hypotheses, "inverse_interval")])
def test_cascade_samplers_reject_bad_intervals(sampler, name):
    depth = torch.full((1, 2, 2), 5.0)
    with pytest.raises(ValueError, match="num_depths"):
        sampler(depth, 1, 0.01)
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match=f"{name}: expected a positive finite value"):
            sampler(depth, 4, bad)
    with pytest.raises(ValueError, match=f"{name}: expected positive"):
        sampler(depth, 4, torch.tensor([0.0]))
    with pytest.raises(ValueError, match=f"{name}: expected finite"):
        sampler(depth, 4, torch.tensor([float("inf")]))
    with pytest.raises(ValueError, match=f"{name}: dimension B"):
        sampler(depth, 4, torch.tensor([0.01, 0.02]))


def test_cascade_rejects_bad_input():
    depth = torch.full((1, 2, 2), 5.0)
    with pytest.raises(ValueError, match="num_depths"):
        cascade_hypotheses(depth, 1, 0.1)
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="interval"):
            cascade_hypotheses(depth, 4, bad)
    with pytest.raises(ValueError, match="interval: expected positive"):
        cascade_hypotheses(depth, 4, torch.tensor([0.0]))
    with pytest.raises(ValueError, match="interval: expected finite"):
        cascade_hypotheses(depth, 4, torch.tensor([float("inf")]))
    with pytest.raises(ValueError, match="interval: dimension B"):
        cascade_hypotheses(depth, 4, torch.tensor([0.1, 0.2]))
    with pytest.raises(ValueError, match="depth: expected finite"):
        cascade_hypotheses(torch.tensor([[[float("nan")]]]), 4, 0.1)
    with pytest.raises(ValueError, match="depth"):
        cascade_hypotheses(torch.ones(2, 2), 4, 0.1)
    with pytest.raises(ValueError, match="depth_min must be < depth_max"):
        cascade_hypotheses(depth, 4, 0.1, clamp=(6.0, 4.0))


# ---------------------------------------------------------------------------------------- per pixel


@pytest.mark.parametrize("batch,num_depths", [(1, 1), (3, 48)])
def test_per_pixel_hypotheses_is_an_expanded_view(dtype, rng, batch, num_depths):
    values = (425.0 + 500.0 * torch.rand(batch, num_depths, generator=rng, dtype=torch.float64)).to(dtype)
    hyp = per_pixel_hypotheses(values, 3, 5)
    assert hyp.shape == (batch, num_depths, 3, 5) and hyp.dtype == dtype
    for b in range(batch):
        for d in range(num_depths):
            assert bool((hyp[b, d] == values[b, d]).all())
    # A view: no copy of the (B, D) samples per pixel.
    assert hyp.data_ptr() == values.data_ptr() and hyp.stride()[2:] == (0, 0)


def test_per_pixel_hypotheses_rejects_bad_input_and_upcasts():
    with pytest.raises(ValueError, match="depth_values: expected 2 dims"):
        per_pixel_hypotheses(torch.ones(2, 3, 4), 3, 5)
    assert per_pixel_hypotheses(torch.ones(1, 4, dtype=torch.bfloat16), 2, 2).dtype == torch.float32


def test_per_pixel_hypotheses_gradcheck(rng):
    values = torch.rand(2, 3, generator=rng, dtype=torch.float64).requires_grad_()
    assert gradcheck(lambda v: per_pixel_hypotheses(v, 2, 3), (values,))


# ---------------------------------------------------------------------------------- inverse cascade


@pytest.mark.parametrize("batch,num_depths", [(1, 8), (2, 32), (3, 3)])
def test_inverse_cascade_matches_naive_loop(dtype, rng, batch, num_depths):
    depth = (430.0 + 500.0 * torch.rand(batch, 3, 4, generator=rng, dtype=torch.float64)).to(dtype)
    step = 1e-5
    hyp = inverse_cascade_hypotheses(depth, num_depths, step)
    assert hyp.shape == (batch, num_depths, 3, 4) and hyp.dtype == dtype
    torch.testing.assert_close(hyp.double(), _naive_cascade(depth, num_depths, step, inverse=True),
                               atol=1e-2 if dtype == torch.float32 else 1e-9, rtol=1e-6)
    # Increasing in depth, evenly spaced in inverse depth, centred on the previous inverse depth.
    assert bool((hyp.diff(dim=1) > 0).all())
    inverse = 1 / hyp.double()
    spacing = num_depths * step / (num_depths - 1)
    torch.testing.assert_close(inverse.diff(dim=1), torch.full_like(inverse[:, 1:], -spacing),
                               atol=1e-8 if dtype == torch.float32 else 1e-15, rtol=0)
    torch.testing.assert_close(inverse.mean(1), 1 / depth.double(), atol=1e-9, rtol=1e-6)


def test_inverse_cascade_clamp_and_tensor_interval(rng):
    depth = torch.tensor([[[426.0, 700.0, 934.0]], [[500.0, 500.0, 500.0]]], dtype=torch.float64)
    step = torch.tensor([2e-5, 1e-5], dtype=torch.float64)
    hyp = inverse_cascade_hypotheses(depth, 8, step, clamp=(425.0, 935.0))
    torch.testing.assert_close(hyp, _naive_cascade(depth, 8, step, clamp=(425.0, 935.0), inverse=True))
    assert bool((hyp >= 425.0 - 1e-9).all() and (hyp <= 935.0 + 1e-9).all())
    torch.testing.assert_close(hyp[0, 0, 0, 0], torch.tensor(425.0, dtype=torch.float64))
    torch.testing.assert_close(hyp[0, -1, 0, 2], torch.tensor(935.0, dtype=torch.float64))
    torch.testing.assert_close(hyp[1], inverse_cascade_hypotheses(depth, 8, step)[1])


def test_inverse_cascade_rejects_bad_input():
    depth = torch.full((1, 2, 2), 5.0)
    with pytest.raises(ValueError, match="depth: inverse-depth sampling needs depths > 0"):
        inverse_cascade_hypotheses(torch.zeros(1, 2, 2), 4, 0.01)
    with pytest.raises(ValueError, match="inverse_interval: the window passes infinite depth"):
        inverse_cascade_hypotheses(depth, 4, 0.1)
    with pytest.raises(ValueError, match=r"clamp\[0\]: inverse-depth sampling needs depth_min > 0"):
        inverse_cascade_hypotheses(depth, 4, 0.1, clamp=(0.0, 10.0))
    # Clamped, a window past infinity stops at depth_max.
    assert float(inverse_cascade_hypotheses(depth, 4, 0.1, clamp=(1.0, 10.0)).max()) == pytest.approx(10.0)


# --------------------------------------------------------------------------------- resize / upsample


@pytest.mark.parametrize("size", [(8, 10), (2, 3), (7, 5)])
def test_resize_constant_per_depth_is_exact(dtype, size):
    values = torch.tensor([[425.0, 437.5, 933.25], [1.0, 2.0, 3.0]], dtype=dtype)
    hyp = values[:, :, None, None].expand(2, 3, 4, 5).contiguous()
    resized = resize_hypotheses(hyp, *size)
    assert resized.shape == (2, 3, *size)
    assert torch.equal(resized, values[:, :, None, None].expand(2, 3, *size))


def test_resize_keeps_each_depth_slice_separate(rng):
    hyp = torch.rand(1, 4, 3, 3, generator=rng, dtype=torch.float64)
    resized = resize_hypotheses(hyp, 6, 6)
    for d in range(4):
        torch.testing.assert_close(resized[:, d], upsample_depth(hyp[:, d], 6, 6))


def test_upsample_depth_closed_form():
    depth = torch.tensor([[[0.0, 1.0], [2.0, 3.0]]], dtype=torch.float64)
    up = upsample_depth(depth, 4, 4)
    # align_corners=False: output pixel i reads input coordinate (i + 0.5) / 2 - 0.5, clamped at the border.
    row = torch.tensor([0.0, 0.25, 0.75, 1.0], dtype=torch.float64)
    expected = row[None, :] + 2.0 * row[:, None]
    torch.testing.assert_close(up[0], expected)
    assert upsample_depth(torch.ones(3, 2, 2), 5, 7).shape == (3, 5, 7)


def test_upsample_depth_center_is_f_interpolate_bit_for_bit(rng):
    depth = 425.0 + 500.0 * torch.rand(2, 5, 7, generator=rng)
    for size in ((10, 14), (20, 28), (3, 4)):
        expected = F.interpolate(depth[:, None], size=size, mode="bilinear", align_corners=False)[:, 0]
        assert torch.equal(upsample_depth(depth, *size), expected)
        assert torch.equal(upsample_depth(depth, *size, convention="center"), expected)


@pytest.mark.parametrize("low,high", [((4, 5), (16, 20)), ((8, 10), (16, 20)), ((5, 7), (12, 13)), ((6, 8), (6, 8))])
def test_upsample_depth_corner_keeps_a_linear_function_of_the_camera_pixels(dtype, low, high):
    # A depth map linear in the low-res pixel coordinates; K scaled by s = w_out / w_in maps low-res pixel x to
    # x * s, so the high-res map is the same function of x / s, wherever x / s lies within the low-res grid.
    (h_in, w_in), (h_out, w_out) = low, high
    ys, xs = torch.meshgrid(torch.arange(h_in, dtype=dtype), torch.arange(w_in, dtype=dtype), indexing="ij")
    depth = (500.0 + 3.0 * xs - 2.0 * ys)[None].expand(2, -1, -1) * torch.tensor([1.0, 2.0], dtype=dtype)[:, None, None]
    up = upsample_depth(depth, h_out, w_out, convention="corner")
    assert up.shape == (2, h_out, w_out) and up.dtype == dtype
    y_hi, x_hi = torch.meshgrid(torch.arange(h_out, dtype=torch.float64), torch.arange(w_out, dtype=torch.float64),
                                indexing="ij")
    x_lo, y_lo = x_hi * w_in / w_out, y_hi * h_in / h_out
    expected = (500.0 + 3.0 * x_lo - 2.0 * y_lo)[None] * torch.tensor([1.0, 2.0], dtype=torch.float64)[:, None, None]
    interior = (x_lo <= w_in - 1) & (y_lo <= h_in - 1)
    assert bool(interior.any())
    torch.testing.assert_close(up.double()[:, interior], expected[:, interior], **_tol(dtype))
    # Beyond the last low-res pixel centre it holds the border value.
    border = (500.0 + 3.0 * torch.minimum(x_lo, torch.tensor(w_in - 1.0))
              - 2.0 * torch.minimum(y_lo, torch.tensor(h_in - 1.0)))[None] * torch.tensor([1.0, 2.0])[:, None, None]
    torch.testing.assert_close(up.double(), border.double(), **_tol(dtype))
    # The centre convention is another map: it reads (x + 0.5) w_in / w_out - 0.5.
    if low != high:
        assert not torch.allclose(upsample_depth(depth, h_out, w_out), up)


def test_upsample_depth_corner_gradcheck(rng):
    depth = torch.rand(2, 3, 4, generator=rng, dtype=torch.float64).requires_grad_()
    assert gradcheck(lambda d: upsample_depth(d, 7, 9, convention="corner"), (depth,))


def test_upsample_depth_rejects_bad_convention():
    with pytest.raises(ValueError, match="convention: expected 'center' or 'corner', got 'edge'"):
        upsample_depth(torch.ones(1, 2, 2), 4, 4, convention="edge")


def test_resize_rejects_bad_shapes():
    with pytest.raises(ValueError, match="hypotheses"):
        resize_hypotheses(torch.ones(2, 3, 4), 4, 4)
    with pytest.raises(ValueError, match="depth"):
        upsample_depth(torch.ones(2, 1, 3, 4), 4, 4)


# ------------------------------------------------------------------------------------- mixed precision


def test_cascade_under_autocast_is_float32(autocast):
    # a 512x640 DTU-like depth map: bfloat16 would put 700 mm on a 4 mm grid, coarser than the 1.3 mm spacing
    device, dtype = autocast
    gen = torch.Generator(device=device).manual_seed(0)
    coarse = 450.0 + 400.0 * torch.rand(1, 128, 160, generator=gen, device=device)
    with torch.autocast(device, dtype=dtype):
        previous = upsample_depth(coarse, 512, 640)
        hyp = cascade_hypotheses(previous, 8, 1.325)
        resized = resize_hypotheses(hyp, 256, 320)
        uniform = uniform_hypotheses(torch.tensor([425.0], device=device), torch.tensor([931.1], device=device),
                                     48, height=4, width=5)
    expected = cascade_hypotheses(upsample_depth(coarse, 512, 640), 8, 1.325)
    assert hyp.dtype == resized.dtype == uniform.dtype == torch.float32
    assert torch.equal(hyp, expected)
    assert torch.equal(resized, resize_hypotheses(expected, 256, 320))


def test_reduced_precision_depth_is_upcast():
    depth = torch.full((1, 4, 5), 700.0).bfloat16()
    hyp = cascade_hypotheses(depth, 8, 1.325)
    assert hyp.dtype == torch.float32
    assert torch.equal(hyp, cascade_hypotheses(depth.float(), 8, 1.325))
    assert upsample_depth(depth, 8, 10).dtype == torch.float32
    assert upsample_depth(depth, 8, 10, convention="corner").dtype == torch.float32
    assert inverse_cascade_hypotheses(depth, 8, 1e-5).dtype == torch.float32
