"""The training step, alone and under ``torchrun`` with 2 gloo processes on CPU.

DDP averages the two processes' gradients, so after one step the optimiser's first moment (``exp_avg``,
0.1 times the gradient) must equal that of one process averaging the gradients of the same two samples
(each through BatchNorm on its own, as DDP does). (The weights themselves are no test: Adam's first step
moves every weight by +-lr, so a gradient within float noise of zero may flip its weight by 2 lr.)
A run stopped after one step and resumed must end with the weights of the uninterrupted run.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.utils.data import default_collate

from geomvs.data import DTUTrainDataset, write_synthetic_dtu
from geomvs_models import StageOutput, TransMVSNet, TransMVSNetOutput
from geomvs_models.losses import transmvsnet_loss
from geomvs_models.training import EpochSampler, TrainConfig, from_official_dict, read_log, train, training_step

CROP = (64, 64)
SEED = 3
STAGES = ("stage1", "stage2", "stage3")


def _one_sample_setup(synthetic):
    """A fresh model (seed 0), its Adam and the first training sample as a batch."""
    dataset = DTUTrainDataset(synthetic.training_root, synthetic.train_list, nviews=3, crop_size=CROP)
    torch.manual_seed(0)
    model = TransMVSNet()
    return model, torch.optim.Adam(model.parameters(), lr=1e-3), default_collate([dataset[0]])


def test_training_step_decreases_loss_on_one_sample(synthetic):
    model, optimizer, batch = _one_sample_setup(synthetic)
    losses = [training_step(model, optimizer, batch) for _ in range(8)]
    assert all(math.isfinite(loss) for loss in losses)
    assert losses[-1] < 0.8 * losses[0]


def test_bf16_step_on_cpu(synthetic):
    model, optimizer, batch = _one_sample_setup(synthetic)
    loss = training_step(model, optimizer, batch, autocast_dtype=torch.bfloat16)
    assert math.isfinite(loss)
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        train(TrainConfig(synthetic.training_root, synthetic.train_list, "unused", device="cpu", precision="fp16",
                          crop_size=CROP))


class _Diverged(torch.nn.Module):
    """The official call of a model whose probabilities have become NaN."""

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.ones(()))

    def forward(self, imgs, proj_matrices, depth_values):
        batch, _, _, height, width = imgs.shape
        stages = []
        for scale in (4, 2, 1):
            size = (batch, 8, height // scale, width // scale)
            prob = self.weight * torch.full(size, float("nan"))
            hypotheses = depth_values[:, :8, None, None].expand(size)
            stages.append(StageOutput(prob[:, 0], prob[:, 0], prob, hypotheses, prob, prob[:, :2]))
        return TransMVSNetOutput(tuple(stages)).as_official_dict()


def test_non_finite_loss_raises_before_the_update(synthetic):
    _, _, batch = _one_sample_setup(synthetic)
    model = _Diverged()
    optimizer = torch.optim.SGD(model.parameters(), lr=1.0)
    with pytest.raises(ValueError, match="non-finite loss nan on this or another process"):
        training_step(model, optimizer, batch)
    assert model.weight.item() == 1.0 and model.weight.grad is None


def test_from_official_dict_inverts_as_official_dict():
    torch.manual_seed(0)
    output = TransMVSNetOutput(tuple(StageOutput(*(torch.rand(2, 4, 3, 5) for _ in range(6))) for _ in STAGES))
    typed = from_official_dict(output.as_official_dict())
    assert len(typed.stages) == len(STAGES)
    for stage, expected in zip(typed.stages, output.stages, strict=True):
        assert all(a is b for a, b in zip(stage, expected, strict=True))  # the same tensors, field by field


@pytest.fixture(scope="module")
def two_rank_data(tmp_path_factory):
    return write_synthetic_dtu(tmp_path_factory.mktemp("dtu"), scans=(1,), num_views=4, train_size=CROP,
                               raw_size=(128, 160), num_points=5000, num_lights=1, test_light=0)


def _train(torchrun, data, out, *extra):
    return torchrun("-m", "geomvs", "train", "--data", str(data.training_root), "--list", str(data.train_list),
                    "--out", str(out), "--nviews", "3", "--crop", *map(str, CROP), "--batch-size", "1", "--lights",
                    "0", "--seed", str(SEED), "--device", "cpu", "--quiet", *extra)


def _reference_first_moment(data) -> list[torch.Tensor]:
    """One process, same seed and samples, averaging the two ranks' gradients by hand: Adam's exp_avg."""
    dataset = DTUTrainDataset(data.training_root, data.train_list, nviews=3, crop_size=CROP, lights=(0,))
    torch.manual_seed(SEED)
    model = TransMVSNet()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4)
    length = len(dataset) // 2
    first = [next(iter(EpochSampler(len(dataset), SEED, 0, rank=rank, world=2, length=length))) for rank in (0, 1)]
    model.train()
    for index in first:
        batch = default_collate([dataset[index]])
        outputs = from_official_dict(model(batch["imgs"], batch["proj_matrices"], batch["depth_values"]))
        loss = transmvsnet_loss(outputs, [batch["depth"][k] for k in STAGES], [batch["mask"][k] for k in STAGES])
        (loss / 2).backward()
    optimizer.step()
    return [optimizer.state[p]["exp_avg"] for p in model.parameters()]


def test_two_gloo_processes_average_gradients_and_resume_exactly(two_rank_data, tmp_path, torchrun):
    _train(torchrun, two_rank_data, tmp_path / "resumed", "--max-steps", "1")
    first = torch.load(tmp_path / "resumed" / "last.ckpt", weights_only=True)
    assert first["step"] == 1
    assert not any(key.startswith("module.") for key in first["model"])
    TransMVSNet().load_state_dict(first["model"], strict=True)
    reference = _reference_first_moment(two_rank_data)
    moments = first["optimizer"]["state"]
    assert len(moments) == len(reference)
    # Float noise of the two reduction orders, against the largest gradient; and 1 % of each tensor's own
    # scale (the gradient of one sample alone, unaveraged, is off by tens of percent).
    overall = max(float(expected.abs().max()) for expected in reference)
    for index, expected in enumerate(reference):
        tolerance = max(1e-2 * float(expected.abs().max()), 1e-4 * overall)
        error = float((moments[index]["exp_avg"] - expected).abs().max())
        assert error <= tolerance, f"parameter {index} {tuple(expected.shape)}: exp_avg off by {error:.3g}"

    _train(torchrun, two_rank_data, tmp_path / "resumed", "--max-steps", "2", "--resume")
    _train(torchrun, two_rank_data, tmp_path / "straight", "--max-steps", "2")
    straight = torch.load(tmp_path / "straight" / "last.ckpt", weights_only=True)
    resumed = torch.load(tmp_path / "resumed" / "last.ckpt", weights_only=True)
    assert straight["step"] == resumed["step"] == 2
    for name, value in straight["model"].items():
        torch.testing.assert_close(resumed["model"][name], value, rtol=0, atol=1e-6, msg=name)
    logs = [read_log(tmp_path / run / "log.jsonl") for run in ("straight", "resumed")]
    assert [entry["step"] for entry in logs[0]] == [1, 2]  # rank 0 alone writes
    assert [entry["loss"] for entry in logs[1]] == pytest.approx([entry["loss"] for entry in logs[0]], abs=1e-6)
