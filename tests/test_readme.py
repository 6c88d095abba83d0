"""The README's API example runs as written."""

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_geometry_api_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    assert namespace["depth"].shape == (1, 128, 160)
    assert namespace["cost"].volume.shape == (1, 48, 128, 160)


def test_mvsnet_style_model_example_runs_and_trains():
    """The README's few-line MVSNet: warp, masked variance, expectation; a gradient reaches its weights."""
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    exec(compile(blocks[1], "README.md", "exec"), namespace)
    depth = namespace["depth"]
    assert depth.shape == (1, 128, 160)
    assert bool(((depth >= 500.0) & (depth <= 950.0)).all())  # an expectation over the hypotheses
    model = namespace["TinyMVSNet"]()
    images, cameras = namespace["views"].images[None].float(), namespace["cameras"]
    model(images, cameras, torch.tensor([500.0]), torch.tensor([950.0])).mean().backward()
    # (the 3D conv's bias shifts every hypothesis alike, which the softmax cancels: its gradient is 0)
    for weight in (model.features.weight, model.features.bias, model.regularize.weight):
        assert weight.grad is not None and bool(weight.grad.abs().sum() > 0)
