"""The README's main job, end to end on a tiny configuration."""

import json

import numpy as np
import trimesh

from geomvs.cli import main
from geomvs.io import read_pfm


def test_demo_writes_every_output_and_sane_scores(tmp_path, capsys):
    out = tmp_path / "demo"
    code = main(["demo", "--out", str(out), "--num-views", "4", "--height", "64", "--width", "80",
                 "--num-depths", "48", "--num-sources", "2", "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "accuracy" in printed and "MAE" in printed
    scores = json.loads((out / "scores.json").read_text())
    assert scores["fused_points"] > 1000
    assert 0 < scores["point_cloud"]["accuracy"] < 20 and 0 < scores["point_cloud"]["completeness"] < 20
    assert scores["depth"]["num_valid"] == 4 * 64 * 80
    depth = read_pfm(out / "depth" / "00000000.pfm")
    assert depth.shape == (64, 80) and np.isfinite(depth).all()
    cloud = trimesh.load(out / "fused.ply")
    assert len(cloud.vertices) == scores["fused_points"]
    previews = sorted(p.name for p in (out / "preview").iterdir())
    assert previews == [f"{v:08d}.png" for v in range(4)] + ["fused_cloud.png"]
    assert (out / "pair.txt").read_text().startswith("4\n")
