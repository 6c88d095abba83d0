"""convert_checkpoint: official and DDP state_dicts to this model's keys."""

import torch

from geomvs_models import TransMVSNet, convert_checkpoint


def test_ddp_prefix_and_fixed_buffer_are_dropped():
    model = TransMVSNet()
    state = {f"module.{k}": v for k, v in model.state_dict().items()}
    state["module.FMT_with_pathway.FMT.pos_encoding.pe"] = torch.zeros(1)
    converted = convert_checkpoint(state)
    assert set(converted) == set(model.state_dict())
    TransMVSNet().load_state_dict(converted, strict=True)


def test_other_keys_are_kept():
    assert convert_checkpoint({"a.b": torch.ones(1)}) == {"a.b": torch.ones(1)}
    assert convert_checkpoint({"module.a.module.b": torch.ones(1)}) == {"a.module.b": torch.ones(1)}
