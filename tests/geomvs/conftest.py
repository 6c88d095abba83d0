"""The geometry package's tests run without network code: installed plugins (``geomvs_models``) stay out."""

import pytest

from geomvs.apps import estimators


@pytest.fixture(autouse=True)
def _without_plugins(monkeypatch):
    monkeypatch.setattr(estimators, "entry_points", lambda group: ())
