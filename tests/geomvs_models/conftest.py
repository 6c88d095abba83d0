"""Shared fixtures of the model tests."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from geomvs_models import slab_conv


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


def _onednn_whole(volume, weight, bias=None, stride=1, padding=1):
    return torch.ops.aten.mkldnn_convolution(volume, weight, bias, [padding] * 3, [stride] * 3, [1, 1, 1], 1)


@pytest.fixture
def onednn_whole():
    """``onednn_whole(volume, weight, bias=None, stride=1, padding=1)``: a whole 3D convolution on oneDNN.

    Asked directly of PyTorch's op: the reference of slab_conv's oneDNN path.
    """
    return _onednn_whole


def _recorder(monkeypatch, name: str) -> list:
    calls, conv = [], getattr(slab_conv, name)

    def counted(volume, *args):
        calls.append(volume.shape)
        return conv(volume, *args)

    monkeypatch.setattr(slab_conv, name, counted)
    return calls


@pytest.fixture
def onednn_calls(monkeypatch):
    """The input shapes of every convolution slab_conv runs on oneDNN in PyTorch's stead, in the list it returns."""
    return _recorder(monkeypatch, "_onednn_conv3d")


@pytest.fixture
def onednn_transposed_calls(monkeypatch):
    """The same for the transposed convolutions."""
    return _recorder(monkeypatch, "_onednn_conv_transpose3d")


@pytest.fixture
def onednn_whole_transposed():
    """``onednn_whole_transposed(volume, weight, stride, padding, output_padding)``: the whole one on oneDNN."""

    def whole(volume, weight, stride, padding, output_padding):
        return torch.ops.mkldnn._convolution_transpose_pointwise(
            volume, weight, None, [padding] * 3, [output_padding] * 3, [stride] * 3, [1, 1, 1], 1, "none", [], ""
        )

    return whole
