"""TransMVSNet under autocast against its float32 self: the forward at 512x640 and a training step.

Pixel coordinates below 256 are exact in bfloat16, so only sizes like these show whether the geometry
stays in float32 (see geomvs.precision). bfloat16 on a CPU without native support is slow (minutes at
512x640), so the forward runs once per module and is shared by the checks.
"""

from __future__ import annotations

import copy

import pytest
import torch
from torch.utils.data import default_collate

from geomvs import MultiViewCameras
from geomvs.data import DTUTrainDataset, write_synthetic_dtu
from geomvs.synthetic import random_scene, render, ring_cameras
from geomvs_models.inference import load_transmvsnet
from geomvs_models.training import training_step

HEIGHT, WIDTH = 512, 640


@pytest.fixture(scope="module")
def scene():
    rig = ring_cameras(3, height=HEIGHT, width=WIDTH, seed=0)
    rendering = render(random_scene(0), *rig, return_normals=False, dtype=torch.float64)
    covered = rendering.depths[rendering.mask]
    cameras = MultiViewCameras(rig.intrinsics[None].float(), rig.extrinsics[None].float(), HEIGHT, WIDTH)
    depth_range = torch.tensor([float(covered.min()) * 0.95]), torch.tensor([float(covered.max()) * 1.05])
    return rendering.images[None].float(), cameras, depth_range


def _forward(model, scene, autocast=None):
    images, cameras, (depth_min, depth_max) = scene
    device, dtype = autocast or ("cpu", torch.bfloat16)
    model = model.to(device)
    with torch.inference_mode(), torch.autocast(device, dtype=dtype, enabled=autocast is not None):
        return model.estimate(images.to(device), cameras.to(device), depth_min.to(device), depth_max.to(device))


@pytest.fixture(scope="module")
def shipped():
    return load_transmvsnet()


@pytest.fixture(scope="module")
def float32_run(shipped, scene):
    return _forward(shipped, scene)


@pytest.fixture(scope="module", params=[
    pytest.param(("cpu", torch.bfloat16), id="cpu-bf16"),
    pytest.param(("cuda", torch.float16), id="cuda-fp16",
                 marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")),
    pytest.param(("cuda", torch.bfloat16), id="cuda-bf16",
                 marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")),
])
def mixed_run(request, shipped, scene):
    return request.param, _forward(copy.deepcopy(shipped), scene, request.param)


def test_forward_at_512x640_gives_the_float32_depth(scene, float32_run, mixed_run):
    _, _, (depth_min, depth_max) = scene
    interval = float(depth_max - depth_min) / 192  # the base interval
    (device, _), mixed = mixed_run
    for _full, reduced in zip(float32_run.stages, mixed.stages):
        # geometry, hypotheses, costs, regularisation and probabilities are float32 under autocast too
        assert reduced.hypotheses.dtype == reduced.prob_volume.dtype == reduced.depth.dtype == torch.float32
    full, reduced = float32_run.stages[-1], mixed.stages[-1]
    error = (reduced.depth.cpu() - full.depth).abs()
    within = (error <= interval).float().mean().item()
    # where the float32 volume has a clear winner, the reduced forward keeps it closer still
    top = full.prob_volume.topk(2, dim=1).values
    clear = (top[:, 0] - top[:, 1]) > 0.5
    within_clear = (error[clear] <= interval).float().mean().item()
    summary = (
        f"within one interval: {within:.2%} of all pixels, {within_clear:.2%} of the {clear.float().mean():.0%} clear"
    )
    assert within >= 0.95, summary
    assert clear.float().mean() > 0.2 and within_clear >= 0.96, summary


@pytest.fixture(scope="module")
def training_sample(tmp_path_factory):
    root = tmp_path_factory.mktemp("dtu")
    synthetic = write_synthetic_dtu(root, scans=(1,), num_views=5, train_size=(64, 64), raw_size=(128, 160),
                                    num_points=5000)
    dataset = DTUTrainDataset(synthetic.training_root, synthetic.train_list, nviews=3, crop_size=(64, 64))
    return default_collate([dataset[0]])


def test_bf16_training_step_moves_the_weights_like_float32(shipped, training_sample):
    """One SGD step (the update is the gradient) from the shipped weights, in train mode."""

    def step(dtype):
        model = copy.deepcopy(shipped).train()
        before = torch.cat([p.detach().flatten().clone() for p in model.parameters()])
        loss = training_step(model, torch.optim.SGD(model.parameters(), lr=1e-3), training_sample,
                             autocast_dtype=dtype)
        return loss, torch.cat([p.detach().flatten() for p in model.parameters()]) - before

    loss32, update32 = step(None)
    loss16, update16 = step(torch.bfloat16)
    cosine = torch.nn.functional.cosine_similarity(update16, update32, dim=0).item()
    apart = ((update16 - update32).norm() / update32.norm()).item()
    summary = f"losses {loss32:.5f} / {loss16:.5f}, updates at cosine {cosine:.4f}, {apart:.1%} apart"
    assert loss16 == pytest.approx(loss32, rel=5e-3), summary
    assert cosine >= 0.97 and apart <= 0.3, summary
