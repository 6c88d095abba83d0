"""Depth-map fusion: geomvs.fusion against a numpy port of the official TransMVSNet dynamic fusion.

(a) ``dynamic_10x256x320``: dynamic fusion of 10 views at 256x320, 9 source views each, PLY writing
    included, on the same inputs:

    * ``geomvs``: :func:`geomvs.fusion.fuse_depth_maps` (``method="dynamic"``) then
      :func:`geomvs.fusion.write_ply`; its two phases (fusion, PLY) are timed apart too.
    * ``geomvs_1_thread``: the same with one intra-op thread (threads waiting on each other suffer most
      when other jobs share the cores).
    * ``numpy_official``: the official ``dynamic_fusion.py`` algorithm written here in numpy float32, one
      (reference, source) pair at a time, with ``scipy.ndimage.map_coordinates`` (order 1, zero border) in
      place of ``cv2.remap`` (OpenCV is no dependency), the official packing (one Python tuple per point
      into structured arrays) and the same binary PLY layout. Its two phases are timed apart too.
    * ``official_script``: the official script itself (``cv2.remap``, plyfile), which needs OpenCV and is not
      run here: its figure for this job on the development machine, idle, is recorded beside the in-run
      reference (``OFFICIAL_SCRIPT``), with the speed-up against it. Compare it only with an idle run.

    Both clouds are checked: point counts, the 1st/99th percentile box, the PLY headers (the same layout
    byte for byte but the count), and geomvs's file read back against its in-memory cloud.

(b) ``streamed_49x512x640``: geometric and dynamic fusion of 49 views at 512x640, 10 source views each (the
    nearest camera centres), streamed from PFM files through :func:`geomvs.fusion.fuse_views` in a fresh
    subprocess, which reports its wall time and its peak resident memory above what it held when fusion
    started (the fused cloud itself, which grows with the scene, is part of it and reported apart).

Depth "estimates" are exact synthetic depth (geomvs.synthetic) with 0.3 % multiplicative noise and 10 %
outliers, which the confidence maps mark low, so about half the pixels survive as in the official runs.

Run ``python benchmarks/bench_fusion.py`` (``--quick`` for a smoke run on small sizes). Prints a table and
writes ``benchmarks/results/fusion.json``.
"""

from __future__ import annotations

import os

# libgomp's idle threads spin; when other jobs share the cores, a spinning thread holds a core its partner
# needs and 2-thread runs get 10-30x slower (measured here). Passive waiting avoids that; it must be set
# before torch loads the OpenMP runtime. An OMP_WAIT_POLICY already in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import machine_record, measure_interleaved  # noqa: E402
from scipy.ndimage import map_coordinates  # noqa: E402

from geomvs.fusion import FusionView, fuse_depth_maps, fuse_views, write_ply  # noqa: E402
from geomvs.io import read_pfm, write_pfm  # noqa: E402
from geomvs.synthetic import random_scene, render, ring_cameras  # noqa: E402

# The official dynamic_fusion.py on this job (10 views 256x320, 9 sources), timed on the development machine,
# idle; OpenCV is no dependency, so it is a recorded figure, not an in-run measurement.
OFFICIAL_SCRIPT = {"views": 10, "H": 256, "W": 320, "seconds": 1.4, "checks_s": 0.8, "packing_ply_s": 0.65}
# The official PLY record: plyfile's PlyElement.describe of float32 x, y, z and uint8 red, green, blue.
PLY_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def estimates(depths: torch.Tensor, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Noisy depth (0.3 % noise, 10 % outliers within +-20 %) and a confidence that flags the outliers."""
    gen = torch.Generator().manual_seed(seed)
    noise = 1 + 0.003 * torch.randn(depths.shape, generator=gen)
    outlier = torch.rand(depths.shape, generator=gen) < 0.1
    jump = 0.8 + 0.4 * torch.rand(depths.shape, generator=gen)
    noisy = depths * torch.where(outlier, jump, noise)
    confidence = torch.where(outlier, 0.15, 0.9) + 0.1 * torch.rand(depths.shape, generator=gen) - 0.05
    return noisy.float(), confidence.float()


def nearest_pairs(extrinsics: torch.Tensor, num_sources: int) -> list[tuple[int, list[int]]]:
    rot, trans = extrinsics[:, :3, :3], extrinsics[:, :3, 3:]
    centres = -(rot.transpose(1, 2) @ trans)[..., 0]
    dist = torch.cdist(centres, centres)
    dist.fill_diagonal_(float("inf"))
    order = dist.argsort(dim=1)[:, :num_sources]
    return [(i, order[i].tolist()) for i in range(len(centres))]


# --- the official algorithm in numpy ------------------------------------------------------------------


def _remap_linear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear sampling blending a zero border in, as cv2.remap(INTER_LINEAR, BORDER_CONSTANT) does."""
    coords = np.stack((y.reshape(-1), x.reshape(-1)))
    return map_coordinates(image, coords, order=1, mode="grid-constant", cval=0.0).reshape(x.shape)


def _reproject_numpy(depth_ref, k_ref, e_ref, depth_src, k_src, e_src):
    h, w = depth_ref.shape
    x_ref, y_ref = np.meshgrid(np.arange(w), np.arange(h))
    x_ref, y_ref = x_ref.reshape(-1), y_ref.reshape(-1)
    ones = np.ones_like(x_ref)
    xyz_ref = np.linalg.inv(k_ref) @ (np.vstack((x_ref, y_ref, ones)) * depth_ref.reshape(-1))
    xyz_src = (e_src @ np.linalg.inv(e_ref) @ np.vstack((xyz_ref, ones)))[:3]
    k_xyz_src = k_src @ xyz_src
    xy_src = k_xyz_src[:2] / k_xyz_src[2:3]
    x_src = xy_src[0].reshape(h, w).astype(np.float32)
    y_src = xy_src[1].reshape(h, w).astype(np.float32)
    sampled = _remap_linear(depth_src, x_src, y_src)
    xyz_src = np.linalg.inv(k_src) @ (np.vstack((xy_src, ones)) * sampled.reshape(-1))
    xyz_back = (e_ref @ np.linalg.inv(e_src) @ np.vstack((xyz_src, ones)))[:3]
    depth_back = xyz_back[2].reshape(h, w).astype(np.float32)
    k_xyz_back = k_ref @ xyz_back
    xy_back = k_xyz_back[:2] / k_xyz_back[2:3]
    return depth_back, xy_back[0].reshape(h, w).astype(np.float32), xy_back[1].reshape(h, w).astype(np.float32)


def numpy_official_dynamic(
    depths, confidences, images, intrinsics, extrinsics, pairs, path, *, thres_view=3, conf=0.3, phases=None
):
    """The official dynamic fusion: per pair checks, level masks, depth averaging, tuple packing, PLY."""
    start = time.perf_counter()
    vertices, colours = [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for ref, srcs in pairs:
            d_ref, k_ref, e_ref = depths[ref], intrinsics[ref], extrinsics[ref]
            h, w = d_ref.shape
            x_ref, y_ref = np.meshgrid(np.arange(w), np.arange(h))
            level_sums = [0] * 9
            top_sum = 0
            reprojected = []
            for src in srcs:
                d_back, x_back, y_back = _reproject_numpy(
                    d_ref, k_ref, e_ref, depths[src], intrinsics[src], extrinsics[src]
                )
                dist = np.sqrt((x_back - x_ref) ** 2 + (y_back - y_ref) ** 2)
                rel = np.abs(d_back - d_ref) / d_ref
                masks = [np.logical_and(dist < i / 4, rel < i / 1300) for i in range(2, 11)]
                d_back[~masks[-1]] = 0
                for i in range(9):
                    level_sums[i] = level_sums[i] + masks[i].astype(np.int32)
                top_sum = top_sum + masks[-1].astype(np.int32)
                reprojected.append(d_back)
            geo = top_sum >= thres_view
            for i in range(2, len(srcs) + 1):
                geo = np.logical_or(geo, level_sums[i - 2] >= i)
            averaged = (sum(reprojected) + d_ref) / (top_sum + 1)
            keep = np.logical_and(confidences[ref] > conf, geo)
            x, y, d = x_ref[keep], y_ref[keep], averaged[keep]
            xyz = np.linalg.inv(k_ref) @ (np.vstack((x, y, np.ones_like(x))) * d)
            world = (np.linalg.inv(e_ref) @ np.vstack((xyz, np.ones_like(x))))[:3]
            vertices.append(world.T)
            colours.append((images[ref].transpose(1, 2, 0)[keep] * 255).astype(np.uint8))
    checked = time.perf_counter()
    vertices = np.concatenate(vertices)
    colours = np.concatenate(colours)
    vertices = np.array([tuple(v) for v in vertices], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    colours = np.array([tuple(c) for c in colours], dtype=[("red", "u1"), ("green", "u1"), ("blue", "u1")])
    packed = np.empty(len(vertices), vertices.dtype.descr + colours.dtype.descr)
    for name in vertices.dtype.names:
        packed[name] = vertices[name]
    for name in colours.dtype.names:
        packed[name] = colours[name]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(packed)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(packed.tobytes())
    if phases is not None:
        phases.setdefault("checks_s", []).append(checked - start)
        phases.setdefault("packing_ply_s", []).append(time.perf_counter() - checked)
    return len(packed)


# --- measurement ------------------------------------------------------------------------------------


def bench_dynamic(num_views: int, height: int, width: int, repeats: int, workdir: Path) -> dict:
    rig = ring_cameras(num_views, height=height, width=width)
    rendering = render(random_scene(0), *rig, return_normals=False)
    depths, confidences = estimates(rendering.depths)
    images = rendering.images.float()
    intrinsics, extrinsics = rig.intrinsics.float(), rig.extrinsics.float()
    pairs = [(i, [j for j in range(num_views) if j != i]) for i in range(num_views)]
    np_args = (depths.numpy(), confidences.numpy(), images.numpy(), intrinsics.numpy(), extrinsics.numpy(), pairs)
    counts = {}
    phases: dict[str, list[float]] = {}
    ours_phases: dict[str, list[float]] = {}
    clouds = {}

    def ours(record: bool = True):
        start = time.perf_counter()
        cloud = fuse_depth_maps(
            depths,
            confidences,
            images,
            intrinsics,
            extrinsics,
            pairs,
            method="dynamic",
            conf_threshold=0.3,
            min_views=3,
            progress=False,
        )
        fused = time.perf_counter()
        write_ply(workdir / "geomvs.io.ply", cloud.points, cloud.colors)
        if record:
            ours_phases.setdefault("fusion_s", []).append(fused - start)
            ours_phases.setdefault("ply_s", []).append(time.perf_counter() - fused)
        counts["geomvs"] = counts["geomvs_1_thread"] = len(cloud.points)
        clouds["geomvs"] = cloud

    def official():
        counts["numpy_official"] = numpy_official_dynamic(*np_args, workdir / "official.ply", phases=phases)

    def ours_one_thread():
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            ours(record=False)
        finally:
            torch.set_num_threads(threads)

    timings = measure_interleaved(
        {"geomvs": ours, "geomvs_1_thread": ours_one_thread, "numpy_official": official}, repeats
    )
    ours_header, ours_rows = read_ply(workdir / "geomvs.io.ply")
    theirs_header, theirs_rows = read_ply(workdir / "official.ply")
    ours_points, theirs_points = xyz(ours_rows), xyz(theirs_rows)
    cloud = clouds["geomvs"]
    rgb = np.stack([ours_rows["red"], ours_rows["green"], ours_rows["blue"]], 1)
    same_job = (OFFICIAL_SCRIPT["views"], OFFICIAL_SCRIPT["H"], OFFICIAL_SCRIPT["W"]) == (num_views, height, width)
    official = OFFICIAL_SCRIPT if same_job else None
    return {
        "config": {"views": num_views, "src_views": num_views - 1, "H": height, "W": width, "method": "dynamic"},
        "points": counts,
        "point_count_ratio": counts["geomvs"] / max(counts["numpy_official"], 1),
        "same_bounding_box_mm": float(
            np.abs(np.percentile(ours_points, [1, 99], axis=0) - np.percentile(theirs_points, [1, 99], axis=0)).max()
        ),
        "ply_header_as_official": _uncounted(ours_header) == _uncounted(theirs_header),
        "ply_read_back_equals_cloud": np.array_equal(ours_points, cloud.points) and np.array_equal(rgb, cloud.colors),
        "variants": timings,
        # The first entry of each phase is the warm-up call's.
        "geomvs_phases_median_s": {name: statistics.median(v[1:]) for name, v in ours_phases.items()},
        "numpy_official_phases_median_s": {name: statistics.median(v[1:]) for name, v in phases.items()},
        "speedup_median": timings["numpy_official"]["median_s"] / timings["geomvs"]["median_s"],
        "speedup_median_1_thread": timings["numpy_official"]["median_s"] / timings["geomvs_1_thread"]["median_s"],
        "official_script": official,
        "speedup_vs_official_script_figure": official and official["seconds"] / timings["geomvs"]["median_s"],
        "speedup_vs_official_script_figure_1_thread": official
        and official["seconds"] / timings["geomvs_1_thread"]["median_s"],
    }


def read_ply(path: Path) -> tuple[bytes, np.ndarray]:
    """The header and the vertex records of a PLY in the official layout (:data:`PLY_VERTEX`)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    return data[:end], np.frombuffer(data, PLY_VERTEX, offset=end)


def _uncounted(header: bytes) -> bytes:
    return re.sub(rb"element vertex \d+\n", b"element vertex N\n", header)


def xyz(rows: np.ndarray) -> np.ndarray:
    return np.stack([rows["x"], rows["y"], rows["z"]], 1)


def _memory_mb(field: str) -> float:
    """A ``/proc/self/status`` memory field (``VmRSS``, ``VmHWM``) in MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(field)


def _stream_child(folder: str, method: str, threads: int) -> None:
    """Subprocess entry: fuse the views stored under ``folder``; print time and peak memory as JSON.

    The peak is the resident high-water mark, reset after the imports (``/proc/self/clear_refs``), minus the
    resident size then; ``getrusage`` would report the parent's peak, which survives ``exec``.
    """
    torch.set_num_threads(threads)
    root = Path(folder)
    cams = np.load(root / "cameras.npz")
    pairs = json.loads((root / "pairs.json").read_text())

    def load_view(i: int) -> FusionView:
        return FusionView(
            torch.from_numpy(read_pfm(root / f"{i:08d}_depth.pfm")),
            torch.from_numpy(cams["intrinsics"][i]),
            torch.from_numpy(cams["extrinsics"][i]),
            torch.from_numpy(np.load(root / f"{i:08d}_image.npy")),
            torch.from_numpy(read_pfm(root / f"{i:08d}_conf.pfm")),
        )

    Path("/proc/self/clear_refs").write_text("5")
    base = _memory_mb("VmRSS")
    start = time.perf_counter()
    cloud = fuse_views(load_view, pairs, method=method, conf_threshold=0.3, min_views=3, progress=False)
    fused = time.perf_counter()
    fusion_peak = _memory_mb("VmHWM") - base
    write_ply(root / f"fused_{method}.ply", cloud.points, cloud.colors)
    seconds = time.perf_counter() - start
    cloud_mb = (cloud.points.nbytes + cloud.colors.nbytes + cloud.view_index.nbytes) / 2**20
    print(
        json.dumps(
            {
                "seconds": seconds,
                "write_ply_s": seconds - (fused - start),
                "points": len(cloud.points),
                "peak_rss_above_start_mb": _memory_mb("VmHWM") - base,
                "peak_rss_above_start_before_ply_mb": fusion_peak,
                "fused_cloud_mb": cloud_mb,
            }
        )
    )


def bench_streamed(num_views: int, height: int, width: int, num_sources: int, threads: int, workdir: Path) -> dict:
    rig = ring_cameras(num_views, height=height, width=width)
    rendering = render(random_scene(0), *rig, return_normals=False)
    depths, confidences = estimates(rendering.depths, seed=1)
    images = (rendering.images * 255).round().to(torch.uint8)
    folder = workdir / "views"
    folder.mkdir()
    for i in range(num_views):
        write_pfm(folder / f"{i:08d}_depth.pfm", depths[i].numpy())
        write_pfm(folder / f"{i:08d}_conf.pfm", confidences[i].numpy())
        np.save(folder / f"{i:08d}_image.npy", images[i].numpy())
    np.savez(
        folder / "cameras.npz", intrinsics=rig.intrinsics.float().numpy(), extrinsics=rig.extrinsics.float().numpy()
    )
    pairs = nearest_pairs(rig.extrinsics, num_sources)
    (folder / "pairs.json").write_text(json.dumps(pairs))
    in_memory_mb = (depths.numel() * 4 * 2 + images.numel()) / 2**20
    out = {
        "config": {"views": num_views, "src_views": num_sources, "H": height, "W": width},
        "all_views_in_memory_mb": in_memory_mb,
    }
    for method in ("geometric", "dynamic"):
        code = (
            f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import bench_fusion as b; "
            f"b._stream_child({str(folder)!r}, {method!r}, {threads})"
        )
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        out[method] = json.loads(result.stdout.strip().splitlines()[-1])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--output", type=Path, default=Path(__file__).parent / "results" / "fusion.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        if args.quick:
            dynamic = bench_dynamic(4, 64, 80, 2, workdir)
            streamed = bench_streamed(8, 64, 80, 4, args.threads, workdir)
        else:
            dynamic = bench_dynamic(10, 256, 320, args.repeats, workdir)
            streamed = bench_streamed(49, 512, 640, 10, args.threads, workdir)
    record = {
        "benchmark": "fusion",
        "quick": args.quick,
        "machine": machine_record(load_before),
        "numpy": np.__version__,
        "threads": args.threads,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "timing": f"{args.repeats} round-robin runs per variant after one warm-up call; wall-clock median, IQR "
        "and min by time.perf_counter, process CPU time by time.process_time",
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "dynamic_10x256x320": dynamic,
        "streamed_49x512x640": streamed,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(record, indent=2) + "\n")

    print(
        f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}, "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}"
    )
    cfg = dynamic["config"]
    print(f"\n(a) dynamic fusion, {cfg['views']} views {cfg['H']}x{cfg['W']}, {cfg['src_views']} sources, PLY included")
    print(f"{'variant':<16}{'median s':>10}{'IQR s':>9}{'min s':>9}{'cpu s':>9}{'points':>10}")
    for name, t in dynamic["variants"].items():
        print(
            f"{name:<16}{t['median_s']:>10.3f}{t['iqr_s']:>9.3f}{t['min_s']:>9.3f}{t['cpu_median_s']:>9.3f}"
            f"{dynamic['points'][name]:>10d}"
        )
    print(
        f"speed-up (median) vs numpy_official: {dynamic['speedup_median']:.1f}x, "
        f"1 thread {dynamic['speedup_median_1_thread']:.1f}x"
    )
    if dynamic["official_script"]:
        print(
            f"speed-up vs the official script's own figure ({dynamic['official_script']['seconds']} s, idle machine, "
            "not this run): "
            f"{dynamic['speedup_vs_official_script_figure']:.1f}x, "
            f"1 thread {dynamic['speedup_vs_official_script_figure_1_thread']:.1f}x"
        )
    for name in ("geomvs", "numpy_official"):
        print(
            f"{name} phases (median s): "
            + ", ".join(f"{k} {v:.3f}" for k, v in dynamic[f"{name}_phases_median_s"].items())
        )
    print(
        f"points {dynamic['point_count_ratio']:.5f} of the reference's, 1-99 % box within "
        f"{dynamic['same_bounding_box_mm']:.3f}; PLY header as the official: {dynamic['ply_header_as_official']}, "
        f"read back equals the cloud: {dynamic['ply_read_back_equals_cloud']}"
    )
    cfg = streamed["config"]
    print(
        f"\n(b) streamed fusion from PFM files, {cfg['views']} views {cfg['H']}x{cfg['W']}, {cfg['src_views']} sources"
        f" (all views in memory would be {streamed['all_views_in_memory_mb']:.0f} MB)"
    )
    print(f"{'method':<12}{'seconds':>9}{'of it PLY':>11}{'points':>10}{'peak MB':>9}{'w/o PLY':>9}{'cloud MB':>10}")
    for method in ("geometric", "dynamic"):
        r = streamed[method]
        print(
            f"{method:<12}{r['seconds']:>9.2f}{r['write_ply_s']:>11.2f}{r['points']:>10d}"
            f"{r['peak_rss_above_start_mb']:>9.0f}{r['peak_rss_above_start_before_ply_mb']:>9.0f}"
            f"{r['fused_cloud_mb']:>10.0f}"
        )


if __name__ == "__main__":
    main()
