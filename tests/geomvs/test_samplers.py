import pytest
import torch
from torch.autograd import gradcheck

from geomvs.samplers import perturbed_hypotheses, stratified_hypotheses


def _range(dtype=torch.float64):
    return torch.tensor([425.0, 0.5, 2.0], dtype=dtype), torch.tensor([935.0, 50.0, 3.0], dtype=dtype)


def _patchmatchnet_init(depth_min, depth_max, offsets):
    """PatchmatchNet's first-iteration formula as a naive loop, by increasing inverse depth.

    Sample j of N is ``1 / (1/max + (j + u_j) / N (1/min - 1/max))``.
    """
    batch, num, height, width = offsets.shape
    out = torch.empty(batch, num, height, width, dtype=torch.float64)
    for b in range(batch):
        inv_min, inv_max = 1 / float(depth_min[b]), 1 / float(depth_max[b])
        for j in range(num):
            for y in range(height):
                for x in range(width):
                    out[b, j, y, x] = 1 / (inv_max + (j + float(offsets[b, j, y, x])) / num * (inv_min - inv_max))
    return out


# -------------------------------------------------------------------------------------- stratified


@pytest.mark.parametrize("batch,num_depths", [(1, 2), (3, 5), (2, 48)])
def test_stratified_bin_centres_closed_form(dtype, batch, num_depths):
    depth_min, depth_max = (t[:batch] for t in _range(dtype))
    hyp = stratified_hypotheses(depth_min, depth_max, num_depths, height=2, width=3)
    assert hyp.shape == (batch, num_depths, 2, 3) and hyp.dtype == dtype
    inverse = stratified_hypotheses(depth_min, depth_max, num_depths, height=2, width=3, inverse=True)
    tol = {"atol": 1e-4, "rtol": 1e-6} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-12}
    for b in range(batch):
        lo, hi = float(depth_min[b]), float(depth_max[b])
        for i in range(num_depths):
            t = (i + 0.5) / num_depths
            torch.testing.assert_close(hyp[b, i], torch.full((2, 3), lo + t * (hi - lo), dtype=dtype), **tol)
            expected = 1 / (1 / lo + t * (1 / hi - 1 / lo))
            torch.testing.assert_close(inverse[b, i], torch.full((2, 3), expected, dtype=dtype), **tol)


@pytest.mark.parametrize("inverse", [False, True])
def test_stratified_jitter_draws_one_sample_inside_each_bin(inverse):
    depth_min, depth_max = _range()
    gen = torch.Generator().manual_seed(3)
    hyp = stratified_hypotheses(depth_min, depth_max, 6, height=8, width=9, inverse=inverse, jitter=True, generator=gen)
    assert hyp.shape == (3, 6, 8, 9)
    # The bin edges, from the bin-centre formula at u = 0 and u = 1.
    steps = torch.arange(7, dtype=torch.float64) / 6
    near, far = (1 / depth_min, 1 / depth_max) if inverse else (depth_min, depth_max)
    edges = near[:, None] + steps[None] * (far - near)[:, None]
    edges = (1 / edges if inverse else edges)[:, :, None, None]
    assert bool((hyp >= edges[:, :-1] - 1e-9).all() and (hyp <= edges[:, 1:] + 1e-9).all())
    # Random per pixel: the pixels of one bin do not share a sample.
    assert bool((hyp.flatten(2).std(dim=2) > 0).all())


def test_stratified_inverse_is_patchmatchnets_initialisation():
    # The same draws: sample i of ours with offset u is PatchmatchNet's sample N - 1 - i with offset 1 - u.
    depth_min, depth_max = _range()
    hyp = stratified_hypotheses(depth_min, depth_max, 48, height=2, width=3, inverse=True, jitter=True,
                                generator=torch.Generator().manual_seed(0))
    offsets = torch.rand(3, 48, 2, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    expected = _patchmatchnet_init(depth_min, depth_max, 1 - offsets.flip(1)).flip(1)
    torch.testing.assert_close(hyp, expected, atol=1e-9, rtol=1e-12)


def test_stratified_generator_makes_it_reproducible():
    depth_min, depth_max = _range(torch.float32)

    def draw(seed):
        return stratified_hypotheses(depth_min, depth_max, 8, height=4, width=5, jitter=True,
                                     generator=torch.Generator().manual_seed(seed))

    assert torch.equal(draw(1), draw(1))
    assert not torch.equal(draw(1), draw(2))


@pytest.mark.parametrize("inverse", [False, True])
def test_stratified_gradcheck(inverse):
    depth_min = torch.tensor([1.0, 2.0], dtype=torch.float64, requires_grad=True)
    depth_max = torch.tensor([3.0, 5.0], dtype=torch.float64, requires_grad=True)

    def fn(lo, hi):
        return stratified_hypotheses(lo, hi, 4, height=2, width=2, inverse=inverse, jitter=True,
                                     generator=torch.Generator().manual_seed(0))

    assert gradcheck(fn, (depth_min, depth_max))


def test_stratified_rejects_bad_input():
    lo, hi = torch.tensor([1.0]), torch.tensor([2.0])
    with pytest.raises(ValueError, match="num_depths"):
        stratified_hypotheses(lo, hi, 1, height=2, width=2)
    with pytest.raises(ValueError, match="depth_min must be < depth_max"):
        stratified_hypotheses(hi, lo, 4, height=2, width=2)
    with pytest.raises(ValueError, match="depth_max: dimension B"):
        stratified_hypotheses(lo, torch.tensor([2.0, 3.0]), 4, height=2, width=2)
    with pytest.raises(ValueError, match="depth_min: inverse-depth sampling needs depth_min > 0"):
        stratified_hypotheses(torch.tensor([0.0]), hi, 4, height=2, width=2, inverse=True)
    with pytest.raises(ValueError, match="generator: given without jitter=True"):
        stratified_hypotheses(lo, hi, 4, height=2, width=2, generator=torch.Generator())


# --------------------------------------------------------------------------------------- perturbed


def _naive_perturbed(depth, depth_min, depth_max, num, step):
    out = torch.empty(depth.shape[0], num, *depth.shape[1:], dtype=torch.float64)
    for b in range(depth.shape[0]):
        inv_near, inv_far = 1 / float(depth_min[b]), 1 / float(depth_max[b])
        delta = step if isinstance(step, float) else float(step[b])
        for y in range(depth.shape[1]):
            for x in range(depth.shape[2]):
                for i in range(num):
                    inverse = 1 / float(depth[b, y, x]) - (i - (num - 1) / 2) * delta
                    out[b, i, y, x] = 1 / min(max(inverse, inv_far), inv_near)
    return out


@pytest.mark.parametrize("batch,num_depths", [(1, 2), (3, 5), (2, 8)])
def test_perturbed_matches_naive_loop(dtype, rng, batch, num_depths):
    depth_min, depth_max = (t[:batch] for t in _range(dtype))
    fraction = torch.rand(batch, 3, 4, generator=rng, dtype=torch.float64)
    depth = (depth_min.double()[:, None, None] + fraction * (depth_max - depth_min).double()[:, None, None]).to(dtype)
    relative = perturbed_hypotheses(depth, depth_min, depth_max, num_depths, spread=0.05)
    assert relative.shape == (batch, num_depths, 3, 4) and relative.dtype == dtype
    step = 0.05 * (1 / depth_min.double() - 1 / depth_max.double())
    tol = {"atol": 1e-3, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-9, "rtol": 1e-12}
    expected = _naive_perturbed(depth, depth_min, depth_max, num_depths, step)
    torch.testing.assert_close(relative.double(), expected, **tol)
    # The same step given as an absolute inverse-depth interval.
    absolute = perturbed_hypotheses(depth, depth_min, depth_max, num_depths, spread=step.to(dtype), relative=False)
    torch.testing.assert_close(absolute, relative, **tol)
    assert bool((relative.diff(dim=1) >= 0).all())
    assert bool((relative >= depth_min[:, None, None, None] * (1 - 1e-6)).all())
    assert bool((relative <= depth_max[:, None, None, None] * (1 + 1e-6)).all())
    if num_depths % 2:
        torch.testing.assert_close(relative[:, num_depths // 2], depth, **tol)


def test_perturbed_clamps_at_the_range():
    depth = torch.tensor([[[426.0, 934.0]]], dtype=torch.float64)
    hyp = perturbed_hypotheses(depth, torch.tensor([425.0]), torch.tensor([935.0]), 4, spread=0.2)
    assert float(hyp[0, 0, 0, 0]) == pytest.approx(425.0) and float(hyp[0, -1, 0, 1]) == pytest.approx(935.0)
    assert float(hyp[0, -1, 0, 0]) > 426.0 and float(hyp[0, 0, 0, 1]) < 934.0


def test_perturbed_gradcheck(rng):
    depth = (2.2 + 0.5 * torch.rand(2, 2, 3, generator=rng, dtype=torch.float64)).requires_grad_()
    depth_min = torch.tensor([2.0, 2.0], dtype=torch.float64, requires_grad=True)
    depth_max = torch.tensor([3.0, 4.0], dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda d, lo, hi: perturbed_hypotheses(d, lo, hi, 3, spread=0.02), (depth, depth_min, depth_max))


def test_perturbed_rejects_bad_input():
    depth, lo, hi = torch.full((1, 2, 2), 5.0), torch.tensor([1.0]), torch.tensor([10.0])
    with pytest.raises(ValueError, match="num_depths"):
        perturbed_hypotheses(depth, lo, hi, 1, spread=0.1)
    with pytest.raises(ValueError, match="depth_min must be < depth_max"):
        perturbed_hypotheses(depth, hi, lo, 4, spread=0.1)
    with pytest.raises(ValueError, match="depth_min: dimension B"):
        perturbed_hypotheses(depth, torch.tensor([1.0, 2.0]), torch.tensor([10.0, 20.0]), 4, spread=0.1)
    with pytest.raises(ValueError, match="depth_min: inverse-depth sampling needs depth_min > 0"):
        perturbed_hypotheses(depth, torch.tensor([0.0]), hi, 4, spread=0.1)
    with pytest.raises(ValueError, match="depth: inverse-depth sampling needs depths > 0"):
        perturbed_hypotheses(-depth, lo, hi, 4, spread=0.1)
    with pytest.raises(ValueError, match="depth: expected finite"):
        perturbed_hypotheses(depth * float("nan"), lo, hi, 4, spread=0.1)
    for bad in (0.0, -0.1, float("inf")):
        with pytest.raises(ValueError, match="spread"):
            perturbed_hypotheses(depth, lo, hi, 4, spread=bad)


# ------------------------------------------------------------------------------------- mixed precision


def test_samplers_under_autocast_are_float32(autocast):
    device, dtype = autocast
    depth_min, depth_max = torch.tensor([425.0], device=device), torch.tensor([935.0], device=device)
    depth = torch.full((1, 4, 5), 700.0, device=device)
    with torch.autocast(device, dtype=dtype):
        stratified = stratified_hypotheses(depth_min, depth_max, 48, height=4, width=5, inverse=True)
        perturbed = perturbed_hypotheses(depth.to(dtype), depth_min, depth_max, 8, spread=0.01)
    assert stratified.dtype == perturbed.dtype == torch.float32
    assert torch.equal(stratified, stratified_hypotheses(depth_min, depth_max, 48, height=4, width=5, inverse=True))
    assert torch.equal(perturbed, perturbed_hypotheses(depth, depth_min, depth_max, 8, spread=0.01))
