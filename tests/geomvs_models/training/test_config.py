"""TrainConfig: the options are checked when the config is made."""

from __future__ import annotations

import pytest
import torch

from geomvs_models.training import train


def test_config_validation(make_config, tmp_path):
    with pytest.raises(ValueError, match="batch_size"):
        make_config(tmp_path, batch_size=0)
    with pytest.raises(ValueError, match="stage_weights"):
        make_config(tmp_path, stage_weights=(1.0, 1.0))
    with pytest.raises(ValueError, match="fewer than one batch"):
        train(make_config(tmp_path, batch_size=64))


def test_precision_and_its_autocast_dtype(make_config, tmp_path):
    assert make_config(tmp_path).autocast_dtype is None
    assert make_config(tmp_path, precision="bf16").autocast_dtype is torch.bfloat16
    assert make_config(tmp_path, precision="fp16").autocast_dtype is torch.float16
    with pytest.raises(ValueError, match="precision: expected one of"):
        make_config(tmp_path, precision="fp8")


def test_model_config_turns_lists_into_tuples(make_config, tmp_path):
    config = make_config(tmp_path, model={"num_depths": [16, 8, 8]}).model_config()
    assert config.num_depths == (16, 8, 8)
    with pytest.raises(ValueError, match="num_depths"):
        make_config(tmp_path, model={"num_depths": [16, 8]})
