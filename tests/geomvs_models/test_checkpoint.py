"""Checkpoint loading: official layout, DDP prefixes, bad files."""

import pytest
import torch

from geomvs_models import TransMVSNet, convert_checkpoint, load_checkpoint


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
    assert convert_checkpoint({"a.b": torch.ones(1)}) == {"a.b": torch.ones(1)}


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.ckpt"):
        load_checkpoint(tmp_path / "nothing.ckpt")
    torch.save({"model": [1, 2, 3]}, tmp_path / "bad.ckpt")
    with pytest.raises(ValueError, match="bad.ckpt"):
        load_checkpoint(tmp_path / "bad.ckpt")


def test_read_checkpoint_model_options_as_tuples(tmp_path):
    from geomvs_models.checkpoint import read_checkpoint

    path = tmp_path / "m.ckpt"
    state = {"w": torch.zeros(2)}
    torch.save({"model": state, "model_config": {"num_depths": [16, 8, 8], "view_weighting": "max"}}, path)
    _, options = read_checkpoint(path)
    assert options == {"num_depths": (16, 8, 8), "view_weighting": "max"}
    torch.save({"model": state}, path)
    assert read_checkpoint(path)[1] is None
