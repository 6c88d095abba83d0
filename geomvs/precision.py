"""The precision policy: geometry in float32 or wider whatever the caller's autocast; features may be reduced.

Under ``torch.autocast`` (bfloat16 or float16) PyTorch runs matrix products, convolutions and a few other
ops in the reduced type. Features survive that; pixel coordinates do not: bfloat16 keeps 8 significant
bits, so a coordinate near 640 is off by up to 2 px, and a camera product ``K [R | t]`` with translations
of hundreds of mm moves the warp by several pixels. So, for the whole project:

* **float32 (float64 inputs stay float64), autocast disabled**: camera products and inverses
  (:mod:`geomvs.cameras`), rays, sampling grids and the bilinear sampling itself
  (:mod:`geomvs.warping`), depth hypotheses, correlation and variance costs and their aggregation over
  views (:mod:`geomvs.cost`), softmax, expectations, winner-take-all and confidences
  (:mod:`geomvs.regression`), consistency, fusion and metrics. Reduced-precision tensor inputs are cast
  to float32 first, and the results are float32.
* **the caller's reduced precision**: convolutions (2D, 3D and deformable), linear layers, batch norm and
  the features they produce. :func:`geomvs.warp_features` returns the warped features in the dtype of
  the source features (sampled in float32 from a float32 grid, then cast).
* **in models** (``geomvs_models``, same rule, kept where bfloat16 was measured to lose the answer): the
  images and the first feature block that reads them, the linear-attention sums over tokens, LayerNorm
  and the residual stream of the transformer, the 3D regularisation of the cost volume and the
  probability volume's softmax, the deformable convolution's sampling positions, and the loss.

float32 is enough for the camera products themselves: a float32 sampling grid is within 6e-4 px of the
float64 one at 1152x1600 (DTU-like cameras), so nothing is promoted to float64 and float32 callers keep the
official float32 arithmetic.

Use :func:`full_precision` on a function whose every floating result is geometry, and
:func:`autocast_disabled` / :func:`at_least_float32` where only part of a function is.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from typing import TypeVar

import torch

__all__ = ["REDUCED_DTYPES", "at_least_float32", "autocast_disabled", "full_precision", "is_reduced"]

REDUCED_DTYPES = (torch.float16, torch.bfloat16)
"""The floating dtypes that geometry is never computed in."""

_Fn = TypeVar("_Fn", bound=Callable)


def is_reduced(tensor: torch.Tensor) -> bool:
    """Whether ``tensor`` is float16 or bfloat16.

    >>> is_reduced(torch.zeros(1, dtype=torch.bfloat16)), is_reduced(torch.zeros(1))
    (True, False)
    """
    return tensor.dtype in REDUCED_DTYPES


def at_least_float32(tensor: torch.Tensor) -> torch.Tensor:
    """``tensor`` cast to float32 if it is float16 or bfloat16, else unchanged (float64, integers, bool).

    >>> at_least_float32(torch.zeros(1, dtype=torch.float16)).dtype
    torch.float32
    """
    return tensor.float() if is_reduced(tensor) else tensor


@contextmanager
def autocast_disabled(*tensors: torch.Tensor) -> Iterator[None]:
    """Run the block with autocast off on the CPU and on the devices of ``tensors``.

    >>> with torch.autocast("cpu", dtype=torch.bfloat16):
    ...     with autocast_disabled():
    ...         (torch.ones(2, 2) @ torch.ones(2, 2)).dtype
    torch.float32
    """
    device_types = {"cpu"} | {t.device.type for t in tensors if isinstance(t, torch.Tensor)}
    with ExitStack() as stack:
        for device_type in sorted(device_types):
            stack.enter_context(torch.autocast(device_type=device_type, enabled=False))
        yield


def full_precision(fn: _Fn) -> _Fn:
    """Decorate a geometry function: autocast off inside, float16 / bfloat16 tensor arguments as float32.

    Tensors passed directly (positionally or by keyword) are cast; float32 and float64 ones are passed
    unchanged, so a float32 call computes exactly what it did without the decorator.

    >>> @full_precision
    ... def product(a, b):
    ...     return a @ b
    >>> with torch.autocast("cpu", dtype=torch.bfloat16):
    ...     product(torch.ones(2, 2), torch.ones(2, 2, dtype=torch.bfloat16)).dtype
    torch.float32
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        tensors = [a for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor)]
        with autocast_disabled(*tensors):
            args = tuple(at_least_float32(a) if isinstance(a, torch.Tensor) else a for a in args)
            kwargs = {k: at_least_float32(v) if isinstance(v, torch.Tensor) else v for k, v in kwargs.items()}
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
