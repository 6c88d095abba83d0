"""The shipped TransMVSNet weights: official layout, model card, and the README's demo scores."""

from __future__ import annotations

import json

import pytest
import torch

from geomvs_models import TransMVSNet
from geomvs_models.inference import SHIPPED_CHECKPOINT, load_transmvsnet, shipped_checkpoint

CARD = SHIPPED_CHECKPOINT.parent / "MODEL_CARD.md"


def test_official_layout_and_model_card():
    path = shipped_checkpoint()
    assert path.stat().st_size < 8 * 2**20  # a few MB: the model alone, no optimiser state
    payload = torch.load(path, weights_only=True)
    assert set(payload) == {"model"}
    TransMVSNet().load_state_dict(payload["model"], strict=True)
    card = CARD.read_text()
    assert "not the published DTU model" in card
    assert "geomvs train" in card and "experiments/synthetic_transmvsnet.sh" in card


def test_demo_default_scores_match_the_readme(tmp_path, capsys):
    """``geomvs demo`` on its defaults, learned model only: the numbers the README prints."""
    from geomvs.apps.cli import main

    assert main(["demo", "--out", str(tmp_path), "--methods", "transmvsnet", "--quiet"]) == 0
    scores = json.loads((tmp_path / "scores.json").read_text())["methods"]["transmvsnet"]
    readme = (SHIPPED_CHECKPOINT.parents[2] / "README.md").read_text()
    row = next(line for line in readme.splitlines() if line.strip().startswith("transmvsnet "))
    mae, within, rmse, points, accuracy, completeness, overall = (float(v) for v in row.split()[1:8])
    assert scores["depth"]["mae"] == pytest.approx(mae, abs=0.05)
    assert scores["depth"]["within_interval"]["2.0"] == pytest.approx(within, abs=0.2)
    assert scores["point_cloud"]["overall"] == pytest.approx(overall, abs=0.01)
    assert load_transmvsnet().training is False
