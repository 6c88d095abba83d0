"""The estimator interface and registry: names, flags built into options, plugins, the plane sweep."""

import argparse
from types import SimpleNamespace

import pytest
import torch

from geomvs.apps import estimators
from geomvs.apps.cli import main
from geomvs.apps.estimators import DepthEstimate, Registry, create_estimator, load_registry, plane_sweep_estimator
from geomvs.plane_sweep import plane_sweep_depth


def _constant(*, value: float = 1.0, device=None):
    def estimate(images, cameras, depth_min, depth_max):
        batch, _, _, height, width = images.shape
        return DepthEstimate(torch.full((batch, height, width), value), torch.ones(batch, height, width))

    return estimate


def _constant_flags(parser):
    parser.add_argument("--value", type=float, help="the depth everywhere")


def test_registry_names_its_estimators_and_refuses_duplicates():
    registry = Registry()
    registry.add_estimator("constant", _constant, add_arguments=_constant_flags, summary="a constant")
    assert list(registry.estimators) == ["constant"]
    assert registry.spec("constant").options() == ("value",)
    with pytest.raises(ValueError, match="'constant': already registered"):
        registry.add_estimator("constant", _constant)
    with pytest.raises(ValueError, match=r"'nope': unknown; expected one of \['constant'\]"):
        registry.create("nope")
    registry.add_command("noop", lambda commands: commands.add_parser("noop"))
    with pytest.raises(ValueError, match="'noop': already registered"):
        registry.add_command("noop", lambda commands: None)


def test_an_estimator_is_built_from_its_own_flags_only():
    spec = Registry().add_estimator("constant", _constant, add_arguments=_constant_flags)
    images = torch.rand(2, 3, 3, 4, 5)
    built = spec.from_args(argparse.Namespace(value=2.5, num_depths=7, device="cpu"), device="cpu")
    estimate = built(images, None, torch.ones(2), torch.ones(2))
    depth = estimate.depth
    assert depth.shape == (2, 4, 5) and bool((depth == 2.5).all())
    assert estimate.stage_confidences == ()  # a single-stage estimator has none
    depth, confidence = estimate  # unpacks as the two maps
    assert depth is estimate.depth and confidence is estimate.confidence
    assert len(estimate) == 2 and estimate[0] is depth and estimate[-1] is confidence
    # A flag left at None keeps the factory's default.
    assert bool((spec.from_args(argparse.Namespace(value=None))(images, None, None, None).depth == 1.0).all())


def test_the_built_in_plane_sweep_is_plane_sweep_depth(rig):
    cams = rig(views=3, height=24, width=32, dtype=torch.float32)
    images = torch.rand(1, 3, 3, 24, 32, generator=torch.Generator().manual_seed(0))
    depth_min, depth_max = torch.tensor([2.0]), torch.tensor([6.0])
    estimate = load_registry(plugins=False).create("plane-sweep", num_depths=16)
    result = estimate(images, cams, depth_min, depth_max)
    reference = plane_sweep_depth(images, cams, depth_min, depth_max, num_depths=16, window=9)
    assert isinstance(result, DepthEstimate)
    assert torch.equal(result.depth, reference.depth) and torch.equal(result.confidence, reference.confidence)
    with pytest.raises(ValueError, match="num_depths: expected at least 2"):
        plane_sweep_estimator(num_depths=1)


def test_plugins_come_from_entry_points_in_name_order(monkeypatch):
    calls = []

    def plugin(name):
        def register(registry):
            calls.append(name)
            registry.add_estimator(name, _constant)

        return SimpleNamespace(name=name, load=lambda: register)

    monkeypatch.setattr(estimators, "entry_points", lambda group: [plugin("zeta"), plugin("alpha")]
                        if group == estimators.PLUGIN_GROUP else [])
    registry = load_registry()
    assert calls == ["alpha", "zeta"]
    # The learned methods first, the baseline last: the demo's order.
    assert list(registry.estimators) == ["alpha", "zeta", "plane-sweep"]
    assert list(load_registry(plugins=False).estimators) == ["plane-sweep"]
    built = create_estimator("alpha", value=3.0)
    assert built(torch.zeros(1, 2, 3, 2, 2), None, None, None).depth.unique().item() == 3.0


def test_the_command_line_adds_the_chosen_estimator_flags(tmp_path, capsys):
    registry = load_registry(plugins=False)
    registry.add_estimator("constant", _constant, add_arguments=_constant_flags, summary="a constant")
    common = ["predict", "--data", str(tmp_path), "--scans", "x", "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as refused:  # --value belongs to another estimator
        main(common + ["--value", "2"], registry=registry)
    assert refused.value.code == 2 and "unrecognized arguments: --value 2" in capsys.readouterr().err
    # accepted, then the (missing) data set is read
    assert main(common + ["--estimator", "constant", "--value", "2"], registry=registry) == 2
    assert "pair.txt, but the file does not exist" in capsys.readouterr().err
    assert main(common + ["--num-depths", "1"], registry=registry) == 2
    assert "--estimator plane-sweep: num_depths: expected at least 2" in capsys.readouterr().err
    with pytest.raises(SystemExit) as shown:
        main(["predict", "--estimator", "constant", "--help"], registry=registry)
    assert shown.value.code == 0
    printed = capsys.readouterr().out
    assert "options of --estimator constant" in printed and "--value" in printed and "--num-depths" not in printed
    assert "constant: a constant" in printed


def test_plugin_commands_join_the_command_line(capsys):
    registry = load_registry(plugins=False)

    def add(commands):
        parser = commands.add_parser("hello", help="say hello")
        parser.set_defaults(run=lambda args: print("hello") or 0)
        return parser

    registry.add_command("hello", add)
    assert main(["hello"], registry=registry) == 0
    assert capsys.readouterr().out == "hello\n"
