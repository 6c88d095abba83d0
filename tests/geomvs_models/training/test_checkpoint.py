"""Checkpoint files: reading, writing, restoring, fine-tuning from one.

Official layout, DDP prefixes, bad files; training checkpoints written atomically, restored exactly,
carrying the model options; fine-tuning from a checkpoint's weights.
"""

from __future__ import annotations

import os
import random

import numpy as np
import pytest
import torch

from geomvs.apps.cli import main
from geomvs_models import TransMVSNet
from geomvs_models.inference import load_transmvsnet
from geomvs_models.training import (
    load_checkpoint,
    read_checkpoint,
    restore_training_checkpoint,
    save_checkpoint_atomic,
    train,
    write_training_checkpoint,
)
from geomvs_models.transmvsnet import TransMVSNetConfig

CROP = (64, 64)


def test_round_trip_with_ddp_prefix_and_fixed_buffer(tmp_path):
    model = TransMVSNet()
    state = {f"module.{k}": v for k, v in model.state_dict().items()}
    state["module.FMT_with_pathway.FMT.pos_encoding.pe"] = torch.zeros(1)
    torch.save({"model": state, "epoch": 3}, tmp_path / "ddp.ckpt")
    loaded = load_checkpoint(tmp_path / "ddp.ckpt")
    assert set(loaded) == set(model.state_dict())
    TransMVSNet().load_state_dict(loaded, strict=True)


def test_bare_state_dict(tmp_path):
    model = TransMVSNet()
    torch.save(model.state_dict(), tmp_path / "bare.pt")
    assert set(load_checkpoint(tmp_path / "bare.pt")) == set(model.state_dict())


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.ckpt"):
        load_checkpoint(tmp_path / "nothing.ckpt")
    torch.save({"model": [1, 2, 3]}, tmp_path / "bad.ckpt")
    with pytest.raises(ValueError, match="bad.ckpt"):
        load_checkpoint(tmp_path / "bad.ckpt")


def test_read_checkpoint_model_options_as_tuples(tmp_path):
    path = tmp_path / "m.ckpt"
    state = {"w": torch.zeros(2)}
    torch.save({"model": state, "model_config": {"num_depths": [16, 8, 8], "view_weighting": "max"}}, path)
    _, options = read_checkpoint(path)
    assert options == {"num_depths": (16, 8, 8), "view_weighting": "max"}
    torch.save({"model": state}, path)
    assert read_checkpoint(path)[1] is None


def test_save_checkpoint_atomic_round_trip(tmp_path):
    path = save_checkpoint_atomic(tmp_path / "sub" / "x.ckpt", {"a": torch.arange(3)})
    assert torch.equal(torch.load(path)["a"], torch.arange(3))
    assert os.listdir(path.parent) == ["x.ckpt"]


def _draws() -> tuple:
    return torch.rand(3).tolist(), np.random.rand(3).tolist(), [random.random() for _ in range(3)]


def test_write_then_restore_gives_back_the_state_and_the_random_streams(tmp_path):
    torch.manual_seed(0)
    model = TransMVSNet(TransMVSNetConfig(num_depths=(16, 8, 8)))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    for parameter in model.parameters():
        parameter.grad = torch.ones_like(parameter)
    optimizer.step()
    path = write_training_checkpoint(tmp_path / "state.ckpt", model, optimizer, epoch=4, step=7)
    expected = _draws()
    state = torch.load(path, weights_only=True)
    assert list(state) == ["model", "optimizer", "epoch", "step", "rng", "model_config"]
    assert (state["epoch"], state["step"], state["model_config"]["num_depths"]) == (4, 7, (16, 8, 8))

    torch.manual_seed(1)
    other = TransMVSNet(TransMVSNetConfig(num_depths=(16, 8, 8)))
    other_optimizer = torch.optim.Adam(other.parameters(), lr=1e-3)
    assert restore_training_checkpoint(path, other, other_optimizer) == 7
    assert _draws() == expected  # the RNG streams continue where the checkpoint left them
    for (name, value), restored in zip(model.state_dict().items(), other.state_dict().values(), strict=True):
        torch.testing.assert_close(restored, value, rtol=0, atol=0, msg=name)
    torch.testing.assert_close(other_optimizer.state_dict()["state"], optimizer.state_dict()["state"], rtol=0, atol=0)
    with pytest.raises(FileNotFoundError, match="missing.ckpt: no checkpoint to resume from"):
        restore_training_checkpoint(tmp_path / "missing.ckpt", other, other_optimizer)


def test_resume_without_checkpoint(make_config, tmp_path):
    with pytest.raises(FileNotFoundError, match="last.ckpt"):
        train(make_config(tmp_path), resume=True)


def test_model_options_travel_with_the_checkpoint(make_config, tmp_path):
    result = train(make_config(tmp_path, max_steps=1, model={"num_depths": [16, 8, 8], "cost_channels": [8, 8, 4]}))
    model = load_transmvsnet(result.checkpoint)  # strict load into the saved configuration
    assert model.config.num_depths == (16, 8, 8) and model.config.cost_channels == (8, 8, 4)
    with pytest.raises(ValueError, match="unknown TransMVSNet options"):
        make_config(tmp_path, model={"depths": [8, 8, 8]})


def test_init_fine_tunes_from_a_checkpoints_weights(synthetic, make_config, tmp_path):
    first = train(make_config(tmp_path / "first", max_steps=2, lr=1e-3))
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
    resumed = train(make_config(tmp_path / "tuned", max_steps=2, init=tmp_path / "missing.ckpt"), resume=True)
    assert resumed.steps == 2
    with pytest.raises(ValueError, match="init: .*model options"):
        train(make_config(tmp_path / "other", max_steps=1, init=first.checkpoint, model={"num_depths": [16, 8, 8]}))
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        train(make_config(tmp_path / "other", max_steps=1, init=tmp_path / "missing.ckpt"))


@pytest.mark.parametrize("content", [b"random bytes, not a checkpoint", b""])
def test_a_file_that_is_no_checkpoint_is_named_without_an_unsafe_hint(tmp_path, content):
    from geomvs_models.training.checkpoint import read_checkpoint

    path = tmp_path / "model.ckpt"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=f"{path}: not a checkpoint torch can load safely") as refused:
        read_checkpoint(path)
    assert "weights_only=False" not in str(refused.value)


def test_a_pickle_with_code_is_refused_and_not_run(tmp_path):
    from geomvs_models.training.checkpoint import read_checkpoint

    path = tmp_path / "hostile.ckpt"
    marker = tmp_path / "ran"
    torch.save({"model": _Hostile(str(marker))}, path)
    with pytest.raises(ValueError, match="holds objects other than tensors") as refused:
        read_checkpoint(path)
    assert not marker.exists() and "weights_only=False" not in str(refused.value)


class _Hostile:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))
