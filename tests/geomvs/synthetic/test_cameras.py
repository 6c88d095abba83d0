import math

import pytest
import torch

from geomvs.synthetic.cameras import CameraRig, intrinsics_matrix, look_at, ring_cameras


def _centres(extrinsics):
    rot, trans = extrinsics[..., :3, :3], extrinsics[..., :3, 3:]
    return -(rot.mT @ trans).squeeze(-1)


def test_look_at_geometry():
    eye = torch.tensor([100.0, -500.0, 300.0], dtype=torch.float64)
    target = torch.tensor([10.0, 20.0, -5.0], dtype=torch.float64)
    ext = look_at(eye, target)
    rot = ext[:3, :3]
    torch.testing.assert_close(rot @ rot.T, torch.eye(3, dtype=torch.float64))
    assert torch.linalg.det(rot) == pytest.approx(1.0)
    torch.testing.assert_close(_centres(ext), eye)
    target_cam = rot @ target + ext[:3, 3]
    torch.testing.assert_close(target_cam[:2], torch.zeros(2, dtype=torch.float64), atol=1e-9, rtol=0)
    assert target_cam[2] == pytest.approx(float((target - eye).norm()))
    # A point above the target appears above it in the image (y down), with x right.
    above = rot @ (target + torch.tensor([0.0, 0.0, 50.0], dtype=torch.float64)) + ext[:3, 3]
    assert above[1] < 0
    assert torch.equal(ext[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))


def test_look_at_batched_dtype_and_errors():
    eyes = torch.randn(4, 2, 3, dtype=torch.float32) * 100 + torch.tensor([0.0, -600.0, 200.0])
    ext = look_at(eyes, torch.zeros(3))
    assert ext.shape == (4, 2, 4, 4) and ext.dtype == torch.float32
    assert look_at((0.0, -600.0, 0.0), (0.0, 0.0, 0.0)).dtype == torch.float64
    with pytest.raises(ValueError, match="eye != target"):
        look_at(torch.zeros(3), torch.zeros(3))
    with pytest.raises(ValueError, match="parallel"):
        look_at((0.0, 0.0, 500.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        look_at(torch.ones(2), torch.zeros(2), torch.ones(2))


def test_look_at_gradcheck():
    eye = torch.tensor([[30.0, -400.0, 120.0]], dtype=torch.float64, requires_grad=True)
    target = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(look_at, (eye, target))


def test_intrinsics_matrix():
    k = intrinsics_matrix(360.0, height=128, width=160)
    torch.testing.assert_close(k, torch.tensor([[360.0, 0, 79.5], [0, 360.0, 63.5], [0, 0, 1]], dtype=torch.float64))
    k2 = intrinsics_matrix((300.0, 310.0), height=10, width=10, principal=(4.0, 6.0), dtype=torch.float32)
    assert k2.dtype == torch.float32 and k2[1, 1] == 310.0 and k2[1, 2] == 6.0


@pytest.mark.parametrize("num_views", [1, 5, 49])
def test_ring_cameras_cardinality(num_views):
    rig = ring_cameras(num_views, height=128, width=160)
    assert isinstance(rig, CameraRig)
    assert rig.intrinsics.shape == (num_views, 3, 3) and rig.extrinsics.shape == (num_views, 4, 4)
    assert rig.intrinsics.dtype == torch.float64 and rig.extrinsics.dtype == torch.float64
    assert (rig.height, rig.width) == (128, 160)


def test_ring_cameras_exact_without_jitter():
    rig = ring_cameras(10, height=64, width=80, distance=700.0, target=(5.0, 6.0, 7.0), jitter=0.0, rows=2)
    centres = _centres(rig.extrinsics)
    target = torch.tensor([5.0, 6.0, 7.0], dtype=torch.float64)
    torch.testing.assert_close((centres - target).norm(dim=-1), torch.full((10,), 700.0, dtype=torch.float64))
    elevations = torch.rad2deg(torch.asin((centres[:, 2] - 7.0) / 700.0))
    torch.testing.assert_close(elevations[:5], torch.full((5,), 20.0, dtype=torch.float64))
    torch.testing.assert_close(elevations[5:], torch.full((5,), 50.0, dtype=torch.float64))
    torch.testing.assert_close(rig.intrinsics[:, 0, 0], torch.full((10,), 180.0, dtype=torch.float64))
    torch.testing.assert_close(rig.intrinsics[:, :2, 2], torch.tensor([39.5, 31.5], dtype=torch.float64).expand(10, 2))
    # Every optical axis passes through the target.
    target_cam = (rig.extrinsics[:, :3, :3] @ target.unsqueeze(-1)).squeeze(-1) + rig.extrinsics[:, :3, 3]
    torch.testing.assert_close(target_cam[:, :2], torch.zeros(10, 2, dtype=torch.float64), atol=1e-9, rtol=0)


def test_ring_cameras_dtu_like_spacing():
    rig = ring_cameras(49, height=128, width=160)
    dirs = _centres(rig.extrinsics)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    angles = torch.rad2deg(torch.acos((dirs @ dirs.T).clamp(-1.0, 1.0)))
    angles.fill_diagonal_(math.inf)
    nearest = angles.min(dim=1).values
    assert nearest.min() > 5.0 and nearest.max() < 12.0
    # Consecutive indices are neighbours (serpentine rows).
    consecutive = torch.rad2deg(torch.acos((dirs[1:] * dirs[:-1]).sum(-1).clamp(-1.0, 1.0)))
    assert consecutive.max() < 12.0
    principal = rig.intrinsics[:, :2, 2]
    assert ((principal - torch.tensor([79.5, 63.5], dtype=torch.float64)).abs() < 1.0).all()
    assert ((rig.intrinsics[:, 0, 0] - 360.0).abs() < 3.0).all()


def test_ring_cameras_seeded_jitter():
    a = ring_cameras(7, height=32, width=40, seed=3)
    b = ring_cameras(7, height=32, width=40, seed=3)
    c = ring_cameras(7, height=32, width=40, seed=4)
    assert torch.equal(a.extrinsics, b.extrinsics) and torch.equal(a.intrinsics, b.intrinsics)
    assert not torch.equal(a.extrinsics, c.extrinsics)
    assert ring_cameras(3, height=32, width=40, focal=100.0, jitter=0.0).intrinsics[0, 0, 0] == 100.0


def test_ring_cameras_errors():
    with pytest.raises(ValueError, match="num_views"):
        ring_cameras(0, height=8, width=8)
    with pytest.raises(ValueError, match="rows"):
        ring_cameras(3, height=8, width=8, rows=4)
    with pytest.raises(ValueError, match="height, width"):
        ring_cameras(3, height=0, width=8)
    with pytest.raises(ValueError, match="distance, focal"):
        ring_cameras(3, height=8, width=8, distance=-1.0)
