"""CostRegNet: its convolutions, cut into slabs at stage-3 sizes, give the logits of plain convolutions."""

import torch
import torch.nn.functional as F

from geomvs_models.cost_regularization import CostRegNet


def test_cost_regnet_at_stage_three_size_is_cut_and_unchanged(
    monkeypatch, conv_calls, onednn_calls, onednn_transposed_calls, onednn_whole, onednn_whole_transposed
):
    """At 256x320 (the 8 -> 1 probability conv would unfold 566 MB) convolutions run in slabs: the same logits.

    The same as whole convolutions on the same kernels (oneDNN for float32 on CPU, see slab_conv).
    """
    torch.manual_seed(0)
    net = CostRegNet(1, 8).eval()
    volume = torch.randn(1, 1, 8, 256, 320)
    calls = conv_calls("conv3d")
    transposed = conv_calls("conv_transpose3d")
    with torch.no_grad():
        logits = net(volume)
    assert logits.shape == (1, 1, 8, 256, 320)
    # 8 convolutions and 3 transposed ones, some in slabs
    assert len(calls) + len(onednn_calls) > 8 and len(transposed) + len(onednn_transposed_calls) > 3
    monkeypatch.undo()
    onednn = torch.backends.mkldnn.is_available()
    conv = onednn_whole if onednn else F.conv3d
    deconv = onednn_whole_transposed if onednn else lambda x, w, *args: F.conv_transpose3d(x, w, None, *args)

    def plain(block, x):
        return block.bn(conv(x, block.conv.weight, None, block.conv.stride[0], block.conv.padding[0])).relu_()

    def plain_transposed(block, x):
        c = block.conv
        return block.bn(deconv(x, c.weight, c.stride[0], c.padding[0], c.output_padding[0])).relu_()

    with torch.no_grad():
        x = volume
        conv0 = plain(net.conv0, x)
        conv2 = plain(net.conv2, plain(net.conv1, conv0))
        conv4 = plain(net.conv4, plain(net.conv3, conv2))
        x = plain(net.conv6, plain(net.conv5, conv4))
        x = conv2 + plain_transposed(net.conv9, conv4 + plain_transposed(net.conv7, x))
        x = conv0 + plain_transposed(net.conv11, x)
        expected = conv(x, net.prob.weight, None, 1, 1)
    assert torch.equal(logits, expected)


def _random_statistics(net):
    gen = torch.Generator().manual_seed(5)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm3d):
            module.running_mean.copy_(torch.randn(module.num_features, generator=gen) * 0.1)
            module.running_var.copy_(torch.rand(module.num_features, generator=gen) + 0.5)
            module.weight.data.copy_(torch.randn(module.num_features, generator=gen))
            module.bias.data.copy_(torch.randn(module.num_features, generator=gen) * 0.1)


def test_inference_in_place_equals_the_graph_recording_forward():
    """Without a graph the skips are added and the BatchNorms applied in place: the same logits, bit for bit."""
    torch.manual_seed(0)
    net = CostRegNet(1, 8).eval()
    _random_statistics(net)
    volume = torch.randn(2, 1, 16, 24, 32)
    with torch.no_grad():
        in_place = net(volume)
    with torch.inference_mode():
        assert torch.equal(net(volume), in_place)
    recorded = net(volume)  # parameters require grad: out of place
    assert recorded.requires_grad
    assert torch.equal(recorded.detach(), in_place)


def test_training_backward_through_the_skips():
    """Train mode and eval mode with grad keep the out-of-place graph: backward runs, every parameter gets a grad."""
    torch.manual_seed(0)
    net = CostRegNet(1, 4)
    volume = torch.randn(1, 1, 8, 16, 16, requires_grad=True)
    for mode in (net.train, net.eval):
        mode()
        net.zero_grad()
        net(volume).square().sum().backward()
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())
        assert volume.grad is not None

