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

Multi-process training (``torchrun --nproc_per_node N -m geomvs train ...``, or several
machines) uses ``torch.distributed``: gloo on CPU, NCCL on GPU (one GPU per process, ``LOCAL_RANK``).
Every process takes its share of each epoch's permutation (sample ``i`` of the permutation goes to
rank ``i % world_size``), gradients are averaged by ``DistributedDataParallel``, the logged loss is the
mean over processes, and rank 0 alone writes the log, checkpoints and curve (which hold the model
without DDP's ``module.`` prefix). ``precision`` ``"bf16"`` / ``"fp16"`` runs the forward pass and loss
under ``torch.autocast`` (fp16 with a gradient scaler, saved with the checkpoint); validation (optional)
scores the finest stage's depth on a held-out scan list after every epoch into ``{out}/val.jsonl``.

Modules, one concern each: ``config`` (:class:`TrainConfig`), ``schedule`` (the learning rate),
``sampler`` (the epoch order), ``checkpoint`` (checkpoint files, read and written), ``log`` (the JSONL
logs), ``curve`` (the loss-curve PNG), ``distributed`` (DDP, batches on the device and the training
step; the device and the process group are :mod:`geomvs.apps.distributed`'s), ``validation`` and
``loop`` (:func:`train`).
"""

from geomvs_models.training.checkpoint import (
    load_checkpoint,
    load_initial_weights,
    read_checkpoint,
    restore_training_checkpoint,
    save_checkpoint_atomic,
    write_training_checkpoint,
)
from geomvs_models.training.config import TrainConfig
from geomvs_models.training.curve import LossCurve, loss_curve, loss_curve_image, moving_average, save_loss_curve
from geomvs_models.training.distributed import from_official_dict, training_step
from geomvs_models.training.log import append_log, read_log, truncate_log
from geomvs_models.training.loop import TrainResult, train
from geomvs_models.training.sampler import EpochSampler
from geomvs_models.training.schedule import learning_rate, set_learning_rate
from geomvs_models.training.validation import validate

__all__ = [
    "TrainConfig",
    "TrainResult",
    "train",
    "training_step",
    "from_official_dict",
    "validate",
    "learning_rate",
    "set_learning_rate",
    "EpochSampler",
    "read_checkpoint",
    "load_checkpoint",
    "load_initial_weights",
    "save_checkpoint_atomic",
    "write_training_checkpoint",
    "restore_training_checkpoint",
    "append_log",
    "read_log",
    "truncate_log",
    "LossCurve",
    "loss_curve",
    "moving_average",
    "loss_curve_image",
    "save_loss_curve",
]
