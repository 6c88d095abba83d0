"""Write ``opencv_remap.npz``: ``cv2.remap`` outputs that tests/geomvs/test_consistency.py holds geomvs against.

The official MVSNet-family fusion samples source depth maps with ``cv2.remap(depth, x, y, cv2.INTER_LINEAR)``;
its scripts pin OpenCV 4 (TransMVSNet: ``opencv-python==4.5.3.56``), whose bilinear remap rounds coordinates
to 1/32 pixel and blends the border with zeros. OpenCV is no dependency of geomvs, so the outputs are stored:
run this once with an OpenCV 4 (``pip install 'opencv-python-headless<5'``; 4.5.3 itself needs numpy 1).

    python tests/data/make_opencv_remap.py
"""

from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    if not cv2.__version__.startswith("4."):
        raise SystemExit(f"OpenCV {cv2.__version__}: expected OpenCV 4, the version the official scripts pin")
    rng = np.random.default_rng(2022)
    height, width = 9, 11
    depth = rng.uniform(400.0, 900.0, (height, width)).astype(np.float32)
    depth[4, 5] = 0.0  # a missing depth inside
    count = 4000
    x = rng.uniform(-2.0, width + 1.0, count)
    y = rng.uniform(-2.0, height + 1.0, count)
    # Ties of the 1/32 rounding, pixel centres on the last row and column, just outside each border,
    # and far away.
    x[:500] = (rng.integers(-64, 32 * width + 64, 500) + 0.5) / 32
    y[:500] = (rng.integers(-64, 32 * height + 64, 500) + 0.5) / 32
    x[500:700], y[700:900] = width - 1, height - 1
    x[900:1000], x[1000:1100] = -1 / 64, width - 1 + 1 / 64
    y[1100:1200], y[1200:1300] = -1 / 64, height - 1 + 1 / 64
    x[1300:1400], y[1400:1500] = rng.uniform(-1.0, 0.0, 100), rng.uniform(height - 1, height, 100)
    x[1500:1550], y[1550:1600] = 1e7, -1e7
    x, y = x.astype(np.float32), y.astype(np.float32)
    sampled = cv2.remap(depth, x.reshape(40, -1), y.reshape(40, -1), interpolation=cv2.INTER_LINEAR).reshape(-1)
    out = Path(__file__).with_name("opencv_remap.npz")
    np.savez_compressed(out, depth=depth, x=x, y=y, sampled=sampled, opencv=np.array(cv2.__version__))
    print(f"{out}: {count} samples of a {height}x{width} map, OpenCV {cv2.__version__}")


if __name__ == "__main__":
    main()
