"""Loading TransMVSNet checkpoints: the official ``{'model': state_dict, ...}`` files and this project's."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import torch

__all__ = ["convert_checkpoint", "load_checkpoint", "read_checkpoint"]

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


def read_checkpoint(
    path: str | Path, *, map_location: str | torch.device = "cpu"
) -> tuple[dict[str, torch.Tensor], dict | None]:
    """The model state_dict of a checkpoint file and the model options saved with it.

    Accepts ``{'model': state_dict, ...}`` (official and this project's training checkpoints) or a bare
    state_dict.

    Returns:
        ``(state_dict, model_config)``: the state_dict converted by :func:`convert_checkpoint`, and the
        :class:`~geomvs_models.transmvsnet.TransMVSNetConfig` fields saved by ``geomvs train`` (None when
        the file has none, as the official checkpoints, which are the default configuration), with
        lists as tuples.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file holds no recognisable state_dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    payload = torch.load(path, map_location=map_location, weights_only=True)
    config = None
    if isinstance(payload, Mapping) and "model" in payload and isinstance(payload["model"], Mapping):
        config = payload.get("model_config")
        payload = payload["model"]
    if not isinstance(payload, Mapping) or not all(isinstance(v, torch.Tensor) for v in payload.values()):
        raise ValueError(f"{path}: expected {{'model': state_dict}} or a state_dict of tensors")
    if config is not None:  # lists (a hand-edited or JSON-born config) become the config's tuples
        config = {key: tuple(value) if isinstance(value, list) else value for key, value in config.items()}
    return convert_checkpoint(payload), config


def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Read a checkpoint file and return the model state_dict inside it (see :func:`read_checkpoint`).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file holds no recognisable state_dict.
    """
    return read_checkpoint(path, map_location=map_location)[0]
