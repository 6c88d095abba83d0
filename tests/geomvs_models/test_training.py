"""Training loop: loss, log, checkpoints that load strict, and a resumed run equal to an uninterrupted one."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from geomvs.data import DTUTrainDataset, write_synthetic_dtu
from geomvs_models import TransMVSNet
from geomvs_models.training import (
    TrainConfig,
    learning_rate,
    loss_curve_image,
    save_checkpoint_atomic,
    train,
    training_step,
)

CROP = (64, 64)  # the model needs multiples of 32


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return write_synthetic_dtu(tmp_path_factory.mktemp("dtu"), scans=(1,), num_views=5, train_size=CROP,
                               raw_size=(128, 160), num_points=5000)


def _config(synthetic, out, **options) -> TrainConfig:
    defaults = dict(epochs=1, batch_size=1, nviews=3, crop_size=CROP, seed=3, device="cpu", progress=False)
    return TrainConfig(synthetic.training_root, synthetic.train_list, out, **{**defaults, **options})


def _log(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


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


def test_train_log_checkpoints_and_curve(synthetic, tmp_path):
    result = train(_config(synthetic, tmp_path, max_steps=3, save_every_steps=2))
    assert result.steps == 3
    entries = _log(result.log)
    assert [entry["step"] for entry in entries] == [1, 2, 3]
    assert all(math.isfinite(entry["loss"]) for entry in entries)
    # the official warm-up: from a third of the rate, linearly over 500 steps
    np.testing.assert_allclose([entry["lr"] for entry in entries], [1e-3 * (1 / 3 + 2 / 3 * k / 500) for k in range(3)],
                               rtol=1e-12)
    state = torch.load(result.checkpoint, weights_only=True)  # plain types: loadable without pickled code
    assert set(state) == {"model", "optimizer", "epoch", "step", "rng", "model_config"}
    assert state["step"] == 3 and set(state["rng"]) == {"torch", "numpy", "python"}
    TransMVSNet().load_state_dict(state["model"], strict=True)
    assert result.curve.is_file() and result.curve.stat().st_size > 0
    assert not [name for name in os.listdir(tmp_path) if name.endswith(".tmp")]
    umask = os.umask(0)
    os.umask(umask)
    assert result.checkpoint.stat().st_mode & 0o777 == 0o666 & ~umask  # as open() would make it


def test_epoch_checkpoint_and_schedule(synthetic, tmp_path):
    # 5 samples (5 views x 1 light) in batches of 2: two steps per epoch; lr halves after epoch 1
    result = train(_config(synthetic, tmp_path, epochs=2, batch_size=2, lights=(0,), milestones=(1,), warmup_steps=0))
    assert result.steps == 4
    assert (tmp_path / "checkpoint_000000.ckpt").is_file() and (tmp_path / "checkpoint_000001.ckpt").is_file()
    assert [entry["lr"] for entry in _log(result.log)] == [1e-3, 1e-3, 5e-4, 5e-4]
    assert [entry["epoch"] for entry in _log(result.log)] == [0, 0, 1, 1]
    state = torch.load(tmp_path / "checkpoint_000000.ckpt", weights_only=True)
    assert state["epoch"] == 0 and state["step"] == 2


def test_learning_rate_is_the_official_warmup_multistep_schedule(synthetic, tmp_path):
    # Reference: PyTorch's own LinearLR warm-up chained with MultiStepLR, both stepped every iteration.
    config = _config(synthetic, tmp_path, lr=1e-3, milestones=(2, 4), milestone_steps=(1000,), lr_gamma=0.5)
    steps_per_epoch = 300
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=config.lr)
    warmup = torch.optim.lr_scheduler.LinearLR(optimizer, start_factor=1 / 3, end_factor=1.0, total_iters=500)
    decay = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=[600, 1000, 1200], gamma=0.5)
    scheduler = torch.optim.lr_scheduler.ChainedScheduler([warmup, decay])
    expected = []
    for _ in range(1500):
        expected.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    actual = [learning_rate(config, step, steps_per_epoch) for step in range(1500)]
    np.testing.assert_allclose(actual, expected, rtol=1e-12)
    assert actual[0] == pytest.approx(1e-3 / 3) and actual[500] == 1e-3 and actual[1499] == 1e-3 / 8
    with pytest.raises(ValueError, match="milestone_steps"):
        _config(synthetic, tmp_path, milestone_steps=(5, 3))
    with pytest.raises(ValueError, match="warmup"):
        _config(synthetic, tmp_path, warmup_factor=0.0)


def test_resume_with_new_step_milestones_follows_the_new_schedule(synthetic, tmp_path):
    # A run continued with a lower rate from step 2 equals one planned that way from the start.
    planned = train(_config(synthetic, tmp_path / "planned", max_steps=3, warmup_steps=0, milestone_steps=(2,)))
    train(_config(synthetic, tmp_path / "extended", max_steps=2, warmup_steps=0))
    extended = train(_config(synthetic, tmp_path / "extended", max_steps=3, warmup_steps=0, milestone_steps=(2,)),
                     resume=True)
    assert [entry["lr"] for entry in _log(extended.log)] == [1e-3, 1e-3, 5e-4]
    a = torch.load(planned.checkpoint, weights_only=True)["model"]
    b = torch.load(extended.checkpoint, weights_only=True)["model"]
    for key, value in a.items():
        torch.testing.assert_close(b[key], value, rtol=0, atol=1e-6, msg=key)


def test_resume_equals_uninterrupted(synthetic, tmp_path):
    straight = train(_config(synthetic, tmp_path / "straight", max_steps=4))
    train(_config(synthetic, tmp_path / "resumed", max_steps=2))
    with open(tmp_path / "resumed" / "log.jsonl", "a") as log:  # a step logged but never saved: the crash
        log.write(json.dumps({"step": 3, "epoch": 0, "loss": -1.0, "lr": 1.0}) + "\n")
    resumed = train(_config(synthetic, tmp_path / "resumed", max_steps=4), resume=True)
    assert resumed.steps == 4
    a = torch.load(straight.checkpoint, weights_only=False)
    b = torch.load(resumed.checkpoint, weights_only=False)
    for key, value in a["model"].items():
        torch.testing.assert_close(b["model"][key], value, rtol=0, atol=1e-6, msg=key)
    losses_a = [entry["loss"] for entry in _log(straight.log)]
    losses_b = [entry["loss"] for entry in _log(resumed.log)]
    assert len(losses_b) == 4
    np.testing.assert_allclose(losses_b, losses_a, rtol=0, atol=1e-6)


def test_model_options_travel_with_the_checkpoint(synthetic, tmp_path):
    from geomvs_models.inference import load_transmvsnet

    result = train(_config(synthetic, tmp_path, max_steps=1, model={"num_depths": [16, 8, 8], "cost_channels": [8, 8, 4]}))
    model = load_transmvsnet(result.checkpoint)  # strict load into the saved configuration
    assert model.config.num_depths == (16, 8, 8) and model.config.cost_channels == (8, 8, 4)
    with pytest.raises(ValueError, match="unknown TransMVSNet options"):
        _config(synthetic, tmp_path, model={"depths": [8, 8, 8]})


def test_validation_scores_the_finest_stage(synthetic, tmp_path):
    from geomvs_models.training import validate

    # 5 samples (5 views x 1 light), 2 per epoch-step: 2 epochs of 2 steps, validation after each epoch
    result = train(_config(synthetic, tmp_path, epochs=2, batch_size=2, lights=(0,), val_scans=synthetic.train_list,
                           val_light=0, val_max_samples=2))
    entries = _log(tmp_path / "val.jsonl")
    assert [(entry["epoch"], entry["step"]) for entry in entries] == [(0, 2), (1, 4)]
    assert all(entry["samples"] == 2 and entry["num_valid"] > 0 and entry["mae"] > 0 for entry in entries)
    # validate() pools pixels: a model that returns the ground truth scores 0
    dataset = DTUTrainDataset(synthetic.training_root, synthetic.train_list, nviews=3, crop_size=CROP, lights=(0,))

    class Oracle(torch.nn.Module):
        def forward(self, imgs, proj_matrices, depth_values):
            return {"depth": self.truth}

    oracle = Oracle()
    oracle.truth = default_collate([dataset[0]])["depth"]["stage3"]
    scores = validate(oracle, torch.utils.data.Subset(dataset, [0]))
    assert scores["mae"] == 0 and scores["within_threshold"][2.0] == 100.0
    assert result.steps == 4


def test_bf16_step_on_cpu(synthetic):
    model, optimizer, batch = _one_sample_setup(synthetic)
    loss = training_step(model, optimizer, batch, autocast_dtype=torch.bfloat16)
    assert math.isfinite(loss)
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        train(TrainConfig(synthetic.training_root, synthetic.train_list, "unused", device="cpu", precision="fp16",
                          crop_size=CROP))


def test_resume_without_checkpoint(synthetic, tmp_path):
    with pytest.raises(FileNotFoundError, match="last.ckpt"):
        train(_config(synthetic, tmp_path), resume=True)


def test_config_validation(synthetic, tmp_path):
    with pytest.raises(ValueError, match="batch_size"):
        _config(synthetic, tmp_path, batch_size=0)
    with pytest.raises(ValueError, match="stage_weights"):
        _config(synthetic, tmp_path, stage_weights=(1.0, 1.0))
    with pytest.raises(ValueError, match="fewer than one batch"):
        train(_config(synthetic, tmp_path, batch_size=64))


def test_save_checkpoint_atomic_round_trip(tmp_path):
    path = save_checkpoint_atomic(tmp_path / "sub" / "x.ckpt", {"a": torch.arange(3)})
    assert torch.equal(torch.load(path)["a"], torch.arange(3))
    assert os.listdir(path.parent) == ["x.ckpt"]


def test_loss_curve_image():
    image = loss_curve_image([3.0, 2.0, 1.0], height=50, width=100, margin=5)
    assert image.shape == (50, 100, 3) and image.dtype == np.uint8
    curve = np.all(image == (30, 60, 200), axis=-1)
    # the first point (highest loss) is top left, the last bottom right
    assert curve[5, 5] and curve[50 - 5 - 1, 100 - 5 - 1]
    assert loss_curve_image([]).shape == (240, 480, 3)


def test_cli_train_and_resume(synthetic, tmp_path, capsys):
    from geomvs_models.cli import main

    config = tmp_path / "config.json"
    config.write_text(json.dumps({"lights": [0], "seed": 3, "device": "cpu", "max_steps": 1}))
    argv = ["train", "--config", str(config), "--data", str(synthetic.training_root), "--list",
            str(synthetic.train_list), "--out", str(tmp_path / "run"), "--epochs", "1", "--batch-size", "1",
            "--nviews", "3", "--crop", *map(str, CROP), "--quiet"]
    assert main(argv) == 0
    assert main([*argv, "--max-steps", "2", "--resume"]) == 0
    assert "trained 2 steps" in capsys.readouterr().out
    assert [entry["step"] for entry in _log(tmp_path / "run" / "log.jsonl")] == [1, 2]
    config.write_text(json.dumps({"bogus": 1}))
    with pytest.raises(SystemExit, match="unknown options"):
        main(argv)


def test_init_fine_tunes_from_a_checkpoints_weights(synthetic, tmp_path):
    from geomvs_models.cli import main

    first = train(_config(synthetic, tmp_path / "first", max_steps=2, lr=1e-3))
    weights = torch.load(first.checkpoint, weights_only=True)["model"]
    # A rate this small barely moves the weights: what the run saved is what it started from (batch-norm
    # statistics move with every batch, so only the parameters are compared).
    weights = {name: weights[name] for name, _ in TransMVSNet().named_parameters()}
    argv = ["train", "--data", str(synthetic.training_root), "--list", str(synthetic.train_list),
            "--epochs", "1", "--batch-size", "1", "--nviews", "3", "--crop", *map(str, CROP), "--seed", "3",
            "--lr", "1e-12", "--max-steps", "1", "--device", "cpu", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "tuned"), "--init", str(first.checkpoint)]) == 0
    assert main([*argv, "--out", str(tmp_path / "fresh")]) == 0
    tuned = torch.load(tmp_path / "tuned" / "last.ckpt", weights_only=True)
    fresh = torch.load(tmp_path / "fresh" / "last.ckpt", weights_only=True)
    assert tuned["step"] == 1 and tuned["optimizer"]["state"][0]["step"] == 1  # fresh step count and Adam
    for key, value in weights.items():
        torch.testing.assert_close(tuned["model"][key], value, rtol=0, atol=1e-9, msg=key)
    assert any(not torch.allclose(fresh["model"][key], value) for key, value in weights.items())
    # A resumed run takes its weights from last.ckpt: init is not read.
    resumed = train(_config(synthetic, tmp_path / "tuned", max_steps=2, init=tmp_path / "missing.ckpt"), resume=True)
    assert resumed.steps == 2
    with pytest.raises(ValueError, match="init: .*model options"):
        train(_config(synthetic, tmp_path / "other", max_steps=1, init=first.checkpoint,
                      model={"num_depths": [16, 8, 8]}))
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        train(_config(synthetic, tmp_path / "other", max_steps=1, init=tmp_path / "missing.ckpt"))
