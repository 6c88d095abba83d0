"""Tests for geomvs_models.attention: linear attention, its references, heads, the attention layer."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from geomvs_models.attention import (
    ATTENTIONS,
    AttentionLayer,
    elu_feature_map,
    linear_attention,
    linear_attention_dense,
    linear_attention_einsum,
    merge_heads,
    softmax_attention,
    split_heads,
)

LINEAR = [linear_attention, linear_attention_einsum, linear_attention_dense]


def _qkv(n, length, s, h, d, dv=None, *, dtype=torch.float64, scale=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    dv = d if dv is None else dv
    q = torch.randn(n, length, h, d, generator=g, dtype=dtype) * scale
    k = torch.randn(n, s, h, d, generator=g, dtype=dtype) * scale
    v = torch.randn(n, s, h, dv, generator=g, dtype=dtype)
    return q, k, v


def _naive_linear(q, k, v, eps=1e-6):
    """Loop over every batch element, query and head; the formula spelled out."""
    n, length, h, _ = q.shape
    out = torch.zeros(n, length, h, v.shape[-1], dtype=q.dtype)
    for b in range(n):
        for i in range(length):
            for j in range(h):
                phi_q = F.elu(q[b, i, j]) + 1  # [D]
                phi_k = F.elu(k[b, :, j]) + 1  # [S, D]
                w = phi_k @ phi_q  # [S]
                out[b, i, j] = (w[:, None] * v[b, :, j]).sum(0) / (w.sum() + eps)
    return out


def _naive_softmax(q, k, v):
    n, length, h, d = q.shape
    out = torch.zeros(n, length, h, v.shape[-1], dtype=q.dtype)
    for b in range(n):
        for j in range(h):
            w = torch.softmax(q[b, :, j] @ k[b, :, j].T / math.sqrt(d), dim=-1)  # [L, S]
            out[b, :, j] = w @ v[b, :, j]
    return out


# --- feature map -----------------------------------------------------------------------------


def test_elu_feature_map_values_and_gradient():
    x = torch.cat([torch.linspace(-30, 30, 2001, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)])
    x.requires_grad_(True)
    y = elu_feature_map(x)
    torch.testing.assert_close(y, F.elu(x) + 1, rtol=0, atol=1e-15)
    assert bool((y > 0).all())
    (grad,) = torch.autograd.grad(y.sum(), x)
    (grad_ref,) = torch.autograd.grad((F.elu(x) + 1).sum(), x)
    torch.testing.assert_close(grad, grad_ref, rtol=1e-14, atol=0)  # includes x == 0: derivative 1
    assert grad[-1].item() == 1.0


def test_elu_feature_map_gradcheck():
    x = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(elu_feature_map, (x,))


# --- smoke, cardinality, exceptions ------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(ATTENTIONS))
@pytest.mark.parametrize("n,length,s,h,d,dv", [(1, 5, 7, 8, 4, 4), (3, 1, 9, 2, 3, 5), (2, 11, 1, 1, 6, 2)])
def test_cardinality(name, n, length, s, h, d, dv):
    q, k, v = _qkv(n, length, s, h, d, dv, dtype=torch.float32)
    out = ATTENTIONS[name](q, k, v)
    assert out.shape == (n, length, h, dv)
    assert out.dtype == torch.float32
    assert bool(torch.isfinite(out).all())


@pytest.mark.parametrize("fn", LINEAR + [softmax_attention])
def test_shape_errors(fn):
    q, k, v = _qkv(2, 5, 7, 8, 4)
    with pytest.raises(ValueError, match="keys: dimension N is 3"):
        fn(q, k[:1].expand(3, -1, -1, -1), v)
    with pytest.raises(ValueError, match="values: dimension S is 6"):
        fn(q, k, v[:, :6])
    with pytest.raises(ValueError, match="keys: dimension D is 3"):
        fn(q, k[..., :3], v)
    with pytest.raises(ValueError, match="queries: expected 4 dims"):
        fn(q.flatten(-2), k, v)
    with pytest.raises(ValueError, match="keys: expected at least one source token"):
        fn(q, k[:, :0], v[:, :0])


# --- equivalences ------------------------------------------------------------------------------


@pytest.mark.parametrize("n,length,s,h,d,dv", [(2, 13, 17, 8, 4, 4), (1, 6, 29, 3, 5, 2)])
def test_linear_matches_dense_reference_float64(n, length, s, h, d, dv):
    q, k, v = _qkv(n, length, s, h, d, dv, scale=2.0)
    ref = linear_attention_dense(q, k, v)
    torch.testing.assert_close(linear_attention(q, k, v), ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(linear_attention_einsum(q, k, v), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("fn", LINEAR)
def test_linear_matches_naive_loop(fn):
    q, k, v = _qkv(2, 5, 9, 3, 4, 2, scale=1.5)
    torch.testing.assert_close(fn(q, k, v), _naive_linear(q, k, v), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("fn", LINEAR)
def test_eps_matters_where_the_normaliser_is_tiny(fn):
    # elu(-20) + 1 ~ 2e-9: the normaliser (~1e-7) is eps-dominated, and every formulation must agree
    # (to the ~1e-7 relative precision of elu(x) + 1 evaluated as expm1(x) + 1 there)
    q, k, v = _qkv(1, 4, 6, 2, 4)
    q = q - 20.0
    out = fn(q, k, v)
    torch.testing.assert_close(out, _naive_linear(q, k, v), rtol=1e-6, atol=1e-12)
    no_eps = fn(q, k, v, eps=0.0)
    torch.testing.assert_close(no_eps, _naive_linear(q, k, v, eps=0.0), rtol=1e-6, atol=1e-12)
    assert (out.abs() < 0.5 * no_eps.abs()).all()


def test_linear_float32_close_to_float64():
    q, k, v = _qkv(2, 300, 400, 8, 4, scale=2.0)
    ref = linear_attention_dense(q, k, v)
    out = linear_attention(q.float(), k.float(), v.float())
    assert out.dtype == torch.float32 and out.is_contiguous()
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)


def test_linear_noncontiguous_inputs():
    q, k, v = _qkv(2, 7, 9, 4, 3)
    qt = q.transpose(0, 1).contiguous().transpose(0, 1)  # same values, permuted strides
    vt = v[..., ::1].transpose(2, 3).contiguous().transpose(2, 3)
    torch.testing.assert_close(linear_attention(qt, k, vt), linear_attention(q, k, v), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_linear_reduced_precision_inputs_are_computed_in_float32(dtype):
    # S = 80000 tokens of values near 1: float16 sums would reach ~1e5 > 65504, bfloat16 ones lose 3 digits
    q, k, v = (t.to(dtype) for t in _qkv(1, 3, 80000, 1, 4, dtype=torch.float32))
    v = v.abs() + 1.0
    out = linear_attention(q, k, v)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, linear_attention(q.float(), k.float(), v.float()), rtol=0, atol=0)
    ref = _naive_linear(q.double(), k.double(), v.double())
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("fn", [linear_attention, linear_attention_einsum, linear_attention_dense])
def test_linear_under_autocast_is_the_float32_result(fn):
    q, k, v = _qkv(2, 300, 500, 4, 8, dtype=torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = fn(q, k, v)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, fn(q, k, v), rtol=0, atol=0)


def test_softmax_matches_naive_loop():
    q, k, v = _qkv(2, 5, 8, 3, 4, 6)
    torch.testing.assert_close(softmax_attention(q, k, v), _naive_softmax(q, k, v), rtol=1e-12, atol=1e-12)


def test_registry_is_swappable():
    q, k, v = _qkv(1, 4, 5, 2, 4)
    assert set(ATTENTIONS) == {"linear", "linear_einsum", "linear_dense", "softmax"}
    for fn in ATTENTIONS.values():
        assert fn(q, k, v).shape == (1, 4, 2, 4)


# --- gradients ---------------------------------------------------------------------------------


@pytest.mark.parametrize("fn", LINEAR + [softmax_attention])
def test_gradcheck(fn):
    q, k, v = (t.requires_grad_(True) for t in _qkv(2, 3, 4, 2, 3, 2))
    assert torch.autograd.gradcheck(fn, (q, k, v))


def test_backward_matches_dense_reference():
    q, k, v = _qkv(2, 9, 11, 4, 4, scale=2.0)
    w = torch.randn(2, 9, 4, 4, dtype=torch.float64)
    grads = []
    for fn in (linear_attention, linear_attention_dense):
        inputs = [t.clone().requires_grad_(True) for t in (q, k, v)]
        grads.append(torch.autograd.grad((fn(*inputs) * w).sum(), inputs))
    for g, g_ref in zip(*grads):
        torch.testing.assert_close(g, g_ref, rtol=1e-11, atol=1e-12)


# --- heads -------------------------------------------------------------------------------------


def test_split_merge_heads():
    x = torch.arange(2 * 3 * 12, dtype=torch.float32).view(2, 3, 12)
    heads = split_heads(x, 4)
    assert heads.shape == (2, 3, 4, 3)
    for h in range(4):
        assert torch.equal(heads[:, :, h], x[:, :, 3 * h : 3 * h + 3])
    assert torch.equal(merge_heads(heads), x)
    assert heads.data_ptr() == x.data_ptr()  # a view, no copy
    with pytest.raises(ValueError, match="do not split into 5 heads"):
        split_heads(x, 5)
    with pytest.raises(ValueError, match="x: expected 3 dims"):
        split_heads(x[0], 4)
    with pytest.raises(ValueError, match="x: expected 4 dims"):
        merge_heads(x)


# --- attention layer ---------------------------------------------------------------------------


def _naive_layer(layer, x, source, eps=1e-6):
    """Per-head projections and the naive linear attention, merged by concatenation."""
    d = layer.query_projection.out_features // layer.num_heads
    heads = []
    for h in range(layer.num_heads):
        rows = slice(h * d, (h + 1) * d)
        q = F.linear(x, layer.query_projection.weight[rows], layer.query_projection.bias[rows])
        k = F.linear(source, layer.key_projection.weight[rows], layer.key_projection.bias[rows])
        v = F.linear(source, layer.value_projection.weight[rows], layer.value_projection.bias[rows])
        heads.append(_naive_linear(q[:, :, None], k[:, :, None], v[:, :, None], eps)[:, :, 0])
    return layer.out_projection(torch.cat(heads, dim=-1))


def test_attention_layer_keys_and_shapes():
    layer = AttentionLayer(32, 8)
    assert {k: tuple(v.shape) for k, v in layer.state_dict().items()} == {
        f"{p}_projection.{t}": (32, 32) if t == "weight" else (32,)
        for p in ("query", "key", "value", "out")
        for t in ("weight", "bias")
    }
    with pytest.raises(ValueError, match="not a multiple of num_heads"):
        AttentionLayer(30, 8)


@pytest.mark.parametrize("n,length,s", [(1, 6, 6), (3, 4, 9)])
def test_attention_layer_matches_naive(n, length, s):
    torch.manual_seed(0)
    layer = AttentionLayer(16, 4).double()
    x = torch.randn(n, length, 16, dtype=torch.float64)
    source = torch.randn(n, s, 16, dtype=torch.float64)
    out = layer(x, source)
    assert out.shape == (n, length, 16)
    torch.testing.assert_close(out, _naive_layer(layer, x, source), rtol=1e-12, atol=1e-12)


def test_attention_layer_swappable_attention():
    torch.manual_seed(0)
    fast = AttentionLayer(16, 4).double()
    for name, fn in ATTENTIONS.items():
        other = AttentionLayer(16, 4, attention=fn).double()
        other.load_state_dict(fast.state_dict())
        x = torch.randn(2, 5, 16, dtype=torch.float64)
        if name.startswith("linear"):
            torch.testing.assert_close(other(x, x), fast(x, x), rtol=1e-12, atol=1e-12)
        else:
            assert not torch.allclose(other(x, x), fast(x, x))


def test_attention_layer_gradcheck():
    torch.manual_seed(0)
    layer = AttentionLayer(8, 2).double()
    x = torch.randn(1, 3, 8, dtype=torch.float64, requires_grad=True)
    source = torch.randn(1, 4, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(layer, (x, source))
