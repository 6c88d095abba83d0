"""TransMVSNet's Feature Matching Transformer (FMT) and its feature pathway to the finer stages.

The FMT runs on the coarsest (1/4 resolution) features, with every pixel a token (row-major, ``h w``
order). Block k of ``num_blocks`` is a self-attention layer followed by a cross-attention layer:

1. every view gets the sine positional encoding once;
2. the reference view passes the self layers only: ``ref_k = self_k(ref_{k-1}, ref_{k-1})``;
3. each source view passes both: ``src = self_k(src, src)``, then ``src = cross_k(src, ref_k)``,
   attending to the reference as it is after the same block's self layer.

The pathway then carries the transformed 1/4 features to the 1/2 and full-resolution features,
FPN style: ``stage2' = smooth_1(up(reduce_1(stage1')) + stage2)``,
``stage3' = smooth_2(up(reduce_2(stage2')) + stage3)``.

The module and parameter names are the official ones, so the ``FMT_with_pathway.*`` entries of an
official checkpoint load into `FMTWithPathway` with the prefix stripped.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from geomvs.checks import check_shapes
from geomvs_models.attention import AttentionFn, AttentionLayer, linear_attention
from geomvs_models.position_encoding import PositionEncodingSine

__all__ = ["EncoderLayer", "FMT", "FMTFeatures", "FMTWithPathway"]


class EncoderLayer(nn.Module):
    """Post-norm transformer layer: attention then a ReLU feed-forward, each with a residual.

    ``x = norm1(x + attention(x, source)); x = norm2(x + linear2(relu(linear1(x))))``. The official
    dropout rate is 0, so there is no dropout.

    Args:
        d_model: token channels C (official 32).
        num_heads: attention heads (official 8).
        d_ff: hidden width of the feed-forward (official 64).
        attention: the inner attention function.
    """

    def __init__(
        self, d_model: int = 32, num_heads: int = 8, *, d_ff: int = 64, attention: AttentionFn = linear_attention
    ) -> None:
        super().__init__()
        self.attention = AttentionLayer(d_model, num_heads, attention=attention)
        self.linear1 = nn.Linear(d_model, d_ff)
        self.linear2 = nn.Linear(d_ff, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        """Update the tokens `x` by attending to `source`.

        Args:
            x: `(N, L, C)`: the tokens updated.
            source: `(N, S, C)`: the tokens attended to (`x` for self-attention).

        Returns:
            `(N, L, C)`.
        """
        x = self.norm1(_residual(x, self.attention(x, source)))
        return self.norm2(_residual(x, self.linear2(F.relu(self.linear1(x), inplace=True))))


class FMT(nn.Module):
    """Feature Matching Transformer: intra-view (self) and reference-to-source (cross) attention.

    ``layers[2k]`` is block k's self layer and ``layers[2k + 1]`` its cross layer
    (``layer_names = ("self", "cross") * num_blocks``), each with its own weights.

    Args:
        d_model: feature channels C (official 32).
        num_heads: attention heads (official 8).
        num_blocks: self + cross pairs (official 4, so 8 layers).
        d_ff: feed-forward width (official 64).
        max_shape: the largest feature map (H, W) the positional table covers.
        attention: the inner attention function of every layer.
    """

    def __init__(
        self,
        d_model: int = 32,
        num_heads: int = 8,
        *,
        num_blocks: int = 4,
        d_ff: int = 64,
        max_shape: tuple[int, int] = (600, 600),
        attention: AttentionFn = linear_attention,
    ) -> None:
        super().__init__()
        self.d_model = d_model
        self.layer_names = ("self", "cross") * num_blocks
        self.layers = nn.ModuleList(
            EncoderLayer(d_model, num_heads, d_ff=d_ff, attention=attention) for _ in self.layer_names
        )
        self.pos_encoding = PositionEncodingSine(d_model, max_shape=max_shape)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The official initialisation: Xavier-uniform on every weight matrix, defaults elsewhere."""
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Transform the coarsest features of all views; view 0 is the reference.

        Source views are independent given the reference, so they are processed as one batch: the
        self layers see them as ``B (V-1)`` maps, and the cross layers see all their tokens as one
        query set of ``(V-1) h w`` tokens per scene, attending to the same reference tokens.

        Args:
            features: `(B, V, C, h, w)`: C = d_model.

        Returns:
            `(B, V, C, h, w)`: the transformed features.

        Raises:
            ValueError: if the shape is wrong or (h, w) exceeds the positional table.
        """
        dims = check_shapes({"features": (features, "B V C h w")}, {"C": self.d_model})
        b, v, c, h, w = (dims[k] for k in "BVChw")
        # 1. positional encoding, then pixels as tokens in (h w) order: one copy to token-major
        tokens = self.pos_encoding(features.flatten(0, 1)).flatten(2).transpose(1, 2).contiguous()
        tokens = tokens.view(b, v, h * w, c)
        ref = tokens[:, 0]  # (B, L, C)
        src = tokens[:, 1:].reshape(b * (v - 1), h * w, c)  # (B (V-1), L, C), a view if B = 1
        # 2-3. block k: self layer on every view, then the sources attend to the reference
        for self_layer, cross_layer in zip(self.layers[0::2], self.layers[1::2]):
            ref = self_layer(ref, ref)
            if v > 1:
                src = self_layer(src, src)
                src = cross_layer(src.view(b, (v - 1) * h * w, c), ref).view(b * (v - 1), h * w, c)
        # 4. back to channels-first maps: one copy, the cat of the transposed views
        maps = [ref.transpose(1, 2).unsqueeze(1), src.view(b, v - 1, h * w, c).transpose(2, 3)]
        return torch.cat(maps, dim=1).view(b, v, c, h, w)


class FMTFeatures(NamedTuple):
    """Multi-stage features after the FMT and its pathway; view 0 is the reference."""

    stage1: torch.Tensor
    """`(B, V, C1, h, w)`: 1/4 resolution, the FMT output."""
    stage2: torch.Tensor
    """`(B, V, C2, 2h, 2w)`: 1/2 resolution."""
    stage3: torch.Tensor
    """`(B, V, C3, 4h, 4w)`: full resolution."""


class FMTWithPathway(nn.Module):
    """The FMT on the coarsest stage plus the pathway to the finer stages (official ``FMT_with_pathway``).

    Args:
        channels: (C1, C2, C3) of the three feature stages, coarse to fine (official (32, 16, 8));
            C1 is the transformer's d_model.
        num_heads: attention heads (official 8).
        num_blocks: self + cross pairs (official 4).
        d_ff: feed-forward width (official 64).
        max_shape: the largest stage-1 map (h, w) the positional table covers.
        attention: the inner attention function.
    """

    def __init__(
        self,
        channels: tuple[int, int, int] = (32, 16, 8),
        *,
        num_heads: int = 8,
        num_blocks: int = 4,
        d_ff: int = 64,
        max_shape: tuple[int, int] = (600, 600),
        attention: AttentionFn = linear_attention,
    ) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.channels = (c1, c2, c3)
        self.FMT = FMT(c1, num_heads, num_blocks=num_blocks, d_ff=d_ff, max_shape=max_shape, attention=attention)
        self.dim_reduction_1 = nn.Conv2d(c1, c2, 1, bias=False)
        self.dim_reduction_2 = nn.Conv2d(c2, c3, 1, bias=False)
        self.smooth_1 = nn.Conv2d(c2, c2, 3, padding=1, bias=False)
        self.smooth_2 = nn.Conv2d(c3, c3, 3, padding=1, bias=False)

    def forward(self, stage1: torch.Tensor, stage2: torch.Tensor, stage3: torch.Tensor) -> FMTFeatures:
        """Transform the coarsest features and pass the result down to the finer stages.

        Args:
            stage1: `(B, V, C1, h, w)`: 1/4-resolution features (FeatureNet stage 1).
            stage2: `(B, V, C2, h2, w2)`: 1/2-resolution features (official h2, w2 = 2h, 2w).
            stage3: `(B, V, C3, h3, w3)`: full-resolution features.

        Returns:
            `FMTFeatures` with the three stacks, shapes as the inputs.

        Raises:
            ValueError: if the shapes or channel counts disagree.

        >>> model = FMTWithPathway(max_shape=(8, 8))
        >>> out = model(torch.rand(1, 3, 32, 4, 5), torch.rand(1, 3, 16, 8, 10), torch.rand(1, 3, 8, 16, 20))
        >>> out.stage1.shape, out.stage3.shape
        (torch.Size([1, 3, 32, 4, 5]), torch.Size([1, 3, 8, 16, 20]))
        """
        c1, c2, c3 = self.channels
        dims = check_shapes(
            {"stage1": (stage1, "B V C1 h w"), "stage2": (stage2, "B V C2 h2 w2"), "stage3": (stage3, "B V C3 h3 w3")},
            {"C1": c1, "C2": c2, "C3": c3},
        )
        b, v = dims["B"], dims["V"]
        out1 = self.FMT(stage1)
        out2 = self.smooth_1(_upsample_add(self.dim_reduction_1(out1.flatten(0, 1)), stage2.flatten(0, 1)))
        out3 = self.smooth_2(_upsample_add(self.dim_reduction_2(out2), stage3.flatten(0, 1)))
        return FMTFeatures(out1, out2.unflatten(0, (b, v)), out3.unflatten(0, (b, v)))


def _residual(x: torch.Tensor, update: torch.Tensor) -> torch.Tensor:
    """``x + update`` in the wider of the two dtypes.

    Under autocast the layers give bfloat16 / float16 updates, and the residual stream stays float32
    (rounding it at every layer loses the features).

    ``update`` is a fresh layer output that its backward does not need, so an equal dtype adds in place.
    """
    return update.add_(x) if update.dtype == x.dtype else x + update


def _upsample_add(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear upsampling of `x` `(N, C, h, w)` to the size of `y` `(N, C, H, W)`, plus `y`."""
    return F.interpolate(x, size=y.shape[-2:], mode="bilinear", align_corners=False).add_(y)
