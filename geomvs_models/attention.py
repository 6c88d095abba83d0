"""Multi-head attention for the Feature Matching Transformer: linear attention and its references.

Every attention function here takes the same three tensors and returns one, so they are swappable
behind `AttentionFn` (and by name through `ATTENTIONS`):

- queries: `[N, L, H, D]`: L query tokens, H heads of D channels,
- keys: `[N, S, H, D]`: S source tokens,
- values: `[N, S, H, Dv]`,
- returns `[N, L, H, Dv]`.

`linear_attention` is the one TransMVSNet uses (Katharopoulos et al., "Transformers are RNNs", in
LoFTR's form): with the feature map phi(x) = elu(x) + 1, token l gets
``sum_s phi(q_l).phi(k_s) v_s / (sum_s phi(q_l).phi(k_s) + eps)`` per head, computed in O(L + S)
through ``KV = sum_s phi(k_s) v_s^T``. `linear_attention_einsum` is the official (LoFTR) einsum
formulation of the same, `linear_attention_dense` materialises the `[N, L, S, H]` matrix (a test
reference, O(L S) memory) and `softmax_attention` is standard scaled dot-product attention.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from geomvs.checks import check_shapes
from geomvs.precision import full_precision

__all__ = [
    "AttentionFn",
    "ATTENTIONS",
    "elu_feature_map",
    "linear_attention",
    "linear_attention_einsum",
    "linear_attention_dense",
    "softmax_attention",
    "split_heads",
    "merge_heads",
    "AttentionLayer",
]

AttentionFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""``fn(queries [N, L, H, D], keys [N, S, H, D], values [N, S, H, Dv]) -> [N, L, H, Dv]``."""

_EPS = 1e-6


def _check_qkv(queries: torch.Tensor, keys: torch.Tensor, values: torch.Tensor) -> dict[str, int]:
    dims = check_shapes(
        {"queries": (queries, "N L H D"), "keys": (keys, "N S H D"), "values": (values, "N S H Dv")}
    )
    if dims["S"] == 0:
        raise ValueError(f"keys: expected at least one source token, got shape {tuple(keys.shape)}")
    return dims


class _EluPlusOne(torch.autograd.Function):
    """elu(x) + 1 with elu's derivative written out, so it is the same on every torch version.

    Forward as ``max(x, 0) + exp(min(x, 0))``: ATen's elu goes through expm1, several times slower than exp on
    CPU, and this form keeps its relative precision for very negative x. The derivative of that expression
    at x = 0 would hang on the boundary gradients of threshold / clamp, which torch releases have changed;
    elu's derivative is 1 for x > 0 and exp(x) = elu(x) + 1 for x <= 0, so it is ``min(out, 1)`` everywhere
    (1 at x = 0) and only the output needs saving.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        out = F.threshold(x, 0.0, 0.0).add_(x.clamp(max=0).exp_())
        ctx.save_for_backward(out)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (out,) = ctx.saved_tensors
        return grad * out.clamp(max=1)


def elu_feature_map(x: torch.Tensor) -> torch.Tensor:
    """The positive feature map of linear attention, elu(x) + 1, elementwise.

    Value and derivative equal elu's (values within one rounding of ``F.elu(x) + 1``, derivative 1 at
    x = 0) on every torch version; see ``_EluPlusOne``.

    Args:
        x: any shape.

    Returns:
        Same shape as `x`, values > 0.

    >>> elu_feature_map(torch.tensor([-1.0, 0.0, 2.0])).tolist() == [torch.tensor(-1.0).exp().item(), 1.0, 3.0]
    True
    """
    return _EluPlusOne.apply(x)


@full_precision
def linear_attention(
    queries: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, *, eps: float = _EPS
) -> torch.Tensor:
    """Linear attention with the elu + 1 feature map (TransMVSNet / LoFTR), fast formulation.

    Per head, with ``Q = elu(q) + 1`` and ``K = elu(k) + 1``: ``KV = sum_s K[s] V[s]^T / S``,
    ``den = Q . sum_s K[s] / S + eps / S`` and ``out = (Q KV) / den``. That is the official
    ``(Q KV') * S / (Q . sum_s K[s] + eps)`` with ``KV'`` computed from ``V / S`` (its float16
    overflow guard), the S moved into the denominator; the 1/S is applied to the small `KV`, saving
    a pass over the values.

    Computed in float32 (float64 stays float64) with autocast off, whatever the inputs' dtype: sums
    over tens of thousands of tokens in bfloat16 or float16 lose the attention (see
    :mod:`geomvs.precision`).

    The heads are contracted all at once: one matmul ``[H*D, S] @ [S, H*Dv]`` gives every head pair
    and the off-diagonal blocks are zeroed; the key means, repeated over each head's Dv columns,
    ride along, so one more matmul ``[L, H*D] @ [H*D, 2*H*Dv]`` yields the numerator and the
    denominator already broadcast per channel. That is more multiply-adds than per-head batched
    matmuls, but these are tiny, and it needs no permuted copies of the token tensors and no
    broadcasting over a trailing dimension of size D (slow on CPU).

    Args:
        queries: `[N, L, H, D]`.
        keys: `[N, S, H, D]`.
        values: `[N, S, H, Dv]`.
        eps: added to the official normaliser (official value 1e-6).

    Returns:
        `[N, L, H, Dv]`, contiguous, float32 or wider.

    Raises:
        ValueError: if the shapes disagree or there is no source token (S = 0).

    >>> linear_attention(torch.rand(2, 5, 8, 4), torch.rand(2, 7, 8, 4), torch.rand(2, 7, 8, 4)).shape
    torch.Size([2, 5, 8, 4])
    """
    dims = _check_qkv(queries, keys, values)
    n, length, heads, dim, dim_v, src = dims["N"], dims["L"], dims["H"], dims["D"], dims["Dv"], dims["S"]
    q = elu_feature_map(queries).reshape(n, length, heads * dim)  # [N, L, H*D]
    k = elu_feature_map(keys).reshape(n, src, heads * dim)  # [N, S, H*D]
    v = values.reshape(n, src, heads * dim_v)  # [N, S, H*Dv]

    head_k = torch.arange(heads * dim, device=q.device) // dim
    head_v = torch.arange(heads * dim_v, device=q.device) // dim_v
    same_head = (head_k[:, None] == head_v[None, :]).to(q.dtype)  # [H*D, H*Dv]
    kv = torch.matmul(k.transpose(1, 2), v) * (same_head * (1.0 / src))  # [N, H*D, H*Dv]
    k_norm = k.mean(dim=1)[:, :, None] * same_head  # [N, H*D, H*Dv]

    num_den = torch.matmul(q, torch.cat([kv, k_norm], dim=2))  # [N, L, 2*H*Dv]
    num, den = num_den[..., : heads * dim_v], num_den[..., heads * dim_v :]
    # den is a slice of a fresh matmul output that its backward does not need
    return (num / den.add_(eps / src)).view(n, length, heads, dim_v)


@full_precision
def linear_attention_einsum(
    queries: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, *, eps: float = _EPS
) -> torch.Tensor:
    """Linear attention written as the official TransMVSNet / LoFTR einsums.

    The same function as `linear_attention`, kept as its reference formulation and speed baseline.

    Args:
        queries: `[N, L, H, D]`.
        keys: `[N, S, H, D]`.
        values: `[N, S, H, Dv]`.
        eps: added to the normaliser.

    Returns:
        `[N, L, H, Dv]`.

    Raises:
        ValueError: if the shapes disagree or there is no source token (S = 0).
    """
    _check_qkv(queries, keys, values)
    q = F.elu(queries) + 1
    k = F.elu(keys) + 1
    src = values.shape[1]
    v = values / src  # the official float16 overflow guard
    kv = torch.einsum("nshd,nshv->nhdv", k, v)  # [N, H, D, Dv]
    z = 1 / (torch.einsum("nlhd,nhd->nlh", q, k.sum(dim=1)) + eps)  # [N, L, H]
    return torch.einsum("nlhd,nhdv,nlh->nlhv", q, kv, z) * src


@full_precision
def linear_attention_dense(
    queries: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, *, eps: float = _EPS
) -> torch.Tensor:
    """Linear attention evaluated the quadratic way, as a reference: materialises `[N, L, S, H]`.

    ``A = (elu(q) + 1) . (elu(k) + 1)^T`` per head, rows normalised by ``sum_s A + eps``, then
    ``A V``. O(L S) memory: for tests and small sizes only.

    Args:
        queries: `[N, L, H, D]`.
        keys: `[N, S, H, D]`.
        values: `[N, S, H, Dv]`.
        eps: added to each row sum.

    Returns:
        `[N, L, H, Dv]`.

    Raises:
        ValueError: if the shapes disagree or there is no source token (S = 0).
    """
    _check_qkv(queries, keys, values)
    similarity = torch.einsum("nlhd,nshd->nlsh", F.elu(queries) + 1, F.elu(keys) + 1)  # [N, L, S, H]
    weights = similarity / (similarity.sum(dim=2, keepdim=True) + eps)
    return torch.einsum("nlsh,nshv->nlhv", weights, values)


def softmax_attention(queries: torch.Tensor, keys: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Standard softmax attention, ``softmax(q k^T / sqrt(D)) v`` per head, through SDPA.

    Not what TransMVSNet uses; offered for comparison. Its cost is quadratic in the token count
    (PyTorch's flash kernels avoid materialising the `[L, S]` matrix, not the work). Unlike the linear
    attentions it runs in the caller's precision: SDPA's kernels accumulate in float32 themselves.

    Args:
        queries: `[N, L, H, D]`.
        keys: `[N, S, H, D]`.
        values: `[N, S, H, Dv]`.

    Returns:
        `[N, L, H, Dv]` (a transposed view).

    Raises:
        ValueError: if the shapes disagree or there is no source token (S = 0).
    """
    _check_qkv(queries, keys, values)
    out = F.scaled_dot_product_attention(queries.transpose(1, 2), keys.transpose(1, 2), values.transpose(1, 2))
    return out.transpose(1, 2)


ATTENTIONS: dict[str, AttentionFn] = {
    "linear": linear_attention,
    "linear_einsum": linear_attention_einsum,
    "linear_dense": linear_attention_dense,
    "softmax": softmax_attention,
}
"""The attention functions by name (for configurations)."""


def split_heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """Split the channels into heads: `[N, L, H*D]` -> `[N, L, H, D]`, a view; head h = channels h*D .. h*D+D-1.

    Raises:
        ValueError: if the channel count is not a multiple of `num_heads`.
    """
    check_shapes({"x": (x, "N L C")})
    if num_heads < 1 or x.shape[-1] % num_heads:
        raise ValueError(f"x: {x.shape[-1]} channels do not split into {num_heads} heads")
    return x.unflatten(-1, (num_heads, x.shape[-1] // num_heads))


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """Inverse of `split_heads`: `[N, L, H, D]` -> `[N, L, H*D]` (a view when it can be)."""
    check_shapes({"x": (x, "N L H D")})
    return x.flatten(-2)


class AttentionLayer(nn.Module):
    """Multi-head attention with input and output projections (official ``AttentionLayer``).

    ``out_projection(merge(attention(split(W_q x), split(W_k source), split(W_v source))))``.

    Args:
        d_model: channels C of the tokens (official 32).
        num_heads: heads H; C must be a multiple (official 8, so 4 channels a head).
        attention: the inner attention function (`linear_attention` in TransMVSNet).
    """

    def __init__(self, d_model: int = 32, num_heads: int = 8, *, attention: AttentionFn = linear_attention) -> None:
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model={d_model} is not a multiple of num_heads={num_heads}")
        self.num_heads = num_heads
        self.attention = attention
        self.query_projection = nn.Linear(d_model, d_model)
        self.key_projection = nn.Linear(d_model, d_model)
        self.value_projection = nn.Linear(d_model, d_model)
        self.out_projection = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        """Attend from the tokens of `x` to those of `source`.

        Args:
            x: `(N, L, C)`: query tokens.
            source: `(N, S, C)`: key / value tokens (`x` itself for self-attention).

        Returns:
            `(N, L, C)`.
        """
        heads = self.num_heads
        queries = split_heads(self.query_projection(x), heads)  # [N, L, H, D]
        keys = split_heads(self.key_projection(source), heads)  # [N, S, H, D]
        values = split_heads(self.value_projection(source), heads)  # [N, S, H, D]
        # The attention is computed in float32; under autocast its result goes back to the projections' dtype.
        attended = self.attention(queries, keys, values).to(values.dtype)
        return self.out_projection(merge_heads(attended))
