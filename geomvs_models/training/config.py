"""The options of a training run: one frozen dataclass, checked when it is made."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import torch

from geomvs_models.transmvsnet import TransMVSNetConfig

__all__ = ["TrainConfig", "PRECISIONS", "STAGES"]

#: ``TrainConfig.precision`` -> the autocast dtype of the forward pass and loss (None: full precision).
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
#: The stage keys of a :class:`~geomvs.data.DTUTrainDataset` batch, coarse to fine.
STAGES = ("stage1", "stage2", "stage3")


@dataclass(frozen=True)
class TrainConfig:
    """Options of :func:`~geomvs_models.training.train` (defaults: the official DTU training script, except ``epochs``).

    Attributes:
        data: the DTU training folder (``Cameras``, ``Rectified``, ``Depths_raw``).
        scans: a scan list file or the scan names.
        out: output folder (log, checkpoints, loss curve).
        epochs: number of epochs.
        batch_size: samples per step (the last incomplete batch of an epoch is dropped, as officially).
        nviews: views per sample, reference included.
        crop_size: ``(height, width)`` of the training images, multiples of 32.
        lights: the DTU lighting conditions sampled (each one a sample per reference view).
        lr: initial learning rate.
        milestones: epochs at which the learning rate is multiplied by ``lr_gamma``.
        milestone_steps: also multiply it by ``lr_gamma`` at these global steps (for runs shorter than
            the epoch milestones; none officially).
        lr_gamma: the factor at each milestone.
        warmup_steps: the rate rises linearly over this many steps (official: 500; 0: no warm-up)...
        warmup_factor: ...from this fraction of it (official: 1/3).
        weight_decay: Adam's weight decay.
        stage_weights: loss weight of each stage.
        focal_gamma: focal-loss parameter (0: the official cross entropy).
        seed: seeds the model initialisation, the RNGs and the per-epoch sample order.
        save_every_steps: also write ``last.ckpt`` every this many steps (0: only at epoch ends).
        max_steps: stop after this many steps in total (None: run all epochs).
        num_workers: DataLoader workers.
        device: ``"cpu"``, ``"cuda"``... (None: CUDA when available; under ``torchrun`` on GPU, the
            process's ``cuda:LOCAL_RANK``).
        deterministic: ``torch.use_deterministic_algorithms`` during training (restored afterwards).
        progress: show a tqdm bar.
        precision: ``"fp32"``, or mixed precision ``"bf16"`` / ``"fp16"`` (autocast; fp16 scales the loss).
        model: :class:`~geomvs_models.transmvsnet.TransMVSNetConfig` fields (e.g. ``{"num_depths": [48, 32, 8]}``);
            saved in each checkpoint as ``model_config``.
        val_scans: a scan list file or names scored after every epoch (None: no validation).
        val_light: the lighting condition of the validation samples.
        val_max_samples: score at most this many validation samples (None: all), the first ones in order.
        backend: ``torch.distributed`` backend under ``torchrun`` (None: NCCL on GPU, gloo on CPU).
        init: start from the model weights of this checkpoint (the official ``--loadckpt``; an official
            file or one of ``geomvs train``), with a fresh optimiser, schedule and step count: fine-tuning.
            A resumed run takes everything from ``last.ckpt`` instead, so ``init`` does not apply to it.
    """

    data: str | os.PathLike
    scans: str | os.PathLike | Sequence[str]
    out: str | os.PathLike
    epochs: int = 16
    batch_size: int = 1
    nviews: int = 5
    crop_size: tuple[int, int] = (512, 640)
    lights: tuple[int, ...] = tuple(range(7))
    lr: float = 1e-3
    milestones: tuple[int, ...] = (6, 8, 12)
    milestone_steps: tuple[int, ...] = ()
    lr_gamma: float = 0.5
    warmup_steps: int = 500
    warmup_factor: float = 1.0 / 3.0
    weight_decay: float = 1e-4
    stage_weights: tuple[float, ...] = (1.0, 1.0, 1.0)
    focal_gamma: float = 0.0
    seed: int = 1
    save_every_steps: int = 0
    max_steps: int | None = None
    num_workers: int = 0
    device: str | None = None
    deterministic: bool = True
    progress: bool = True
    precision: str = "fp32"
    model: dict = field(default_factory=dict)
    val_scans: str | os.PathLike | Sequence[str] | None = None
    val_light: int = 3
    val_max_samples: int | None = None
    backend: str | None = None
    init: str | os.PathLike | None = None

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision: expected one of {sorted(PRECISIONS)}, got {self.precision!r}")
        if self.val_max_samples is not None and self.val_max_samples < 1:
            raise ValueError(f"val_max_samples: expected a positive integer or None, got {self.val_max_samples}")
        self.model_config()  # fails early on unknown or invalid model options
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a positive integer, got {getattr(self, name)}")
        if self.save_every_steps < 0 or self.num_workers < 0:
            raise ValueError(f"save_every_steps, num_workers: expected >= 0, got "
                             f"{self.save_every_steps}, {self.num_workers}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps: expected a positive integer or None, got {self.max_steps}")
        if not self.lr > 0:
            raise ValueError(f"lr: expected > 0, got {self.lr}")
        if self.warmup_steps < 0 or not 0 < self.warmup_factor <= 1:
            raise ValueError(f"warmup_steps, warmup_factor: expected >= 0 and in (0, 1], got "
                             f"{self.warmup_steps}, {self.warmup_factor}")
        for name in ("milestones", "milestone_steps"):
            values = tuple(getattr(self, name))
            if list(values) != sorted(values) or any(value < 0 for value in values):
                raise ValueError(f"{name}: expected increasing non-negative integers, got {values}")
        if len(self.stage_weights) != len(STAGES):
            raise ValueError(f"stage_weights: expected {len(STAGES)} values, got {self.stage_weights}")

    @property
    def autocast_dtype(self) -> torch.dtype | None:
        """The autocast dtype of ``precision`` (None for ``"fp32"``: no autocast)."""
        return PRECISIONS[self.precision]

    def model_config(self) -> TransMVSNetConfig:
        """The :class:`~geomvs_models.transmvsnet.TransMVSNetConfig` of ``model`` (lists become tuples).

        Returns:
            The model configuration.

        Raises:
            ValueError: an option that :class:`~geomvs_models.transmvsnet.TransMVSNetConfig` does not have or refuses.
        """
        known = {f.name for f in fields(TransMVSNetConfig)}
        unknown = sorted(set(self.model) - known)
        if unknown:
            raise ValueError(f"model: unknown TransMVSNet options {unknown}; expected some of {sorted(known)}")
        options = {key: tuple(value) if isinstance(value, list) else value for key, value in self.model.items()}
        return TransMVSNetConfig(**options)
