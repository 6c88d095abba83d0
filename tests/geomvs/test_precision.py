"""The precision policy helpers: autocast off inside, reduced-precision tensors upcast, wider ones untouched."""

import pytest
import torch

from geomvs.precision import REDUCED_DTYPES, at_least_float32, autocast_disabled, full_precision, is_reduced


@full_precision
def _product(a, b, *, scale=None):
    out = a @ b
    return out if scale is None else out * scale


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_reduced_tensors_are_upcast(dtype):
    a = torch.randn(3, 4).to(dtype)
    b = torch.randn(4, 2).to(dtype)
    scale = torch.tensor(2.0, dtype=dtype)
    out = _product(a, b, scale=scale)
    assert out.dtype == torch.float32
    assert torch.equal(out, (a.float() @ b.float()) * 2.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_full_precision_tensors_pass_unchanged(dtype):
    a, b = torch.randn(3, 4, dtype=dtype), torch.randn(4, 2, dtype=dtype)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = _product(a, b)
    assert out.dtype == dtype
    assert torch.equal(out, a @ b)


def test_autocast_is_off_inside_and_restored_after(autocast):
    device, dtype = autocast
    a = torch.randn(8, 8, device=device)
    with torch.autocast(device, dtype=dtype):
        assert (a @ a).dtype == dtype
        with autocast_disabled(a):
            assert (a @ a).dtype == torch.float32
        assert (a @ a).dtype == dtype
        assert _product(a, a).dtype == torch.float32
        assert (a @ a).dtype == dtype


def test_non_tensor_and_integer_arguments_untouched():
    index = torch.arange(3)
    mask = torch.tensor([True, False])

    @full_precision
    def echo(*args, **kwargs):
        return args, kwargs

    args, kwargs = echo(index, 2.5, "x", mask=mask)
    assert args[0] is index and args[1:] == (2.5, "x") and kwargs["mask"] is mask


def test_helpers():
    assert set(REDUCED_DTYPES) == {torch.float16, torch.bfloat16}
    assert is_reduced(torch.zeros(1, dtype=torch.float16)) and not is_reduced(torch.zeros(1, dtype=torch.float64))
    x = torch.zeros(2, dtype=torch.float64)
    assert at_least_float32(x) is x
    assert at_least_float32(torch.zeros(2, dtype=torch.bfloat16)).dtype == torch.float32


def test_gradients_flow_through_the_upcast():
    a = torch.randn(3, 3, dtype=torch.bfloat16, requires_grad=True)
    _product(a, torch.eye(3)).sum().backward()
    assert a.grad is not None and a.grad.dtype == torch.bfloat16
    assert torch.equal(a.grad, torch.ones(3, 3, dtype=torch.bfloat16))
