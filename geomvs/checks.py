"""Input validation for the public entry points of geomvs and of models built on it (a public contract).

One helper binds named dimensions across several arguments, so a mismatch between, say, the
batch size of the features and of the cameras is reported with both shapes.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

__all__ = ["check_shapes", "check_finite", "check_num_depths", "check_depth_range"]


def check_shapes(
    specs: Mapping[str, tuple[torch.Tensor, str]],
    dims: Mapping[str, int] | None = None,
) -> dict[str, int]:
    """Check tensor shapes against named-dimension specs and bind the names across arguments.

    Args:
        specs: argument name -> (tensor, spec). A spec is space-separated dimension names
            (``"B C H W"``); an integer literal demands that size; ``"*"`` accepts any size;
            a leading ``"..."`` accepts any number of leading dimensions.
        dims: names already bound (e.g. ``{"C": 3}``).

    Returns:
        The binding of every dimension name to its size.

    Raises:
        ValueError: naming the argument, the expected spec and the actual shape.

    >>> check_shapes({"x": (torch.zeros(2, 3), "B C")})
    {'B': 2, 'C': 3}
    """
    bound: dict[str, int] = dict(dims or {})
    origin: dict[str, str] = {name: "given" for name in bound}
    for arg, (tensor, spec) in specs.items():
        if not isinstance(tensor, torch.Tensor):
            raise ValueError(f"{arg}: expected a torch.Tensor of shape ({spec}), got {type(tensor).__name__}")
        names = spec.split()
        shape = tuple(tensor.shape)
        if names and names[0] == "...":
            names = names[1:]
            if len(shape) < len(names):
                raise ValueError(f"{arg}: expected shape (..., {' '.join(names)}), got {shape}")
            shape = shape[len(shape) - len(names):]
        elif len(shape) != len(names):
            raise ValueError(f"{arg}: expected {len(names)} dims ({spec}), got shape {tuple(tensor.shape)}")
        for name, size in zip(names, shape):
            if name == "*":
                continue
            if name.isdigit():
                if size != int(name):
                    raise ValueError(f"{arg}: expected shape ({spec}), got {tuple(tensor.shape)}")
                continue
            if name in bound and bound[name] != size:
                raise ValueError(
                    f"{arg}: dimension {name} is {size} but {origin[name]} has {name}={bound[name]} "
                    f"(expected ({spec}), got {tuple(tensor.shape)})"
                )
            bound.setdefault(name, size)
            origin.setdefault(name, arg)
    return bound


def check_finite(name: str, tensor: torch.Tensor) -> None:
    """Raise ``ValueError`` if ``tensor`` holds a NaN or an infinity."""
    if not bool(torch.isfinite(tensor).all()):
        bad = int((~torch.isfinite(tensor)).sum())
        raise ValueError(f"{name}: expected finite values, found {bad} non-finite entries")


def check_num_depths(num_depths: int) -> None:
    """Validate a hypothesis count.

    Raises:
        ValueError: if D < 2.
    """
    if int(num_depths) < 2:
        raise ValueError(f"num_depths: expected at least 2 hypotheses, got {num_depths}")


def check_depth_range(depth_min: torch.Tensor, depth_max: torch.Tensor, num_depths: int) -> None:
    """Validate a depth range and hypothesis count.

    Args:
        depth_min: shape `(B,)`: nearest depth per batch element.
        depth_max: shape `(B,)`: farthest depth per batch element.
        num_depths: the number of hypotheses D.

    Raises:
        ValueError: if D < 2, a bound is not finite, or depth_min >= depth_max anywhere.
    """
    check_num_depths(num_depths)
    check_finite("depth_min", depth_min)
    check_finite("depth_max", depth_max)
    if bool((depth_min >= depth_max).any()):
        raise ValueError(
            f"depth_min must be < depth_max, got depth_min={depth_min.tolist()} depth_max={depth_max.tolist()}"
        )
