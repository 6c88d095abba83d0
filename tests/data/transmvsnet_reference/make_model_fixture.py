"""Copy the official TransMVSNet reference data the model equivalence test needs into this folder.

Run once from a workplace that has ``../shared/reference`` (the tests never read it):

    python tests/data/transmvsnet_reference/make_model_fixture.py [path/to/transmvsnet_official_v3_128x160]
"""

import json
import shutil
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT = HERE.parents[2] / ".." / "shared" / "reference" / "transmvsnet_official_v3_128x160"


def main() -> None:
    source = Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT
    shutil.copyfile(source / "checkpoint.ckpt", HERE / "checkpoint.ckpt")
    inputs = np.load(source / "inputs.npz")
    # The images are uint8 / 255, so uint8 storage is exact and four times smaller.
    images = np.round(inputs["imgs"] * 255).astype(np.uint8)
    assert np.array_equal(images.astype(np.float32) / 255, inputs["imgs"])
    arrays = {k: inputs[k] for k in inputs.files if k != "imgs"}
    np.savez_compressed(HERE / "model_inputs.npz", imgs_uint8=images, **arrays)
    outputs = np.load(source / "outputs.npz")
    intermediates = np.load(source / "intermediates.npz")
    # The logit gaps, and each stage's aggregated similarity (CostRegNet's input) with the stage-1 view
    # weights, for the cost-volume check.
    kept = [k for k in intermediates.files if k.endswith(("logit_gap", "_similarity")) or k == "view_weights_stage1"]
    extra = {k: intermediates[k] for k in kept}
    np.savez_compressed(HERE / "model_outputs.npz", **{k: outputs[k] for k in outputs.files}, **extra)
    keys = json.loads((source / "state_dict_keys.json").read_text())
    (HERE / "state_dict_keys.json").write_text(json.dumps(keys, indent=0))


if __name__ == "__main__":
    main()
