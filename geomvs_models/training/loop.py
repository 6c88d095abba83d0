"""The training loop: :func:`train`, in the order of the algorithm.

1. Join the process group (under ``torchrun``), pick the device, make the run deterministic.
2. Read the data sets; count the steps of an epoch and of the run.
3. Seed the RNGs, build the model, Adam and (fp16) the gradient scaler.
4. Resume from ``last.ckpt`` (model, optimiser, RNG states, step; later log lines dropped), or start fresh
   (optionally from ``init``'s weights, with fresh logs).
5. Per epoch, the batches of :class:`~geomvs_models.training.EpochSampler`; per batch, set the scheduled rate,
   take a step, log it. At epoch ends write ``checkpoint_{epoch}.ckpt`` and ``last.ckpt`` and validate;
   in between write ``last.ckpt`` every ``save_every_steps``.
6. Save what the last checkpoint missed, draw the loss curve.

Rank 0 alone writes files; every process keeps the step count, so they agree on when to save.
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import re
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from geomvs.apps.distributed import process_group, rank, select_device, world_size
from geomvs.apps.records import output_lock
from geomvs.data import DTUTrainDataset
from geomvs.io.atomic import remove_stale_temporaries
from geomvs_models.training.checkpoint import (
    load_initial_weights,
    restore_training_checkpoint,
    write_training_checkpoint,
)
from geomvs_models.training.config import TrainConfig
from geomvs_models.training.curve import save_loss_curve
from geomvs_models.training.distributed import distributed_model, to_device, training_step
from geomvs_models.training.log import append_log, read_log, truncate_log
from geomvs_models.training.run_options import RUN_OPTIONS, write_run_options
from geomvs_models.training.sampler import EpochSampler
from geomvs_models.training.schedule import learning_rate, set_learning_rate
from geomvs_models.training.stopping import StopRequests, stop_requests
from geomvs_models.training.validation import validate
from geomvs_models.transmvsnet import TransMVSNet

__all__ = ["TrainResult", "run_files", "train"]

_log = logging.getLogger(__name__)


class TrainResult(NamedTuple):
    """What :func:`train` did: total ``steps`` done, the final ``checkpoint``, the ``log`` and loss ``curve``."""

    steps: int
    checkpoint: Path
    log: Path
    curve: Path


def train(config: TrainConfig, *, resume: bool = False, overwrite: bool = False) -> TrainResult:
    """Train TransMVSNet on a DTU-layout training set; with ``resume``, continue from ``{out}/last.ckpt``.

    Under ``torchrun`` (``WORLD_SIZE`` > 1) it joins the process group (or uses one already set up),
    trains with ``DistributedDataParallel`` and leaves the group as it found it. Temporary files that an
    interrupted save left in ``out`` are removed first; ``{out}/.geomvs.lock`` keeps a second run out meanwhile.

    Args:
        config: the options.
        resume: restore model, optimiser, gradient scaler, RNG states and step from
            ``{out}/last.ckpt`` and continue exactly where it stopped (log lines of later steps are dropped).
        overwrite: start afresh in an ``out`` that holds a run, removing that run's files; without it (and
            without ``resume``) such a folder is refused, so an earlier run is never lost by accident.

    Returns:
        The steps done in total and the paths written.

    Raises:
        FileNotFoundError: ``resume`` without ``{out}/last.ckpt``; missing data files.
        ValueError: a data set with fewer samples than one batch per process; ``fp16`` on CPU; ``out`` holding
            a run without ``resume`` or ``overwrite``; both of them.
    """
    if resume and overwrite:
        raise ValueError("resume, overwrite: expected one of them (continue a run, or replace it), got both")
    lead = int(os.environ.get("RANK", "0")) == 0  # before the process group exists: torchrun's rank
    # one run at a time in a folder: the lead process holds the lock
    with output_lock(config.out, "train") if lead else contextlib.nullcontext():
        earlier = run_files(config.out)
        # run.json alone is a run that stopped before its first step: nothing to lose, nothing to resume
        if [path for path in earlier if path.name != RUN_OPTIONS] and not resume:
            if not overwrite:
                names = ", ".join(path.name for path in earlier[:4]) + (", ..." if len(earlier) > 4 else "")
                raise ValueError(f"{config.out}: holds a training run ({names}); pass --resume to continue it or "
                                 "--overwrite to replace it")
            if lead:
                for path in earlier:
                    path.unlink()
                _log.info("--overwrite: removed the earlier run's %d file(s) from %s", len(earlier), config.out)
        if lead:
            for path in remove_stale_temporaries(config.out):
                _log.info("removed %s, left by an interrupted save", path)
        world = int(os.environ.get("WORLD_SIZE", "1"))
        device = select_device(config.device, world)
        if config.precision == "fp16" and device.type != "cuda":
            raise ValueError(f"precision: fp16 needs a CUDA device (got {device}); use bf16 on CPU")
        # CUDA has ops without a deterministic kernel (and cuBLAS needs CUBLAS_WORKSPACE_CONFIG): warn there
        with (process_group(world, device, backend=config.backend),
              _deterministic_algorithms(config.deterministic, warn_only=device.type != "cpu")):
            return _Run(config, device).train(resume)


def run_files(out: str | os.PathLike) -> list[Path]:
    """The files of a training run in ``out``: logs, checkpoints and the loss curve (none for a new folder)."""
    folder = Path(out)
    if not folder.is_dir():
        return []
    names = ("log.jsonl", "val.jsonl", "last.ckpt", "loss_curve.png", RUN_OPTIONS)
    return sorted(path for path in folder.iterdir()
                  if path.is_file() and (path.name in names or re.fullmatch(r"checkpoint_\d+\.ckpt", path.name)))


@contextlib.contextmanager
def _deterministic_algorithms(enabled: bool, *, warn_only: bool) -> Iterator[None]:
    """``torch.use_deterministic_algorithms`` for the block, restored afterwards."""
    previous = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(enabled, warn_only=warn_only)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])


class _Run:
    """One process's share of a training run: its data, model, optimiser and files."""

    def __init__(self, config: TrainConfig, device: torch.device):
        self.config, self.device = config, device
        self.world, self.rank = world_size(), rank()
        self.lead = self.rank == 0
        out = Path(config.out)
        out.mkdir(parents=True, exist_ok=True)
        self.out = out
        self.log_path, self.last_path, self.val_path = out / "log.jsonl", out / "last.ckpt", out / "val.jsonl"
        self.curve_path = out / "loss_curve.png"

        # 2. data and step counts
        self.dataset = DTUTrainDataset(config.data, config.scans, nviews=config.nviews,
                                       crop_size=tuple(config.crop_size), lights=config.lights)
        self.steps_per_epoch = len(self.dataset) // (config.batch_size * self.world)
        if self.steps_per_epoch == 0:
            raise ValueError(f"{config.data}: {len(self.dataset)} training samples, fewer than one batch of "
                             f"{config.batch_size} for each of {self.world} process(es)")
        self.val_dataset = None
        if config.val_scans is not None:
            self.val_dataset = DTUTrainDataset(config.data, config.val_scans, nviews=config.nviews,
                                               crop_size=tuple(config.crop_size), lights=(config.val_light,))
        self.total_steps = config.epochs * self.steps_per_epoch
        if config.max_steps is not None:
            self.total_steps = min(self.total_steps, config.max_steps)

        # 3. seeds, then the model: the seed decides the initial weights
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        random.seed(config.seed)
        self.model = TransMVSNet(config.model_config()).to(device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr, betas=(0.9, 0.999),
                                          weight_decay=config.weight_decay)
        self.scaler = torch.amp.GradScaler(device.type) if config.precision == "fp16" else None
        self.step = 0
        self.saved_step = -1  # the step of the last last.ckpt

    def train(self, resume: bool) -> TrainResult:
        """Run (or continue) the training to its last step (steps 4 to 6 of the module docstring)."""
        if resume:
            self._resume()
        else:
            self._start_fresh()
        network = distributed_model(self.model)
        network.train()
        self._steps(network)
        if self.saved_step != self.step:
            self._save_last((self.step - 1) // self.steps_per_epoch if self.step else 0)
        if self.lead:
            entries = read_log(self.log_path)
            save_loss_curve(self.curve_path, [entry["loss"] for entry in entries],
                            steps=[entry["step"] for entry in entries],
                            learning_rates=[entry.get("lr") for entry in entries])
        if self.world > 1:
            dist.barrier()  # the files exist for every process when it returns
        return TrainResult(self.step, self.last_path, self.log_path, self.curve_path)

    def _resume(self) -> None:
        """Restore the newest checkpoint that loads: ``last.ckpt``, else the epoch checkpoints, newest first."""
        epochs = sorted(self.out.glob("checkpoint_*.ckpt"), reverse=True)
        candidates = [path for path in (self.last_path, *epochs) if path.is_file()]
        if not candidates:
            raise FileNotFoundError(f"{self.last_path}: no checkpoint to resume from")
        refused = []
        for path in candidates:
            try:
                self.step = self.saved_step = restore_training_checkpoint(
                    path, self.model, self.optimizer, self.scaler, map_location=self.device)
            except ValueError as error:
                refused.append(str(error))
                continue
            break
        else:
            raise ValueError(f"{self.out}: no checkpoint to resume from loads ({'; '.join(refused)})")
        for reason in refused:
            _log.warning("--resume: %s; falling back to an older checkpoint", reason)
        if self.lead:
            truncate_log(self.log_path, self.step)
            if self.val_path.exists():
                truncate_log(self.val_path, self.step)
        _log.info("resumed %s at step %d", path, self.step)

    def _start_fresh(self) -> None:
        if self.config.init is not None:
            load_initial_weights(self.model, self.config.init)
            _log.info("initial weights: %s", self.config.init)
        if self.lead:
            for path in (self.log_path, self.val_path):
                path.unlink(missing_ok=True)  # a fresh run starts fresh logs
            write_run_options(self.out, self.config)  # what `geomvs train --out DIR --resume` restores

    def _steps(self, network: torch.nn.Module) -> None:
        """Step 5, stopped cleanly by Ctrl-C (or SIGTERM): ``last.ckpt`` is saved at the step reached.

        The first signal is noted and acted on between two steps, where the state is whole (every process of a
        torchrun group agrees on that step); a second one interrupts at once, without saving.
        """
        with stop_requests() as stop:
            try:
                self._run_steps(network, stop)
            except (KeyboardInterrupt, RuntimeError) as error:
                # DataLoader workers take the terminal's Ctrl-C too, and their end surfaces as a RuntimeError
                if not stop.requested or (isinstance(error, KeyboardInterrupt) and not stop.between_steps):
                    raise
                if self.saved_step != self.step:
                    self._save_last((self.step - 1) // self.steps_per_epoch if self.step else 0)
                if self.lead:
                    _log.warning("interrupted after step %d: saved %s; continue with geomvs train --out %s --resume",
                                 self.step, self.last_path, self.out)
                raise KeyboardInterrupt from None

    def _run_steps(self, network: torch.nn.Module, stop: StopRequests) -> None:
        """The remaining steps, epoch by epoch, with their logs, checkpoints and validations."""
        from tqdm.auto import tqdm

        config = self.config
        bar = tqdm(total=self.total_steps, initial=self.step, desc=f"train {Path(config.out).name}",
                   disable=not (config.progress and self.lead), dynamic_ncols=True)
        while self.step < self.total_steps:
            epoch, offset = divmod(self.step, self.steps_per_epoch)
            for batch in self._epoch_batches(epoch, offset):
                rate = learning_rate(config, self.step, self.steps_per_epoch)
                set_learning_rate(self.optimizer, rate)
                loss = training_step(network, self.optimizer, batch, stage_weights=config.stage_weights,
                                     gamma=config.focal_gamma, autocast_dtype=config.autocast_dtype,
                                     scaler=self.scaler)
                self.step += 1
                if self.lead:
                    append_log(self.log_path, {"step": self.step, "epoch": epoch, "loss": loss, "lr": rate})
                bar.update(1)
                bar.set_postfix(epoch=epoch, loss=f"{loss:.4f}")
                if self.step % self.steps_per_epoch == 0:
                    self._end_epoch(epoch)
                elif config.save_every_steps and self.step % config.save_every_steps == 0:
                    self._save_last(epoch)
                if stop.agreed(self.device):
                    bar.close()
                    stop.between_steps = True
                    raise KeyboardInterrupt
                if self.step >= self.total_steps:
                    break
        bar.close()

    def _epoch_batches(self, epoch: int, offset: int) -> Iterator[dict]:
        """This process's batches of ``epoch`` from its ``offset``-th step on, on the device."""
        batch_size = self.config.batch_size
        sampler = EpochSampler(len(self.dataset), self.config.seed, epoch, offset * batch_size, rank=self.rank,
                               world=self.world, length=self.steps_per_epoch * batch_size)
        loader = DataLoader(self.dataset, batch_size=batch_size, drop_last=True,
                            num_workers=self.config.num_workers, sampler=sampler)
        for batch in loader:
            yield to_device(batch, self.device)

    def _end_epoch(self, epoch: int) -> None:
        self._save(self.out / f"checkpoint_{epoch:06d}.ckpt", epoch)
        self._save_last(epoch)
        if self.val_dataset is not None:
            self._validate(epoch)

    def _save_last(self, epoch: int) -> None:
        self.saved_step = self.step
        self._save(self.last_path, epoch)

    def _save(self, path: Path, epoch: int) -> None:
        if self.lead:
            write_training_checkpoint(path, self.model, self.optimizer, self.scaler, epoch=epoch, step=self.step)

    def _validate(self, epoch: int) -> None:
        if self.lead:
            scores = validate(self.model, self.val_dataset, device=self.device,
                              max_samples=self.config.val_max_samples, autocast_dtype=self.config.autocast_dtype)
            append_log(self.val_path, {"step": self.step, "epoch": epoch, **scores})
            _log.info("validation after epoch %d: MAE %.4f, within %s", epoch, scores["mae"],
                      scores["within_threshold"])
        if self.world > 1:
            dist.barrier()
