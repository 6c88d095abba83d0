"""Pictures: robust ranges, depth / confidence / error panels, drawing with colorbars, atomic PNG files."""

from concurrent.futures import ThreadPoolExecutor

import matplotlib
import matplotlib.colors
import numpy as np
import pytest
import torch
from skimage.io import imread

from geomvs.apps import visualize
from geomvs.apps.rendering import render_points
from geomvs.apps.visualize import (
    CONFIDENCE_CMAP,
    DEPTH_CMAP,
    ERROR_CMAP,
    Panel,
    cloud_panels,
    colorize,
    depth_errors,
    depth_panels,
    error_panels,
    render_panels,
    robust_range,
    save_panels,
    stage_confidence_panels,
)
from geomvs.cameras import scale_intrinsics
from geomvs.metrics import depth_metrics


def _scene(height=12, width=16, seed=0):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth = rng.uniform(400.0, 900.0, (height, width))
    depth[0, :3] = [np.nan, 0.0, -5.0]  # invalid estimates
    confidence = rng.uniform(0.0, 1.0, (height, width))
    return image, depth, confidence


def test_colorize_orders_values_and_blacks_out_the_mask():
    values = np.array([[0.0, 0.5, 1.0, 7.0]])
    mask = np.array([[True, True, True, False]])
    rgb = colorize(values, mask=mask, vmin=0.0, vmax=1.0)
    assert rgb.shape == (1, 4, 3) and rgb.dtype == np.uint8
    assert (rgb[0, 3] == 0).all()
    brightness = rgb[0, :3].astype(int).sum(axis=1)
    assert brightness[0] < brightness[1] < brightness[2]
    with pytest.raises(ValueError, match="mask"):
        colorize(values, mask=mask[:, :2])


def test_robust_range_is_the_percentiles_of_the_valid_pixels():
    rng = np.random.default_rng(1)
    values = rng.normal(size=(20, 30))
    values[0, 0], values[1, 1] = np.nan, np.inf
    mask = rng.uniform(size=values.shape) > 0.3
    keep = mask & np.isfinite(values)
    assert robust_range(values, mask) == pytest.approx(tuple(np.percentile(values[keep], [2, 98])))
    assert robust_range(torch.from_numpy(values), percentiles=(5, 50)) == pytest.approx(
        tuple(np.percentile(values[np.isfinite(values)], [5, 50])))
    assert robust_range(np.full((2, 2), np.nan)) == (0.0, 1.0)


def test_depth_panels_robust_range_units_and_a_confidence_colormap_of_its_own():
    image, depth, confidence = _scene()
    panels = depth_panels(image, torch.from_numpy(depth), confidence, units="mm")
    assert [p.title for p in panels] == ["image", "depth", "confidence"]
    assert panels[0].values.dtype == np.uint8 and panels[0].values.shape == (12, 16, 3)
    shown = panels[1].values
    assert shown.shape == (12, 16) and np.isnan(shown[0, :3]).all() and np.isfinite(shown[0, 3:]).all()
    valid = depth[np.isfinite(depth) & (depth > 0)]
    assert (panels[1].vmin, panels[1].vmax) == pytest.approx(tuple(np.percentile(valid, [2, 98])))
    assert panels[1].label == "depth (mm)" and panels[1].cmap == DEPTH_CMAP
    assert panels[2].cmap == CONFIDENCE_CMAP != DEPTH_CMAP
    assert (panels[2].vmin, panels[2].vmax) == (0.0, 1.0)
    explicit = depth_panels(image, depth, confidence, units="m", vmin=100.0, vmax=200.0)[1]
    assert (explicit.vmin, explicit.vmax, explicit.label) == (100.0, 200.0, "depth (m)")
    masked = depth_panels(image, depth, confidence, units="mm", mask=depth > 600)[1]
    assert np.isnan(masked.values[depth <= 600]).all()
    assert masked.vmin == pytest.approx(np.percentile(depth[depth > 600], 2))
    with pytest.raises(ValueError, match="confidence"):
        depth_panels(image, depth, confidence[:, :5], units="mm")


def test_stage_confidence_panels_show_each_stage_at_its_own_pixels():
    rng = np.random.default_rng(3)
    stages = [rng.uniform(0, 1, (3, 4)), torch.from_numpy(rng.uniform(0, 1, (6, 8))), rng.uniform(0, 1, (12, 16))]
    written = rng.uniform(0, 1, (12, 16))
    panels = stage_confidence_panels(stages, written)
    assert [p.title for p in panels] == ["stage 1 confidence (3x4)", "stage 2 confidence (6x8)",
                                         "stage 3 confidence (12x16)", "confidence written (12x16)"]
    for panel, stage, factor in zip(panels, stages, (4, 2, 1)):
        naive = np.array([[np.asarray(stage)[y // factor, x // factor] for x in range(16)] for y in range(12)])
        assert np.array_equal(panel.values, naive)
        assert (panel.cmap, panel.vmin, panel.vmax, panel.label) == (CONFIDENCE_CMAP, 0.0, 1.0, "confidence")
    assert np.array_equal(panels[-1].values, written)
    with pytest.raises(ValueError, match=r"stage_confidences\[0\].*\(5, 4\)"):
        stage_confidence_panels([rng.uniform(0, 1, (5, 4))], written)
    with pytest.raises(ValueError, match="confidence"):
        stage_confidence_panels(stages, written[None])


def test_depth_errors_against_a_naive_loop_and_depth_metrics():
    rng = np.random.default_rng(2)
    gt = rng.uniform(500.0, 900.0, (9, 11))
    est = gt + rng.normal(0.0, 8.0, gt.shape)
    est[0, 0], est[0, 1] = np.nan, np.inf
    mask = rng.uniform(size=gt.shape) > 0.2
    mask[0, :2] = True
    errors = depth_errors(est, gt, mask, interval=4.0, multiple=2.0)
    for y in range(9):
        for x in range(11):
            if not mask[y, x]:
                assert np.isnan(errors.abs_error[y, x]) and not errors.within[y, x]
                continue
            expected = abs(est[y, x] - gt[y, x]) if np.isfinite(est[y, x]) else np.inf
            assert errors.abs_error[y, x] == expected
            assert errors.within[y, x] == (expected <= 8.0)
    metric = depth_metrics(torch.from_numpy(est), torch.from_numpy(gt), torch.from_numpy(mask), interval=4.0)
    assert 100.0 * errors.within.sum() / mask.sum() == pytest.approx(metric.within_interval[2.0])


def test_error_panels_share_the_ground_truths_range_and_show_the_errors():
    image, gt, confidence = _scene(seed=3)
    gt = np.abs(np.nan_to_num(gt)) + 500.0
    est = gt + np.random.default_rng(4).normal(0.0, 10.0, gt.shape)
    mask = np.ones(gt.shape, bool)
    mask[:, :4] = False
    panels = error_panels(image, gt, est, confidence, mask=mask, interval=5.0, units="mm")
    assert len(panels) == 6
    truth, estimate, conf, error, within = panels[1:]
    expected_range = tuple(np.percentile(gt[mask], [2, 98]))
    assert (truth.vmin, truth.vmax) == pytest.approx(expected_range)
    assert (estimate.vmin, estimate.vmax) == (truth.vmin, truth.vmax)
    assert np.isnan(truth.values[~mask]).all() and np.isfinite(estimate.values).all()
    naive = np.where(mask, np.abs(est - gt), np.nan)
    np.testing.assert_array_equal(error.values, naive)
    assert (error.vmin, error.vmax) == pytest.approx((0.0, np.percentile(naive[mask], 98)))
    assert error.label == "error (mm)" and f"MAE {np.abs(est - gt)[mask].mean():.3g} mm" in error.title
    np.testing.assert_array_equal(within.values, np.where(mask, (np.abs(est - gt) <= 10.0).astype(float), np.nan))
    assert f"{100 * (np.abs(est - gt)[mask] <= 10.0).mean():.1f}%" in within.title
    assert len({DEPTH_CMAP, conf.cmap, error.cmap}) == 3 and error.cmap == ERROR_CMAP


def _close(picture: np.ndarray, rgb) -> int:
    """How many pixels of ``picture`` have the colour ``rgb`` (up to rounding)."""
    return int((np.abs(picture.astype(int) - np.asarray(rgb, int)).max(axis=-1) <= 2).sum())


def test_render_panels_draws_each_map_in_its_colormap_at_the_datas_resolution():
    half = np.full((40, 80), 0.5)
    half_nan = half.copy()
    half_nan[:, :40] = np.nan
    panels = [Panel("depth", half, DEPTH_CMAP, 0.0, 1.0, "depth (mm)"),
              Panel("confidence", half_nan, CONFIDENCE_CMAP, 0.0, 1.0, "confidence"),
              Panel("image", np.zeros((40, 80, 3), np.uint8))]
    picture = render_panels(panels)
    assert picture.dtype == np.uint8 and picture.ndim == 3 and picture.shape[2] == 3
    # 80 pixels wide is shown twice as large (160, the narrowest panel), so each panel covers 160 x 80 pixels.
    assert 3 * 160 < picture.shape[1] < 3 * 160 + 200 and 80 < picture.shape[0] < 80 + 120
    depth_colour = matplotlib.colormaps[DEPTH_CMAP](0.5, bytes=True)[:3]
    confidence_colour = matplotlib.colormaps[CONFIDENCE_CMAP](0.5, bytes=True)[:3]
    area = 160 * 80  # less the frame drawn over its border, plus a few pixels of the colorbar
    assert 0.9 * area < _close(picture, depth_colour) < 1.1 * area
    assert 0.45 * area < _close(picture, confidence_colour) < 0.55 * area
    no_data = np.round(np.array(matplotlib.colors.to_rgb(visualize._NO_DATA)) * 255)
    assert 0.45 * area < _close(picture, no_data) < 0.55 * area
    big = render_panels([Panel("image", np.zeros((400, 1280, 3), np.uint8))])
    assert big.shape[1] < 640 + 100  # wide data are shown at most 640 pixels wide
    with pytest.raises(ValueError, match=r"panels\[1\]"):
        render_panels([panels[0], Panel("x", np.zeros((5, 5)), DEPTH_CMAP)])


def test_save_panels_writes_the_picture_atomically(tmp_path, monkeypatch):
    image, depth, confidence = _scene()
    panels = depth_panels(image, depth, confidence, units="mm")
    save_panels(tmp_path / "preview.png", panels)
    np.testing.assert_array_equal(imread(tmp_path / "preview.png"), render_panels(panels))
    assert [p.name for p in tmp_path.iterdir()] == ["preview.png"]

    def interrupted(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr("geomvs.io.atomic.os.replace", interrupted)
    with pytest.raises(OSError, match="disk full"):
        save_panels(tmp_path / "other.png", panels)
    assert [p.name for p in tmp_path.iterdir()] == ["preview.png"]  # no half-written file, no temporary


def test_cloud_panels_reference_colours_beside_an_oblique_shaded_view():
    k = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
    e = torch.eye(4)
    u, v = np.meshgrid(np.linspace(-0.4, 0.4, 60), np.linspace(-0.3, 0.3, 45))
    points = np.stack([u.ravel(), v.ravel(), np.full(u.size, 2.0)], axis=1)
    colors = np.random.default_rng(5).integers(0, 256, points.shape, dtype=np.uint8)
    reference, oblique = cloud_panels(points, colors, k, e, 12, 16, scale=2.0)
    assert reference.values.shape == oblique.values.shape == (24, 32, 3)
    k2 = scale_intrinsics(k.double(), 2.0, convention="center")
    np.testing.assert_array_equal(reference.values, render_points(points, colors, k2, e, 24, 32, radius=1))
    shaded = oblique.values
    assert (shaded[..., 0] == shaded[..., 1]).all() and (shaded[..., 1] == shaded[..., 2]).all()
    assert (shaded[12, 16] > 0).all()  # the cloud's centre is seen at the middle of the oblique view
    assert "35° right, 25° up" in oblique.title and "2700 points" in reference.title


def test_pictures_drawn_from_threads_equal_those_drawn_one_by_one():
    rows = [depth_panels(*_scene(seed=seed), units="mm") for seed in range(3)]
    alone = [render_panels(panels) for panels in rows]
    with ThreadPoolExecutor(max_workers=3) as pool:
        together = list(pool.map(render_panels, rows))
    for a, b in zip(alone, together, strict=True):
        np.testing.assert_array_equal(a, b)


def test_cloud_panels_of_an_empty_cloud_are_black():
    # A camera at the world's origin: no centre to turn round but the point ahead of it.
    panels = cloud_panels(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), torch.eye(3), torch.eye(4), 4, 5)
    assert [p.values.shape for p in panels] == [(4, 5, 3)] * 2 and not any(p.values.any() for p in panels)
