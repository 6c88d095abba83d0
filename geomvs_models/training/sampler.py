"""The sample order of an epoch: a pure function of ``(seed, epoch)``, shared out over processes."""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import Sampler

__all__ = ["EpochSampler"]


class EpochSampler(Sampler[int]):
    """Rank ``rank``'s share of a permutation drawn from a generator seeded by ``(seed, epoch)``.

    The permutation's ``i``-th sample goes to rank ``i % world``; each rank keeps ``length`` samples (an equal
    share, so every rank takes the same number of steps) and yields them from position ``start`` on. Since
    the order depends on nothing else, a run resumed in the middle of an epoch sees the samples that an
    uninterrupted one would.

    Args:
        size: the number of samples in the data set.
        seed: the run's seed.
        epoch: the epoch.
        start: the position in this rank's share to start from (samples already trained on are skipped).
        rank: this process's rank.
        world: the number of processes.
        length: the samples each rank keeps (None: ``size // world``).

    >>> list(EpochSampler(6, seed=1, epoch=0, rank=1, world=2)) == list(EpochSampler(6, 1, 0, rank=1, world=2))
    True
    >>> len(EpochSampler(6, seed=1, epoch=0, start=1, world=2))
    2
    """

    def __init__(self, size: int, seed: int, epoch: int, start: int = 0, *, rank: int = 0, world: int = 1,
                 length: int | None = None):
        self.size, self.seed, self.epoch, self.start = size, seed, epoch, start
        self.rank, self.world = rank, world
        self.length = size // world if length is None else length

    def __iter__(self) -> Iterator[int]:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        order = torch.randperm(self.size, generator=generator)[self.rank :: self.world][: self.length]
        return iter(order[self.start :].tolist())

    def __len__(self) -> int:
        return self.length - self.start
