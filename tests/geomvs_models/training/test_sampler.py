"""EpochSampler: the order is a function of (seed, epoch), shared out over ranks without overlap."""

from __future__ import annotations

import torch

from geomvs_models.training import EpochSampler


def test_ranks_share_out_the_epoch_permutation():
    size, world = 11, 3
    permutation = torch.randperm(size, generator=torch.Generator().manual_seed(5 * 1_000_003 + 2)).tolist()
    shares = [list(EpochSampler(size, 5, 2, rank=rank, world=world)) for rank in range(world)]
    for rank, share in enumerate(shares):
        assert share == permutation[rank::world][: size // world]
    assert len({index for share in shares for index in share}) == world * (size // world)  # no sample twice


def test_order_depends_on_seed_and_epoch_only():
    assert list(EpochSampler(20, 1, 0)) == list(EpochSampler(20, 1, 0))
    assert list(EpochSampler(20, 1, 0)) != list(EpochSampler(20, 1, 1))
    assert list(EpochSampler(20, 1, 0)) != list(EpochSampler(20, 2, 0))
    assert sorted(EpochSampler(20, 1, 0)) == list(range(20))


def test_start_and_length():
    full = list(EpochSampler(10, 3, 4, length=8))
    resumed = EpochSampler(10, 3, 4, start=3, length=8)
    assert len(full) == 8 and len(resumed) == 5
    assert list(resumed) == full[3:]
