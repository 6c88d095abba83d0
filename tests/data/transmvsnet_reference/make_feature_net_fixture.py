"""Extract the FeatureNet part of the official TransMVSNet reference into ``feature_net.npz``.

Run once, from the repository root, where ``../shared/reference`` (or ``/work/shared/reference``) exists:

    python tests/data/transmvsnet_reference/make_feature_net_fixture.py

The tests only read the small ``.npz`` it writes:

- ``param/<key>``: every ``feature.*`` state_dict entry of ``checkpoint.ckpt``, prefix stripped, in
  state_dict order (``keys`` lists that order); float32 (``num_batches_tracked``: int64);
- ``image_u8``: view 0 of ``inputs.npz`` ``imgs`` as uint8, ``(1, 3, 128, 160)``; ``u8 / 255`` in float32
  reproduces the reference input bit for bit (checked here);
- ``stage1``, ``stage2``: ``feat_raw_stage{1,2}_view0``, ``(1, 32, 32, 40)`` and ``(1, 16, 64, 80)``;
- ``stage3_sub2``: ``feat_raw_stage3_view0[..., ::2, ::2]``, ``(1, 8, 64, 80)``: every other row and
  column of the full-resolution output, to keep the file small.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
CANDIDATES = [
    HERE.parents[2] / ".." / "shared" / "reference" / "transmvsnet_official_v3_128x160",
    Path("/work/shared/reference/transmvsnet_official_v3_128x160"),
]


def main() -> None:
    source = next((path for path in CANDIDATES if (path / "checkpoint.ckpt").is_file()), None)
    if source is None:
        sys.exit(f"reference not found in any of {[str(p) for p in CANDIDATES]}")
    state = torch.load(source / "checkpoint.ckpt", map_location="cpu", weights_only=True)["model"]
    prefix = "feature."
    params = {key[len(prefix):]: value.numpy() for key, value in state.items() if key.startswith(prefix)}

    images = np.load(source / "inputs.npz")["imgs"][:, 0]
    image_u8 = np.round(images * 255).astype(np.uint8)
    if not np.array_equal(image_u8.astype(np.float32) / np.float32(255), images):
        sys.exit("view 0 is not exactly uint8 / 255; store it as float32 instead")

    inter = np.load(source / "intermediates.npz")
    arrays = {f"param/{key}": value for key, value in params.items()}
    arrays["keys"] = np.array(list(params))
    arrays["image_u8"] = image_u8
    arrays["stage1"] = inter["feat_raw_stage1_view0"].astype(np.float32)
    arrays["stage2"] = inter["feat_raw_stage2_view0"].astype(np.float32)
    arrays["stage3_sub2"] = np.ascontiguousarray(inter["feat_raw_stage3_view0"][..., ::2, ::2]).astype(np.float32)
    out = HERE / "feature_net.npz"
    np.savez_compressed(out, **arrays)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB, {len(params)} parameters)")


if __name__ == "__main__":
    main()
