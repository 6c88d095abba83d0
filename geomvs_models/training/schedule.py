"""The official learning-rate schedule (``WarmupMultiStepLR`` stepped every iteration) as a function of the step."""

from __future__ import annotations

import torch

from geomvs_models.training.config import TrainConfig

__all__ = ["learning_rate", "set_learning_rate"]


def learning_rate(config: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """The learning rate of the step after ``step`` completed ones (the official ``WarmupMultiStepLR``).

    ``lr * w * lr_gamma ** n``: ``w`` rises linearly from ``warmup_factor`` at step 0 to 1 at
    ``warmup_steps``; ``n`` counts the milestones reached, ``milestones`` in epochs (epoch ``e``
    begins at step ``e * steps_per_epoch``) and ``milestone_steps`` in steps. A pure function of the
    step, so a resumed run (even one given new milestones) follows it exactly.

    Args:
        config: the run's options (``lr``, ``warmup_steps``, ``warmup_factor``, ``milestones``,
            ``milestone_steps``, ``lr_gamma``).
        step: the number of steps completed.
        steps_per_epoch: optimisation steps in one epoch.

    Returns:
        The learning rate.
    """
    warmup = 1.0
    if step < config.warmup_steps:
        alpha = step / config.warmup_steps
        warmup = config.warmup_factor * (1.0 - alpha) + alpha
    reached = sum(epoch * steps_per_epoch <= step for epoch in config.milestones)
    reached += sum(milestone <= step for milestone in config.milestone_steps)
    return config.lr * warmup * config.lr_gamma ** reached


def set_learning_rate(optimizer: torch.optim.Optimizer, rate: float) -> None:
    """Give every parameter group of ``optimizer`` the learning rate ``rate``.

    Args:
        optimizer: the optimiser.
        rate: the learning rate.
    """
    for group in optimizer.param_groups:
        group["lr"] = rate
