"""Extract the FMT test fixture ``fmt.npz`` from the official TransMVSNet reference run.

Reads ``shared/reference/transmvsnet_official_v3_128x160/`` (checkpoint.ckpt, intermediates.npz)
and writes, next to this script, only what ``tests/geomvs_models/test_fmt.py`` needs:

- ``param.<name>``: every ``FMT_with_pathway.*`` state_dict tensor, the prefix stripped;
- ``raw_stage{1,2,3}_view0``: FeatureNet outputs of the reference view, ``(1, C, H, W)``;
- ``fmt_stage{1,2,3}_view0``: the official FMT / pathway outputs for that view.

Run once from the repository root: ``python tests/data/transmvsnet_reference/make_fmt_fixture.py``
(optionally with the reference folder as the first argument).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

PREFIX = "FMT_with_pathway."
DEFAULT_REFERENCE = Path(__file__).resolve().parents[4] / "shared/reference/transmvsnet_official_v3_128x160"


def main(reference: Path = DEFAULT_REFERENCE) -> None:
    ckpt_path, inter_path = reference / "checkpoint.ckpt", reference / "intermediates.npz"
    for path in (ckpt_path, inter_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: the official reference file is missing")
    state = torch.load(ckpt_path, map_location="cpu", weights_only=True)["model"]
    arrays = {f"param.{k[len(PREFIX):]}": v.numpy() for k, v in state.items() if k.startswith(PREFIX)}
    inter = np.load(inter_path)
    for s in (1, 2, 3):
        arrays[f"raw_stage{s}_view0"] = inter[f"feat_raw_stage{s}_view0"]
    arrays["fmt_stage1_view0"] = inter["feat_fmt_stage1"][:1]
    arrays["fmt_stage2_view0"] = inter["feat_fmt_stage2_view0"]
    arrays["fmt_stage3_view0"] = inter["feat_fmt_stage3_view0"]
    out = Path(__file__).resolve().parent / "fmt.npz"
    np.savez_compressed(out, **arrays)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB, {len(arrays)} arrays)")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_REFERENCE)
