"""The ``geomvs`` command: one entry point for every command, its estimators and those plugins add.

``geomvs demo`` runs the main job on the embedded default, ``predict`` / ``fuse`` / ``evaluate`` walk a data
set, ``colmap`` turns a COLMAP model of users' photos into one, ``synthetic`` writes procedural data sets;
installed plugins (``geomvs.plugins`` entry points, see
:mod:`geomvs.apps.estimators`) add estimators and commands, e.g. ``geomvs_models`` adds ``--estimator
transmvsnet`` and ``geomvs train``. ``python -m geomvs`` is the same command.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import fields
from pathlib import Path

from geomvs.apps.estimators import Registry, load_registry

__all__ = ["USER_ERRORS", "build_parser", "check_device", "main"]


def _demo(args: argparse.Namespace, registry: Registry) -> int:
    from geomvs.apps.demo import DemoConfig, run_demo

    config = DemoConfig(**{f.name: getattr(args, f.name) for f in fields(DemoConfig)})
    check_device(args.device)
    names = _demo_methods(args.methods, registry)
    for name in names:
        for option, value in registry.spec(name).demo_defaults.items():
            if getattr(args, option, None) is None:
                setattr(args, option, value)
    methods = {name: _build(registry, name, args, "demo") for name in names}
    settings = {name: _estimator_settings(args, registry, name) for name in names}
    scores = run_demo(args.out, config, methods=methods, method_settings=settings, overwrite=args.overwrite,
                      progress=not args.quiet)
    print(f"\nsynthetic scene {config.seed} ({config.num_views} views, {config.height}x{config.width}, "
          f"depth interval {scores['depth_interval_mm']:.2f} mm) -> {args.out}")
    print(f"  {'method':<12} {'MAE mm':>8} {'<2 int. %':>9} {'RMSE mm':>8} {'points':>8} {'acc. mm':>8} "
          f"{'compl. mm':>9} {'overall mm':>10} {'time s':>7}")
    for name, result in scores["methods"].items():
        depth, cloud = result["depth"], result["point_cloud"]
        print(f"  {name:<12} {depth['mae']:8.2f} {depth['within_interval'][2.0]:9.1f} {depth['rmse']:8.2f} "
              f"{result['fused_points']:8d} {cloud['accuracy']:8.3f} {cloud['completeness']:9.3f} "
              f"{cloud['overall']:10.3f} {result['seconds']:7.1f}")
    scan = f"scene{config.seed}"
    print(f"geomvs demo: {args.out}/{{{','.join(scores['methods'])}}}/ in predict's layout ({scan}/depth_est, "
          f"confidence, preview, ...; {scan}.ply; {scan}_cloud.png), {args.out}/scores.json, in "
          f"{scores['seconds']:.1f} s; e.g. geomvs evaluate --depth-est {args.out}/{names[0]}/{scan}/depth_est "
          f"--depth-gt {args.out}/ground_truth --interval {scores['depth_interval_mm']:.4f}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    import time

    from geomvs.apps.evaluate import evaluate_depth_folder, evaluate_point_cloud
    from geomvs.io.atomic import atomic_write_json

    if not (args.pred or args.depth_est):
        raise SystemExit("geomvs evaluate: give --pred/--gt point clouds, --depth-est/--depth-gt folders, or both")
    if args.json and Path(args.json).exists() and not args.overwrite:
        raise ValueError(f"--json {args.json}: exists; pass --overwrite to replace it, or name another file")
    began = time.perf_counter()
    summary: dict = {}
    if args.pred:
        if not args.gt:
            raise SystemExit("geomvs evaluate: --pred needs --gt")
        cloud = evaluate_point_cloud(args.pred, args.gt, max_dist=args.max_dist,
                                     downsample=args.downsample or None, thresholds=tuple(args.fscore),
                                     progress=not args.quiet)
        summary["point_cloud"] = cloud
        dtu = cloud["dtu"]
        print(f"point cloud {args.pred}: accuracy {dtu['accuracy']:.4f}, completeness {dtu['completeness']:.4f}, "
              f"overall {dtu['overall']:.4f} ({dtu['num_pred']} / {dtu['num_gt']} points scored)")
        for threshold, score in cloud["fscore"].items():
            print(f"  threshold {threshold:g}: precision {100 * score['precision']:.2f} %, "
                  f"recall {100 * score['recall']:.2f} %, F-score {100 * score['fscore']:.2f} %")
    if args.depth_est:
        if not args.depth_gt:
            raise SystemExit("geomvs evaluate: --depth-est needs --depth-gt")
        depth = evaluate_depth_folder(args.depth_est, args.depth_gt, interval=args.interval,
                                      gt_pattern=args.depth_gt_pattern, progress=not args.quiet)
        summary["depth_maps"] = depth
        d = depth["depth"]
        within = "".join(f", within {k:g} intervals {v:.1f} %" for k, v in d["within_interval"].items())
        missing, total = d["non_finite"], d["num_valid"] + d["non_finite"]
        share = (f"; {missing} of {total} valid pixels ({100 * missing / total:.2f} %) have a non-finite estimate, "
                 "not scored") if missing else ""
        print(f"depth maps ({depth['maps']}): MAE {d['mae']:.4f}, RMSE {d['rmse']:.4f}, abs-rel {d['abs_rel']:.5f}"
              f"{within}{share}")
    if args.json:
        atomic_write_json(args.json, summary)
    written = f"; summary in {args.json}" if args.json else ""
    print(f"geomvs evaluate: done in {time.perf_counter() - began:.1f} s{written}")
    return 0


def _dtu_eval(args: argparse.Namespace) -> int:
    import re
    import time

    from geomvs._optional import progress_bar
    from geomvs.io import read_ply_points
    from geomvs.io.atomic import atomic_write_json
    from geomvs.metrics import dtu_eval_files, dtu_eval_scan, dtu_mean_scores, read_obs_mask, read_plane

    began = time.perf_counter()
    if bool(args.scans) == bool(args.list):
        raise SystemExit("geomvs dtu-eval: give --scans N... or --list FILE, one of them")
    if args.list and not Path(args.list).is_file():
        raise FileNotFoundError(f"--list {args.list}: no such file")
    source = f"--list {args.list}" if args.list else "--scans"
    numbers = []
    for token in args.scans or Path(args.list).read_text().split():
        match = re.fullmatch(r"(?:scan)?(\d+)", token)
        if match is None:
            raise ValueError(f"{source}: expected scan numbers (1) or names (scan1), got {token!r}")
        numbers.append(int(match.group(1)))
    if len(set(numbers)) != len(numbers):
        raise ValueError(f"{source}: a scan is listed twice: {numbers}")
    try:
        args.pattern.format(scan=1, name="scan1")
    except (KeyError, IndexError, ValueError) as error:
        raise ValueError(f"--pattern {args.pattern!r}: {error!r}; its fields are {{scan}} (the number, e.g. "
                         "{scan:03d}) and {name} (scan1)") from None
    if not (0 < args.max_dist <= 60 and args.dst > 0):
        raise ValueError(f"--max-dist {args.max_dist} --dst {args.dst}: expected 0 < max-dist <= 60 (MaxDistCP "
                         "searches 60 mm) and dst > 0")
    if args.json and Path(args.json).exists() and not args.overwrite:
        raise ValueError(f"--json {args.json}: exists; pass --overwrite to replace it, or name another file")
    if args.json and not Path(args.json).resolve().parent.is_dir():
        raise FileNotFoundError(f"--json {args.json}: its folder does not exist")
    jobs = []  # every file is checked before the first scan is scored
    for number in numbers:
        files = dtu_eval_files(args.dtu, number)
        pred = Path(args.pred) / args.pattern.format(scan=number, name=f"scan{number}")
        if not pred.is_file():
            raise FileNotFoundError(f"{pred}: no such prediction of scan {number} (--pred, --pattern {args.pattern!r})")
        jobs.append((number, pred, files))

    scores = {}
    bar = progress_bar(jobs, desc="dtu-eval", unit="scan", disable=args.quiet)
    for number, pred, files in bar:
        bar.set_description(f"dtu-eval scan{number}")
        try:
            scores[f"scan{number}"] = dtu_eval_scan(
                read_ply_points(pred), read_ply_points(files.stl), read_obs_mask(files.obs_mask),
                read_plane(files.plane), dst=args.dst, max_dist=args.max_dist, seed=args.seed)
        except ValueError as error:
            raise ValueError(f"scan{number} ({pred}): {error}") from error
    bar.close()
    mean = dtu_mean_scores(list(scores.values()))

    print(f"{'scan':<10}{'acc. mm':>10}{'comp. mm':>10}{'overall mm':>12}{'points':>11}{'reduced':>11}")
    for name, s in scores.items():
        print(f"{name:<10}{s.accuracy:10.4f}{s.completeness:10.4f}{s.overall:12.4f}{s.num_pred:11d}"
              f"{s.num_reduced:11d}")
    print(f"{'mean':<10}{mean.accuracy:10.4f}{mean.completeness:10.4f}{mean.overall:12.4f}")
    seconds = time.perf_counter() - began
    if args.json:
        atomic_write_json(args.json, {
            "protocol": "DTU's MATLAB evaluation (reducePts_haa, ObsMask, Plane, MaxDistCP 60 mm, ComputeStat_web)",
            "settings": {"dtu": str(Path(args.dtu).resolve()), "pred": str(Path(args.pred).resolve()),
                         "pattern": args.pattern, "dst": args.dst, "max_dist": args.max_dist, "search_dist": 60.0,
                         "seed": args.seed},
            "scans": {name: {"pred_file": str(pred), **s._asdict()}
                      for (name, s), (_, pred, _) in zip(scores.items(), jobs)},
            "mean": mean._asdict(),
            "seconds": seconds,
        }, indent=2)
    written = f"; scores in {args.json}" if args.json else ""
    print(f"geomvs dtu-eval: {len(scores)} scan(s) in {seconds:.1f} s: mean accuracy {mean.accuracy:.4f}, "
          f"completeness {mean.completeness:.4f}, overall {mean.overall:.4f}{written}")
    return 0


def _scan_numbers(tokens: list[str]) -> list[int]:
    """``["1-3", "7"]`` -> ``[1, 2, 3, 7]`` (inclusive ranges and single numbers)."""
    numbers: list[int] = []
    for token in tokens:
        first, dash, last = token.partition("-")
        if not (first.isdigit() and (not dash or last.isdigit())):
            raise SystemExit(f"geomvs synthetic: --scans: expected numbers or ranges like 1-32, got {token!r}")
        numbers.extend(range(int(first), int(last if dash else first) + 1))
    return numbers


def _synthetic(args: argparse.Namespace) -> int:
    import shutil
    import time

    from geomvs.apps.records import earlier_output_done, output_lock, read_record, write_record
    from geomvs.data import write_synthetic_dtu

    began = time.perf_counter()
    options = {"scans": _scan_numbers(args.scans), "num_views": args.views, "seed": args.seed,
               "train_size": tuple(args.train_size), "raw_size": tuple(args.raw_size) if args.raw_size else None,
               "num_lights": args.lights, "test_light": args.test_light, "num_points": args.num_points,
               "checker_share": args.checker_share}
    out = Path(args.out)
    with output_lock(out, "synthetic"):
        record_path = out / SYNTHETIC_RECORD
        record = read_record(record_path)
        folders = [out / name for name in _SYNTHETIC_FOLDERS if (out / name).exists()]
        if earlier_output_done(out, record, options, folders, command="synthetic", what="a synthetic data set",
                               overwrite=args.overwrite):
            print(f"geomvs synthetic: {out} holds these scans already ({record_path}); nothing to do")
            return 0
        for folder in folders:  # this command's own, of other options or cut short: written again whole
            shutil.rmtree(folder)
        write_record(record_path, {"command": "synthetic", "options": options, "complete": False})
        written = write_synthetic_dtu(out, **options, progress=not args.quiet)
        write_record(record_path, {"command": "synthetic", "options": options, "complete": True})
    seconds = time.perf_counter() - began
    size = f"{written.train_size[0]}x{written.train_size[1]}"
    raw = f"{written.raw_size[0]}x{written.raw_size[1]}"
    print(f"geomvs synthetic: {len(written.scans)} scan(s) under {written.root} in {seconds:.1f} s: training layout "
          f"{written.training_root} ({size}), testing layout {written.testing_root} ({raw}), lists "
          f"{written.train_list.parent}")
    return 0


SYNTHETIC_RECORD = "synthetic.json"
"""The options ``geomvs synthetic`` wrote a data set with, in its root."""

_SYNTHETIC_FOLDERS = ("dtu_training", "dtu_testing", "lists", "Points", "ObsMask")


def _colmap(args: argparse.Namespace) -> int:
    import os
    import shlex
    import shutil
    import time

    from geomvs.apps.records import earlier_output_done, file_digest, output_lock, read_record, write_record
    from geomvs.data import colmap_to_mvsnet

    began = time.perf_counter()
    model, images, out = Path(args.model), Path(args.images), Path(args.out)
    for option, folder in (("--model", model), ("--images", images)):
        if not folder.is_dir():
            raise FileNotFoundError(f"{option} {folder}: expected a folder, it does not exist")
    written = [out / name for name in _COLMAP_WRITES]
    for option, folder in (("--model", model), ("--images", images)):
        inside = [path for path in written if folder.resolve().is_relative_to(path.resolve())]
        if inside:  # replacing the output would remove the input
            raise ValueError(f"{option} {folder}: lies in {inside[0]}, which geomvs colmap writes; choose another "
                             "--out")
    # The model files are part of the options: a model reconstructed again is another conversion.
    model_files = {path.name: file_digest(path) for path in sorted(model.iterdir())
                   if path.name in _COLMAP_MODEL_FILES and path.is_file()}
    options = {"model": str(model.resolve()), "images": str(images.resolve()), "model_files": model_files,
               "num_depths": args.num_depths, "num_sources": args.num_sources, "half_pixel": args.half_pixel,
               "depth_percentiles": list(args.depth_percentiles), "depth_margins": list(args.depth_margins)}
    with output_lock(out, "colmap"):
        record_path = out / COLMAP_RECORD
        record = read_record(record_path)
        existing = [path for path in written if path.exists()]
        if earlier_output_done(out, record, options, existing, command="colmap", what="a conversion",
                               overwrite=args.overwrite, whole=len(existing) == len(written)):
            print(f"geomvs colmap: {out} holds this conversion already ({record_path}); nothing to do")
            return 0
        # Converted beside the old output first: a model or image the converter refuses leaves that as it was.
        staging = out / _COLMAP_STAGING
        shutil.rmtree(staging, ignore_errors=True)
        try:
            colmap_to_mvsnet(model, images, staging, num_depths=args.num_depths, num_sources=args.num_sources,
                             half_pixel=args.half_pixel, depth_percentiles=tuple(args.depth_percentiles),
                             depth_margins=tuple(args.depth_margins), progress=not args.quiet)
            write_record(record_path, {"command": "colmap", "options": options, "complete": False})
            for path in existing:  # this command's own (the record says so), of other options or cut short
                if path.is_dir():
                    shutil.rmtree(path)
                else:
                    path.unlink()
            for path in written:
                os.replace(staging / path.name, path)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        write_record(record_path, {"command": "colmap", "options": options, "complete": True})
    views = len(list((out / "images").iterdir()))
    scene = out if out.name not in ("", "..") else out.resolve()
    data, scan = scene.parent, scene.name
    print(f"geomvs colmap: {views} views under {out} in {time.perf_counter() - began:.1f} s; next: geomvs predict "
          f"--layout mvsnet --data {shlex.quote(str(data))} --scans {shlex.quote(scan)} "
          f"--out {shlex.quote(str(data / 'outputs'))}")
    return 0


COLMAP_RECORD = "colmap.json"
"""The options ``geomvs colmap`` converted a model with, in the scene folder it wrote."""

_COLMAP_WRITES = ("images", "cams", "pair.txt")
_COLMAP_STAGING = ".colmap-partial"
_COLMAP_MODEL_FILES = tuple(f"{name}.{form}" for name in ("cameras", "images", "points3D") for form in ("bin", "txt"))


def _dataset(args: argparse.Namespace):
    from geomvs import data

    if args.scans and args.list:
        raise SystemExit("geomvs predict: give --scans NAME... or --list FILE, not both")
    scans = args.scans if args.scans else args.list
    if not scans:
        raise SystemExit("geomvs predict: give --scans NAME... or --list FILE")
    if args.layout == "dtu-test":
        return data.DTUTestDataset(args.data, scans, nviews=args.nviews, max_h=args.max_h, max_w=args.max_w)
    if args.layout == "tanks":
        return data.TanksAndTemplesDataset(args.data, scans, nviews=args.nviews)
    folders = [str(Path(args.data) / scan) for scan in data.read_name_list(scans)]
    return data.MVSNetFolderDataset(folders, nviews=args.nviews, max_h=args.max_h, max_w=args.max_w)


def _predict(args: argparse.Namespace, registry: Registry) -> int:
    import time

    import torch

    from geomvs.apps.distributed import rank, torchrun_processes, world_size
    from geomvs.apps.pipeline import predict_dataset

    began = time.perf_counter()
    if args.device is None:
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    check_device(args.device)
    # under torchrun: one process per GPU (cuda:LOCAL_RANK), each predicting its share of the views
    with torchrun_processes(args.device) as device:
        args.device = str(device)
        estimator = _build(registry, args.estimator, args, "predict")
        dataset = _dataset(args)
        folders = predict_dataset(dataset, estimator, args.out, settings=_predict_settings(args, registry),
                                  overwrite=args.overwrite, progress=not args.quiet,
                                  depth_units="mm" if args.layout == "dtu-test" else "scene units")
        processes = f" by {world_size()} processes" if world_size() > 1 else ""
        if rank() == 0:
            print(f"geomvs predict: {len(dataset)} view(s) of {len(folders)} scan(s) "
                  f"({', '.join(f.name for f in folders)}) under {args.out}{processes} in "
                  f"{time.perf_counter() - began:.1f} s; next: geomvs fuse --out {args.out}")
    return 0


def _predict_settings(args: argparse.Namespace, registry: Registry) -> dict:
    """What identifies predict's results: the data set options and :func:`_estimator_settings`.

    The device, progress and output options are left out: they change where and how it runs, not the depths.
    """
    return {"data": str(Path(args.data).resolve()), "layout": args.layout, "nviews": args.nviews,
            "max_h": args.max_h, "max_w": args.max_w, **_estimator_settings(args, registry, args.estimator)}


def _estimator_settings(args: argparse.Namespace, registry: Registry, name: str) -> dict:
    """An estimator's name, its options as parsed, and the digest of every file they name (its weights)."""
    from geomvs.apps.records import file_digest

    options = {option: getattr(args, option, None) for option in registry.spec(name).options()}
    files = {option: file_digest(value) for option, value in options.items()
             if isinstance(value, str) and Path(value).is_file()}
    return {"estimator": name, "options": options, "files": files}


def _fuse(args: argparse.Namespace) -> int:
    import time

    from geomvs.apps.distributed import gather, rank, torchrun_processes, world_size
    from geomvs.apps.pipeline import fuse_output

    began = time.perf_counter()
    if args.method == "gipuma":
        options = {"prob_threshold": args.prob_threshold, "disp_threshold": args.disp_threshold,
                   "num_consistent": args.num_consistent}
        filters = f"--prob-threshold {args.prob_threshold}, --num-consistent {args.num_consistent}"
    else:
        options = {"conf_threshold": args.conf_threshold, "min_views": args.min_views}
        if args.sampling != "bilinear":  # the default is no option, so earlier records (and the demo's) still match
            options["sampling"] = args.sampling
        filters = f"--conf-threshold {args.conf_threshold}, --min-views {args.min_views}"
    # fusion runs on the CPU; under torchrun each process fuses its share of the scans (gloo, on any machine)
    with torchrun_processes("cpu", backend="gloo"):
        lead = rank() == 0
        result = fuse_output(args.out, method=args.method, overwrite=args.overwrite, progress=not args.quiet,
                             **options)
        for path in result.written if lead else ():
            print(path)
        if args.gipuma_input:
            from geomvs.apps.gipuma_input import write_gipuma_input

            notes = {}
            for path in result.written[rank()::world_size()]:  # this process's share
                folder = write_gipuma_input(path.with_suffix(""), path.with_suffix("") / "gipuma_input",
                                            prob_threshold=args.prob_threshold, disp_threshold=args.disp_threshold,
                                            num_consistent=args.num_consistent)
                notes[path] = f"{folder} (run {folder / 'fusibile.sh'} with the official binary)"
            notes = {path: note for share in gather(notes) for path, note in share.items()}
            for path in result.written if lead else ():
                print(notes[path])
    if not lead:
        return 2 if result.empty else 0
    print(f"geomvs fuse: {len(result.written)} point cloud(s) under {args.out} in {time.perf_counter() - began:.1f} s")
    if result.empty:
        print(f"geomvs fuse: {', '.join(result.empty)}: no pixel passed the filters ({args.method}, {filters}), no "
              "PLY written; lower them, or look at the masks in {scan}/mask/ and the previews", file=sys.stderr)
        return 2
    return 0


def _build(registry: Registry, name: str, args: argparse.Namespace, command: str):
    """Estimator ``name`` from its own flags; a value its factory refuses exits with the factory's message."""
    try:
        return registry.spec(name).from_args(args, device=args.device)
    except ValueError as error:
        raise SystemExit(f"geomvs {command}: --estimator {name}: {error}") from error


def _demo_methods(requested: list[str] | None, registry: Registry) -> list[str]:
    """The demo's methods: those asked for, else every registered estimator (plugins first)."""
    names = requested or list(registry.estimators)
    unknown = [name for name in names if name not in registry.estimators]
    if unknown:
        raise SystemExit(f"geomvs demo: --methods: unknown {unknown}; expected some of {list(registry.estimators)}")
    return names


class _SharedFlags:
    """A parser through which several estimators add their flags.

    A flag another one added already is shared (``demo --checkpoint`` for every learned method), not an
    argparse conflict.
    """

    def __init__(self, group):
        self._group = group
        self._seen = group._option_string_actions  # shared with the parser, so it holds the demo's own flags

    def add_argument(self, *flags, **options):
        if any(flag in self._seen for flag in flags):
            return None
        return self._group.add_argument(*flags, **options)


def _chosen(argv: list[str] | None, registry: Registry) -> tuple[str | None, list[str]]:
    """The sub-command and the estimators named on the command line.

    Read before the full parse, so that only the flags of those estimators are added.
    """
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("command", nargs="?")
    pre.add_argument("--estimator", default="plane-sweep")
    pre.add_argument("--methods", nargs="+")
    known, _ = pre.parse_known_args(argv)
    if known.command == "predict":
        return known.command, [known.estimator] if known.estimator in registry.estimators else []
    if known.command == "demo":
        return known.command, [name for name in known.methods or registry.estimators if name in registry.estimators]
    return known.command, []


def build_parser(registry: Registry, argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The command-line parser: the built-in commands, then the registry's.

    Args:
        registry: estimators and plugin commands (:func:`~geomvs.apps.estimators.load_registry`).
        argv: the arguments to be parsed (None: ``sys.argv[1:]``); the flags of the estimators they name
            (``predict --estimator``, ``demo --methods``) are added, and only those.
    """
    command, chosen = _chosen(sys.argv[1:] if argv is None else argv, registry)
    listing = "; ".join(f"{spec.name}: {spec.summary}" for spec in registry.estimators.values())
    parser = argparse.ArgumentParser(
        prog="geomvs", description="Multi-view stereo with geomvs: the demo on a built-in scene, the paper's "
        "pipeline on data sets (predict, fuse, evaluate), your own photos (colmap), synthetic data sets"
        + "".join(f", {name}" for name in registry.commands) + ". geomvs COMMAND --help describes each.",
        epilog="An error ends in one line naming its cause (exit status 2); add --debug anywhere on the command "
        "line to see the traceback instead.",
    )
    commands = parser.add_subparsers(dest="command", required=True)

    from geomvs.apps.demo import DemoConfig

    demo = commands.add_parser(
        "demo",
        help="reconstruct a built-in synthetic scene with each depth method (depth -> fusion -> scores)",
        description="Render a procedural scene, estimate every view's depth with each method (by default "
        f"all of: {', '.join(registry.estimators)}), fuse a point cloud per method and score depth and cloud "
        "against the exact ground truth.",
        epilog=f"Estimators: {listing}.",
    )
    demo.add_argument("--methods", nargs="+", help=f"depth methods to run (default: {' '.join(registry.estimators)})")
    demo.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    for field in fields(DemoConfig):
        demo.add_argument(f"--{field.name.replace('_', '-')}", dest=field.name, type=type(field.default),
                          default=field.default, help=f"{field.metadata['help']} (default: {field.default})")
    demo.add_argument("--device", default="cpu", help="where the methods run (default: cpu)")
    demo.add_argument("--overwrite", action="store_true",
                      help="replace the results of a demo with other settings in --out (without it, refused)")
    demo.add_argument("--quiet", action="store_true", help="no progress bars")
    if command == "demo":
        shared = _SharedFlags(demo.add_argument_group("options of the methods"))
        for name in chosen:
            registry.estimators[name].add_flags(shared)
    demo.set_defaults(run=lambda args: _demo(args, registry))

    evaluate = commands.add_parser(
        "evaluate",
        help="score a point cloud (DTU accuracy/completeness, F-score) and/or depth maps against ground truth",
        description="Score a reconstruction: a PLY against a ground-truth PLY (DTU-style accuracy, completeness, "
        "overall, in the clouds' units; precision/recall/F-score at thresholds) and/or a folder of depth PFMs "
        "against ground-truth PFMs of the same names (ground truth > 0 is valid).",
    )
    evaluate.add_argument("--pred", help="reconstructed point cloud (PLY; default: none)")
    evaluate.add_argument("--gt", help="ground-truth point cloud (PLY), needed with --pred")
    evaluate.add_argument("--max-dist", type=float, default=20.0, help="DTU outlier distance (default: 20)")
    evaluate.add_argument("--downsample", type=float, default=0.2,
                          help="DTU minimum spacing of the prediction, 0 to keep all points (default: 0.2)")
    evaluate.add_argument("--fscore", type=float, nargs="*", default=[], metavar="T",
                          help="F-score thresholds in the clouds' units (Tanks and Temples; default: none)")
    evaluate.add_argument("--depth-est", help="folder of estimated depth maps (*.pfm; default: none)")
    evaluate.add_argument("--depth-gt",
                          help="folder of ground-truth depth maps with the same names, needed with --depth-est")
    evaluate.add_argument("--depth-gt-pattern", metavar="PATTERN",
                          help="ground-truth name of each estimated {view}.pfm, e.g. 'depth_map_{view:04d}.pfm' "
                          "(DTU Depths_raw); default: the same file name")
    evaluate.add_argument("--interval", type=float,
                          help="depth interval, for the within-k-intervals scores (default: none, no such scores)")
    evaluate.add_argument("--json", help="also write the summary here (JSON; default: printed only)")
    evaluate.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    evaluate.add_argument("--quiet", action="store_true", help="no progress bars")
    evaluate.set_defaults(run=_evaluate)

    dtu_eval = commands.add_parser(
        "dtu-eval",
        help="score point clouds as DTU's official MATLAB evaluation does (accuracy / completeness / overall, mm)",
        description="Score each scan's predicted point cloud by DTU's MATLAB evaluation, rule by rule: reduce it "
        "to 0.2 mm spacing (reducePts_haa), distances both ways searched within 60 mm over the bounding box "
        "(MaxDistCP), accuracy over the predicted points on the observation mask (ObsMask), completeness over the "
        "ground-truth points above the plane (Plane), distances under --max-dist averaged per scan, and the "
        "per-scan means averaged (ComputeStat_web). Ground truth in the official 'SampleSet/MVS Data' layout: "
        "{dtu}/Points/stl/stl{NNN}_total.ply, {dtu}/ObsMask/ObsMask{N}_10.mat, {dtu}/ObsMask/Plane{N}.mat.",
    )
    dtu_eval.add_argument("--dtu", required=True, help="the folder holding Points/ and ObsMask/ (DTU's MVS Data)")
    dtu_eval.add_argument("--scans", nargs="+", help="scan numbers (1 4 9) or names (scan1); or --list")
    dtu_eval.add_argument("--list", help="file of scan numbers or names (scan1), one per line; or --scans")
    dtu_eval.add_argument("--pred", required=True, help="the folder of the predicted point clouds (PLY)")
    dtu_eval.add_argument("--pattern", default="mvsnet{scan:03d}_l3.ply",
                          help="file name of each scan's prediction in --pred; fields {scan}, the number (formats "
                          "like {scan:03d} apply), and {name}, scan{N}; '{name}.ply' reads what geomvs fuse writes "
                          "(default: mvsnet{scan:03d}_l3.ply, the official naming)")
    dtu_eval.add_argument("--max-dist", type=float, default=20.0,
                          help="distances at or above this are outliers, left out of the means, mm (default: 20)")
    dtu_eval.add_argument("--dst", type=float, default=0.2,
                          help="the prediction is reduced so that no two points are within this, mm (default: 0.2)")
    dtu_eval.add_argument("--seed", type=int, default=0,
                          help="seeds the random visiting order of the reduction; MATLAB's own order cannot be "
                          "reproduced, scores vary with it as between MATLAB runs (default: 0)")
    dtu_eval.add_argument("--json", help="also write the scores here (strict JSON; default: printed only)")
    dtu_eval.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    dtu_eval.add_argument("--quiet", action="store_true", help="no progress bar")
    dtu_eval.set_defaults(run=_dtu_eval)

    predict = commands.add_parser(
        "predict",
        help="estimate the depth of every view of a data set (PFM depth + confidence, PNG previews)",
        description="Run a depth estimator over a data set in a published layout and write, per scan, "
        "depth_est/, confidence/, cams/, images/, preview/ and pair.txt (the official TransMVSNet layout). Under "
        "torchrun each process predicts its share of the views, and the output is one process's.",
        epilog=f"Estimators: {listing}. Each has its own options: geomvs predict --estimator NAME --help.",
    )
    predict.add_argument("--data", required=True, help="data set root")
    predict.add_argument("--layout", choices=["mvsnet", "dtu-test", "tanks"], default="mvsnet",
                         help="mvsnet: {data}/{scan}/images, cams, pair.txt (default); dtu-test; tanks")
    predict.add_argument("--scans", nargs="*", help="scan / scene names (or --list)")
    predict.add_argument("--list", help="file with one scan name per line (or --scans)")
    predict.add_argument("--out", required=True, help="output folder")
    predict.add_argument("--estimator", default="plane-sweep", choices=list(registry.estimators),
                         help="the depth estimator (default: plane-sweep)")
    predict.add_argument("--nviews", type=int, default=5, help="views per sample, reference included (default: 5)")
    predict.add_argument("--max-h", type=int, default=None,
                         help="resize to fit this height (multiple of 32; default: the images' own, floored to 32)")
    predict.add_argument("--max-w", type=int, default=None,
                         help="resize to fit this width (multiple of 32; default: the images' own, floored to 32)")
    predict.add_argument("--device", help="cpu, cuda, cuda:1, ... (default: cuda when available); under torchrun, "
                         "cuda is each process's own GPU, cuda:LOCAL_RANK")
    predict.add_argument("--overwrite", action="store_true",
                         help="replace scans predicted with other settings (without it they are refused; a rerun "
                         "with the same settings continues where it stopped)")
    predict.add_argument("--quiet", action="store_true", help="no progress bars")
    if command == "predict":
        for name in chosen:
            registry.estimators[name].add_flags(predict.add_argument_group(f"options of --estimator {name}"))
    predict.set_defaults(run=lambda args: _predict(args, registry))

    from geomvs.consistency import SAMPLINGS
    from geomvs.fusibile import FUSIBILE_DEFAULTS

    fuse = commands.add_parser(
        "fuse", help="fuse the depth maps written by predict into one PLY per scan",
        description="Filter each scan's depth maps by photometric confidence and geometric consistency across "
        "the views of its pair.txt (or, with --method gipuma, by fusibile's rules across every view), and fuse what "
        "passes into {out}/{scan}.ply (coloured points, in the cameras' units). A scan predict did not finish, or "
        "one whose files are of several runs, is refused. Under torchrun each process fuses its share of the scans.",
    )
    fuse.add_argument("--out", required=True, help="the folder predict wrote")
    fuse.add_argument("--method", choices=["geometric", "dynamic", "gipuma"], default="geometric",
                      help="geometric consistency, TransMVSNet's dynamic fusion, or gipuma's fusibile (the published "
                      "DTU numbers' fusion; every view checked against every other) (default: geometric)")
    fuse.add_argument("--conf-threshold", type=float, default=0.3,
                      help="geometric / dynamic: keep pixels whose confidence exceeds this; TransMVSNet's confidence "
                      "from predict is the three stages' product unless --confidence finest (default: 0.3)")
    fuse.add_argument("--min-views", type=int, default=None,
                      help="geometric / dynamic: consistent source views needed (default: 5 geometric, 3 dynamic)")
    fuse.add_argument("--sampling", choices=SAMPLINGS, default="bilinear",
                      help="geometric / dynamic: how a source depth map is read at a reprojected point: exact "
                      "bilinear, or opencv: the official scripts' cv2.remap with OpenCV 4 (the version they pin), "
                      "coordinates rounded to 1/32 pixel and the border blended with zeros (default: bilinear)")
    fuse.add_argument("--prob-threshold", type=float, default=FUSIBILE_DEFAULTS["prob_threshold"],
                      help="gipuma: zero the depths of confidence below this first (default: 0.01, gipuma.py's)")
    fuse.add_argument("--disp-threshold", type=float, default=FUSIBILE_DEFAULTS["disp_threshold"],
                      help="gipuma: disparity difference a consistent view may have, in pixels (default: 0.25)")
    fuse.add_argument("--num-consistent", type=int, default=FUSIBILE_DEFAULTS["num_consistent"],
                      help="gipuma: consistent views a point needs (default: 3)")
    fuse.add_argument("--gipuma-input", action="store_true",
                      help="also write each scan in the official fusibile binary's input layout, "
                      "{out}/{scan}/gipuma_input/ with fusibile.sh (default: no)")
    fuse.add_argument("--overwrite", action="store_true",
                      help="replace point clouds fused with other settings (without it they are refused)")
    fuse.add_argument("--quiet", action="store_true", help="no progress bars")
    fuse.set_defaults(run=_fuse)

    synthetic = commands.add_parser(
        "synthetic",
        help="write procedural scenes with exact ground truth in the DTU training and testing layouts",
        description="Render procedural scenes (geomvs.synthetic) from one ring of cameras and write them as DTU's "
        "training layout (Cameras, Rectified, Depths_raw), testing layout ({scan}/images, cams, pair.txt), "
        "ground-truth point clouds (Points/stl) and observation masks (ObsMask). Deterministic.",
    )
    synthetic.add_argument("--out", required=True, help="output folder")
    synthetic.add_argument("--scans", nargs="+", default=["1"],
                           help="scan numbers or ranges, e.g. 1-32 40 (default: 1)")
    synthetic.add_argument("--views", type=int, default=49, help="cameras per scan (default: 49, as DTU)")
    synthetic.add_argument("--train-size", type=int, nargs=2, default=[512, 640], metavar=("H", "W"),
                           help="rectified training images (default: 512 640)")
    synthetic.add_argument("--raw-size", type=int, nargs=2, metavar=("H", "W"),
                           help="raw depth and testing images (default: DTU's proportions, 1200 1600 for 512 640)")
    synthetic.add_argument("--lights", type=int, default=7, help="lighting conditions (default: 7)")
    synthetic.add_argument("--test-light", type=int, default=3, help="lighting of the testing images (default: 3)")
    synthetic.add_argument("--num-points", type=int, default=1_000_000,
                           help="surface samples per scan for the ground-truth cloud (default: 1000000)")
    synthetic.add_argument("--seed", type=int, default=0, help="seed of the cameras and scenes (default: 0)")
    synthetic.add_argument("--checker-share", type=float, default=0.1,
                           help="probability that a surface gets checkers, many finer than a 1/4-resolution "
                                "feature map resolves: harder training scenes (default: 0.1)")
    synthetic.add_argument("--overwrite", action="store_true",
                           help="replace a data set of other options in --out (without it, it is refused)")
    synthetic.add_argument("--quiet", action="store_true", help="no progress bar")
    synthetic.set_defaults(run=_synthetic)

    colmap = commands.add_parser(
        "colmap",
        help="convert a COLMAP sparse model of your own photos into a scene folder predict --layout mvsnet reads",
        description="Convert a COLMAP sparse model (cameras, images, points3D as .bin or .txt; binary where both "
        "are there, as COLMAP reads) and its images into an MVSNet-layout scene folder: images/ (JPEG), cams/ "
        "(world-to-camera pose, K in integer pixel centres, a depth range from the sparse points each view sees) "
        "and pair.txt (MVSNet's view selection on those points). Only distortion-free camera models convert: run "
        "colmap image_undistorter first and convert its sparse/ and images/.",
    )
    colmap.add_argument("--model", required=True,
                        help="the COLMAP model folder, e.g. sparse/0, or the sparse/ of colmap image_undistorter")
    colmap.add_argument("--images", required=True,
                        help="the folder the model's image names are relative to (image_undistorter's images/)")
    colmap.add_argument("--out", required=True,
                        help="the scene folder to write: its parent is predict's --data and its name the scan")
    colmap.add_argument("--num-depths", type=int, default=192,
                        help="depth hypotheses on each view's depth line (default: 192)")
    colmap.add_argument("--num-sources", type=int, default=10,
                        help="source views per view in pair.txt, at most (default: 10)")
    colmap.add_argument("--depth-percentiles", type=float, nargs=2, default=[1.0, 99.0], metavar=("LO", "HI"),
                        help="percentiles of the sparse points' depths in a view taken as its nearest and farthest "
                        "(default: 1 99)")
    colmap.add_argument("--depth-margins", type=float, nargs=2, default=[0.75, 1.25], metavar=("LO", "HI"),
                        help="factors on those depths giving the depth range (default: 0.75 1.25)")
    colmap.add_argument("--no-half-pixel", dest="half_pixel", action="store_false",
                        help="keep COLMAP's principal point, as the colmap2mvsnet script does (default: move it by "
                        "-0.5 pixel, from COLMAP's pixel centres at +0.5 to geomvs's integer ones)")
    colmap.add_argument("--overwrite", action="store_true",
                        help="replace a conversion of other options in --out (without it, it is refused)")
    colmap.add_argument("--quiet", action="store_true", help="no progress bar")
    colmap.set_defaults(run=_colmap)
    for spec in registry.commands.values():
        spec.add_parser(commands)
    return parser


def main(argv: list[str] | None = None, *, registry: Registry | None = None) -> int:
    """The ``geomvs`` command.

    A user's error (a missing or malformed file, a bad option, a full disk, a missing device) ends in one line
    on stderr naming the command and the cause, and exit status 2; ``--debug`` anywhere on the command line
    shows the traceback instead. Ctrl-C ends with status 130.

    Args:
        argv: arguments (None: ``sys.argv[1:]``).
        registry: estimators and commands (None: :func:`~geomvs.apps.estimators.load_registry`, the built-in
            ones and every installed plugin's).

    Returns:
        The exit status.
    """
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [arg for arg in argv if arg != "--debug"]
    registry = load_registry() if registry is None else registry
    args = build_parser(registry, argv).parse_args(argv)
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print(f"geomvs {args.command}: interrupted", file=sys.stderr)
        return 130
    except SystemExit as error:
        if debug or not isinstance(error.code, str):
            raise
        print(error.code, file=sys.stderr)
        return 2
    except USER_ERRORS as error:
        if debug:
            raise
        print(f"geomvs {args.command}: {_one_line(error)}", file=sys.stderr)
        return 2


USER_ERRORS = (ValueError, OSError, ImportError)
"""What a user's input or machine can cause: bad values and files (ValueError, and the checks' messages name
the option or file), files and disks (OSError: missing, unreadable, full), missing extras (ImportError)."""


def _one_line(error: BaseException) -> str:
    """The error's message on one line (an OSError without a message gets its errno text and file)."""
    text = " ".join(str(error).split())
    return text or type(error).__name__


def check_device(device: str, option: str = "--device") -> str:
    """``device`` if torch can use it here, else a one-line ``ValueError`` naming the option.

    Args:
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ...
        option: the flag, for the message.
    """
    import torch

    try:
        parsed = torch.device(device)
    except RuntimeError as error:
        raise ValueError(f"{option}: expected cpu, cuda or cuda:N, got {device!r}") from error
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{option} {device}: CUDA is not available on this machine (torch "
                             f"{torch.__version__}); use --device cpu")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise ValueError(f"{option} {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif parsed.type != "cpu":
        raise ValueError(f"{option}: expected cpu, cuda or cuda:N, got {device!r}")
    return device
