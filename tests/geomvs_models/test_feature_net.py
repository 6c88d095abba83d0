"""Tests of geomvs_models.feature_net against the official TransMVSNet FeatureNet outputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from geomvs_models import deform_conv
from geomvs_models.feature_net import FeatureNet, FeaturePyramid

FIXTURE = Path(__file__).resolve().parents[1] / "data" / "transmvsnet_reference" / "feature_net.npz"


@pytest.fixture(scope="module")
def reference():
    """The official FeatureNet weights (random, seeded), view-0 image and outputs; see the fixture script."""
    data = np.load(FIXTURE)
    keys = [str(key) for key in data["keys"]]
    state = {key: torch.from_numpy(data[f"param/{key}"]) for key in keys}
    image = torch.from_numpy(data["image_u8"]).float() / 255
    expected = [torch.from_numpy(data[name]) for name in ("stage1", "stage2", "stage3_sub2")]
    return keys, state, image, expected


def test_state_dict_keys_and_shapes_are_official(reference):
    keys, state, _, _ = reference
    ours = FeatureNet().state_dict()
    assert list(ours) == keys
    assert {k: tuple(v.shape) for k, v in ours.items()} == {k: tuple(v.shape) for k, v in state.items()}
    assert {k: v.dtype for k, v in ours.items()} == {k: v.dtype for k, v in state.items()}


def test_matches_official_outputs(reference):
    _, state, image, expected = reference
    net = FeatureNet()
    net.load_state_dict(state, strict=True)
    net.eval()
    with torch.no_grad():
        out = net(image)
    assert isinstance(out, FeaturePyramid)
    actual = [out.stage1, out.stage2, out.stage3[..., ::2, ::2]]
    for level, (a, e) in enumerate(zip(actual, expected), start=1):
        assert a.shape == e.shape, level
        # The reference's own float32-vs-float64 gap is ~2e-4 here (DCNs amplify rounding); we see <= 1.5e-4.
        torch.testing.assert_close(a, e, atol=5e-4, rtol=0, msg=lambda m, level=level: f"stage{level}: {m}")


def test_inference_runs_channels_last_and_a_recorded_graph_planar(reference, monkeypatch):
    """Channels last without a graph (faster convolutions), planar with one: the same values, planar features out.

    Planar BatchNorm gradients do not depend on the thread count.
    """
    _, state, image, _ = reference
    net = FeatureNet()
    net.load_state_dict(state, strict=True)
    net.eval()
    layouts, conv = [], deform_conv.modulated_deform_conv2d

    def recorded_layout(input, *args, **kwargs):
        layouts.append(input.is_contiguous(memory_format=torch.channels_last) and not input.is_contiguous())
        return conv(input, *args, **kwargs)

    monkeypatch.setattr(deform_conv, "modulated_deform_conv2d", recorded_layout)
    with torch.no_grad():
        fast = net(image)
    graph = net(image)
    assert layouts == [True] * 9 + [False] * 9
    for a, b in zip(fast, graph):
        assert a.is_contiguous() and b.is_contiguous()
        torch.testing.assert_close(a, b.detach(), atol=5e-4, rtol=0)


@pytest.mark.parametrize("batch", [1, 2])
def test_cardinality(batch):
    net = FeatureNet().eval()
    with torch.no_grad():
        out = net(torch.rand(batch, 3, 24, 40))
    assert [tuple(f.shape) for f in out] == [(batch, 32, 6, 10), (batch, 16, 12, 20), (batch, 8, 24, 40)]


def test_base_channels():
    net = FeatureNet(base_channels=4).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 16, 16))
    assert [f.shape[1] for f in out] == [16, 8, 4]


def test_batch_is_per_image_in_eval(reference):
    _, state, image, _ = reference
    net = FeatureNet()
    net.load_state_dict(state)
    net.eval()
    images = torch.cat([image[..., :64, :96], image[..., 64:, 64:]])
    with torch.no_grad():
        both = net(images)
        single = net(images[1:])
    for a, b in zip(both, single):
        torch.testing.assert_close(a[1:], b, atol=5e-4, rtol=0)  # conv rounding, amplified by the DCNs


def test_train_backward_reaches_every_parameter():
    torch.manual_seed(0)
    net = FeatureNet().train()
    out = net(torch.rand(2, 3, 16, 20))
    sum(f.square().mean() for f in out).backward()
    for name, param in net.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
    # Zero-initialised offset convolutions still get a gradient (the sampling is differentiable).
    assert net.out3[1].conv_offset_mask.weight.grad.abs().sum() > 0


def test_exceptions():
    net = FeatureNet()
    with pytest.raises(ValueError, match="images"):
        net(torch.rand(1, 4, 16, 16))
    with pytest.raises(ValueError, match="multiples of 4"):
        net(torch.rand(1, 3, 18, 16))


def test_images_are_read_in_float32_under_autocast():
    # k / 255 does not fit bfloat16: the first block reads the images in float32, the rest takes bfloat16
    torch.manual_seed(0)
    net = FeatureNet().eval()
    images = torch.randint(0, 256, (1, 3, 32, 48)).float() / 255
    first = []
    net.conv0.register_forward_hook(lambda module, args, out: first.append((args[0], out)))
    with torch.no_grad():
        net(images)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = net(images)
    (image32, block32), (image16, block16) = first
    assert image16.dtype == block16.dtype == torch.float32
    assert torch.equal(image16, image32) and torch.equal(block16, block32)
    assert out.stage3.dtype == torch.bfloat16  # the features after it are the caller's precision
