"""The loss-curve picture."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np

from geomvs_models.training import loss_curve_image, save_loss_curve


def test_loss_curve_image():
    image = loss_curve_image([3.0, 2.0, 1.0], height=50, width=100, margin=5)
    assert image.shape == (50, 100, 3) and image.dtype == np.uint8
    curve = np.all(image == (30, 60, 200), axis=-1)
    # the first point (highest loss) is top left, the last bottom right
    assert curve[5, 5] and curve[50 - 5 - 1, 100 - 5 - 1]
    assert loss_curve_image([]).shape == (240, 480, 3)


def test_non_finite_losses_are_left_out():
    np.testing.assert_array_equal(loss_curve_image([3.0, float("nan"), 2.0, float("inf"), 1.0]),
                                  loss_curve_image([3.0, 2.0, 1.0]))


def test_save_loss_curve_writes_the_image_as_png(tmp_path):
    losses = [5.0, 4.0, 4.5, 2.0]
    save_loss_curve(tmp_path / "curve.png", losses)
    np.testing.assert_array_equal(iio.imread(tmp_path / "curve.png"), loss_curve_image(losses))
