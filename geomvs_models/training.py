"""Training TransMVSNet on DTU-layout data: the official schedule, atomic checkpoints and exact resume.

Adam (lr 1e-3, weight decay 1e-4) with the official schedule (``WarmupMultiStepLR`` stepped every
iteration: a linear warm-up from a third of the rate over the first 500 steps, then the rate halved at
epochs 6, 8 and 12; see :func:`learning_rate`), the official loss
(:func:`~geomvs_models.losses.transmvsnet_loss`). Every step appends one JSON line to
``{out}/log.jsonl``; checkpoints hold model (official key layout), optimiser, epoch, step and the
torch / numpy / python RNG states (the rate is a function of the step) and are written
atomically (a temporary file in the same folder, then ``os.replace``). The sample order of an
epoch comes from a generator seeded by ``(seed, epoch)``, so a run resumed from ``last.ckpt``
sees exactly the batches, and ends with exactly the weights, of an uninterrupted run.

Multi-process training (``torchrun --nproc_per_node N -m geomvs_models.cli train ...``, or several
machines) uses ``torch.distributed``: gloo on CPU, NCCL on GPU (one GPU per process, ``LOCAL_RANK``).
Every process takes its share of each epoch's permutation (sample ``i`` of the permutation goes to
rank ``i % world_size``), gradients are averaged by ``DistributedDataParallel``, the logged loss is the
mean over processes, and rank 0 alone writes the log, checkpoints and curve (which hold the model
without DDP's ``module.`` prefix). ``precision`` ``"bf16"`` / ``"fp16"`` runs the forward pass and loss
under ``torch.autocast`` (fp16 with a gradient scaler, saved with the checkpoint); validation (optional)
scores the finest stage's depth on a held-out scan list after every epoch into ``{out}/val.jsonl``.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import random
import types
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Sampler

from geomvs.data import DTUTrainDataset
from geomvs.io.atomic import atomic_write_bytes

__all__ = ["TrainConfig", "TrainResult", "train", "training_step", "validate", "learning_rate",
           "save_checkpoint_atomic", "loss_curve_image"]

_log = logging.getLogger(__name__)
_STAGES = ("stage1", "stage2", "stage3")
_PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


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
        if self.precision not in _PRECISIONS:
            raise ValueError(f"precision: expected one of {sorted(_PRECISIONS)}, got {self.precision!r}")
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
        if len(self.stage_weights) != len(_STAGES):
            raise ValueError(f"stage_weights: expected {len(_STAGES)} values, got {self.stage_weights}")

    def model_config(self):
        """The :class:`~geomvs_models.transmvsnet.TransMVSNetConfig` of ``model`` (lists become tuples)."""
        from geomvs_models.transmvsnet import TransMVSNetConfig

        known = {f.name for f in fields(TransMVSNetConfig)}
        unknown = sorted(set(self.model) - known)
        if unknown:
            raise ValueError(f"model: unknown TransMVSNet options {unknown}; expected some of {sorted(known)}")
        options = {key: tuple(value) if isinstance(value, list) else value for key, value in self.model.items()}
        return TransMVSNetConfig(**options)


class TrainResult(NamedTuple):
    """What :func:`train` did: total ``steps`` done, the final ``checkpoint``, the ``log`` and loss ``curve``."""

    steps: int
    checkpoint: Path
    log: Path
    curve: Path


class _EpochSampler(Sampler[int]):
    """Rank ``rank``'s share of a permutation drawn from a generator seeded by ``(seed, epoch)``.

    The permutation's ``i``-th sample goes to rank ``i % world``; each rank keeps ``length`` samples (an equal
    share, so every rank takes the same number of steps) and yields them from position ``start`` on.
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


def save_checkpoint_atomic(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save`` to a temporary file next to ``path``, then rename it over ``path`` (never half-written).

    The file gets the permissions of a plain ``open`` under the process umask.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(path, buffer.getvalue())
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


def learning_rate(config: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """The learning rate of the step after ``step`` completed ones (the official ``WarmupMultiStepLR``).

    ``lr * w * lr_gamma ** n``: ``w`` rises linearly from ``warmup_factor`` at step 0 to 1 at
    ``warmup_steps``; ``n`` counts the milestones reached, ``milestones`` in epochs (epoch ``e``
    begins at step ``e * steps_per_epoch``) and ``milestone_steps`` in steps. A pure function of the
    step, so a resumed run (even one given new milestones) follows it exactly.
    """
    warmup = 1.0
    if step < config.warmup_steps:
        alpha = step / config.warmup_steps
        warmup = config.warmup_factor * (1.0 - alpha) + alpha
    reached = sum(epoch * steps_per_epoch <= step for epoch in config.milestones)
    reached += sum(milestone <= step for milestone in config.milestone_steps)
    return config.lr * warmup * config.lr_gamma ** reached


def _rng_state() -> dict:
    """The torch, numpy and python RNG states in types ``torch.load(weights_only=True)`` accepts."""
    kind, keys, position, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "position": int(position),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": random.getstate(),
    }


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    np.random.set_state((numpy_state["kind"], numpy_state["keys"].numpy().astype(np.uint32), numpy_state["position"],
                         numpy_state["has_gauss"], numpy_state["cached_gaussian"]))
    random.setstate(state["python"])


def _world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def training_step(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: dict,
    *,
    stage_weights: Sequence[float] = (1.0, 1.0, 1.0),
    gamma: float = 0.0,
    autocast_dtype: torch.dtype | None = None,
    scaler: "torch.amp.GradScaler | None" = None,
) -> float:
    """One optimisation step of the official loss on a collated :class:`~geomvs.data.DTUTrainDataset` batch.

    Under ``torch.distributed`` (a DDP-wrapped ``model``) the finiteness check and the returned loss are
    agreed over all processes, so every process raises or steps together.

    Args:
        model: a :class:`~geomvs_models.transmvsnet.TransMVSNet` (or anything with its official call).
        optimizer: the optimiser of its parameters.
        batch: ``imgs`` `(B, V, 3, H, W)`, ``proj_matrices`` / ``depth`` / ``mask`` per stage, ``depth_values``
            `(B, N)`, on the model's device.
        stage_weights: loss weight per stage.
        gamma: focal parameter.
        autocast_dtype: run forward and loss under ``torch.autocast`` in this dtype (None: full precision).
        scaler: a gradient scaler (fp16), or None.

    Returns:
        The loss before the update (the mean over processes).

    Raises:
        ValueError: a non-finite loss (naming the samples), before any update.
    """
    from geomvs_models.losses import transmvsnet_loss

    device_type = batch["imgs"].device.type
    with torch.autocast(device_type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
        outputs = model(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
        loss = transmvsnet_loss(
            _stage_outputs(outputs), [batch["depth"][key] for key in _STAGES], [batch["mask"][key] for key in _STAGES],
            stage_weights=stage_weights, gamma=gamma,
        )
    world = _world()
    finite = bool(torch.isfinite(loss.detach()))
    if world > 1:
        flag = torch.tensor([float(finite)], device=loss.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MIN)
        finite = bool(flag.item())
    if not finite:
        raise ValueError(f"non-finite loss {loss.item()} on this or another process (samples {batch.get('filename')})")
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    else:
        loss.backward()
        optimizer.step()
    value = loss.detach().float()
    if world > 1:
        value = value.reshape(1).clone()
        dist.all_reduce(value)
        value = value / world
    return float(value)


@torch.no_grad()
def validate(
    model: torch.nn.Module,
    dataset: torch.utils.data.Dataset,
    *,
    device: torch.device | str = "cpu",
    max_samples: int | None = None,
    autocast_dtype: torch.dtype | None = None,
    thresholds: Sequence[float] = (2.0, 4.0, 8.0),
) -> dict:
    """Depth metrics of the finest stage over a training-layout data set (model in eval mode, then restored).

    Pixels are pooled over the samples (``mask`` of the finest stage); errors are in depth units (mm for
    DTU), thresholds too, like the official ``thres2mm`` / ``thres4mm`` / ``thres8mm`` scores.

    Returns:
        ``{"mae", "rmse", "within_threshold": {t: percent}, "num_valid", "samples"}``.
    """
    from geomvs.metrics import depth_metrics

    was_training = model.training
    model.eval()
    count = len(dataset) if max_samples is None else min(len(dataset), max_samples)
    loader = DataLoader(torch.utils.data.Subset(dataset, range(count)), batch_size=1)
    abs_sum = square_sum = 0.0
    within = {float(t): 0.0 for t in thresholds}
    valid = 0
    try:
        for batch in loader:
            batch = _to_device(batch, torch.device(device))
            with torch.autocast(batch["imgs"].device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
                outputs = model(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
            mask = batch["mask"]["stage3"] > 0.5
            if not mask.any():
                continue
            scores = depth_metrics(outputs["depth"].float(), batch["depth"]["stage3"], mask, thresholds=thresholds)
            n = scores.num_valid
            valid += n
            abs_sum += scores.mae * n
            square_sum += scores.rmse**2 * n
            for t, percent in scores.within_threshold.items():
                within[float(t)] += percent * n
    finally:
        model.train(was_training)
    if valid == 0:
        raise ValueError(f"validation: none of the {count} samples has a valid ground-truth pixel")
    return {"mae": abs_sum / valid, "rmse": math.sqrt(square_sum / valid),
            "within_threshold": {t: value / valid for t, value in within.items()}, "num_valid": valid,
            "samples": count}


def train(config: TrainConfig, *, resume: bool = False) -> TrainResult:
    """Train TransMVSNet on a DTU-layout training set; with ``resume``, continue from ``{out}/last.ckpt``.

    Under ``torchrun`` (``WORLD_SIZE`` > 1) it joins the process group (or uses one already set up),
    trains with ``DistributedDataParallel`` and leaves the group as it found it.

    Args:
        config: the options.
        resume: restore model, optimiser, gradient scaler, RNG states and step from
            ``{out}/last.ckpt`` and continue exactly where it stopped (log lines of later steps are dropped).

    Returns:
        The steps done in total and the paths written.

    Raises:
        FileNotFoundError: ``resume`` without ``{out}/last.ckpt``; missing data files.
        ValueError: a data set with fewer samples than one batch per process; ``fp16`` on CPU.
    """
    previous = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    joined = world > 1 and not dist.is_initialized()
    device = _device(config, world)
    if joined:
        backend = config.backend or ("nccl" if device.type == "cuda" else "gloo")
        dist.init_process_group(backend)
    # CUDA has ops without a deterministic kernel (and cuBLAS needs CUBLAS_WORKSPACE_CONFIG): warn there
    torch.use_deterministic_algorithms(config.deterministic, warn_only=device.type != "cpu")
    try:
        return _train(config, resume, device)
    finally:
        torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])
        if joined:
            dist.destroy_process_group()


def _load_initial_weights(model: torch.nn.Module, config: TrainConfig) -> None:
    """``config.init``'s weights into ``model``, whose configuration must be the checkpoint's."""
    from geomvs_models.checkpoint import read_checkpoint

    state_dict, options = read_checkpoint(config.init)
    if options is not None:
        ours = asdict(model.config)
        # depth_chunk changes memory, not the network
        differing = sorted(key for key in options if key in ours and key != "depth_chunk" and options[key] != ours[key])
        if differing:
            raise ValueError(f"init: {config.init} was trained with model options "
                             f"{ {key: options[key] for key in differing} }, this run has "
                             f"{ {key: ours[key] for key in differing} } (give the same --config model options)")
    model.load_state_dict(state_dict, strict=True)


def _device(config: TrainConfig, world: int) -> torch.device:
    if config.device is not None:
        device = torch.device(config.device)
    elif torch.cuda.is_available():
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")) if world > 1 else 0)
    else:
        device = torch.device("cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if config.precision == "fp16" and device.type != "cuda":
        raise ValueError(f"precision: fp16 needs a CUDA device (got {device}); use bf16 on CPU")
    return device


def _train(config: TrainConfig, resume: bool, device: torch.device) -> TrainResult:
    from tqdm.auto import tqdm

    from geomvs.apps.visualize import save_png
    from geomvs_models.transmvsnet import TransMVSNet

    world = _world()
    rank = dist.get_rank() if world > 1 else 0
    lead = rank == 0
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path, last_path, val_path = out / "log.jsonl", out / "last.ckpt", out / "val.jsonl"

    dataset = DTUTrainDataset(config.data, config.scans, nviews=config.nviews, crop_size=tuple(config.crop_size),
                              lights=config.lights)
    steps_per_epoch = len(dataset) // (config.batch_size * world)
    if steps_per_epoch == 0:
        raise ValueError(f"{config.data}: {len(dataset)} training samples, fewer than one batch of "
                         f"{config.batch_size} for each of {world} process(es)")
    val_dataset = None
    if config.val_scans is not None:
        val_dataset = DTUTrainDataset(config.data, config.val_scans, nviews=config.nviews,
                                      crop_size=tuple(config.crop_size), lights=(config.val_light,))
    total_steps = config.epochs * steps_per_epoch
    if config.max_steps is not None:
        total_steps = min(total_steps, config.max_steps)
    autocast_dtype = _PRECISIONS[config.precision]

    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    model = TransMVSNet(config.model_config()).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, betas=(0.9, 0.999),
                                 weight_decay=config.weight_decay)
    scaler = torch.amp.GradScaler(device.type) if config.precision == "fp16" else None
    step = 0
    if resume:
        if not last_path.is_file():
            raise FileNotFoundError(f"{last_path}: no checkpoint to resume from")
        state = torch.load(last_path, map_location=device, weights_only=True)
        model.load_state_dict(state["model"], strict=True)
        optimizer.load_state_dict(state["optimizer"])
        if scaler is not None and "scaler" in state:
            scaler.load_state_dict(state["scaler"])
        _set_rng_state(state["rng"])
        step = int(state["step"])
        if lead:
            _truncate_log(log_path, step)
            if val_path.exists():
                _truncate_log(val_path, step)
        _log.info("resumed %s at step %d", last_path, step)
    else:
        if config.init is not None:
            _load_initial_weights(model, config)
            _log.info("initial weights: %s", config.init)
        if lead:
            for path in (log_path, val_path):
                path.unlink(missing_ok=True)  # a fresh run starts fresh logs
    # Every process starts from rank 0's weights (equal anyway: same seed, same initialisation).
    network = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    saved = {"step": step if resume else -1}

    def save(path: Path, epoch: int) -> None:
        if path == last_path:
            saved["step"] = step
        if not lead:
            return
        payload = {
            "model": model.state_dict(), "optimizer": optimizer.state_dict(), "epoch": epoch, "step": step,
            "rng": _rng_state(), "model_config": asdict(model.config),
        }
        if scaler is not None:
            payload["scaler"] = scaler.state_dict()
        save_checkpoint_atomic(path, payload)

    def run_validation(epoch: int) -> None:
        if lead:
            scores = validate(model, val_dataset, device=device, max_samples=config.val_max_samples,
                              autocast_dtype=autocast_dtype)
            with open(val_path, "a") as file:
                file.write(json.dumps({"step": step, "epoch": epoch, **scores}) + "\n")
            _log.info("validation after epoch %d: MAE %.4f, within %s", epoch, scores["mae"],
                      scores["within_threshold"])
        if world > 1:
            dist.barrier()

    network.train()
    bar = tqdm(total=total_steps, initial=step, desc="train", disable=not (config.progress and lead),
               dynamic_ncols=True)
    with open(log_path, "a") if lead else contextlib.nullcontext() as log:
        while step < total_steps:
            epoch, offset = divmod(step, steps_per_epoch)
            sampler = _EpochSampler(len(dataset), config.seed, epoch, offset * config.batch_size, rank=rank,
                                    world=world, length=steps_per_epoch * config.batch_size)
            loader = DataLoader(dataset, batch_size=config.batch_size, drop_last=True,
                                num_workers=config.num_workers, sampler=sampler)
            for batch in loader:
                batch = _to_device(batch, device)
                rate = learning_rate(config, step, steps_per_epoch)
                for group in optimizer.param_groups:
                    group["lr"] = rate
                value = training_step(network, optimizer, batch, stage_weights=config.stage_weights,
                                      gamma=config.focal_gamma, autocast_dtype=autocast_dtype, scaler=scaler)
                step += 1
                if lead:
                    log.write(json.dumps({"step": step, "epoch": epoch, "loss": value,
                                          "lr": rate}) + "\n")
                    log.flush()
                bar.update(1)
                bar.set_postfix(epoch=epoch, loss=f"{value:.4f}")
                if step % steps_per_epoch == 0:
                    save(out / f"checkpoint_{epoch:06d}.ckpt", epoch)
                    save(last_path, epoch)
                    if val_dataset is not None:
                        run_validation(epoch)
                elif config.save_every_steps and step % config.save_every_steps == 0:
                    save(last_path, epoch)
                if step >= total_steps:
                    break
    bar.close()
    if saved["step"] != step:
        save(last_path, (step - 1) // steps_per_epoch if step else 0)
    curve = out / "loss_curve.png"
    if lead:
        save_png(curve, loss_curve_image([entry["loss"] for entry in _read_log(log_path)]))
    if world > 1:
        dist.barrier()  # the files exist for every process when it returns
    return TrainResult(step, last_path, log_path, curve)
