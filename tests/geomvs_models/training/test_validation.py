"""Validation: the finest stage's depth against the ground truth, pixels pooled over the samples."""

from __future__ import annotations

import torch
from torch.utils.data import default_collate

from geomvs.data import DTUTrainDataset
from geomvs_models.training import read_log, train, validate

CROP = (64, 64)


def test_validation_scores_the_finest_stage(synthetic, make_config, tmp_path):
    # 5 samples (5 views x 1 light), 2 per epoch-step: 2 epochs of 2 steps, validation after each epoch
    result = train(make_config(tmp_path, epochs=2, batch_size=2, lights=(0,), val_scans=synthetic.train_list,
                               val_light=0, val_max_samples=2))
    entries = read_log(tmp_path / "val.jsonl")
    assert [(entry["epoch"], entry["step"]) for entry in entries] == [(0, 2), (1, 4)]
    assert all(entry["samples"] == 2 and entry["num_valid"] > 0 and entry["mae"] > 0 for entry in entries)
    # validate() pools pixels: a model that returns the ground truth scores 0
    dataset = DTUTrainDataset(synthetic.training_root, synthetic.train_list, nviews=3, crop_size=CROP, lights=(0,))

    class Oracle(torch.nn.Module):
        def forward(self, imgs, proj_matrices, depth_values):
            return {"depth": self.truth}

    oracle = Oracle()
    oracle.truth = default_collate([dataset[0]])["depth"]["stage3"]
    scores = validate(oracle, torch.utils.data.Subset(dataset, [0]))
    assert scores["mae"] == 0 and scores["within_threshold"][2.0] == 100.0
    assert result.steps == 4
