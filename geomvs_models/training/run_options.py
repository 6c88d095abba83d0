"""A run's options, saved beside its checkpoints, so that ``geomvs train --out DIR --resume`` needs no more.

A fresh run writes ``{out}/run.json`` (every :class:`~geomvs_models.training.config.TrainConfig` field but the
progress bar). A resumed run on the command line starts from those options; an option given again with
another value is refused unless it only changes how far or where the run goes (:data:`EXTENT_OPTIONS`) or is
named with ``--override``, and each change is logged.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict
from pathlib import Path

from geomvs.io.atomic import atomic_write_bytes
from geomvs_models.training.config import TrainConfig

__all__ = ["RUN_OPTIONS", "EXTENT_OPTIONS", "write_run_options", "read_run_options", "resumed_options"]

_log = logging.getLogger(__name__)

RUN_OPTIONS = "run.json"
"""The file name of a run's options in its output folder."""

EXTENT_OPTIONS = frozenset({"epochs", "max_steps", "save_every_steps", "num_workers", "device", "backend",
                            "val_max_samples", "progress", "init"})
"""Options a resumed run may change freely: how long it runs, where, how often it saves; not what it learns."""

_FLAGS = {"scans": "--list", "crop_size": "--crop", "val_scans": "--val-list", "model": "--config's model"}


def _plain(value):
    """JSON's view of a value (tuples and lists alike, paths as strings), for saving and comparing."""
    return json.loads(json.dumps(value, default=os.fspath))


def write_run_options(out: str | os.PathLike, config: TrainConfig) -> Path:
    """Write ``{out}/run.json`` atomically; returns its path."""
    options = {key: _plain(value) for key, value in asdict(config).items() if key != "progress"}
    path = Path(out) / RUN_OPTIONS
    atomic_write_bytes(path, (json.dumps(options, indent=2, sort_keys=True) + "\n").encode())
    return path


def read_run_options(out: str | os.PathLike) -> dict | None:
    """The options of the run in ``out`` (None when it has no ``run.json``).

    Raises:
        ValueError: a ``run.json`` that is not a JSON object, naming the file.
    """
    path = Path(out) / RUN_OPTIONS
    if not path.is_file():
        return None
    try:
        options = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: expected the JSON object of a run's options ({error})") from None
    if not isinstance(options, dict):
        raise ValueError(f"{path}: expected the JSON object of a run's options, got {type(options).__name__}")
    return options


def resumed_options(saved: dict, given: dict, *, override: frozenset[str] | set[str] = frozenset(),
                    source: str = RUN_OPTIONS) -> dict:
    """The options of a resumed run: ``saved``, with the ``given`` ones that may change.

    Args:
        saved: the run's options (:func:`read_run_options`).
        given: the options given again (from the command line or a config file).
        override: option names whose change is accepted although it changes what the run learns.
        source: the file ``saved`` came from, for messages.

    Returns:
        The options to resume with (each change is logged).

    Raises:
        ValueError: an option given with another value than the run's, not an extent option and not in
            ``override``, naming its flag, both values and ``--override``.
    """
    options = dict(saved)
    for key, value in given.items():
        old = saved.get(key)
        if _plain(value) == old:
            continue
        if key not in EXTENT_OPTIONS and key not in override:
            flag = _FLAGS.get(key, "--" + key.replace("_", "-"))
            raise ValueError(f"--resume: {flag} {_plain(value)} differs from the run's {old} ({source}); pass "
                             f"--override {key} to change it")
        _log.info("resume: %s %s -> %s%s", key, old, _plain(value), " (--override)" if key in override else "")
        options[key] = value
    return options
