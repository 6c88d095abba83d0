"""One depth-estimator interface and one registry, for ``geomvs predict``, ``geomvs demo`` and Python callers.

An estimator maps the views of one reference image to its depth::

    estimator(images (B, V, 3, H, W), cameras (MultiViewCameras, B x V, H x W), depth_min (B,), depth_max (B,))
        -> DepthEstimate(depth (B, H, W), confidence (B, H, W)[, stage_confidences])

with view 0 the reference, images RGB in [0, 1] and depths in the cameras' units. Inputs may come on any
device; an estimator moves them where it runs and returns its maps there. The command line calls it under
``torch.inference_mode``.

A :class:`Registry` names estimators and the commands model packages add. Each estimator registers a
factory (keyword options -> estimator) and the command-line flags of those options; the command line builds
the chosen estimator from its own flags alone, so a flag of one estimator is an error for another.
:func:`load_registry` holds the built-in plane sweep and whatever installed packages declare under the
``geomvs.plugins`` entry-point group (``geomvs_models`` adds TransMVSNet and ``geomvs train``): ``geomvs``
itself never imports a model package.

>>> registry = load_registry(plugins=False)
>>> estimator = registry.create("plane-sweep", num_depths=8)
>>> cameras = MultiViewCameras(torch.eye(3).repeat(1, 2, 1, 1) * 16, torch.eye(4).repeat(1, 2, 1, 1), 8, 8)
>>> estimator(torch.rand(1, 2, 3, 8, 8), cameras, torch.ones(1), torch.full((1,), 2.0)).depth.shape
torch.Size([1, 8, 8])
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Protocol

import torch

from geomvs.cameras import MultiViewCameras
from geomvs.checks import check_num_depths
from geomvs.plane_sweep import plane_sweep_depth

__all__ = [
    "PLUGIN_GROUP",
    "DepthEstimate",
    "Estimator",
    "EstimatorSpec",
    "CommandSpec",
    "Registry",
    "load_registry",
    "create_estimator",
    "plane_sweep_estimator",
]

PLUGIN_GROUP = "geomvs.plugins"
"""Entry-point group of packages that add estimators or commands: each entry is a ``register(registry)``."""


@dataclass(frozen=True)
class DepthEstimate:
    """What an estimator returns; a sequence of its two maps, ``depth, confidence = estimate``, as before stages.

    Attributes:
        depth: shape `(B, H, W)`: depth of the reference view.
        confidence: shape `(B, H, W)`: in [0, 1], higher is surer.
        stage_confidences: a coarse-to-fine estimator's confidence of each stage, coarsest first, each
            `(B, h_s, w_s)` at that stage's resolution (TransMVSNet: 1/4, 1/2 and 1); ``predict`` shows them beside
            ``confidence``. Empty (the default) for a single-stage estimator.
    """

    depth: torch.Tensor
    confidence: torch.Tensor
    stage_confidences: tuple[torch.Tensor, ...] = ()

    def _maps(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.depth, self.confidence

    def __iter__(self):
        """``depth``, then ``confidence`` (the stages only by name)."""
        return iter(self._maps())

    def __len__(self) -> int:
        return 2

    def __getitem__(self, index):
        """``estimate[0]`` is the depth, ``estimate[1]`` the confidence."""
        return self._maps()[index]


class Estimator(Protocol):
    """The depth-estimator interface (see the module docstring)."""

    def __call__(  # noqa: D102 (the class docstring is the interface)
        self, images: torch.Tensor, cameras: MultiViewCameras, depth_min: torch.Tensor, depth_max: torch.Tensor
    ) -> DepthEstimate: ...


ArgumentAdder = Callable[[argparse.ArgumentParser], None]


@dataclass(frozen=True)
class EstimatorSpec:
    """A registered estimator.

    Attributes:
        name: its name on the command line (``--estimator NAME``, ``--methods NAME``).
        build: keyword options -> :class:`Estimator`; every option has a default, and ``device`` is one.
        add_arguments: adds the flags of ``build``'s options to a parser (each flag's ``dest`` is the option's
            name; a flag left at ``None`` leaves the option at its default), or None for no flags.
        summary: one line for ``--help``.
        demo_defaults: options ``geomvs demo`` gives the estimator when the command line leaves them unset (the
            demo fuses every method at one confidence threshold, so a cascade gives a confidence on the same
            scale as the others').
    """

    name: str
    build: Callable[..., Estimator]
    add_arguments: ArgumentAdder | None = None
    summary: str = ""
    demo_defaults: Mapping[str, object] = field(default_factory=dict)

    def add_flags(self, parser) -> None:
        """Add its flags to ``parser`` (anything with ``add_argument``); none when it has no options."""
        if self.add_arguments is not None:
            self.add_arguments(parser)

    def options(self) -> tuple[str, ...]:
        """The option names its flags set, in the order they were added."""
        parser = argparse.ArgumentParser(add_help=False)
        self.add_flags(parser)
        return tuple(action.dest for action in parser._actions)

    def from_args(self, args: argparse.Namespace, **fixed) -> Estimator:
        """Build it from parsed flags (those left at None keep their defaults) and ``fixed`` options."""
        options = {name: getattr(args, name) for name in self.options() if getattr(args, name, None) is not None}
        return self.build(**options, **fixed)


@dataclass(frozen=True)
class CommandSpec:
    """A command a package adds to ``geomvs``.

    Attributes:
        name: the sub-command.
        add_parser: called with the sub-parsers object; adds the command's parser and sets its ``run``
            default (parsed args -> exit status).
    """

    name: str
    add_parser: Callable[[argparse._SubParsersAction], argparse.ArgumentParser]


@dataclass
class Registry:
    """Estimators and commands by name, in registration order."""

    estimators: dict[str, EstimatorSpec] = field(default_factory=dict)
    commands: dict[str, CommandSpec] = field(default_factory=dict)

    def add_estimator(
        self, name: str, build: Callable[..., Estimator], *, add_arguments: ArgumentAdder | None = None,
        summary: str = "", demo_defaults: Mapping[str, object] | None = None,
    ) -> EstimatorSpec:
        """Register an estimator factory and its flags (see :class:`EstimatorSpec`).

        Raises:
            ValueError: the name is taken.
        """
        if name in self.estimators:
            raise ValueError(f"estimator {name!r}: already registered")
        spec = EstimatorSpec(name, build, add_arguments, summary, dict(demo_defaults or {}))
        self.estimators[name] = spec
        return spec

    def add_command(
        self, name: str, add_parser: Callable[[argparse._SubParsersAction], argparse.ArgumentParser]
    ) -> None:
        """Register a command (see :class:`CommandSpec`).

        Raises:
            ValueError: the name is taken.
        """
        if name in self.commands:
            raise ValueError(f"command {name!r}: already registered")
        self.commands[name] = CommandSpec(name, add_parser)

    def spec(self, name: str) -> EstimatorSpec:
        """The estimator registered as ``name``.

        Raises:
            ValueError: no such estimator, naming the known ones.
        """
        if name not in self.estimators:
            raise ValueError(f"estimator {name!r}: unknown; expected one of {sorted(self.estimators)}")
        return self.estimators[name]

    def create(self, name: str, **options) -> Estimator:
        """Build the estimator ``name`` with keyword ``options`` (its factory's; e.g. ``device``)."""
        return self.spec(name).build(**options)


def load_registry(*, plugins: bool = True) -> Registry:
    """A registry of every installed plugin's estimators and commands (with ``plugins``), then the plane sweep.

    Plugins are the ``geomvs.plugins`` entry points (:data:`PLUGIN_GROUP`), loaded in name order.
    """
    registry = Registry()
    if plugins:
        for entry in sorted(entry_points(group=PLUGIN_GROUP), key=lambda entry: entry.name):
            entry.load()(registry)
    # Registered last, so that ``geomvs demo`` runs the learned methods first and the baseline after them.
    registry.add_estimator(
        "plane-sweep", plane_sweep_estimator, add_arguments=_plane_sweep_arguments,
        summary="weight-free ZNCC plane sweep over the depth range (no learned weights)",
    )
    return registry


def create_estimator(name: str, **options) -> Estimator:
    """``load_registry().create(name, **options)``: an estimator by name, plugins included."""
    return load_registry().create(name, **options)


def plane_sweep_estimator(
    *, num_depths: int = 128, window: int = 9, device: str | torch.device | None = None
) -> Estimator:
    """The ZNCC plane sweep (:func:`geomvs.plane_sweep.plane_sweep_depth`) as an :class:`Estimator`.

    Args:
        num_depths: hypotheses, uniform over ``[depth_min, depth_max]``.
        window: ZNCC window side in pixels.
        device: where it runs (None: where the inputs are).
    """
    check_num_depths(num_depths)  # at build time, before any data is read

    def estimate(images, cameras, depth_min, depth_max) -> DepthEstimate:
        result = plane_sweep_depth(
            images.to(device), cameras.to(device), depth_min.to(device), depth_max.to(device),
            num_depths=num_depths, window=window,
        )
        return DepthEstimate(result.depth, result.confidence)

    return estimate


def _plane_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--num-depths", type=int, default=128, help="plane-sweep hypotheses (default: 128)")
