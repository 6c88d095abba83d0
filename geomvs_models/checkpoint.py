"""Loading TransMVSNet checkpoints: the official ``{'model': state_dict, ...}`` files and this project's."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import torch

__all__ = ["convert_checkpoint", "load_checkpoint"]

# Buffers rebuilt at construction that some saved files carry.
_NON_PERSISTENT = ("FMT_with_pathway.FMT.pos_encoding.pe",)


def convert_checkpoint(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Official/DDP state_dict -> this model's: strips ``module.`` prefixes and fixed buffers.

    Args:
        state_dict: parameter name -> tensor.

    Returns:
        A new dict that loads into :class:`~geomvs_models.transmvsnet.TransMVSNet` with ``strict=True``.
    """
    converted = {}
    for key, value in state_dict.items():
        name = key[len("module."):] if key.startswith("module.") else key
        if name not in _NON_PERSISTENT:
            converted[name] = value
    return converted


def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Read a checkpoint file and return the model state_dict inside it.

    Accepts ``{'model': state_dict, ...}`` (official and this project's training checkpoints) or a bare
    state_dict.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file holds no recognisable state_dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    payload = torch.load(path, map_location=map_location, weights_only=True)
    if isinstance(payload, Mapping) and "model" in payload and isinstance(payload["model"], Mapping):
        payload = payload["model"]
    if not isinstance(payload, Mapping) or not all(isinstance(v, torch.Tensor) for v in payload.values()):
        raise ValueError(f"{path}: expected {{'model': state_dict}} or a state_dict of tensors")
    return convert_checkpoint(payload)
