"""The official checkpoint boundary: official (and DDP) state_dicts converted to this model's keys.

Reading and writing checkpoint files is :mod:`geomvs_models.training.checkpoint`.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

__all__ = ["convert_checkpoint"]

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
