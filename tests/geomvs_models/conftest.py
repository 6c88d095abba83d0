"""Shared fixtures of the model tests."""

from __future__ import annotations

import pytest
import torch.nn.functional as F


@pytest.fixture
def conv_calls(monkeypatch):
    """``conv_calls(name)`` records the input shape of every ``F.<name>`` call of the test in the list it returns."""

    def count(name: str) -> list:
        calls = []
        conv = getattr(F, name)

        def counted(*args, **kwargs):
            calls.append(args[0].shape)
            return conv(*args, **kwargs)

        monkeypatch.setattr(F, name, counted)
        return calls

    return count
