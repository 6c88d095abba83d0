"""Pictures: colour maps, PNG writing, point-cloud rendering."""

import numpy as np
import pytest
import torch
from skimage.io import imread

from geomvs.apps.visualize import colorize, depth_preview, render_points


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


def test_depth_preview_writes_a_png(tmp_path):
    depth_preview(tmp_path / "d.png", torch.rand(6, 9))
    assert imread(tmp_path / "d.png").shape == (6, 9, 3)


def test_render_points_projects_and_keeps_the_nearest():
    k = torch.tensor([[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]])
    e = torch.eye(4)
    # Two points on the ray of pixel (u, v) = (6, 5): the nearer one (red) must win.
    points = np.array([[0.2 * 2, 0.2 * 2, 2.0], [0.2 * 1, 0.2 * 1, 1.0], [0.0, 0.0, -1.0]])
    colors = np.array([[0, 0, 255], [255, 0, 0], [0, 255, 0]], dtype=np.uint8)
    image = render_points(points, colors, k, e, 8, 10)
    assert tuple(image[5, 6]) == (255, 0, 0)
    assert image.sum() == 255  # the point behind the camera is not drawn
    with pytest.raises(ValueError, match="points, colors"):
        render_points(points, colors[:2], k, e, 8, 10)
