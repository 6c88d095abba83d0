"""The weight-free plane-sweep baseline: ZNCC against a naive loop, depth of a textured plane."""

import math

import pytest
import torch

from geomvs import MultiViewCameras
from geomvs.plane_sweep import plane_sweep_depth, zncc
from geomvs.synthetic import Plane, Scene, noise_texture, render, ring_cameras


def naive_zncc(ref, src, window, eps):
    """ZNCC of one pixel pair of single-channel images with replicate padding, written out."""
    h, w = ref.shape
    r = window // 2
    out = torch.zeros(h, w, dtype=ref.dtype)
    for y in range(h):
        for x in range(w):
            ys = [min(max(y + dy, 0), h - 1) for dy in range(-r, r + 1)]
            xs = [min(max(x + dx, 0), w - 1) for dx in range(-r, r + 1)]
            a = ref[ys][:, xs].flatten()
            b = src[ys][:, xs].flatten()
            cov = ((a - a.mean()) * (b - b.mean())).mean()
            out[y, x] = cov / math.sqrt(a.var(unbiased=False) * b.var(unbiased=False) + eps)
    return out


def test_zncc_matches_naive_loop():
    torch.manual_seed(0)
    ref = torch.rand(2, 2, 6, 7, dtype=torch.float64)
    warped = torch.rand(2, 2, 3, 6, 7, dtype=torch.float64)
    got = zncc(ref, warped, window=3, eps=1e-8)
    assert got.shape == (2, 3, 6, 7)
    for b in range(2):
        for d in range(3):
            expected = sum(naive_zncc(ref[b, c], warped[b, c, d], 3, 1e-8) for c in range(2)) / 2
            torch.testing.assert_close(got[b, d], expected)


def test_zncc_is_one_for_affine_copies_and_bounded():
    torch.manual_seed(1)
    ref = torch.rand(1, 1, 10, 12, dtype=torch.float64)
    warped = (0.5 * ref + 0.2)[:, :, None]
    torch.testing.assert_close(
        zncc(ref, warped, window=5), torch.ones(1, 1, 10, 12, dtype=torch.float64), atol=1e-4, rtol=0
    )
    score = zncc(ref, torch.rand(1, 1, 4, 10, 12, dtype=torch.float64), window=5)
    assert score.abs().max() <= 1 + 1e-9


def test_zncc_rejects_even_window():
    with pytest.raises(ValueError, match="window"):
        zncc(torch.rand(1, 1, 5, 5), torch.rand(1, 1, 2, 5, 5), window=4)


@pytest.fixture(scope="module")
def textured_wall():
    """A noise-textured wall facing the reference camera of a 4-view rig: exact depth everywhere."""
    rig = ring_cameras(4, height=96, width=128, jitter=0.0)
    # The wall's in-plane axes are the reference camera's x and y axes: fronto-parallel at 600 mm.
    rotation = rig.extrinsics[0, :3, :3]
    wall = Plane((0, 0, 0), rotation[0].tolist(), rotation[1].tolist(), (900, 900),
                 texture=noise_texture(3, size=256), tile=120.0)
    views = render(Scene([wall]), *rig, dtype=torch.float64)
    cameras = MultiViewCameras(rig.intrinsics[None], rig.extrinsics[None], rig.height, rig.width)
    return views, cameras


def test_plane_sweep_recovers_a_textured_plane(textured_wall):
    views, cameras = textured_wall
    gt = views.depths[0]
    near, far = float(gt.min()) * 0.9, float(gt.max()) * 1.1
    result = plane_sweep_depth(
        views.images[None].float(), cameras.to(torch.float32), torch.tensor([near]), torch.tensor([far]), num_depths=96
    )
    assert result.depth.shape == result.confidence.shape == (1, 96, 128)
    assert result.score.shape == result.hypotheses.shape == (1, 96, 96, 128)
    interval = (far - near) / 95
    inner = (slice(8, -8), slice(8, -8))
    error = (result.depth[0] - gt.float()).abs()[inner]
    assert (error <= interval).float().mean() > 0.95
    # A wrong depth range cannot explain the images as well: the matching score drops.
    wrong = plane_sweep_depth(
        views.images[None].float(),
        cameras.to(torch.float32),
        torch.tensor([far * 1.5]),
        torch.tensor([far * 2.0]),
        num_depths=16,
    )
    assert wrong.score.amax(1)[0][inner].mean() < result.score.amax(1)[0][inner].mean() - 0.2


def test_plane_sweep_batch_and_errors(textured_wall):
    views, cameras = textured_wall
    images = views.images[None].float()
    cams = cameras.to(torch.float32)
    with pytest.raises(ValueError, match="at least one source"):
        plane_sweep_depth(images[:, :1], cams.select([0]), torch.tensor([500.0]), torch.tensor([900.0]))
    with pytest.raises(ValueError, match="depth_min must be < depth_max"):
        plane_sweep_depth(images, cams, torch.tensor([900.0]), torch.tensor([500.0]))
    with pytest.raises(ValueError, match="images"):
        plane_sweep_depth(images[:, :, :, :50], cams, torch.tensor([500.0]), torch.tensor([900.0]))
