"""The official TransMVSNet ``test.py`` and its fusion beside ``geomvs predict`` + ``geomvs fuse``, in one run.

On one DTU-testing-layout scan rendered by ``geomvs synthetic`` (exact ground truth is not needed here), with
the shipped checkpoint (``geomvs_models/weights/transmvsnet_synthetic.ckpt``, official key layout), on the
CPU:

1. the official ``test.py`` (MegviiRobot/TransMVSNet, commit 86e52ba), run unchanged in a subprocess with
   the options of ``scripts/test_dtu.sh`` (``--numdepth 192 --ndepths 48,32,8 --depth_inter_r 4,1,0.5
   --interval_scale 1.06``), ``--num_view 3``, its normal fusion (``--filter_method normal --conf 0.03
   --thres_view 5``). Its moves to CUDA (``model.cuda()``, ``utils.tocuda``) are made no-ops before the
   script starts, so it runs on the CPU; nothing else is touched.
2. ``geomvs predict --layout dtu-test --estimator transmvsnet --nviews 3`` (the official confidence, the
   three stages' product) and ``geomvs fuse --method geometric --conf-threshold 0.03 --min-views 5
   --sampling opencv`` (the official ``cv2.remap`` rule of OpenCV 4).
3. ``geomvs fuse`` of the official depth maps (``test.py``'s output folder as it is, whose cameras carry a
   zero depth line), which isolates the fusion from the network's float rounding.
4. The comparison the issue asks for: depth equal on at least 99.9 % of pixels, confidence within 1e-3,
   the fused cloud within 1 % in point count with at least 99 % of its points within 0.01 mm of an
   official point (both ways), and the masks the two fusions write.

Needs, besides geomvs: a checkout of the official code (``git clone https://github.com/MegviiRobot/TransMVSNet``)
and the packages its ``test.py`` imports, in the same environment: ``torchvision`` (its DCN), ``opencv-python``
(or ``-headless``), ``plyfile``, ``einops``, ``matplotlib``, ``Pillow``. None of them is a geomvs dependency,
so this check is not part of the test suite. The official scripts pin OpenCV 4.5.3, which cannot load with
numpy 2; any OpenCV 4 (``pip install 'opencv-python-headless<5'``) samples as it does. OpenCV 5 changed
``cv2.remap``'s bilinear rule to unrounded coordinates (measured: it then equals exact bilinear to float
rounding), which ``--sampling bilinear`` matches instead.

    python experiments/official_pipeline_check.py --official ../TransMVSNet --work out/official_check
    python experiments/official_pipeline_check.py --official ../TransMVSNet --work out/official_check --size 480 640

Writes ``{work}/comparison.json`` and prints one line per criterion. Exit status 0 when all hold, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from geomvs.io import read_pfm

# Runs the official script in a fresh interpreter: moves to CUDA become no-ops, then test.py runs as __main__.
_OFFICIAL_SHIM = """
import runpy, sys, torch
torch.nn.Module.cuda = lambda self, *args, **kwargs: self
torch.Tensor.cuda = lambda self, *args, **kwargs: self
torch.set_num_threads({threads})
sys.path.insert(0, {code!r})
import utils
utils.tocuda = lambda sample: sample
sys.argv = {argv!r}
runpy.run_path({script!r}, run_name="__main__")
"""


def _run(command: list[str], *, log: Path, title: str | None = None, cwd: Path | None = None,
         env: dict | None = None) -> float:
    """Run ``command`` (its output appended to ``log`` after ``title``, default the command); its wall time (s).

    Raises:
        SystemExit: when it fails.
    """
    start = time.perf_counter()
    with open(log, "a") as out:
        out.write(f"$ {title or ' '.join(command)}\n")
        out.flush()
        done = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, cwd=cwd, env=env)
    if done.returncode:
        raise SystemExit(f"{title or command[0]} ... failed (exit {done.returncode}); see {log}")
    return time.perf_counter() - start


def _geomvs(*args: str) -> list[str]:
    return [sys.executable, "-m", "geomvs", *args]


def _read_cloud(path: Path) -> np.ndarray:
    """A PLY's vertices, `(N, 3)` float64."""
    return np.asarray(trimesh.load(path).vertices, dtype=np.float64)


def _compare_clouds(ours: np.ndarray, official: np.ndarray, tolerance: float) -> dict:
    """Share of each cloud's points within ``tolerance`` (mm) of a point of the other."""
    near_official = cKDTree(official).query(ours, distance_upper_bound=tolerance)[0] <= tolerance
    near_ours = cKDTree(ours).query(official, distance_upper_bound=tolerance)[0] <= tolerance
    return {
        "points_geomvs": int(len(ours)),
        "points_official": int(len(official)),
        "count_ratio": len(ours) / max(len(official), 1),
        "geomvs_near_official": float(near_official.mean()) if len(ours) else 0.0,
        "official_near_geomvs": float(near_ours.mean()) if len(official) else 0.0,
    }


def _read_mask(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path)) > 127


def compare(work: Path, scan: str, views: list[int]) -> list[dict]:
    """Per-view depth, confidence and masks of ``{work}/official`` and ``{work}/geomvs``."""
    official, ours = work / "official" / scan, work / "geomvs" / scan
    per_view = []
    for view in views:
        name = f"{view:08d}"
        depth_off, depth_ours = (read_pfm(root / "depth_est" / f"{name}.pfm") for root in (official, ours))
        conf_off, conf_ours = (read_pfm(root / "confidence" / f"{name}.pfm") for root in (official, ours))
        if depth_off.shape != depth_ours.shape:
            raise SystemExit(f"view {name}: depth {depth_ours.shape} here, {depth_off.shape} official")
        record = {
            "view": view,
            "shape": list(depth_off.shape),
            "depth_equal": float((depth_off == depth_ours).mean()),
            "depth_max_abs_mm": float(np.abs(depth_off - depth_ours).max()),
            "confidence_max_abs": float(np.abs(conf_off - conf_ours).max()),
            "confidence_beyond_1e-3": float((np.abs(conf_off - conf_ours) > 1e-3).mean()),
        }
        for kind in ("photo", "geo", "final"):
            mask_off = _read_mask(official / "mask" / f"{name}_{kind}.png")
            mask_ours = _read_mask(ours / "mask" / f"{name}_{kind}.png")
            record[f"{kind}_mask_agree"] = float((mask_off == mask_ours).mean())
            record[f"{kind}_mask_share_official"] = float(mask_off.mean())
            record[f"{kind}_mask_share_geomvs"] = float(mask_ours.mean())
        per_view.append(record)
    return per_view


def verdict(result: dict) -> list[tuple[str, float, str, bool]]:
    """(criterion, measured value, goal, met) for the issue's four criteria."""
    views, cloud = result["views"], result["cloud"]
    depth_equal = min(v["depth_equal"] for v in views)
    confidence = max(v["confidence_max_abs"] for v in views)
    confidence_share = max(v["confidence_beyond_1e-3"] for v in views)
    count = abs(cloud["count_ratio"] - 1.0)
    near = min(cloud["geomvs_near_official"], cloud["official_near_geomvs"])
    return [
        ("depth equal, worst view (share of pixels)", depth_equal, ">= 0.999", depth_equal >= 0.999),
        ("confidence, largest difference", confidence, "<= 1e-3", confidence <= 1e-3),
        ("confidence, share of pixels beyond 1e-3, worst view", confidence_share, "0", confidence_share == 0),
        ("point count, relative difference", count, "<= 0.01", count <= 0.01),
        ("points within 0.01 mm of the other cloud (worse way)", near, ">= 0.99", near >= 0.99),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--official", type=Path, required=True, help="a checkout of MegviiRobot/TransMVSNet")
    parser.add_argument("--work", type=Path, default=Path("out/official_check"), help="working folder")
    parser.add_argument("--size", type=int, nargs=2, default=(256, 320), metavar=("H", "W"),
                        help="testing image size, multiples of 32 (default: 256 320)")
    parser.add_argument("--views", type=int, default=10, help="cameras of the scan (default: 10)")
    parser.add_argument("--nviews", type=int, default=3, help="views per sample (default: 3)")
    parser.add_argument("--conf", type=float, default=0.03, help="confidence threshold (default: 0.03, test.py's)")
    parser.add_argument("--thres-view", type=int, default=5, help="consistent views needed (default: 5, test.py's)")
    parser.add_argument("--sampling", choices=("opencv", "bilinear"), default="opencv",
                        help="geomvs fuse --sampling (default: opencv, the official rule under OpenCV 4)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of both runs (default: 2)")
    parser.add_argument("--tolerance", type=float, default=0.01, help="point distance counted as the same, mm")
    args = parser.parse_args(argv)

    work, code = args.work.resolve(), args.official.resolve()
    if not (code / "test.py").is_file():
        parser.error(f"--official {code}: no test.py (expected a checkout of MegviiRobot/TransMVSNet)")
    height, width = args.size
    if height % 32 or width % 32:
        parser.error(f"--size {height} {width}: expected multiples of 32")
    work.mkdir(parents=True, exist_ok=True)
    log = work / "log.txt"
    checkpoint = Path(__file__).resolve().parents[1] / "geomvs_models" / "weights" / "transmvsnet_synthetic.ckpt"
    data, scan = work / "data", "scan1"
    env_threads = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}

    times = {}
    if not (data / "synthetic.json").is_file():
        times["synthetic_s"] = _run(_geomvs("synthetic", "--out", str(data), "--scans", "1", "--views", str(args.views),
                                            "--train-size", "128", "160", "--raw-size", str(height), str(width),
                                            "--lights", "1", "--test-light", "0", "--num-points", "20000", "--quiet"),
                                    log=log)
    testing, test_list = data / "dtu_testing", data / "lists" / "test.txt"

    official_argv = ["test.py", "--dataset", "general_eval", "--batch_size", "1", "--testpath", str(testing),
                     "--testlist", str(test_list), "--loadckpt", str(checkpoint), "--outdir", str(work / "official"),
                     "--numdepth", "192", "--ndepths", "48,32,8", "--depth_inter_r", "4.0,1.0,0.5",
                     "--interval_scale", "1.06", "--num_view", str(args.nviews), "--max_h", str(height),
                     "--max_w", str(width), "--filter_method", "normal", "--conf", str(args.conf),
                     "--thres_view", str(args.thres_view), "--num_worker", "1"]
    official_cloud = work / "official" / f"mvsnet{int(scan[4:]):03d}_l3.ply"
    if not official_cloud.is_file():
        shim = _OFFICIAL_SHIM.format(threads=args.threads, code=str(code), argv=official_argv,
                                     script=str(code / "test.py"))
        times["official_test_py_s"] = _run([sys.executable, "-c", shim], log=log, title=" ".join(official_argv),
                                           cwd=code, env=env_threads)

    def fuse(out: Path) -> float:
        return _run(_geomvs("fuse", "--out", str(out), "--method", "geometric", "--conf-threshold", str(args.conf),
                            "--min-views", str(args.thres_view), "--sampling", args.sampling, "--quiet"), log=log)

    ours = work / "geomvs"
    if not (ours / f"{scan}.ply").is_file():
        times["geomvs_predict_s"] = _run(_geomvs("predict", "--data", str(testing), "--layout", "dtu-test",
                                                 "--list", str(test_list), "--out", str(ours),
                                                 "--estimator", "transmvsnet", "--nviews", str(args.nviews),
                                                 "--max-h", str(height), "--max-w", str(width), "--device", "cpu",
                                                 "--quiet"), log=log)
        times["geomvs_fuse_s"] = fuse(ours)

    # The fusion alone: geomvs fuse on the official depth maps (test.py's output folder, its pair.txt added).
    alone_out = work / "fuse_official"
    if not (alone_out / f"{scan}.ply").is_file():
        for sub in ("depth_est", "confidence", "cams", "images"):
            shutil.copytree(work / "official" / scan / sub, alone_out / scan / sub, dirs_exist_ok=True)
        shutil.copy(testing / scan / "pair.txt", alone_out / scan / "pair.txt")
        times["geomvs_fuse_official_depth_s"] = fuse(alone_out)

    import cv2  # only the official run needs OpenCV: its version, for the record

    views = sorted(int(p.stem) for p in (work / "official" / scan / "depth_est").glob("*.pfm"))
    official_points = _read_cloud(official_cloud)
    result = {
        "views": compare(work, scan, views),
        "cloud": _compare_clouds(_read_cloud(ours / f"{scan}.ply"), official_points, args.tolerance),
        "fusion_of_official_depth": _compare_clouds(_read_cloud(alone_out / f"{scan}.ply"), official_points,
                                                    args.tolerance),
        "settings": {"size": [height, width], "views": args.views, "nviews": args.nviews, "conf": args.conf,
                     "thres_view": args.thres_view, "tolerance_mm": args.tolerance, "sampling": args.sampling,
                     "opencv": cv2.__version__, "torch": torch.__version__, "threads": args.threads,
                     "official_argv": official_argv[1:]},
        "times": times,
    }
    checks = verdict(result)
    result["criteria"] = [{"criterion": c, "value": v, "goal": g, "met": m} for c, v, g, m in checks]
    (work / "comparison.json").write_text(json.dumps(result, indent=2) + "\n")
    for criterion, value, goal, met in checks:
        print(f"{'ok ' if met else 'NOT'} {criterion}: {value:.6g} (goal {goal})")
    print(f"clouds: {result['cloud']['points_geomvs']} points here, {result['cloud']['points_official']} official; "
          f"details in {work / 'comparison.json'}")
    alone = result["fusion_of_official_depth"]
    print(f"fusion alone (geomvs fuse of the official depth maps): {alone['points_geomvs']} points, "
          f"{100 * min(alone['geomvs_near_official'], alone['official_near_geomvs']):.4f} % within {args.tolerance} mm")
    return 0 if all(met for *_, met in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
