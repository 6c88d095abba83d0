"""``geomvs train`` under ``torchrun`` with 2 gloo processes on CPU.

DDP averages the two processes' gradients, so after one step the optimiser's first moment (``exp_avg``,
0.1 times the gradient) must equal that of one process averaging the gradients of the same two samples
(each through BatchNorm on its own, as DDP does). (The weights themselves are no test: Adam's first step
moves every weight by +-lr, so a gradient within float noise of zero may flip its weight by 2 lr.)
A run stopped after one step and resumed must end with the weights of the uninterrupted run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
from torch.utils.data import default_collate

from geomvs.data import DTUTrainDataset, write_synthetic_dtu
from geomvs_models import TransMVSNet
from geomvs_models.losses import transmvsnet_loss
from geomvs_models.training import _EpochSampler, _stage_outputs

CROP = (64, 64)
SEED = 3
STAGES = ("stage1", "stage2", "stage3")


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return write_synthetic_dtu(tmp_path_factory.mktemp("dtu"), scans=(1,), num_views=4, train_size=CROP,
                               raw_size=(128, 160), num_points=5000, num_lights=1, test_light=0)


def _torchrun(synthetic, out, *extra):
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "geomvs_models.cli", "train", "--data", str(synthetic.training_root), "--list",
               str(synthetic.train_list), "--out", str(out), "--nviews", "3", "--crop", *map(str, CROP),
               "--batch-size", "1", "--lights", "0", "--seed", str(SEED), "--device", "cpu", "--quiet", *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def _reference_first_moment(synthetic) -> list[torch.Tensor]:
    """One process, same seed and samples, averaging the two ranks' gradients by hand: Adam's exp_avg."""
    dataset = DTUTrainDataset(synthetic.training_root, synthetic.train_list, nviews=3, crop_size=CROP, lights=(0,))
    torch.manual_seed(SEED)
    model = TransMVSNet()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4)
    length = len(dataset) // 2
    first = [next(iter(_EpochSampler(len(dataset), SEED, 0, rank=rank, world=2, length=length))) for rank in (0, 1)]
    model.train()
    for index in first:
        batch = default_collate([dataset[index]])
        outputs = model(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
        loss = transmvsnet_loss(_stage_outputs(outputs), [batch["depth"][k] for k in STAGES],
                                [batch["mask"][k] for k in STAGES])
        (loss / 2).backward()
    optimizer.step()
    return [optimizer.state[p]["exp_avg"] for p in model.parameters()]


def test_two_gloo_processes_average_gradients_and_resume_exactly(synthetic, tmp_path):
    _torchrun(synthetic, tmp_path / "resumed", "--max-steps", "1")
    first = torch.load(tmp_path / "resumed" / "last.ckpt", weights_only=True)
    assert first["step"] == 1
    assert not any(key.startswith("module.") for key in first["model"])
    TransMVSNet().load_state_dict(first["model"], strict=True)
    reference = _reference_first_moment(synthetic)
    moments = first["optimizer"]["state"]
    assert len(moments) == len(reference)
    # Float noise of the two reduction orders, against the largest gradient; and 1 % of each tensor's own
    # scale (the gradient of one sample alone, unaveraged, is off by tens of percent).
    overall = max(float(expected.abs().max()) for expected in reference)
    for index, expected in enumerate(reference):
        tolerance = max(1e-2 * float(expected.abs().max()), 1e-4 * overall)
        error = float((moments[index]["exp_avg"] - expected).abs().max())
        assert error <= tolerance, f"parameter {index} {tuple(expected.shape)}: exp_avg off by {error:.3g}"

    _torchrun(synthetic, tmp_path / "resumed", "--max-steps", "2", "--resume")
    _torchrun(synthetic, tmp_path / "straight", "--max-steps", "2")
    straight = torch.load(tmp_path / "straight" / "last.ckpt", weights_only=True)
    resumed = torch.load(tmp_path / "resumed" / "last.ckpt", weights_only=True)
    assert straight["step"] == resumed["step"] == 2
    for name, value in straight["model"].items():
        torch.testing.assert_close(resumed["model"][name], value, rtol=0, atol=1e-6, msg=name)
    logs = [[json.loads(line) for line in (tmp_path / run / "log.jsonl").read_text().splitlines()]
            for run in ("straight", "resumed")]
    assert [entry["step"] for entry in logs[0]] == [1, 2]  # rank 0 alone writes
    assert [entry["loss"] for entry in logs[1]] == pytest.approx([entry["loss"] for entry in logs[0]], abs=1e-6)
