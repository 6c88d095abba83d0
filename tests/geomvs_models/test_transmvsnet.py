"""TransMVSNet against the official implementation's outputs (random weights, official layout)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from geomvs import MultiViewCameras
from geomvs_models import TransMVSNet, load_checkpoint, transmvsnet_paper

DATA = Path(__file__).resolve().parents[1] / "data" / "transmvsnet_reference"
STAGE_DEPTHS = {1: 48, 2: 32, 3: 8}


@pytest.fixture(scope="module")
def reference():
    inputs = np.load(DATA / "model_inputs.npz")
    imgs = torch.from_numpy(inputs["imgs_uint8"].astype(np.float32) / 255)
    proj = {f"stage{s}": torch.from_numpy(inputs[f"proj_stage{s}"]) for s in (1, 2, 3)}
    depth_values = torch.from_numpy(inputs["depth_values"])
    outputs = dict(np.load(DATA / "model_outputs.npz"))
    return imgs, proj, depth_values, outputs


@pytest.fixture(scope="module")
def official_run(reference):
    imgs, proj, depth_values, _ = reference
    model = TransMVSNet()
    model.load_state_dict(load_checkpoint(DATA / "checkpoint.ckpt"), strict=True)
    model.eval()
    with torch.no_grad():
        return model(imgs, proj, depth_values)


def test_state_dict_matches_official_keys_and_shapes():
    expected = json.loads((DATA / "state_dict_keys.json").read_text())
    state = TransMVSNet().state_dict()
    assert list(state) == [entry["key"] for entry in expected]
    for entry in expected:
        assert list(state[entry["key"]].shape) == entry["shape"], entry["key"]
    params = sum(p.numel() for p in TransMVSNet().parameters())
    assert params == 1_148_924


# The largest differences measured on 1 and 2 threads with torch 2.13.0 and 2.14.1 (CPU, oneDNN's 3D
# convolutions, which the official code does not run) are 4.6e-5, 6.2e-5 and 9.0e-5 in probability: float32
# noise, as the official model's own float32 outputs are 4.4e-5, 5.9e-5 and 1.7e-4 from its float64 ones
# (the reference's meta.json). The bounds: twice that noise at stage 1 (another CPU's kernels sum in another
# order), less than a factor 2 above the measured differences at stages 2 and 3.
PROB_BOUNDS = {1: 9e-5, 2: 1e-4, 3: 2e-4}


@pytest.mark.parametrize("stage", [1, 2, 3])
def test_stage_outputs_match_official(official_run, reference, stage):
    outputs = reference[3]
    got = official_run[f"stage{stage}"]
    hyp_ref = torch.from_numpy(outputs[f"stage{stage}_depth_values"])
    assert got["depth_values"].shape == hyp_ref.shape == (1, STAGE_DEPTHS[stage], *hyp_ref.shape[-2:])
    # every per-pixel hypothesis agrees (no winner-take-all flip upstream), so every probability compares
    torch.testing.assert_close(got["depth_values"], hyp_ref, rtol=0, atol=1e-3)
    prob_ref = torch.from_numpy(outputs[f"stage{stage}_prob_volume"])
    assert (got["prob_volume"] - prob_ref).abs().max() <= PROB_BOUNDS[stage]
    assert torch.equal(got["depth"], torch.from_numpy(outputs[f"stage{stage}_depth"]))
    conf_ref = torch.from_numpy(outputs[f"stage{stage}_photometric_confidence"])
    assert (got["photometric_confidence"] - conf_ref).abs().max() <= PROB_BOUNDS[stage]


def test_cost_volumes_match_official_similarity(reference):
    """Each stage's view-aggregated correlation (CostRegNet's input) against the official one."""
    imgs, proj, depth_values, outputs = reference
    model = TransMVSNet()
    model.load_state_dict(load_checkpoint(DATA / "checkpoint.ckpt"), strict=True)
    model.eval()
    volumes = []
    hooks = [net.register_forward_hook(lambda module, args, out: volumes.append(args[0][:, 0]))
             for net in model.cost_regularization]
    with torch.no_grad():
        out = model(imgs, proj, depth_values)
    for hook in hooks:
        hook.remove()
    for stage, volume in enumerate(volumes, start=1):
        expected = torch.from_numpy(outputs[f"stage{stage}_similarity"])
        assert volume.shape == expected.shape
        # measured: at most 4.2e-5 of the stage's largest similarity (1 and 2 threads, torch 2.13 / 2.14)
        assert (volume - expected).abs().max() <= 1e-4 * expected.abs().max(), f"stage {stage}"
    # the learned view weights, sigmoids in (0, 1): measured at most 7.3e-5 apart
    weights_ref = torch.from_numpy(outputs["view_weights_stage1"])
    assert (out["stage1"]["view_weights"] - weights_ref).abs().max() <= 2e-4


def test_top_level_is_finest_stage(official_run):
    for key in ("depth", "photometric_confidence", "prob_volume", "depth_values"):
        assert official_run[key] is official_run["stage3"][key]


def test_estimate_equals_official_call(reference, official_run):
    imgs, proj, depth_values, _ = reference
    model = TransMVSNet()
    model.load_state_dict(load_checkpoint(DATA / "checkpoint.ckpt"), strict=True)
    model.eval()
    cameras = MultiViewCameras.from_proj_matrices(proj["stage3"], 128, 160)
    with torch.no_grad():
        out = model.estimate(imgs, cameras, depth_values[:, 0], depth_values[:, -1])
    assert torch.equal(out.depth, official_run["depth"])
    assert torch.allclose(out.stages[0].prob_volume, official_run["stage1"]["prob_volume"], atol=1e-6)


def test_depth_chunking_gives_the_same_result(reference, official_run):
    imgs, proj, depth_values, _ = reference
    model = TransMVSNet(TransMVSNet().config.__class__(depth_chunk=5))
    model.load_state_dict(load_checkpoint(DATA / "checkpoint.ckpt"), strict=True)
    model.eval()
    with torch.no_grad():
        out = model(imgs, proj, depth_values)
    for stage in (1, 2, 3):
        a, b = out[f"stage{stage}"]["prob_volume"], official_run[f"stage{stage}"]["prob_volume"]
        assert torch.allclose(a, b, atol=1e-5)


def test_all_stages_send_gradients_into_the_fmt(reference):
    imgs, proj, depth_values, _ = reference
    # Gradient flow needs no realistic geometry: two views, a 64x64 crop.
    imgs = imgs[:, :2, :, :64, :64]
    proj = {k: v[:, :2] for k, v in proj.items()}
    torch.manual_seed(0)
    model = TransMVSNet()
    model.train()
    for stage in (1, 2, 3):
        model.zero_grad()
        out = model(imgs, proj, depth_values)
        out[f"stage{stage}"]["prob_volume"].square().sum().backward()
        grads = [p.grad for n, p in model.FMT_with_pathway.FMT.named_parameters() if n.startswith("layers.")]
        assert all(g is not None and g.abs().sum() > 0 for g in grads), f"stage {stage}"


def test_paper_variant_runs_with_max_weighting(reference):
    imgs, proj, depth_values, _ = reference
    model = transmvsnet_paper().eval()
    assert not any(k.startswith("DepthNet.pixel_wise_net") for k in model.state_dict())
    with torch.no_grad():
        out = model(imgs[:, :2], {k: v[:, :2] for k, v in proj.items()}, depth_values)
    assert out["depth"].shape == (1, 128, 160)
    assert torch.isfinite(out["prob_volume"]).all()


def test_bad_inputs_raise():
    model = TransMVSNet().eval()
    imgs = torch.rand(1, 3, 3, 100, 160)
    proj = {f"stage{s}": torch.eye(4).repeat(1, 3, 2, 1, 1) for s in (1, 2, 3)}
    with pytest.raises(ValueError, match="multiples of 32"):
        model(imgs, proj, torch.linspace(400, 900, 192)[None])
    with pytest.raises(ValueError, match="stage3"):
        model(torch.rand(1, 3, 3, 128, 160), {"stage1": proj["stage1"]}, torch.linspace(400, 900, 192)[None])
    with pytest.raises(ValueError, match="imgs"):
        model(torch.rand(3, 3, 128, 160), proj, torch.linspace(400, 900, 192)[None])
