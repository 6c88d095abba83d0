"""A tiny synthetic DTU training set and the options of a short CPU run on it."""

from __future__ import annotations

import pytest

from geomvs.data import write_synthetic_dtu
from geomvs_models.training import TrainConfig

CROP = (64, 64)  # the model needs multiples of 32


@pytest.fixture(scope="session")
def synthetic(tmp_path_factory):
    return write_synthetic_dtu(tmp_path_factory.mktemp("dtu"), scans=(1,), num_views=5, train_size=CROP,
                               raw_size=(128, 160), num_points=5000)


@pytest.fixture
def make_config(synthetic):
    """``make_config(out, **options)``: a :class:`TrainConfig` of one epoch of 3-view 64x64 crops on the CPU."""

    def make(out, **options) -> TrainConfig:
        defaults = dict(epochs=1, batch_size=1, nviews=3, crop_size=CROP, seed=3, device="cpu", progress=False)
        return TrainConfig(synthetic.training_root, synthetic.train_list, out, **{**defaults, **options})

    return make
