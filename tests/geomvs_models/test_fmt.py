"""Tests for geomvs_models.fmt (and position_encoding): the FMT, its layers and the feature pathway.

Golden data: ``tests/data/transmvsnet_reference/fmt.npz`` (see make_fmt_fixture.py there), the
official FMT_with_pathway weights (random, seeded) with the reference view's features in and out.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from geomvs_models.attention import linear_attention_dense, linear_attention_einsum, softmax_attention
from geomvs_models.fmt import FMT, EncoderLayer, FMTFeatures, FMTWithPathway
from geomvs_models.position_encoding import PositionEncodingSine, sine_position_table

FIXTURE = Path(__file__).resolve().parents[1] / "data" / "transmvsnet_reference" / "fmt.npz"


@pytest.fixture(scope="module")
def golden():
    if not FIXTURE.is_file():
        pytest.fail(f"{FIXTURE} is missing: run tests/data/transmvsnet_reference/make_fmt_fixture.py")
    with np.load(FIXTURE) as z:
        return {k: torch.from_numpy(z[k]) for k in z.files}


def _official_state(golden):
    return {k[len("param.") :]: v for k, v in golden.items() if k.startswith("param.")}


def _tiny(**kw):
    """A small FMTWithPathway: channels (8, 4, 2), 2 heads, 2 blocks, float64."""
    torch.manual_seed(0)
    opts = dict(num_heads=2, num_blocks=2, d_ff=16, max_shape=(16, 16))
    opts.update(kw)
    return FMTWithPathway((8, 4, 2), **opts).double()


def _stages(b, v, channels=(8, 4, 2), h=3, w=4, *, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return tuple(
        torch.randn(b, v, c, h * 2**i, w * 2**i, generator=g, dtype=dtype) for i, c in enumerate(channels)
    )


# --- positional encoding -----------------------------------------------------------------------


def test_sine_table_closed_form():
    table = sine_position_table(32, 600, 600, dtype=torch.float64)
    assert table.shape == (32, 600, 600)
    for y, x in [(0, 0), (0, 599), (17, 3), (599, 250)]:
        for i in range(8):
            f = math.exp(-2 * i * math.log(10000.0) / 16)
            expected = [math.sin((x + 1) * f), math.cos((x + 1) * f), math.sin((y + 1) * f), math.cos((y + 1) * f)]
            for j in range(4):
                assert table[4 * i + j, y, x].item() == pytest.approx(expected[j], abs=1e-12)


def test_sine_table_float32_like_official():
    # the official table is computed in float32; positions up to 600 cost ~1e-4 of phase there
    for h, w in [(1, 600), (600, 1)]:
        t32 = sine_position_table(32, h, w)
        assert t32.dtype == torch.float32
        t64 = sine_position_table(32, h, w, dtype=torch.float64)
        torch.testing.assert_close(t32.double(), t64, rtol=0, atol=2e-4)
    assert PositionEncodingSine().pe.dtype == torch.float32


def test_sine_table_errors():
    with pytest.raises(ValueError, match="multiple of 4"):
        sine_position_table(30, 4, 4)
    with pytest.raises(ValueError, match="positive sizes"):
        sine_position_table(8, 0, 4)


def test_position_encoding_module():
    pe = PositionEncodingSine(8, max_shape=(6, 7))
    assert pe.state_dict() == {}  # non-persistent, as in the official checkpoint
    x = torch.randn(2, 8, 4, 5, dtype=torch.float64)
    pe = pe.double()
    torch.testing.assert_close(pe(x), x + sine_position_table(8, 4, 5, dtype=torch.float64).double(), rtol=0, atol=1e-7)
    assert pe(x).shape == (2, 8, 4, 5)
    with pytest.raises(ValueError, match="exceeds the positional table's max_shape 6x7"):
        pe(torch.randn(1, 8, 7, 5, dtype=torch.float64))
    with pytest.raises(ValueError, match="dimension C is 4"):
        pe(torch.randn(1, 4, 2, 2, dtype=torch.float64))


# --- encoder layer -----------------------------------------------------------------------------


@pytest.mark.parametrize("n,length,s", [(1, 5, 5), (2, 4, 7)])
def test_encoder_layer_formula(n, length, s):
    torch.manual_seed(0)
    layer = EncoderLayer(16, 4, d_ff=24).double()
    x = torch.randn(n, length, 16, dtype=torch.float64)
    source = torch.randn(n, s, 16, dtype=torch.float64)
    y = F.layer_norm(x + layer.attention(x, source), (16,), layer.norm1.weight, layer.norm1.bias)
    hidden = torch.relu(F.linear(y, layer.linear1.weight, layer.linear1.bias))
    ffn = F.linear(hidden, layer.linear2.weight, layer.linear2.bias)
    expected = F.layer_norm(y + ffn, (16,), layer.norm2.weight, layer.norm2.bias)
    torch.testing.assert_close(layer(x, source), expected, rtol=1e-12, atol=1e-12)


def test_encoder_layer_keys():
    keys = set(EncoderLayer().state_dict())
    assert keys == {
        *(f"attention.{p}_projection.{t}" for p in ("query", "key", "value", "out") for t in ("weight", "bias")),
        *(f"{m}.{t}" for m in ("linear1", "linear2", "norm1", "norm2") for t in ("weight", "bias")),
    }


# --- state dict and init -----------------------------------------------------------------------


def test_state_dict_matches_official(golden):
    official = _official_state(golden)
    ours = FMTWithPathway().state_dict()
    assert list(ours) == list(official)  # same names, same order
    assert {k: tuple(v.shape) for k, v in ours.items()} == {k: tuple(v.shape) for k, v in official.items()}
    model = FMTWithPathway()
    model.load_state_dict(official, strict=True)
    assert "FMT.pos_encoding.pe" not in ours
    assert tuple(model.FMT.pos_encoding.pe.shape) == (32, 600, 600)
    assert model.FMT.layer_names == ("self", "cross") * 4


def test_official_init_is_xavier():
    model = FMTWithPathway()
    for name, p in model.FMT.named_parameters():
        if p.dim() > 1:
            bound = math.sqrt(6.0 / (p.shape[0] + p.shape[1]))
            default_bound = 1.0 / math.sqrt(p.shape[1])  # nn.Linear's own init
            assert p.abs().max() <= bound, name
            assert p.abs().max() > default_bound, name


# --- golden: the reference view ----------------------------------------------------------------


@pytest.mark.parametrize("num_sources", [0, 2])
def test_reference_view_matches_official(golden, num_sources):
    model = FMTWithPathway().eval()
    model.load_state_dict(_official_state(golden), strict=True)
    g = torch.Generator().manual_seed(1)
    stages = []
    for s in (1, 2, 3):
        ref = golden[f"raw_stage{s}_view0"][:, None]  # (1, 1, C, H, W)
        src = torch.randn(1, num_sources, *ref.shape[2:], generator=g)  # sources must not change view 0
        stages.append(torch.cat([ref, src], dim=1))
    with torch.no_grad():
        out = model(*stages)
    assert isinstance(out, FMTFeatures)
    for s in (1, 2, 3):
        expected = golden[f"fmt_stage{s}_view0"]
        torch.testing.assert_close(out[s - 1][:, 0], expected, rtol=0, atol=5e-5 * max(1.0, expected.abs().max()))


# --- the batched source path against the per-view definition -----------------------------------


def _tokens(x):
    return x.flatten(2).transpose(1, 2)  # (N, C, h, w) -> (N, h w, C)


def _naive_fmt_with_pathway(model, stage1, stage2, stage3):
    """The per-view official algorithm: a python loop over scenes and views, one view at a time."""
    fmt = model.FMT
    b, v, c, h, w = stage1.shape
    outs = [[], [], []]
    for i in range(b):
        ref = _tokens(fmt.pos_encoding(stage1[i, :1]))
        ref_after_self = []
        for layer, name in zip(fmt.layers, fmt.layer_names):
            if name == "self":
                ref = layer(ref, ref)
                ref_after_self.append(ref)
        views = [ref]
        for j in range(1, v):
            src = _tokens(fmt.pos_encoding(stage1[i, j : j + 1]))
            for k, (layer, name) in enumerate(zip(fmt.layers, fmt.layer_names)):
                src = layer(src, src) if name == "self" else layer(src, ref_after_self[k // 2])
            views.append(src)
        for j, t in enumerate(views):
            f1 = t.transpose(1, 2).reshape(1, c, h, w)
            up = F.interpolate(model.dim_reduction_1(f1), size=stage2.shape[-2:], mode="bilinear", align_corners=False)
            f2 = model.smooth_1(up + stage2[i, j : j + 1])
            up = F.interpolate(model.dim_reduction_2(f2), size=stage3.shape[-2:], mode="bilinear", align_corners=False)
            f3 = model.smooth_2(up + stage3[i, j : j + 1])
            for out, f in zip(outs, (f1, f2, f3)):
                out.append(f[0])
    return [torch.stack(o).unflatten(0, (b, v)) for o in outs]


@pytest.mark.parametrize("b,v", [(1, 1), (1, 3), (2, 4)])
def test_batched_matches_per_view_loop(b, v):
    model = _tiny()
    stages = _stages(b, v)
    out = model(*stages)
    expected = _naive_fmt_with_pathway(model, *stages)
    for got, exp, inp in zip(out, expected, stages):
        assert got.shape == inp.shape
        torch.testing.assert_close(got, exp, rtol=1e-12, atol=1e-12)


def test_official_size_batched_matches_per_view_loop(golden):
    model = FMTWithPathway().double().eval()
    model.load_state_dict(_official_state(golden))
    stages = _stages(2, 3, (32, 16, 8), 6, 5)
    with torch.no_grad():
        out = model(*stages)
        expected = _naive_fmt_with_pathway(model, *stages)
    for got, exp in zip(out, expected):
        torch.testing.assert_close(got, exp, rtol=1e-11, atol=1e-11)


def test_scenes_are_independent():
    model = _tiny()
    stages = _stages(3, 2)
    out = model(*stages)
    single = model(*(s[1:2] for s in stages))
    for a, b in zip(out, single):
        torch.testing.assert_close(a[1:2], b, rtol=1e-12, atol=1e-12)


def test_sources_do_not_affect_each_other_or_the_reference():
    model = _tiny()
    stages = _stages(1, 3)
    out = model(*stages)
    out_two = model(*(s[:, :2] for s in stages))  # drop source view 2
    for a, b in zip(out, out_two):
        torch.testing.assert_close(a[:, :2], b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("attention", [linear_attention_einsum, linear_attention_dense])
def test_attention_is_swappable(attention):
    fast = _tiny()
    other = _tiny(attention=attention)
    other.load_state_dict(fast.state_dict())
    stages = _stages(1, 3)
    for a, b in zip(fast(*stages), other(*stages)):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)
    softmax = _tiny(attention=softmax_attention)
    softmax.load_state_dict(fast.state_dict())
    assert not torch.allclose(softmax(*stages).stage1, fast(*stages).stage1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_follows_module_and_input(dtype):
    model = FMTWithPathway((8, 4, 2), num_heads=2, num_blocks=1, d_ff=8, max_shape=(8, 8)).to(dtype)
    out = model(*_stages(1, 2, dtype=dtype))
    assert all(o.dtype == dtype for o in out)


# --- exceptions --------------------------------------------------------------------------------


def test_shape_errors():
    model = _tiny()
    s1, s2, s3 = _stages(1, 2)
    with pytest.raises(ValueError, match="stage1: dimension C1 is 4"):
        model(s1[:, :, :4], s2, s3)
    with pytest.raises(ValueError, match="stage2: dimension V is 1"):
        model(s1, s2[:, :1], s3)
    with pytest.raises(ValueError, match="stage3: expected 5 dims"):
        model(s1, s2, s3[0])
    with pytest.raises(ValueError, match="exceeds the positional table's max_shape 16x16"):
        model.FMT(torch.zeros(1, 2, 8, 17, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="features: dimension C is 6"):
        model.FMT(torch.zeros(1, 2, 6, 3, 3, dtype=torch.float64))


# --- gradients ---------------------------------------------------------------------------------


def test_gradcheck_fmt():
    fmt = FMT(8, 2, num_blocks=1, d_ff=8, max_shape=(4, 4)).double()
    x = torch.randn(1, 2, 8, 2, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(fmt, (x,))


def test_gradcheck_pathway():
    model = FMTWithPathway((8, 4, 2), num_heads=2, num_blocks=1, d_ff=8, max_shape=(4, 4)).double()
    stages = tuple(s.requires_grad_(True) for s in _stages(1, 2, h=2, w=2))
    assert torch.autograd.gradcheck(lambda *s: tuple(model(*s)), stages, fast_mode=True)


def _layer_grads(model, loss):
    model.zero_grad(set_to_none=True)
    loss.backward()
    nonzero = {}
    for i, layer in enumerate(model.FMT.layers):
        grads = [p.grad for p in layer.parameters()]
        nonzero[i] = [g is not None and bool(g.abs().sum() > 0) for g in grads]
    return nonzero


def test_gradients_reach_layers_through_the_pathway():
    model = _tiny(num_blocks=4)
    stages = _stages(1, 3)
    weights = torch.randn_like(stages[2][:, 1])

    # a source view's stage-3 output depends on all 8 layers: its own self and cross layers,
    # and the reference states its cross layers attend to
    nonzero = _layer_grads(model, (model(*stages).stage3[:, 1] * weights).sum())
    assert all(all(flags) for flags in nonzero.values()), nonzero
    for conv in (model.dim_reduction_1, model.dim_reduction_2, model.smooth_1, model.smooth_2):
        assert conv.weight.grad.abs().sum() > 0

    # the reference view's output passes the self layers only: cross layers get exactly zero
    nonzero = _layer_grads(model, (model(*stages).stage3[:, 0] * weights).sum())
    for i, flags in nonzero.items():
        assert all(flags) if i % 2 == 0 else not any(flags), (i, flags)
    for layer in model.FMT.layers[1::2]:
        assert all(p.grad is None or not p.grad.any() for p in layer.parameters())


def test_stage_inputs_receive_gradients():
    model = _tiny()
    stages = tuple(s.requires_grad_(True) for s in _stages(1, 2))
    model(*stages).stage3.sum().backward()
    for s in stages:
        assert s.grad is not None and s.grad.abs().sum() > 0


def test_fmt_module_alone():
    fmt = FMT(8, 2, num_blocks=2, d_ff=16, max_shape=(8, 8)).double()
    x = torch.randn(2, 3, 8, 4, 5, dtype=torch.float64)
    y = fmt(x)
    assert y.shape == x.shape and y.is_contiguous()
    assert len(fmt.layers) == 4
