import re

import pytest
import torch

from geomvs.checks import check_depth_range, check_finite, check_shapes


def test_check_shapes_binds_names_across_arguments():
    dims = check_shapes(
        {"features": (torch.zeros(2, 8, 4, 5), "B C H W"), "depths": (torch.zeros(2, 3, 4, 5), "B D H W")}
    )
    assert dims == {"B": 2, "C": 8, "H": 4, "W": 5, "D": 3}
    assert check_shapes({"x": (torch.zeros(7, 3, 3), "... 3 3")}) == {}
    assert check_shapes({"x": (torch.zeros(2, 9), "B *")}) == {"B": 2}
    assert check_shapes({"x": (torch.zeros(2, 5), "B N")}, {"B": 2}) == {"B": 2, "N": 5}


def test_bound_mismatch_names_both_arguments():
    specs = {"features": (torch.zeros(2, 8, 4, 5), "B C H W"), "depths": (torch.zeros(3, 6, 4, 5), "B D H W")}
    with pytest.raises(ValueError) as error:
        check_shapes(specs)
    message = str(error.value)
    assert message.startswith("depths:") and "features" in message
    assert "dimension B is 3 but features has B=2" in message
    assert "(3, 6, 4, 5)" in message and "B D H W" in message
    with pytest.raises(ValueError, match="x: dimension C is 4 but given has C=3"):
        check_shapes({"x": (torch.zeros(2, 4), "B C")}, {"C": 3})


def test_messages_name_the_argument():
    with pytest.raises(ValueError, match=re.escape("intrinsics: expected 3 dims (B 3 3), got shape (3, 3)")):
        check_shapes({"intrinsics": (torch.eye(3), "B 3 3")})
    with pytest.raises(ValueError, match=re.escape("intrinsics: expected shape (B 3 3), got (2, 3, 4)")):
        check_shapes({"intrinsics": (torch.zeros(2, 3, 4), "B 3 3")})
    with pytest.raises(ValueError, match=re.escape("pose: expected shape (..., 4 4), got (4,)")):
        check_shapes({"pose": (torch.zeros(4), "... 4 4")})
    with pytest.raises(ValueError, match="pose: expected a torch.Tensor of shape \\(B 4 4\\), got ndarray"):
        import numpy as np

        check_shapes({"pose": (np.eye(4)[None], "B 4 4")})


def test_check_finite():
    check_finite("depth", torch.ones(3))
    bad = torch.tensor([1.0, float("nan"), float("inf"), -float("inf")])
    with pytest.raises(ValueError, match="depth: expected finite values, found 3 non-finite entries"):
        check_finite("depth", bad)


def test_check_depth_range():
    check_depth_range(torch.tensor([1.0, 2.0]), torch.tensor([2.0, 3.0]), 2)
    with pytest.raises(ValueError, match="num_depths: expected at least 2 hypotheses, got 1"):
        check_depth_range(torch.tensor([1.0]), torch.tensor([2.0]), 1)
    with pytest.raises(ValueError, match="depth_min: expected finite"):
        check_depth_range(torch.tensor([float("nan")]), torch.tensor([2.0]), 4)
    with pytest.raises(ValueError, match="depth_max: expected finite"):
        check_depth_range(torch.tensor([1.0]), torch.tensor([float("inf")]), 4)
    with pytest.raises(ValueError, match=re.escape("depth_min must be < depth_max, got depth_min=[1.0, 5.0]")):
        check_depth_range(torch.tensor([1.0, 5.0]), torch.tensor([2.0, 5.0]), 4)
