"""Training TransMVSNet on DTU-layout data: the official schedule, atomic checkpoints and exact resume.

Adam (lr 1e-3, weight decay 1e-4), the learning rate halved at epochs 6, 8 and 12 (``MultiStepLR``
stepped once per epoch), the official loss (:func:`~geomvs_models.losses.transmvsnet_loss`).
Every step appends one JSON line to ``{out}/log.jsonl``; checkpoints hold model (official key layout),
optimiser, scheduler, epoch, step and the torch / numpy / python RNG states and are written
atomically (a temporary file in the same folder, then ``os.replace``). The sample order of an
epoch comes from a generator seeded by ``(seed, epoch)``, so a run resumed from ``last.ckpt``
sees exactly the batches, and ends with exactly the weights, of an uninterrupted run.
"""

from __future__ import annotations

import json
import logging
import os
import random
import tempfile
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from geomvs.data import DTUTrainDataset

__all__ = ["TrainConfig", "TrainResult", "train", "training_step", "save_checkpoint_atomic", "loss_curve_image"]

_log = logging.getLogger(__name__)
_STAGES = ("stage1", "stage2", "stage3")


@dataclass(frozen=True)
class TrainConfig:
    """Options of :func:`train` (defaults: the official DTU training script, except ``epochs``).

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
        lr_gamma: the factor at each milestone.
        weight_decay: Adam's weight decay.
        stage_weights: loss weight of each stage.
        focal_gamma: focal-loss parameter (0: the official cross entropy).
        seed: seeds the model initialisation, the RNGs and the per-epoch sample order.
        save_every_steps: also write ``last.ckpt`` every this many steps (0: only at epoch ends).
        max_steps: stop after this many steps in total (None: run all epochs).
        num_workers: DataLoader workers.
        device: ``"cpu"``, ``"cuda"``... (None: CUDA when available).
        deterministic: ``torch.use_deterministic_algorithms`` during training (restored afterwards).
        progress: show a tqdm bar.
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
    lr_gamma: float = 0.5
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

    def __post_init__(self) -> None:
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
        if len(self.stage_weights) != len(_STAGES):
            raise ValueError(f"stage_weights: expected {len(_STAGES)} values, got {self.stage_weights}")


class TrainResult(NamedTuple):
    """What :func:`train` did: total ``steps`` done, the final ``checkpoint``, the ``log`` and loss ``curve``."""

    steps: int
    checkpoint: Path
    log: Path
    curve: Path


class _EpochSampler(Sampler[int]):
    """A permutation drawn from a generator seeded by ``(seed, epoch)``, from position ``start`` on."""

    def __init__(self, size: int, seed: int, epoch: int, start: int = 0):
        self.size, self.seed, self.epoch, self.start = size, seed, epoch, start

    def __iter__(self) -> Iterator[int]:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        return iter(torch.randperm(self.size, generator=generator)[self.start:].tolist())

    def __len__(self) -> int:
        return self.size - self.start


def save_checkpoint_atomic(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save`` to a temporary file next to ``path``, then rename it over ``path`` (never half-written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            torch.save(payload, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def _to_device(value, device: torch.device):
    if isinstance(value, torch.Tensor):
        return value.to(device, non_blocking=True)
    if isinstance(value, dict):
        return {key: _to_device(item, device) for key, item in value.items()}
    return value


def _stage_outputs(outputs: dict) -> list[types.SimpleNamespace]:
    return [types.SimpleNamespace(prob_volume=outputs[key]["prob_volume"], hypotheses=outputs[key]["depth_values"])
            for key in _STAGES]


def _read_log(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    entries = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip():
            try:
                entries.append(json.loads(line))
            except json.JSONDecodeError as error:
                raise ValueError(f"{path}:{number}: expected one JSON object per line ({error})") from None
    return entries


def _truncate_log(path: Path, steps: int) -> None:
    """Drop lines of steps after the checkpoint (a crash may have logged steps it never saved)."""
    entries = [entry for entry in _read_log(path) if entry["step"] <= steps]
    text = "".join(json.dumps(entry) + "\n" for entry in entries)
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(text)
    os.replace(temporary, path)


def loss_curve_image(losses: Sequence[float], *, height: int = 240, width: int = 480, margin: int = 12) -> np.ndarray:
    """Rasterise a loss curve (a dark polyline on white, y from min to max loss) without a plotting library.

    Returns:
        shape `(height, width, 3)` uint8.
    """
    image = np.full((height, width, 3), 255, np.uint8)
    image[margin:height - margin, margin] = 160  # axes
    image[height - margin, margin:width - margin] = 160
    values = np.asarray(losses, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return image
    low, high = values.min(), values.max()
    span = high - low if high > low else 1.0
    xs = margin + (width - 2 * margin - 1) * (np.arange(values.size) / max(values.size - 1, 1))
    ys = height - margin - 1 - (height - 2 * margin - 1) * (values - low) / span
    if values.size == 1:
        xs, ys = np.repeat(xs, 2), np.repeat(ys, 2)
    for (x0, y0), (x1, y1) in zip(zip(xs[:-1], ys[:-1]), zip(xs[1:], ys[1:])):
        samples = int(max(abs(x1 - x0), abs(y1 - y0))) + 2
        px = np.round(np.linspace(x0, x1, samples)).astype(int)
        py = np.round(np.linspace(y0, y1, samples)).astype(int)
        image[py, px] = (30, 60, 200)
    return image


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def training_step(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: dict,
    *,
    stage_weights: Sequence[float] = (1.0, 1.0, 1.0),
    gamma: float = 0.0,
) -> float:
    """One optimisation step of the official loss on a collated :class:`~geomvs.data.DTUTrainDataset` batch.

    Args:
        model: a :class:`~geomvs_models.transmvsnet.TransMVSNet` (or anything with its official call).
        optimizer: the optimiser of its parameters.
        batch: ``imgs`` `(B, V, 3, H, W)`, ``proj_matrices`` / ``depth`` / ``mask`` per stage, ``depth_values``
            `(B, N)`, on the model's device.
        stage_weights: loss weight per stage.
        gamma: focal parameter.

    Returns:
        The loss before the update.

    Raises:
        ValueError: a non-finite loss (naming the samples), before any update.
    """
    from geomvs_models.losses import transmvsnet_loss

    outputs = model(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
    loss = transmvsnet_loss(
        _stage_outputs(outputs), [batch["depth"][key] for key in _STAGES], [batch["mask"][key] for key in _STAGES],
        stage_weights=stage_weights, gamma=gamma,
    )
    if not torch.isfinite(loss):
        raise ValueError(f"non-finite loss {loss.item()} (samples {batch.get('filename')})")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def train(config: TrainConfig, *, resume: bool = False) -> TrainResult:
    """Train TransMVSNet on a DTU-layout training set; with ``resume``, continue from ``{out}/last.ckpt``.

    Args:
        config: the options.
        resume: restore model, optimiser, scheduler, RNG states and step from ``{out}/last.ckpt``
            and continue exactly where it stopped (log lines of later steps are dropped).

    Returns:
        The steps done in total and the paths written.

    Raises:
        FileNotFoundError: ``resume`` without ``{out}/last.ckpt``; missing data files.
        ValueError: a data set with fewer samples than one batch.
    """
    previous = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    # CUDA has ops without a deterministic kernel (and cuBLAS needs CUBLAS_WORKSPACE_CONFIG): warn there
    on_cpu = (config.device or ("cuda" if torch.cuda.is_available() else "cpu")) == "cpu"
    torch.use_deterministic_algorithms(config.deterministic, warn_only=not on_cpu)
    try:
        return _train(config, resume)
    finally:
        torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])


def _train(config: TrainConfig, resume: bool) -> TrainResult:
    from tqdm.auto import tqdm

    from geomvs.visualize import save_png
    from geomvs_models.transmvsnet import TransMVSNet

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path, last_path = out / "log.jsonl", out / "last.ckpt"
    device = torch.device(config.device or ("cuda" if torch.cuda.is_available() else "cpu"))

    dataset = DTUTrainDataset(config.data, config.scans, nviews=config.nviews, crop_size=tuple(config.crop_size),
                              lights=config.lights)
    steps_per_epoch = len(dataset) // config.batch_size
    if steps_per_epoch == 0:
        raise ValueError(f"{config.data}: {len(dataset)} training samples, fewer than one batch of {config.batch_size}")
    total_steps = config.epochs * steps_per_epoch
    if config.max_steps is not None:
        total_steps = min(total_steps, config.max_steps)

    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    model = TransMVSNet().to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, betas=(0.9, 0.999),
                                 weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=list(config.milestones),
                                                     gamma=config.lr_gamma)
    step = 0
    if resume:
        if not last_path.is_file():
            raise FileNotFoundError(f"{last_path}: no checkpoint to resume from")
        state = torch.load(last_path, map_location=device, weights_only=False)
        model.load_state_dict(state["model"], strict=True)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        _set_rng_state(state["rng"])
        step = int(state["step"])
        _truncate_log(log_path, step)
        _log.info("resumed %s at step %d", last_path, step)
    elif log_path.exists():
        log_path.unlink()  # a fresh run starts a fresh log

    saved = {"step": step if resume else -1}

    def save(path: Path, epoch: int) -> Path:
        if path == last_path:
            saved["step"] = step
        return save_checkpoint_atomic(path, {
            "model": model.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "epoch": epoch, "step": step, "rng": _rng_state(),
        })

    model.train()
    bar = tqdm(total=total_steps, initial=step, desc="train", disable=not config.progress, dynamic_ncols=True)
    with open(log_path, "a") as log:
        while step < total_steps:
            epoch, offset = divmod(step, steps_per_epoch)
            loader = DataLoader(
                dataset, batch_size=config.batch_size, drop_last=True, num_workers=config.num_workers,
                sampler=_EpochSampler(len(dataset), config.seed, epoch, offset * config.batch_size),
            )
            for batch in loader:
                batch = _to_device(batch, device)
                value = training_step(model, optimizer, batch, stage_weights=config.stage_weights,
                                      gamma=config.focal_gamma)
                step += 1
                log.write(json.dumps({"step": step, "epoch": epoch, "loss": value,
                                      "lr": optimizer.param_groups[0]["lr"]}) + "\n")
                log.flush()
                bar.update(1)
                bar.set_postfix(epoch=epoch, loss=f"{value:.4f}")
                if step % steps_per_epoch == 0:
                    scheduler.step()  # the milestones count epochs
                    save(out / f"checkpoint_{epoch:06d}.ckpt", epoch)
                    save(last_path, epoch)
                elif config.save_every_steps and step % config.save_every_steps == 0:
                    save(last_path, epoch)
                if step >= total_steps:
                    break
    bar.close()
    if saved["step"] != step:
        save(last_path, (step - 1) // steps_per_epoch if step else 0)
    curve = out / "loss_curve.png"
    save_png(curve, loss_curve_image([entry["loss"] for entry in _read_log(log_path)]))
    return TrainResult(step, last_path, log_path, curve)
