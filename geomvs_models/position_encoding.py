"""2-D sine positional encoding of feature maps (LoFTR's, as TransMVSNet's FMT uses it).

The channels come in groups of four per frequency f_i: ``sin(x f_i), cos(x f_i), sin(y f_i),
cos(y f_i)``, with pixel positions counted from 1 (x along columns, y down rows) and
``f_i = exp(-2 i ln(10000) / (C / 2))`` for ``i = 0 .. C/4 - 1``. This is LoFTR's corrected
frequency schedule (``temp_bug_fix=True``), which the official TransMVSNet uses.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from geomvs.checks import check_shapes
from geomvs.precision import at_least_float32

__all__ = ["sine_position_table", "PositionEncodingSine"]


def sine_position_table(
    d_model: int,
    height: int,
    width: int,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The sine positional table.

    Args:
        d_model: channels C, a multiple of 4.
        height: rows H.
        width: columns W.
        dtype: of the table; computed in it (the official table is float32).
        device: of the table.

    Returns:
        `(C, H, W)`: ``table[4i + 0, y, x] = sin((x + 1) f_i)``, ``[4i + 1] = cos((x + 1) f_i)``,
        ``[4i + 2] = sin((y + 1) f_i)``, ``[4i + 3] = cos((y + 1) f_i)`` for 0-based indices x, y.

    Raises:
        ValueError: if C is not a positive multiple of 4 or a size is not positive.

    >>> sine_position_table(8, 3, 5).shape
    torch.Size([8, 3, 5])
    """
    if d_model < 4 or d_model % 4:
        raise ValueError(f"d_model: expected a positive multiple of 4, got {d_model}")
    if height < 1 or width < 1:
        raise ValueError(f"height, width: expected positive sizes, got {height}x{width}")
    ones = torch.ones(height, width, dtype=dtype, device=device)
    y = ones.cumsum(0)  # 1 .. H down the rows
    x = ones.cumsum(1)  # 1 .. W along the columns
    half = d_model // 2
    freq = torch.exp(torch.arange(0, half, 2, dtype=dtype, device=device) * (-math.log(10000.0) / half))
    freq = freq[:, None, None]  # [C/4, 1, 1]
    table = torch.empty(d_model, height, width, dtype=dtype, device=device)
    table[0::4] = torch.sin(x * freq)
    table[1::4] = torch.cos(x * freq)
    table[2::4] = torch.sin(y * freq)
    table[3::4] = torch.cos(y * freq)
    return table


class PositionEncodingSine(nn.Module):
    """Adds the sine positional table to a feature map (official ``PositionEncodingSine``).

    The table is built once for `max_shape` and kept as a non-persistent buffer ``pe``, so it is not
    in the state_dict (as in the official model) and follows the module's `.to()`.

    Args:
        d_model: channels C, a multiple of 4 (official 32).
        max_shape: the largest (H, W) it encodes (official (600, 600): 2400 x 2400 images at 1/4).
    """

    pe: torch.Tensor

    def __init__(self, d_model: int = 32, *, max_shape: tuple[int, int] = (600, 600)) -> None:
        super().__init__()
        self.d_model = d_model
        self.register_buffer("pe", sine_position_table(d_model, *max_shape), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Add the table's top-left `(H, W)` corner.

        Args:
            x: `(N, C, H, W)`: features.

        Returns:
            `(N, C, H, W)`: ``x + pe[:, :H, :W]``.

        Raises:
            ValueError: if C differs from d_model or (H, W) exceeds max_shape.
        """
        dims = check_shapes({"x": (x, "N C H W")}, {"C": self.d_model})
        max_h, max_w = self.pe.shape[-2:]
        if dims["H"] > max_h or dims["W"] > max_w:
            raise ValueError(
                f"x: feature map {dims['H']}x{dims['W']} exceeds the positional table's max_shape {max_h}x{max_w}"
            )
        # float16 / bfloat16 features (autocast) get the float32 table: the tokens start the transformer's
        # float32 residual stream.
        x = at_least_float32(x)
        return x + self.pe[:, : dims["H"], : dims["W"]].to(dtype=x.dtype)
