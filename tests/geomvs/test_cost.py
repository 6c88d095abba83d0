import pytest
import torch
from torch.autograd import gradcheck
from torch.profiler import ProfilerActivity, profile

from geomvs.cost import (
    CostVolume,
    VarianceVolume,
    aggregate_views,
    correlation_volume,
    groupwise_correlation,
    max_correlation_weights,
    pairwise_correlation,
    variance_cost,
    variance_volume,
)
from geomvs.warping import warp_features


def _tol(dtype):
    return {"atol": 1e-5, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-12, "rtol": 1e-12}


def _rand(*shape, generator, dtype=torch.float64):
    return torch.randn(*shape, generator=generator, dtype=torch.float64).to(dtype)


# ------------------------------------------------------------------------------------- correlations


@pytest.mark.parametrize("batch,num_depths", [(1, 1), (2, 3)])
def test_pairwise_correlation_matches_naive_loop(dtype, rng, batch, num_depths):
    ref = _rand(batch, 4, 3, 5, generator=rng, dtype=dtype)
    warped = _rand(batch, 4, num_depths, 3, 5, generator=rng, dtype=dtype)
    out = pairwise_correlation(ref, warped)
    assert out.shape == (batch, num_depths, 3, 5) and out.dtype == dtype
    expected = torch.zeros(batch, num_depths, 3, 5, dtype=torch.float64)
    for b in range(batch):
        for d in range(num_depths):
            for y in range(3):
                for x in range(5):
                    products = [float(ref[b, c, y, x]) * float(warped[b, c, d, y, x]) for c in range(4)]
                    expected[b, d, y, x] = sum(products) / 4
    torch.testing.assert_close(out.double(), expected, **_tol(dtype))


@pytest.mark.parametrize("groups", [1, 2, 4, 8])
def test_groupwise_correlation_matches_naive_loop(rng, groups):
    ref = _rand(2, 8, 3, 4, generator=rng)
    warped = _rand(2, 8, 5, 3, 4, generator=rng)
    out = groupwise_correlation(ref, warped, groups)
    assert out.shape == (2, groups, 5, 3, 4)
    size = 8 // groups
    expected = torch.zeros_like(out)
    for g in range(groups):
        for c in range(g * size, (g + 1) * size):
            expected[:, g] += ref[:, c, None] * warped[:, c] / size
    torch.testing.assert_close(out, expected)
    if groups == 1:
        torch.testing.assert_close(out[:, 0], pairwise_correlation(ref, warped))


def test_correlations_reject_bad_input(rng):
    ref, warped = _rand(2, 6, 3, 4, generator=rng), _rand(2, 6, 5, 3, 4, generator=rng)
    with pytest.raises(ValueError, match="groups"):
        groupwise_correlation(ref, warped, 4)
    with pytest.raises(ValueError, match="groups"):
        groupwise_correlation(ref, warped, 0)
    with pytest.raises(ValueError, match="warped: dimension C is 5 but ref_features has C=6"):
        pairwise_correlation(ref, warped[:, :5])
    with pytest.raises(ValueError, match="warped"):
        pairwise_correlation(ref, warped[:, :, 0])


def test_pairwise_correlation_gradcheck(rng):
    ref = _rand(1, 3, 2, 3, generator=rng).requires_grad_()
    warped = _rand(1, 3, 2, 2, 3, generator=rng).requires_grad_()
    assert gradcheck(pairwise_correlation, (ref, warped))


# -------------------------------------------------------------------------------------------- variance


@pytest.mark.parametrize("sources", [1, 4])
def test_variance_cost_is_population_variance_over_views(dtype, rng, sources):
    ref = _rand(2, 3, 4, 5, generator=rng, dtype=dtype)
    warped = _rand(2, sources, 3, 6, 4, 5, generator=rng, dtype=dtype)
    out = variance_cost(ref, warped)
    assert out.shape == (2, 3, 6, 4, 5)
    stacked = torch.cat((ref[:, None, :, None].expand(-1, 1, -1, 6, -1, -1), warped), dim=1)
    torch.testing.assert_close(out, torch.var(stacked, dim=1, unbiased=False), **_tol(dtype))
    with pytest.raises(ValueError, match="warped"):
        variance_cost(ref, warped[:, 0])


# ---------------------------------------------------------------------------------- view aggregation


@pytest.mark.parametrize("sources", [1, 2, 4])
def test_aggregate_views_formula(rng, sources):
    similarities = _rand(2, sources, 3, 4, 5, generator=rng)
    weights = torch.rand(2, sources, 4, 5, generator=rng, dtype=torch.float64)
    out = aggregate_views(similarities, weights)
    expected = (similarities * weights[:, :, None]).sum(1) / (1e-5 + weights.sum(1)[:, None])
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(aggregate_views(similarities), similarities.sum(1) / sources)
    torch.testing.assert_close(aggregate_views(similarities, weights, eps=0.5),
                               (similarities * weights[:, :, None]).sum(1) / (0.5 + weights.sum(1)[:, None]))


def test_max_correlation_weights_closed_form(rng):
    similarities = _rand(2, 3, 4, 2, 2, generator=rng)
    weights = max_correlation_weights(similarities)
    assert weights.shape == (2, 3, 2, 2)
    for b in range(2):
        for s in range(3):
            for y in range(2):
                for x in range(2):
                    assert weights[b, s, y, x] == max(0.0, float(similarities[b, s, :, y, x].max()))


def test_aggregation_rejects_bad_input(rng):
    similarities = _rand(2, 3, 4, 5, 6, generator=rng)
    with pytest.raises(ValueError, match="weights: dimension S is 2 but similarities has S=3"):
        aggregate_views(similarities, torch.ones(2, 2, 5, 6))
    with pytest.raises(ValueError, match="weights"):
        aggregate_views(similarities, torch.ones(2, 3, 4, 5, 6))
    with pytest.raises(ValueError, match="similarities"):
        max_correlation_weights(similarities[0])


# ------------------------------------------------------------------------------- correlation_volume


def _scene(rig, rng, batch=2, sources=3, channels=4, num_depths=5, height=6, width=7, dtype=torch.float64):
    cams = rig(batch=batch, views=sources + 1, height=height, width=width, dtype=dtype)
    features = _rand(batch, sources + 1, channels, height, width, generator=rng, dtype=dtype)
    hypotheses = 2.0 + 3.0 * torch.rand(batch, num_depths, height, width, generator=rng, dtype=torch.float64)
    hypotheses = hypotheses.to(dtype)
    return features[:, 0], features[:, 1:], hypotheses, cams.pixel_transforms()[:, 1:]


def _unfused(ref, src, hypotheses, transforms):
    """Similarities `(B, S, D, H, W)`: warp each view in full, then correlate."""
    return torch.stack(
        [pairwise_correlation(ref, warp_features(src[:, s], hypotheses, transforms[:, s]).features)
         for s in range(src.shape[1])],
        dim=1,
    )


def _learned_like(similarity):
    """A stand-in for the official per-pixel network: `(B, D, H, W)` -> `(B, H, W)` in (0, 1)."""
    return torch.sigmoid(3 * similarity).amax(dim=1)


def _view_weights_option(kind, rng, dtype, learned):
    """The ``view_weights`` argument of each kind, for a (2, 3, 6, 7) scene's (B, S, H, W)."""
    if kind == "tensor":
        return torch.rand(2, 3, 6, 7, generator=rng, dtype=torch.float64).to(dtype)
    return {"none": None, "max": "max", "callable": learned}[kind]


@pytest.mark.parametrize("chunk", [None, 1, 2, 5])
@pytest.mark.parametrize("kind", ["none", "tensor", "max", "callable"])
def test_correlation_volume_equals_warp_correlate_aggregate(rig, rng, dtype, kind, chunk):
    ref, src, hypotheses, transforms = _scene(rig, rng, dtype=dtype)
    similarities = _unfused(ref, src, hypotheses, transforms)
    weights = _view_weights_option(kind, rng, dtype, _learned_like)
    result = correlation_volume(ref, src, hypotheses, transforms, view_weights=weights, depth_chunk=chunk)
    assert isinstance(result, CostVolume)
    assert result.volume.shape == (2, 5, 6, 7) and result.view_weights.shape == (2, 3, 6, 7)
    expected_weights = {
        "none": torch.ones(2, 3, 6, 7, dtype=dtype),
        "tensor": weights,
        "max": max_correlation_weights(similarities),
        "callable": torch.stack([_learned_like(similarities[:, s]) for s in range(3)], dim=1),
    }[kind]
    torch.testing.assert_close(result.view_weights, expected_weights, **_tol(dtype))
    expected = aggregate_views(similarities, None if kind == "none" else expected_weights)
    torch.testing.assert_close(result.volume, expected, **_tol(dtype))


@pytest.mark.parametrize("batch,sources,num_depths", [(1, 1, 2), (3, 2, 4)])
def test_correlation_volume_cardinality(rig, rng, batch, sources, num_depths):
    ref, src, hypotheses, transforms = _scene(rig, rng, batch=batch, sources=sources, num_depths=num_depths)
    result = correlation_volume(ref, src, hypotheses, transforms, view_weights="max", depth_chunk=3)
    assert result.volume.shape == (batch, num_depths, 6, 7)
    assert result.view_weights.shape == (batch, sources, 6, 7)


def test_correlation_volume_chunks_agree_to_rounding(rig, rng):
    ref, src, hypotheses, transforms = _scene(rig, rng, channels=8, num_depths=7, dtype=torch.float32)
    with torch.no_grad():
        whole = correlation_volume(ref, src, hypotheses, transforms, view_weights="max")
        for chunk in (1, 3, 7):
            chunked = correlation_volume(ref, src, hypotheses, transforms, view_weights="max", depth_chunk=chunk)
            # The channel mean of a chunk may add in another order than that of the whole volume: one ulp.
            torch.testing.assert_close(chunked.volume, whole.volume, atol=1e-6, rtol=1e-6)
            torch.testing.assert_close(chunked.view_weights, whole.view_weights, atol=1e-6, rtol=1e-6)
        in_place = correlation_volume(ref, src, hypotheses, transforms, view_weights="max", depth_chunk=3)
    # With gradients enabled (no in-place shortcut) the result is the same bit for bit.
    with_grad = correlation_volume(
        ref.clone().requires_grad_(), src, hypotheses, transforms, view_weights="max", depth_chunk=3
    )
    assert with_grad.volume.requires_grad and torch.equal(with_grad.volume.detach(), in_place.volume)


def test_correlation_volume_gradcheck(rig, rng):
    ref, src, hypotheses, transforms = _scene(rig, rng, batch=1, sources=2, channels=2, num_depths=3, height=3, width=4)
    inputs = tuple(x.clone().requires_grad_() for x in (ref, src, hypotheses))

    def fn(ref_features, src_features, hyp):
        return correlation_volume(ref_features, src_features, hyp, transforms, view_weights="max", depth_chunk=2).volume

    assert gradcheck(fn, inputs)

    def learned(ref_features, src_features, hyp):
        return correlation_volume(ref_features, src_features, hyp, transforms, view_weights=_learned_like).volume

    assert gradcheck(learned, inputs)


def test_correlation_volume_rejects_bad_input(rig, rng):
    ref, src, hypotheses, transforms = _scene(rig, rng)
    with pytest.raises(ValueError, match="view_weights"):
        correlation_volume(ref, src, hypotheses, transforms, view_weights="mean")
    with pytest.raises(ValueError, match="view_weights: dimension S is 2 but src_features has S=3"):
        correlation_volume(ref, src, hypotheses, transforms, view_weights=torch.ones(2, 2, 6, 7))
    with pytest.raises(ValueError, match=r"view_weights\(similarity\)"):
        correlation_volume(ref, src, hypotheses, transforms, view_weights=lambda s: s.amax(1, keepdim=True))
    with pytest.raises(ValueError, match="depth_chunk"):
        correlation_volume(ref, src, hypotheses, transforms, depth_chunk=0)
    with pytest.raises(ValueError, match="src_pix_from_ref_pix: dimension S"):
        correlation_volume(ref, src, hypotheses, transforms[:, :2])
    with pytest.raises(ValueError, match="hypotheses: dimension H"):
        correlation_volume(ref, src, hypotheses[:, :, :5], transforms)


# ------------------------------------------------------------------------------- grouped correlation


def test_aggregate_views_grouped_matches_naive_loop(rng):
    similarities = _rand(2, 3, 4, 2, 2, 3, generator=rng)
    weights = torch.rand(2, 3, 2, 3, generator=rng, dtype=torch.float64)
    out = aggregate_views(similarities, weights)
    assert out.shape == (2, 4, 2, 2, 3)
    expected = torch.zeros_like(out)
    for b, g, d, y, x in torch.cartesian_prod(*[torch.arange(n) for n in out.shape]).tolist():
        numerator = sum(float(weights[b, s, y, x] * similarities[b, s, g, d, y, x]) for s in range(3))
        expected[b, g, d, y, x] = numerator / (1e-5 + float(weights[b, :, y, x].sum()))
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(aggregate_views(similarities), similarities.sum(1) / 3)
    # The paper's weights on grouped input: the largest group mean over groups and depths, clamped at 0.
    max_weights = max_correlation_weights(similarities)
    for b, s, y, x in [(0, 0, 0, 0), (1, 2, 1, 2), (1, 1, 0, 1)]:
        assert max_weights[b, s, y, x] == max(0.0, float(similarities[b, s, :, :, y, x].max()))
    with pytest.raises(ValueError, match="weights: dimension S is 2 but similarities has S=3"):
        aggregate_views(similarities, weights[:, :2])
    with pytest.raises(ValueError, match="similarities: expected 5 dims"):
        aggregate_views(similarities[:, :, 0, 0], weights)


def _unfused_grouped(ref, src, hypotheses, transforms, groups):
    """Similarities `(B, S, G, D, H, W)`: warp each view in full, then group-wise correlate."""
    return torch.stack(
        [groupwise_correlation(ref, warp_features(src[:, s], hypotheses, transforms[:, s]).features, groups)
         for s in range(src.shape[1])],
        dim=1,
    )


def _learned_like_grouped(similarity):
    """A stand-in for a learned per-pixel network on grouped similarity: `(B, G, D, H, W)` -> `(B, H, W)`."""
    return torch.sigmoid(3 * similarity).mean(dim=1).amax(dim=1)


@pytest.mark.parametrize("chunk", [None, 2])
@pytest.mark.parametrize("kind", ["none", "tensor", "max", "callable"])
@pytest.mark.parametrize("groups", [1, 2, 8])
def test_grouped_correlation_volume_equals_groupwise_then_weighted_mean(rig, rng, dtype, kind, chunk, groups):
    ref, src, hypotheses, transforms = _scene(rig, rng, channels=8, dtype=dtype)
    similarities = _unfused_grouped(ref, src, hypotheses, transforms, groups)
    weights = _view_weights_option(kind, rng, dtype, _learned_like_grouped)
    result = correlation_volume(ref, src, hypotheses, transforms, view_weights=weights, groups=groups,
                                depth_chunk=chunk)
    assert result.volume.shape == (2, groups, 5, 6, 7) and result.view_weights.shape == (2, 3, 6, 7)
    expected_weights = {
        "none": torch.ones(2, 3, 6, 7, dtype=dtype),
        "tensor": weights,
        "max": similarities.amax(dim=(2, 3)).clamp_min(0),
        "callable": torch.stack([_learned_like_grouped(similarities[:, s]) for s in range(3)], dim=1),
    }[kind]
    torch.testing.assert_close(result.view_weights, expected_weights, **_tol(dtype))
    w = expected_weights[:, :, None, None]
    expected = (similarities * w).sum(1) / (w.sum(1) + (0.0 if kind == "none" else 1e-5))
    torch.testing.assert_close(result.volume, expected, **_tol(dtype))
    if groups == 1 and kind != "callable":
        pairwise = correlation_volume(ref, src, hypotheses, transforms, view_weights=weights, depth_chunk=chunk)
        torch.testing.assert_close(result.volume[:, 0], pairwise.volume, **_tol(dtype))
        torch.testing.assert_close(result.view_weights, pairwise.view_weights, **_tol(dtype))


@pytest.mark.parametrize("batch,sources,num_depths,groups", [(1, 1, 2, 2), (3, 2, 4, 4)])
def test_grouped_correlation_volume_cardinality(rig, rng, batch, sources, num_depths, groups):
    ref, src, hypotheses, transforms = _scene(rig, rng, batch=batch, sources=sources, num_depths=num_depths)
    result = correlation_volume(ref, src, hypotheses, transforms, view_weights="max", groups=groups, depth_chunk=3)
    assert result.volume.shape == (batch, groups, num_depths, 6, 7)
    assert result.view_weights.shape == (batch, sources, 6, 7)


def test_grouped_correlation_volume_rejects_bad_groups(rig, rng):
    ref, src, hypotheses, transforms = _scene(rig, rng)
    for bad in (0, 3, 8):
        with pytest.raises(ValueError, match="groups: expected None or a divisor of the channel count 4"):
            correlation_volume(ref, src, hypotheses, transforms, groups=bad)


def test_grouped_correlation_volume_gradcheck(rig, rng):
    ref, src, hypotheses, transforms = _scene(rig, rng, batch=1, sources=2, channels=4, num_depths=3, height=3, width=4)
    inputs = tuple(x.clone().requires_grad_() for x in (ref, src, hypotheses))

    def fn(ref_features, src_features, hyp):
        return correlation_volume(
            ref_features, src_features, hyp, transforms, view_weights="max", groups=2, depth_chunk=2
        ).volume

    assert gradcheck(fn, inputs)


# ------------------------------------------------------------------------------------ variance volume


def _stacked_warp(ref, src, hypotheses, transforms):
    """All views `(B, V, C, D, H, W)` (reference first) and their validity `(B, V, D, H, W)`."""
    warps = [warp_features(src[:, s], hypotheses, transforms[:, s]) for s in range(src.shape[1])]
    ref_volume = ref[:, None, :, None].expand(-1, -1, -1, hypotheses.shape[1], -1, -1)
    features = torch.cat([ref_volume, torch.stack([w.features for w in warps], dim=1)], dim=1)
    valid = torch.cat([torch.ones_like(warps[0].valid[:, None]), torch.stack([w.valid for w in warps], dim=1)], 1)
    return features, valid


def _naive_masked_variance(features, valid):
    """Two-pass masked mean and variance over the views: `(B, C, D, H, W)`, and the count `(B, D, H, W)`."""
    mask = valid[:, :, None].to(features.dtype)
    count = mask.sum(1)
    mean = (mask * features).sum(1) / count
    return (mask * (features - mean[:, None]).pow(2)).sum(1) / count, count[:, 0]


@pytest.mark.parametrize("chunk", [None, 2])
def test_variance_volume_unmasked_is_variance_cost_of_the_stacked_warp(rig, rng, dtype, chunk):
    ref, src, hypotheses, transforms = _scene(rig, rng, dtype=dtype)
    result = variance_volume(ref, src, hypotheses, transforms, masked=False, depth_chunk=chunk)
    assert isinstance(result, VarianceVolume)
    assert result.volume.shape == (2, 4, 5, 6, 7) and result.volume.dtype == dtype
    stacked, _ = _stacked_warp(ref, src, hypotheses, transforms)
    torch.testing.assert_close(result.volume, variance_cost(ref, stacked[:, 1:]), **_tol(dtype))
    assert torch.equal(result.view_count, torch.full((2, 5, 6, 7), 4.0, dtype=dtype))


@pytest.mark.parametrize("chunk", [None, 1, 3])
def test_variance_volume_masked_matches_naive_masked_variance(rig, rng, dtype, chunk):
    ref, src, hypotheses, transforms = _scene(rig, rng, dtype=dtype)
    result = variance_volume(ref, src, hypotheses, transforms, depth_chunk=chunk)
    expected, count = _naive_masked_variance(*_stacked_warp(ref, src, hypotheses, transforms))
    torch.testing.assert_close(result.volume, expected, **_tol(dtype))
    assert torch.equal(result.view_count, count)


def test_variance_volume_masked_differs_where_sources_are_invalid(rig, rng):
    # The measured case: 5 views, depths from close to far, so many cells lie outside some source image.
    ref, src, hypotheses, transforms = _scene(rig, rng, sources=4, channels=3, num_depths=6, height=16, width=20)
    hypotheses = torch.linspace(2.0, 6.0, 6, dtype=torch.float64)[None, :, None, None].expand(2, 6, 16, 20)
    masked = variance_volume(ref, src, hypotheses, transforms, depth_chunk=4)
    unmasked = variance_volume(ref, src, hypotheses, transforms, masked=False, depth_chunk=4)
    partial = masked.view_count < 5
    # Most cells miss a source (95 % here), some see all five views (173 cells).
    assert float(partial.double().mean()) > 0.3 and int((~partial).sum()) > 50
    expected, count = _naive_masked_variance(*_stacked_warp(ref, src, hypotheses, transforms))
    torch.testing.assert_close(masked.volume, expected)
    assert torch.equal(masked.view_count, count)
    difference = (masked.volume - unmasked.volume).abs().amax(1)
    assert float(difference[partial].min()) > 1e-6 and float(difference[partial].mean()) > 0.1
    # Where every source is valid both are the same variance.
    torch.testing.assert_close(masked.volume.permute(0, 2, 3, 4, 1)[~partial],
                               unmasked.volume.permute(0, 2, 3, 4, 1)[~partial])


@pytest.mark.parametrize("batch,sources,num_depths", [(1, 1, 2), (3, 2, 4)])
def test_variance_volume_cardinality(rig, rng, batch, sources, num_depths):
    ref, src, hypotheses, transforms = _scene(rig, rng, batch=batch, sources=sources, num_depths=num_depths)
    result = variance_volume(ref, src, hypotheses, transforms, depth_chunk=3)
    assert result.volume.shape == (batch, 4, num_depths, 6, 7)
    assert result.view_count.shape == (batch, num_depths, 6, 7)
    assert bool((result.view_count >= 1).all() and (result.view_count <= sources + 1).all())


def test_variance_volume_rejects_bad_input(rig, rng):
    ref, src, hypotheses, transforms = _scene(rig, rng)
    with pytest.raises(ValueError, match="depth_chunk"):
        variance_volume(ref, src, hypotheses, transforms, depth_chunk=0)
    with pytest.raises(ValueError, match="src_pix_from_ref_pix: dimension S"):
        variance_volume(ref, src, hypotheses, transforms[:, :2])
    with pytest.raises(ValueError, match="src_features: dimension C"):
        variance_volume(ref, src[:, :, :3], hypotheses, transforms)
    with pytest.raises(ValueError, match="hypotheses: dimension W"):
        variance_volume(ref, src, hypotheses[..., :5], transforms)


@pytest.mark.parametrize("masked", [True, False])
def test_variance_volume_gradcheck(rig, rng, masked):
    ref, src, hypotheses, transforms = _scene(rig, rng, batch=1, sources=2, channels=2, num_depths=3, height=3, width=4)
    inputs = tuple(x.clone().requires_grad_() for x in (ref, src, hypotheses))

    def fn(ref_features, src_features, hyp):
        return variance_volume(ref_features, src_features, hyp, transforms, masked=masked, depth_chunk=2).volume

    assert gradcheck(fn, inputs)


def test_variance_volume_in_place_path_is_bit_identical(rig, rng):
    ref, src, hypotheses, transforms = _scene(rig, rng, dtype=torch.float32)
    with torch.no_grad():
        in_place = variance_volume(ref, src, hypotheses, transforms, depth_chunk=2)
    with_grad = variance_volume(ref.clone().requires_grad_(), src, hypotheses, transforms, depth_chunk=2)
    assert with_grad.volume.requires_grad and torch.equal(with_grad.volume.detach(), in_place.volume)


# ------------------------------------------------------------------------------------------ peak memory


def _allocator_peak(fn):
    """Highest running total of the CPU allocations the profiler records while ``fn`` runs (bytes)."""
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    try:
        events = prof.profiler.kineto_results.events()
    except AttributeError:  # pragma: no cover - profiler internals moved
        pytest.skip("torch.profiler does not expose its memory events here")
    running = peak = 0
    for _, nbytes in sorted((e.start_ns(), e.nbytes()) for e in events if e.name() == "[memory]"):
        running += nbytes
        peak = max(peak, running)
    return peak


def test_correlation_volume_peak_memory_stays_near_one_chunk(rig, rng):
    batch, sources, channels, num_depths, height, width = 1, 3, 16, 16, 32, 40
    ref, src, hypotheses, transforms = _scene(
        rig, rng, batch=batch, sources=sources, channels=channels, num_depths=num_depths, height=height,
        width=width, dtype=torch.float32,
    )
    chunk = 2
    warped_chunk = batch * channels * chunk * height * width * 4
    warped_full = warped_chunk * num_depths // chunk
    similarity = batch * num_depths * height * width * 4
    with torch.no_grad():
        fused = _allocator_peak(
            lambda: correlation_volume(ref, src, hypotheses, transforms, view_weights="max", depth_chunk=chunk)
        )
        unchunked = _allocator_peak(lambda: correlation_volume(ref, src, hypotheses, transforms, view_weights="max"))
    if unchunked == 0:
        pytest.skip("torch.profiler recorded no CPU allocations")
    # One warped chunk, its sampling grid, a channels-last copy of one source's features and a handful of
    # (B, D, H, W) similarity volumes (about 0.7 MB here) ...
    assert fused <= 2 * warped_chunk + 8 * similarity
    # ... where holding a full warped volume costs at least that volume (about 1.8 MB).
    assert unchunked >= warped_full and fused < 0.5 * unchunked


def test_variance_volume_peak_memory_holds_no_stacked_views(rig, rng):
    sources, num_depths, chunk = 4, 16, 2
    ref, src, hypotheses, transforms = _scene(
        rig, rng, batch=1, sources=sources, channels=8, num_depths=num_depths, height=32, width=40, dtype=torch.float32
    )
    volume = ref.numel() * num_depths * 4  # bytes of one (B, C, D, H, W) float32 volume
    warped_chunk = volume * chunk // num_depths
    count = hypotheses.numel() * 4
    with torch.no_grad():
        fused = _allocator_peak(lambda: variance_volume(ref, src, hypotheses, transforms, depth_chunk=chunk))
    if fused == 0:
        pytest.skip("torch.profiler recorded no CPU allocations")
    # The two running sums (1.3 MB here), the count and a few chunk-sized temporaries (1.6 MB measured),
    # where stacking the warped sources takes S volumes (2.6 MB) before any sum.
    assert fused <= 2 * volume + count + 4 * warped_chunk
    assert fused < sources * volume


# ------------------------------------------------------------------------------------- mixed precision


def _dtu_scene(dtu_cameras, device, *, channels=8, num_depths=6, height=512, width=640):
    cams = dtu_cameras(views=3, height=height, width=width, device=device)
    gen = torch.Generator(device=device).manual_seed(0)
    features = torch.randn(1, 3, channels, height, width, generator=gen, device=device)
    hypotheses = 520.0 + 160.0 * torch.rand(1, num_depths, height, width, generator=gen, device=device)
    return features, hypotheses, cams.pixel_transforms()[:, 1:]


@pytest.mark.parametrize("weights", [None, "max", "callable"])
def test_correlation_volume_under_autocast_is_the_float32_volume(dtu_cameras, autocast, weights):
    # bfloat16 features as a model under autocast makes them; correlation, weights and the mean in float32
    device, dtype = autocast
    features, hypotheses, transforms = _dtu_scene(dtu_cameras, device)
    features = features.to(dtype)
    view_weights = _learned_like if weights == "callable" else weights
    with torch.no_grad(), torch.autocast(device, dtype=dtype):
        got = correlation_volume(features[:, 0], features[:, 1:], hypotheses, transforms,
                                 view_weights=view_weights, depth_chunk=4)
    with torch.no_grad():
        expected = correlation_volume(features[:, 0].float(), features[:, 1:].float(), hypotheses, transforms,
                                      view_weights=view_weights, depth_chunk=4)
    assert got.volume.dtype == got.view_weights.dtype == torch.float32
    assert torch.equal(got.volume, expected.volume)
    assert torch.equal(got.view_weights, expected.view_weights)


def test_costs_of_reduced_precision_inputs_are_float32(rng):
    ref = torch.randn(1, 16, 5, 6, generator=rng).bfloat16()
    warped = torch.randn(1, 16, 4, 5, 6, generator=rng).bfloat16()
    sources = torch.randn(1, 2, 16, 4, 5, 6, generator=rng).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        results = {
            "pairwise": (pairwise_correlation(ref, warped), pairwise_correlation(ref.float(), warped.float())),
            "groupwise": (groupwise_correlation(ref, warped, 4), groupwise_correlation(ref.float(), warped.float(), 4)),
            "variance": (variance_cost(ref, sources), variance_cost(ref.float(), sources.float())),
        }
    for name, (got, expected) in results.items():
        assert got.dtype == torch.float32, name
        assert torch.equal(got, expected), name


def test_variance_volume_under_autocast_is_the_float32_volume(dtu_cameras, autocast):
    device, dtype = autocast
    features, hypotheses, transforms = _dtu_scene(dtu_cameras, device, height=128, width=160)
    features = features.to(dtype)
    with torch.no_grad(), torch.autocast(device, dtype=dtype):
        got = variance_volume(features[:, 0], features[:, 1:], hypotheses, transforms, depth_chunk=4)
    with torch.no_grad():
        expected = variance_volume(features[:, 0].float(), features[:, 1:].float(), hypotheses, transforms,
                                   depth_chunk=4)
    assert got.volume.dtype == got.view_count.dtype == torch.float32
    assert torch.equal(got.volume, expected.volume) and torch.equal(got.view_count, expected.view_count)
