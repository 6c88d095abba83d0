import math

import numpy as np
import pytest
import torch

from geomvs.io import ViewPair, read_pair_txt, write_pair_txt
from geomvs.view_selection import select_views, view_selection_scores


def _naive_scores(points, visible, centres, theta0=5.0, sigma1=1.0, sigma2=10.0):
    """The colmap2mvsnet loop: every view pair, every point both see, one Gaussian each."""
    num_views = len(centres)
    out = np.zeros((num_views, num_views))
    for i in range(num_views):
        for j in range(num_views):
            if i == j:
                continue
            for p in range(len(points)):
                if not (visible[p][i] and visible[p][j]):
                    continue
                a = [centres[i][k] - points[p][k] for k in range(3)]
                b = [centres[j][k] - points[p][k] for k in range(3)]
                dot = sum(x * y for x, y in zip(a, b))
                cos = dot / math.sqrt(sum(x * x for x in a)) / math.sqrt(sum(x * x for x in b))
                theta = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
                sigma = sigma1 if theta <= theta0 else sigma2
                out[i, j] += math.exp(-((theta - theta0) ** 2) / (2 * sigma**2))
    return out


def _scene(num_points, num_views, seed=0, density=0.5):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1, 1, (num_points, 3)) + [0, 0, 10]
    angles = rng.uniform(-0.6, 0.6, num_views)
    centres = np.stack([10 * np.sin(angles), rng.uniform(-1, 1, num_views), 10 - 10 * np.cos(angles)], axis=1)
    visible = rng.random((num_points, num_views)) < density
    return points, visible, centres


def test_hand_computed_two_views():
    centres = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    # A point on the z axis at distance z sees the baseline under 2 * atan(1 / z).
    angles = [5.0, 15.0, 3.0, 40.0]
    points = np.array([[0.0, 0.0, 1.0 / math.tan(math.radians(a / 2))] for a in angles])
    visibility = [[0, 1], [1, 0], [0, 1], [0]]  # the 40-degree point is seen by view 0 only
    scores = view_selection_scores(points, visibility, centres)
    expected = 1.0 + math.exp(-100 / 200) + math.exp(-4 / 2)
    np.testing.assert_allclose(scores, [[0.0, expected], [expected, 0.0]], rtol=1e-12)


@pytest.mark.parametrize("num_points,num_views", [(1, 2), (7, 3), (40, 5), (60, 9)])
def test_matches_naive_loop(num_points, num_views):
    points, visible, centres = _scene(num_points, num_views, seed=num_points)
    scores = view_selection_scores(points, visible, centres)
    assert scores.shape == (num_views, num_views) and scores.dtype == np.float64
    np.testing.assert_allclose(scores, _naive_scores(points, visible, centres), rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(np.diag(scores), 0.0)
    np.testing.assert_array_equal(scores, scores.T)


def test_options_match_naive_loop():
    points, visible, centres = _scene(30, 4, seed=5, density=0.8)
    options = {"theta0": 12.0, "sigma1": 3.0, "sigma2": 6.0}
    np.testing.assert_allclose(
        view_selection_scores(points, visible, centres, **options),
        _naive_scores(points, visible, centres, **options),
        rtol=1e-10,
    )


def test_visibility_forms_agree():
    points, visible, centres = _scene(50, 6, seed=2)
    tracks = [np.flatnonzero(row)[::-1] for row in visible]  # any order
    with_repeats = [np.r_[t, t] for t in tracks]
    reference = view_selection_scores(points, visible, centres)
    np.testing.assert_allclose(view_selection_scores(points, tracks, centres), reference, rtol=1e-12)
    np.testing.assert_allclose(view_selection_scores(points, with_repeats, centres), reference, rtol=1e-12)
    np.testing.assert_allclose(
        view_selection_scores(torch.from_numpy(points), torch.from_numpy(visible), torch.from_numpy(centres)),
        reference,
        rtol=1e-12,
    )
    lists = [[int(v) for v in t] for t in tracks]
    np.testing.assert_allclose(view_selection_scores(points.tolist(), lists, centres.tolist()), reference, rtol=1e-12)


def test_no_covisible_points():
    centres = np.eye(3)
    scores = view_selection_scores(np.zeros((2, 3)) + 5, [[0], []], centres)
    np.testing.assert_array_equal(scores, np.zeros((3, 3)))
    np.testing.assert_array_equal(view_selection_scores(np.zeros((0, 3)), [], centres), np.zeros((3, 3)))


@pytest.mark.parametrize(
    "points,visibility,centres,kwargs,message",
    [
        (np.zeros((2, 2)), [[0], [0]], np.ones((2, 3)), {}, "points: expected shape"),
        (np.zeros((2, 3)), [[0], [0]], np.ones((2, 4)), {}, "camera_centers: expected shape"),
        (np.zeros((2, 3)), [[0]], np.ones((2, 3)), {}, r"visibility: expected one view list per point \(2\)"),
        (np.zeros((2, 3)), [[0], [2]], np.ones((2, 3)), {}, r"visibility: expected view indices in \[0, 2\)"),
        (np.zeros((2, 3)), [[0], [-1]], np.ones((2, 3)), {}, r"visibility: expected view indices in \[0, 2\)"),
        (np.zeros((2, 3)), [[0.0], [1.0]], np.ones((2, 3)), {}, "visibility: expected integer view indices"),
        (np.zeros((2, 3)), np.ones((2, 3), bool), np.ones((2, 3)), {}, "visibility: dimension V is 3"),
        (np.zeros((2, 3)), np.ones((2, 2)), np.ones((2, 3)), {}, "visibility: a 2-D array must be a bool"),
        (np.full((2, 3), np.nan), [[0], [1]], np.ones((2, 3)), {}, "points: expected finite"),
        (np.zeros((2, 3)), [[0], [1]], np.ones((2, 3)), {"sigma1": 0.0}, "sigma1: expected a positive"),
        (np.zeros((2, 3)), [[0], [1]], np.ones((2, 3)), {"sigma2": -1.0}, "sigma2: expected a positive"),
        (np.zeros((2, 3)), [[0], [1]], np.ones((2, 3)), {"theta0": math.nan}, "theta0: expected a finite"),
        (np.ones((2, 3)), [[0, 1], [1]], np.ones((2, 3)), {}, "points: point 0 lies on the centre of camera 0"),
    ],
)
def test_scores_reject(points, visibility, centres, kwargs, message):
    with pytest.raises(ValueError, match=message):
        view_selection_scores(points, visibility, centres, **kwargs)


def _naive_select(scores, num_sources):
    out = []
    for ref in range(len(scores)):
        candidates = [(-scores[ref][v], v) for v in range(len(scores)) if v != ref and scores[ref][v] > 0]
        chosen = sorted(candidates)[:num_sources]
        out.append((ref, [v for _, v in chosen], [-s for s, _ in chosen]))
    return out


@pytest.mark.parametrize("num_views,num_sources", [(1, 10), (3, 1), (6, 3), (12, 10)])
def test_select_views_matches_naive(num_views, num_sources):
    rng = np.random.default_rng(num_views)
    scores = rng.integers(0, 4, (num_views, num_views)).astype(float)  # many ties and zeros
    scores = scores + scores.T
    np.fill_diagonal(scores, 7.0)  # the reference itself must never be picked
    got = select_views(scores, num_sources=num_sources)
    assert len(got) == num_views and all(isinstance(e, ViewPair) for e in got)
    assert [tuple(e) for e in got] == _naive_select(scores.tolist(), num_sources)
    for entry in got:
        assert len(entry.src_views) <= num_sources and entry.ref_view not in entry.src_views


def test_select_views_example():
    scores = np.array([[0.0, 2.0, 5.0, 0.0], [2.0, 0.0, 1.0, 1.0], [5.0, 1.0, 0.0, -3.0], [0.0, 1.0, -3.0, 0.0]])
    got = select_views(torch.from_numpy(scores), num_sources=2)
    assert got == [
        ViewPair(0, [2, 1], [5.0, 2.0]),
        ViewPair(1, [0, 2], [2.0, 1.0]),
        ViewPair(2, [0, 1], [5.0, 1.0]),
        ViewPair(3, [1], [1.0]),
    ]


def test_scores_to_pair_file(tmp_path):
    points, visible, centres = _scene(80, 7, seed=9)
    pairs = select_views(view_selection_scores(points, visible, centres), num_sources=4)
    path = tmp_path / "pair.txt"
    write_pair_txt(path, pairs)
    assert read_pair_txt(path) == pairs


@pytest.mark.parametrize(
    "scores,num_sources,message",
    [
        (np.zeros((2, 3)), 1, r"scores: dimension V is 3"),
        (np.zeros(3), 1, r"scores: expected 2 dims"),
        (np.full((2, 2), np.inf), 1, r"scores: expected finite"),
        (np.zeros((2, 2)), 0, r"num_sources: expected a positive integer"),
        (np.zeros((2, 2)), 2.5, r"num_sources: expected a positive integer"),
    ],
)
def test_select_views_reject(scores, num_sources, message):
    with pytest.raises(ValueError, match=message):
        select_views(scores, num_sources=num_sources)
