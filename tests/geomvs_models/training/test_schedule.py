"""The learning rate: the official WarmupMultiStepLR, a pure function of the step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geomvs_models.training import learning_rate, set_learning_rate


def test_learning_rate_is_the_official_warmup_multistep_schedule(make_config, tmp_path):
    # Reference: PyTorch's own LinearLR warm-up chained with MultiStepLR, both stepped every iteration.
    config = make_config(tmp_path, lr=1e-3, milestones=(2, 4), milestone_steps=(1000,), lr_gamma=0.5)
    steps_per_epoch = 300
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=config.lr)
    warmup = torch.optim.lr_scheduler.LinearLR(optimizer, start_factor=1 / 3, end_factor=1.0, total_iters=500)
    decay = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=[600, 1000, 1200], gamma=0.5)
    scheduler = torch.optim.lr_scheduler.ChainedScheduler([warmup, decay])
    expected = []
    for _ in range(1500):
        expected.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    actual = [learning_rate(config, step, steps_per_epoch) for step in range(1500)]
    np.testing.assert_allclose(actual, expected, rtol=1e-12)
    assert actual[0] == pytest.approx(1e-3 / 3) and actual[500] == 1e-3 and actual[1499] == 1e-3 / 8
    with pytest.raises(ValueError, match="milestone_steps"):
        make_config(tmp_path, milestone_steps=(5, 3))
    with pytest.raises(ValueError, match="warmup"):
        make_config(tmp_path, warmup_factor=0.0)


def test_set_learning_rate_sets_every_group():
    weights, biases = torch.nn.Parameter(torch.zeros(2)), torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.Adam([{"params": [weights]}, {"params": [biases], "lr": 0.5}], lr=1e-3)
    set_learning_rate(optimizer, 0.25)
    assert [group["lr"] for group in optimizer.param_groups] == [0.25, 0.25]
