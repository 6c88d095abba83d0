import numpy as np
import pytest
from scipy.io import savemat
from scipy.spatial.distance import cdist

from geomvs.metrics import (
    DTUScores,
    FScore,
    ObservationMask,
    downsample_mask,
    downsample_points,
    dtu_scores,
    fscore,
    nearest_distances,
)


def _grid(n: int = 10, spacing: float = 1.0) -> np.ndarray:
    axis = np.arange(n) * spacing
    return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)


def _sphere(n: int, radius: float) -> np.ndarray:
    """Fibonacci directions: the same n directions for every radius."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1 - 2 * i / n)
    azimuth = np.pi * (1 + np.sqrt(5)) * i
    dirs = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=-1)
    return radius * dirs


def _naive_greedy(points: np.ndarray, voxel: float, seed: int) -> np.ndarray:
    """DTU's ReducePts rule, one point at a time in the documented visiting order."""
    keep = np.ones(len(points), dtype=bool)
    for i in np.random.default_rng(seed).permutation(len(points)):
        if keep[i]:
            keep[np.linalg.norm(points - points[i], axis=1) < voxel] = False
            keep[i] = True
    return keep


def _clustered_cloud(seed: int = 0) -> np.ndarray:
    """A noisy surface plus a dense clump (more than 16 points within the spacing)."""
    rng = np.random.default_rng(seed)
    surface = np.c_[rng.uniform(0, 4, (1200, 2)), rng.normal(0, 0.05, 1200)]
    clump = rng.normal(2.0, 0.02, (200, 3))
    return np.concatenate([surface, clump])


class TestNearestDistances:
    def test_against_brute_force(self):
        rng = np.random.default_rng(0)
        query, reference = rng.normal(size=(300, 3)), rng.normal(size=(200, 3))
        np.testing.assert_allclose(nearest_distances(query, reference), cdist(query, reference).min(axis=1))

    def test_upper_bound_returns_inf_beyond(self):
        dist = nearest_distances(np.array([[0.0, 0, 1], [0, 0, 5]]), np.zeros((1, 3)), upper_bound=2.0)
        assert dist[0] == pytest.approx(1.0) and dist[1] == np.inf

    @pytest.mark.parametrize("n", [1, 7])
    def test_cardinality(self, n):
        assert nearest_distances(np.zeros((n, 3)), np.ones((4, 3))).shape == (n,)

    def test_bad_input_raises(self):
        with pytest.raises(ValueError, match="reference: empty point set"):
            nearest_distances(np.zeros((2, 3)), np.zeros((0, 3)))
        with pytest.raises(ValueError, match="query: expected shape"):
            nearest_distances(np.zeros((2, 2)), np.zeros((2, 3)))


class TestObservationMask:
    def _mask(self) -> ObservationMask:
        volume = np.zeros((4, 3, 2), dtype=bool)
        volume[1, 2, 0] = True
        volume[3, 0, 1] = True
        return ObservationMask(volume, np.array([10.0, 20.0, 30.0]), 0.5)

    def test_voxel_centres_and_rounding(self):
        mask = self._mask()
        points = np.array(
            [
                [10.5, 21.0, 30.0],  # centre of voxel (1, 2, 0)
                [10.74, 21.2, 30.24],  # rounds to (1, 2, 0)
                [10.76, 21.0, 30.0],  # rounds to (2, 2, 0): unobserved
                [11.5, 20.0, 30.5],  # centre of voxel (3, 0, 1)
                [10.0, 20.0, 30.0],  # voxel (0, 0, 0): unobserved
            ]
        )
        np.testing.assert_array_equal(mask.contains(points), [True, True, False, True, False])

    def test_outside_volume_is_false(self):
        full = ObservationMask(np.ones((2, 2, 2), dtype=bool), np.zeros(3), 1.0)
        points = np.array([[-0.6, 0, 0], [-0.4, 0, 0], [1.4, 1.4, 1.4], [1.6, 0, 0], [0, 0, 100], [np.nan, 0, 0]])
        np.testing.assert_array_equal(full.contains(points), [False, True, True, False, False, False])

    def test_matches_explicit_voxel_lookup(self):
        rng = np.random.default_rng(1)
        volume = rng.random((6, 5, 4)) > 0.5
        mask = ObservationMask(volume, np.array([-1.0, 2.0, 0.5]), 0.25)
        points = rng.uniform(-1.5, 3.5, (500, 3))
        expected = []
        for p in points:
            idx = np.floor((p - mask.origin) / 0.25 + 0.5).astype(int)
            inside = all(0 <= idx[a] < volume.shape[a] for a in range(3))
            expected.append(bool(inside and volume[tuple(idx)]))
        np.testing.assert_array_equal(mask.contains(points), expected)

    def test_from_mat_round_trip(self, tmp_path):
        volume = np.random.default_rng(2).random((5, 4, 3)) > 0.5
        path = tmp_path / "ObsMask1_10.mat"
        savemat(path, {"ObsMask": volume, "BB": np.array([[1.0, 2.0, 3.0], [6.0, 6.0, 6.0]]), "Res": 0.5})
        mask = ObservationMask.from_mat(path)
        np.testing.assert_array_equal(mask.volume, volume)
        np.testing.assert_array_equal(mask.origin, [1.0, 2.0, 3.0])
        assert mask.resolution == 0.5

    def test_from_mat_errors_name_the_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="missing.mat"):
            ObservationMask.from_mat(tmp_path / "missing.mat")
        path = tmp_path / "bad.mat"
        savemat(path, {"ObsMask": np.ones((2, 2, 2), dtype=bool), "Res": 1.0})
        with pytest.raises(ValueError, match=r"bad.mat: expected variables .* missing \['BB'\]"):
            ObservationMask.from_mat(path)

    def test_bad_fields_raise(self):
        with pytest.raises(ValueError, match="volume: expected a bool array"):
            ObservationMask(np.ones((2, 2)), np.zeros(3), 1.0)
        with pytest.raises(ValueError, match="origin: expected 3 finite values"):
            ObservationMask(np.ones((2, 2, 2), dtype=bool), np.zeros(2), 1.0)
        with pytest.raises(ValueError, match="resolution: expected a positive"):
            ObservationMask(np.ones((2, 2, 2), dtype=bool), np.zeros(3), 0.0)


class TestDownsample:
    def test_spacing(self):
        points = _clustered_cloud()
        kept = downsample_points(points, voxel=0.2)
        dist = cdist(kept, kept)
        np.fill_diagonal(dist, np.inf)
        assert dist.min() >= 0.2

    def test_maximal(self):
        points = _clustered_cloud()
        mask = downsample_mask(points, voxel=0.2)
        assert cdist(points[~mask], points[mask]).min(axis=1).max() < 0.2

    @pytest.mark.parametrize("seed", [0, 3])
    def test_equals_sequential_dtu_rule(self, seed):
        points = _clustered_cloud(seed)
        np.testing.assert_array_equal(downsample_mask(points, voxel=0.2, seed=seed), _naive_greedy(points, 0.2, seed))

    def test_deterministic_and_seeded(self):
        points = _clustered_cloud()
        np.testing.assert_array_equal(downsample_points(points, seed=5), downsample_points(points, seed=5))
        assert not np.array_equal(downsample_mask(points, seed=5), downsample_mask(points, seed=6))

    def test_keeps_input_order(self):
        points = _clustered_cloud()
        np.testing.assert_array_equal(downsample_points(points), points[downsample_mask(points)])

    def test_sparse_cloud_unchanged_and_duplicates_collapse(self):
        grid = _grid(5)
        np.testing.assert_array_equal(downsample_points(grid, voxel=0.9), grid)
        assert downsample_points(np.repeat(grid, 40, axis=0), voxel=0.9).shape == grid.shape

    @pytest.mark.parametrize("n", [1, 2, 50])
    def test_cardinality(self, n):
        assert downsample_points(np.zeros((n, 3))).shape == (1, 3)
        assert downsample_mask(np.zeros((n, 3))).shape == (n,)

    def test_bad_input_raises(self):
        with pytest.raises(ValueError, match="points: empty point set"):
            downsample_points(np.zeros((0, 3)))
        with pytest.raises(ValueError, match="points: expected finite values"):
            downsample_points(np.array([[0.0, np.inf, 0.0]]))
        with pytest.raises(ValueError, match="voxel: expected a positive"):
            downsample_points(np.zeros((3, 3)), voxel=-1.0)


class TestDTUScores:
    def test_shifted_grid(self):
        gt = _grid(10, spacing=1.0)
        offset = np.array([0.3, -0.2, 0.1])  # every component < half the spacing
        scores = dtu_scores(gt + offset, gt, downsample=None)
        expected = np.linalg.norm(offset)
        assert isinstance(scores, DTUScores)
        assert scores.accuracy == pytest.approx(expected, rel=1e-12)
        assert scores.completeness == pytest.approx(expected, rel=1e-12)
        assert scores.overall == pytest.approx(expected, rel=1e-12)
        assert scores.num_pred == scores.num_gt == scores.num_pred_within == scores.num_gt_within == 1000

    def test_concentric_spheres(self):
        pred, gt = _sphere(3000, 100.0), _sphere(3000, 101.5)
        scores = dtu_scores(pred, gt, downsample=None)
        assert scores.accuracy == pytest.approx(1.5, rel=1e-9)
        assert scores.completeness == pytest.approx(1.5, rel=1e-9)

    def test_partial_coverage_against_brute_force(self):
        rng = np.random.default_rng(0)
        gt = rng.uniform(0, 60, (400, 3))
        pred = np.concatenate([gt[:250] + rng.normal(0, 2.0, (250, 3)), rng.uniform(100, 130, (30, 3))])
        for max_dist in (5.0, 20.0, 1e3):
            acc_d, comp_d = cdist(pred, gt).min(axis=1), cdist(gt, pred).min(axis=1)
            scores = dtu_scores(pred, gt, max_dist=max_dist, downsample=None)
            assert scores.accuracy == pytest.approx(acc_d[acc_d < max_dist].mean(), rel=1e-12)
            assert scores.completeness == pytest.approx(comp_d[comp_d < max_dist].mean(), rel=1e-12)
            assert scores.num_pred_within == int((acc_d < max_dist).sum())
            assert scores.num_gt_within == int((comp_d < max_dist).sum())

    def test_max_dist_cut_off(self):
        gt = _grid(4, spacing=1.0)
        offset = np.array([0.0, 0.0, 0.25])
        outliers = np.array([[50.0, 1.5, 1.5], [1.5, -60.0, 1.5]])
        far_gt = np.array([[200.0, 200.0, 200.0]])
        scores = dtu_scores(np.concatenate([gt + offset, outliers]), np.concatenate([gt, far_gt]), downsample=None)
        assert scores.accuracy == pytest.approx(0.25) and scores.completeness == pytest.approx(0.25)
        assert (scores.num_pred, scores.num_pred_within) == (66, 64)
        assert (scores.num_gt, scores.num_gt_within) == (65, 64)

    def test_distance_equal_to_max_dist_is_dropped(self):
        scores = dtu_scores(np.array([[0.0, 0, 0.5], [20.0, 0, 0]]), np.zeros((1, 3)), downsample=None)
        assert scores.accuracy == pytest.approx(0.5) and scores.num_pred_within == 1

    def test_obs_mask_selects_points_for_accuracy_only(self):
        gt = np.array([[0.0, 0, 0], [10.0, 0, 0]])
        pred = np.array([[0.0, 0, 1.0], [10.0, 0, 3.0]])
        volume = np.zeros((3, 1, 1), dtype=bool)
        volume[0] = True  # only the voxel around x = 0
        mask = ObservationMask(volume, np.array([0.0, 0.0, 0.0]), 5.0)
        scores = dtu_scores(pred, gt, downsample=None, obs_mask=mask)
        assert scores.accuracy == pytest.approx(1.0) and scores.num_pred == 1
        assert scores.completeness == pytest.approx(2.0) and scores.num_gt == 2

    def test_gt_plane_selects_points_for_completeness(self):
        gt = np.array([[0.0, 0, 1.0], [0.0, 0, -1.0]])
        pred = np.array([[0.0, 0, 1.5], [0.0, 0, -4.0]])
        scores = dtu_scores(pred, gt, downsample=None, gt_plane=np.array([0.0, 0.0, 1.0, 0.0]))
        assert scores.completeness == pytest.approx(0.5) and scores.num_gt == 1
        assert scores.accuracy == pytest.approx((0.5 + 3.0) / 2)  # measured against all gt points

    def test_downsample_first(self):
        pred, gt = _clustered_cloud(1), _clustered_cloud(2)
        expected = dtu_scores(downsample_points(pred, voxel=0.2, seed=4), gt, downsample=None)
        assert dtu_scores(pred, gt, downsample=0.2, seed=4) == expected
        assert expected.num_pred < len(pred)

    def test_bad_input_raises(self):
        pts = _grid(3)
        with pytest.raises(ValueError, match="pred: empty point set"):
            dtu_scores(np.zeros((0, 3)), pts)
        with pytest.raises(ValueError, match="gt: empty point set"):
            dtu_scores(pts, np.zeros((0, 3)))
        with pytest.raises(ValueError, match="gt: expected finite values"):
            dtu_scores(pts, np.array([[np.nan, 0.0, 0.0]]))
        with pytest.raises(ValueError, match="pred: expected 2 dims"):
            dtu_scores(np.zeros(3), pts)
        with pytest.raises(ValueError, match="max_dist: expected a positive"):
            dtu_scores(pts, pts, max_dist=0.0)
        with pytest.raises(ValueError, match="downsample: expected a positive"):
            dtu_scores(pts, pts, downsample=0.0)
        with pytest.raises(ValueError, match="pred: no point closer than max_dist"):
            dtu_scores(pts + 100.0, pts, downsample=None)
        empty_mask = ObservationMask(np.zeros((2, 2, 2), dtype=bool), np.zeros(3), 1.0)
        with pytest.raises(ValueError, match="pred: no point inside obs_mask"):
            dtu_scores(pts, pts, obs_mask=empty_mask)
        with pytest.raises(ValueError, match="gt: no point above gt_plane"):
            dtu_scores(pts, pts, gt_plane=np.array([0.0, 0.0, 1.0, -100.0]))
        with pytest.raises(ValueError, match="gt_plane: expected 4 finite values"):
            dtu_scores(pts, pts, gt_plane=np.ones(3))


class TestFScore:
    def test_hand_built(self):
        gt = np.array([[0.0, 0, 0], [10.0, 0, 0], [20.0, 0, 0], [30.0, 0, 0]])
        pred = np.array([[0.0, 0, 0.5], [10.0, 0, 2.0], [100.0, 0, 0]])
        result = fscore(pred, gt, threshold=1.0)
        assert isinstance(result, FScore)
        assert result.precision == pytest.approx(1 / 3)
        assert result.recall == pytest.approx(1 / 4)
        assert result.fscore == pytest.approx(2 / 7)
        wide = fscore(pred, gt, threshold=2.5)
        assert (wide.precision, wide.recall) == pytest.approx((2 / 3, 1 / 2))

    def test_threshold_is_strict_and_zero_when_nothing_matches(self):
        gt, pred = np.zeros((1, 3)), np.array([[0.0, 0.0, 0.5]])
        assert fscore(pred, gt, threshold=0.5) == (0.0, 0.0, 0.0)
        assert fscore(pred, gt, threshold=0.5000001) == (1.0, 1.0, 1.0)

    def test_concentric_spheres(self):
        pred, gt = _sphere(2000, 10.0), _sphere(2000, 10.2)
        assert fscore(pred, gt, threshold=0.19).fscore == 0.0
        assert fscore(pred, gt, threshold=0.21).fscore == pytest.approx(1.0)

    def test_against_brute_force(self):
        rng = np.random.default_rng(3)
        pred, gt = rng.uniform(0, 10, (300, 3)), rng.uniform(0, 10, (250, 3))
        dist = cdist(pred, gt)
        precision, recall = (dist.min(axis=1) < 0.8).mean(), (dist.min(axis=0) < 0.8).mean()
        result = fscore(pred, gt, threshold=0.8)
        assert (result.precision, result.recall) == pytest.approx((precision, recall))
        assert result.fscore == pytest.approx(2 * precision * recall / (precision + recall))

    def test_bad_input_raises(self):
        pts = _grid(2)
        with pytest.raises(ValueError, match="pred: empty point set"):
            fscore(np.zeros((0, 3)), pts, threshold=1.0)
        with pytest.raises(ValueError, match="gt: expected shape"):
            fscore(pts, np.zeros((4, 4)), threshold=1.0)
        with pytest.raises(ValueError, match="pred: expected finite values"):
            fscore(np.full((1, 3), np.nan), pts, threshold=1.0)
        with pytest.raises(ValueError, match="threshold: expected a positive"):
            fscore(pts, pts, threshold=-0.1)


@pytest.mark.slow
def test_million_point_cloud():
    rng = np.random.default_rng(0)
    n = 2_000_000
    xy = rng.uniform(0, 140, (n, 2))
    pred = np.c_[xy, 5 * np.sin(xy[:, 0] / 10) + rng.normal(0, 0.05, n)]
    gt = downsample_points(pred[: n // 4] + 0.05, seed=1)
    scores = dtu_scores(pred, gt)
    assert scores.num_pred < n and 0 < scores.accuracy < 1 and 0 < scores.completeness < 1
