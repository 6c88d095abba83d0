"""The example MVSNet: built from geomvs ops alone, it trains, and runs as a registered estimator."""

import importlib.util
import json
from pathlib import Path

import torch

from geomvs.apps.cli import main
from geomvs.apps.estimators import load_registry
from geomvs.cameras import MultiViewCameras
from geomvs.synthetic import random_scene, render, ring_cameras

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "mvsnet.py"


def _example():
    spec = importlib.util.spec_from_file_location("mvsnet_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _scene(height=64, width=80, views=3):
    rig = ring_cameras(views, height=height, width=width, seed=0)
    rendering = render(random_scene(0), rig.intrinsics, rig.extrinsics, height, width)
    cameras = MultiViewCameras(rig.intrinsics[None].float(), rig.extrinsics[None].float(), height, width)
    covered = rendering.depths[0][rendering.mask[0]]
    depth_range = (torch.tensor([float(covered.min()) * 0.95]), torch.tensor([float(covered.max()) * 1.05]))
    return rendering.images[None].float(), cameras, depth_range, rendering.depths[0].float(), rendering.mask[0]


def _train(example, steps: int):
    """A few Adam steps of the example on one synthetic view: smooth-L1 on the depth, where there is ground truth."""
    torch.manual_seed(0)
    model = example.MVSNet(num_depths=16)
    images, cameras, (depth_min, depth_max), depth_gt, mask = _scene()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(steps):
        depth, confidence = model(images, cameras, depth_min, depth_max)
        assert depth.shape == confidence.shape == (1, 64, 80)
        loss = torch.nn.functional.smooth_l1_loss(depth[0][mask], depth_gt[mask])
        optimizer.zero_grad()
        loss.backward()
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
        optimizer.step()
        losses.append(loss.item())
    return model, losses


def test_it_trains_a_few_steps_on_geomvs_ops():
    _, losses = _train(_example(), 12)
    assert losses[-1] < 0.8 * losses[0], losses


def test_it_runs_as_a_registered_estimator(tmp_path, capsys):
    example = _example()
    weights = tmp_path / "mvsnet.pt"
    torch.save(_train(example, 12)[0].state_dict(), weights)
    registry = load_registry(plugins=False)
    example.register(registry)
    out = tmp_path / "demo"
    code = main(["demo", "--out", str(out), "--methods", "mvsnet", "plane-sweep", "--checkpoint", str(weights),
                 "--num-views", "3", "--height", "64", "--width", "80", "--num-depths", "16", "--num-sources", "2",
                 "--conf-threshold", "0", "--min-views", "1", "--quiet"], registry=registry)
    assert code == 0
    scores = json.loads((out / "scores.json").read_text())
    assert list(scores["methods"]) == ["mvsnet", "plane-sweep"]
    assert scores["methods"]["mvsnet"]["depth"]["num_valid"] == 3 * 64 * 80
