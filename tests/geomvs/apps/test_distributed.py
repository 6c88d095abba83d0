"""The device and agreement helpers, in one process (the tests of ``predict`` / ``fuse`` run them under torchrun)."""

from __future__ import annotations

import pytest
import torch

from geomvs.apps import distributed


@pytest.mark.parametrize(("device", "world", "local_rank", "expected"),
                         [("cuda", 1, None, 0), ("cuda", 2, "1", 1), ("cuda:1", 1, None, 1), (None, 2, "1", 1)])
def test_a_cuda_device_without_an_index_gets_one(monkeypatch, device, world, local_rank, expected):
    """``--device cuda`` names no index, which ``torch.cuda.set_device`` needs (simulated: no GPU here)."""
    chosen_by_torch = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(torch.cuda, "set_device", chosen_by_torch.append)
    if local_rank is not None:
        monkeypatch.setenv("LOCAL_RANK", local_rank)
    chosen = distributed.select_device(device, world)
    assert chosen == torch.device("cuda", expected) and chosen_by_torch == [chosen]


def test_cuda_where_there_is_none_is_one_message(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="device: cuda: CUDA is not available on this machine"):
        distributed.select_device("cuda", 1)
    assert distributed.select_device(None, 2) == torch.device("cpu")


def _refuse():
    raise ValueError("refused")


def test_without_torchrun_one_process_decides_alone(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    with distributed.torchrun_processes("cpu") as device:
        assert device == torch.device("cpu") and not torch.distributed.is_initialized()
        assert (distributed.world_size(), distributed.rank()) == (1, 0)
        assert distributed.lead_decides(lambda: {"todo": [1, 2]}) == {"todo": [1, 2]}
        assert distributed.gather("mine") == ["mine"]
        with pytest.raises(ValueError, match="refused"):
            distributed.lead_decides(_refuse)
