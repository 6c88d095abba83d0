"""Depth prediction over a data set and per-scan fusion, in the official TransMVSNet output layout.

``predict`` writes, for every reference view of a scan::

    {out}/{scan}/depth_est/{ref:08d}.pfm      depth at the working resolution
    {out}/{scan}/confidence/{ref:08d}.pfm     photometric confidence
    {out}/{scan}/cams/{ref:08d}_cam.txt       the camera of that depth map (K at its resolution)
    {out}/{scan}/images/{ref:08d}.jpg         the reference image at that resolution
    {out}/{scan}/preview/{ref:08d}.png        image | depth | confidence, colour-mapped
    {out}/{scan}/preview/{ref:08d}_stages.png each stage's confidence beside the one written (estimators with
                                              stages: TransMVSNet; the official test.py's confidence/*_1|2|3.png)
    {out}/{scan}/pair.txt                     the data set's view selection (see predict_dataset)
    {out}/{scan}/manifest.json                the settings, the views expected and those done, and each view's
                                              stored image size and depth map size (``sizes``: view ->
                                              ``[H, W, h, w]``; the map is the whole frame resized)

and ``fuse`` reads that layout back, view by view, into ``{out}/{scan}.ply`` (its settings in
``{out}/{scan}/fusion.json``, a picture in ``{out}/{scan}_cloud.png``, each view's masks in
``{out}/{scan}/mask``). Neither loses or mixes earlier output: see :func:`predict_dataset` and
:func:`fuse_output`. The depth estimator is any :class:`~geomvs.apps.estimators.Estimator`;
:func:`predict_dataset` adapts each batched official-layout sample to it (images, the finest stage's
cameras, the first and last depth sample), once for every estimator.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from geomvs._optional import progress_bar, require
from geomvs.apps.distributed import gather, lead_decides, rank, world_size
from geomvs.apps.estimators import Estimator
from geomvs.apps.records import as_json, differences, output_lock, read_record, write_record
from geomvs.apps.visualize import (
    cloud_panels,
    depth_panels,
    error_panels,
    save_panels,
    save_png,
    stage_confidence_panels,
)
from geomvs.cameras import MultiViewCameras
from geomvs.fusibile import fusibile_fusion
from geomvs.fusion import FusedCloud, FusionView, iter_fused_views
from geomvs.io import ViewPair, read_cam_txt, read_pair_txt, read_pfm, write_cam_txt, write_pair_txt, write_pfm
from geomvs.io.atomic import atomic_write_bytes
from geomvs.io.ply import write_ply

iio = require("imageio.v3", extra="io", purpose="reading and writing images")

__all__ = ["MANIFEST", "FUSION_RECORD", "FuseResult", "estimator_inputs", "predict_dataset", "fuse_scan", "fuse_output"]

log = logging.getLogger(__name__)

def estimator_inputs(sample: dict) -> tuple[torch.Tensor, MultiViewCameras, torch.Tensor, torch.Tensor]:
    """The :class:`~geomvs.apps.estimators.Estimator` inputs of a batched official-layout sample.

    Args:
        sample: ``imgs`` `(B, V, 3, H, W)`, ``proj_matrices["stage3"]`` `(B, V, 2, 4, 4)` and ``depth_values``
            `(B, N)` (the loaders of :mod:`geomvs.data`, collated).

    Returns:
        ``(images, cameras, depth_min, depth_max)``: the images, the full-resolution cameras, and the first
        and last depth samples `(B,)`.
    """
    values = sample["depth_values"]
    return sample["imgs"], MultiViewCameras.from_sample(sample), values[:, 0], values[:, -1]


def predict_dataset(
    dataset: torch.utils.data.Dataset,
    estimator: Estimator,
    out_dir: str | Path,
    *,
    settings: Mapping | None = None,
    overwrite: bool = False,
    progress: bool | str = True,
    depth_units: str = "scene units",
) -> list[Path]:
    """Run ``estimator`` on every sample and write the output layout (see the module docstring).

    ``pair.txt`` lists, for every predicted reference view, the sources of the data set's own
    selection when the dataset exposes it (``dataset.pairs``: scan -> :class:`~geomvs.io.ViewPair`
    entries, as the loaders of :mod:`geomvs.data` do), else the sources the sample used. The official
    fusion checks each depth map against all the sources of the data set's ``pair.txt`` (10 on DTU),
    not only the ``nviews - 1`` the network saw, and :func:`fuse_scan` does the same.

    Nothing is lost or mixed: each scan folder keeps ``manifest.json`` (``settings``, the reference views
    expected, those done, ``complete``), updated after every view. A rerun with the same settings skips the
    views done (an interrupted run continues); a scan predicted with other settings, or holding depth maps
    without a manifest, is refused before any work starts unless ``overwrite``, which first removes that
    scan's earlier outputs (its fused cloud included). ``{out}/.geomvs.lock`` keeps a second run out meanwhile.

    Under ``torch.distributed`` (``torchrun``; call it from every process) each process predicts every
    ``world_size``-th view still to do. Rank 0 alone holds the lock, checks and writes the manifests (a refusal
    is raised by every process); each process records the views it finished in its own
    ``{scan}/manifest.rank{R}.json``, and rank 0 merges those into the manifests (and removes them) once every
    process is done, so the output is what one process writes. A rerun, with any number of processes, also
    skips the views of those journals.

    Args:
        dataset: yields official-layout samples (``imgs``, ``proj_matrices``, ``depth_values``,
            ``filename`` ``"{scan}/{}/{ref:08d}{}"``, ``view_ids``), e.g. the loaders of :mod:`geomvs.data`; its
            ``metas`` (``scan``, ``ref_view`` per sample, as theirs) tell the views before any is read.
        estimator: the depth estimator (:class:`~geomvs.apps.estimators.Estimator`), called on
            :func:`estimator_inputs` of every sample.
        out_dir: output folder.
        settings: what identifies the run's results (JSON values: estimator, its options, checkpoint digest,
            data set options); the command line records every option that changes a depth map.
        overwrite: replace scans predicted with other settings instead of refusing them.
        progress: show a progress bar, labelled "predict {scan}" (a string replaces "predict", e.g. the method);
            rank 0's only, under torch.distributed.
        depth_units: the units of the data set's depths, on the previews' colorbars (``"mm"`` for DTU).

    Returns:
        The scan folders written.

    Raises:
        ValueError: a scan predicted with other settings or holding foreign depth maps (without
            ``overwrite``); a scan name that is no plain folder name; another run holding the lock.
    """
    out = Path(out_dir)
    settings = as_json(dict(settings or {}))
    plan: dict[str, list[tuple[int, int]]] = {}  # scan -> (sample index, reference view)
    pairs: dict[str, list[ViewPair]] = {}
    selection = {(scan, entry.ref_view): entry
                 for scan, entries in (getattr(dataset, "pairs", None) or {}).items() for entry in entries}
    for index, (scan, ref, used) in enumerate(_sample_views(dataset)):
        _scan_folder(out, scan)
        plan.setdefault(scan, []).append((index, ref))
        pairs.setdefault(scan, []).append(selection.get((scan, ref)) or ViewPair(ref, used, [1.0] * len(used)))
    expected = {scan: [ref for _, ref in views] for scan, views in plan.items()}
    world, me = world_size(), rank()
    with contextlib.ExitStack() as held:

        def start() -> dict[str, tuple[list[int], dict[str, list[int]]]]:
            held.enter_context(output_lock(out, "predict"))
            states = {scan: _scan_state(out, scan, expected[scan], settings, overwrite)
                      for scan in plan}  # every scan checked before any is touched
            for scan, (record, kept, sizes) in states.items():
                if record is None:
                    _remove_outputs(out, scan)
                _write_manifest(out, scan, settings, expected[scan], kept, sizes)
                _remove_journals(out / scan)  # merged into the manifest just written
                write_pair_txt(out / scan / "pair.txt", pairs[scan])
            return {scan: (kept, sizes) for scan, (_, kept, sizes) in states.items()}

        started = lead_decides(start)  # rank 0 holds the lock and checks; every process gets its verdict
        done = {scan: list(kept) for scan, (kept, _) in started.items()}
        sizes = {scan: dict(kept_sizes) for scan, (_, kept_sizes) in started.items()}
        todo = [index for scan, views in plan.items() for index, ref in views if ref not in done[scan]]
        skipped = len(dataset) - len(todo)
        if skipped and me == 0:
            log.info("%s: %d view(s) already predicted with these settings, skipped", out, skipped)
        mine = todo[me::world]  # this process's share; every view's files are its alone
        loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, mine), batch_size=1, shuffle=False)
        label = progress if isinstance(progress, str) else "predict"
        bar = progress_bar(loader, desc=label, unit="view", disable=not progress or me != 0, total=len(mine))
        for batch in bar:
            filename = batch["filename"][0]
            scan, ref = filename.split("/")[0], int(batch["view_ids"][0, 0])
            bar.set_description(f"{label} {scan}")
            with torch.inference_mode():
                estimate = estimator(*estimator_inputs(batch))
            depth, confidence = estimate  # a DepthEstimate, or any pair of maps
            stages = getattr(estimate, "stage_confidences", ())
            _write_view(out, scan, ref, batch, depth[0].float().cpu(), confidence[0].float().cpu(),
                        [stage[0].float().cpu() for stage in stages], depth_units)
            done[scan].append(ref)
            if hasattr(dataset, "image_size"):
                sizes[scan][str(ref)] = [*dataset.image_size(scan, ref), *depth.shape[-2:]]
            if world == 1:
                _write_manifest(out, scan, settings, expected[scan], done[scan], sizes[scan])
            else:  # one writer per file: each process records the views it predicted in its own journal
                _write_journal(out / scan, me, world, settings, done[scan][len(started[scan][0]):], sizes[scan])
        if world > 1:  # rank 0, once every process is done
            lead_decides(lambda: _merge_journals(out, expected))
    return [out / scan for scan in plan]


MANIFEST = "manifest.json"
"""Each predicted scan's record (see :func:`predict_dataset`)."""

FUSION_RECORD = "fusion.json"
"""Each fused scan's record, in its scan folder (see :func:`fuse_output`)."""

_STAGES_PREVIEW = "_stages.png"
"""Suffix of a view's stage-confidence preview in ``preview/`` (optional: only estimators with stages write it)."""

_JOURNAL = "manifest.rank{rank}.json"
"""Under torchrun, the views a process predicted in this run (see :func:`predict_dataset`), beside the manifest."""

_VIEW_FILES = {"depth_est": ".pfm", "confidence": ".pfm", "cams": "_cam.txt", "images": ".jpg", "preview": ".png"}


def _sample_views(dataset) -> list[tuple[str, int, list[int]]]:
    """``(scan, reference view, source views)`` of every sample.

    From ``dataset.metas`` (no image read), else from the samples themselves.
    """
    metas = getattr(dataset, "metas", None)
    if metas is not None:
        return [(meta.scan, int(meta.ref_view), [int(v) for v in meta.src_views]) for meta in metas]
    return [(sample["filename"].split("/")[0], int(sample["view_ids"][0]), [int(v) for v in sample["view_ids"][1:]])
            for sample in dataset]


def _scan_state(out: Path, scan: str, expected: list[int], settings: dict, overwrite: bool
                ) -> tuple[dict | None, list[int], dict[str, list[int]]]:
    """``(manifest, views done, their sizes)`` of a scan to continue, or ``(None, [], {})`` for one to start afresh.

    The views done are the manifest's and its journals' (an interrupted run of several processes) whose files
    are all there.

    Raises:
        ValueError: the scan holds results of other settings or foreign depth maps, without ``overwrite``.
    """
    folder = out / scan
    record = read_record(folder / MANIFEST)
    if record is None:
        foreign = _view_files(folder) + [p for p in (out / f"{scan}.ply",) if p.exists()]
        if foreign and not overwrite:
            raise ValueError(f"{folder}: holds depth maps without {MANIFEST} (another tool's or an earlier "
                             f"geomvs's, e.g. {foreign[0].relative_to(out)}); pass --overwrite to replace them, or "
                             "choose another --out")
        return None, [], {}
    changed = differences(record.get("settings", {}), settings)
    if record.get("views") != expected:
        changed.append(f"reference views: {len(record.get('views') or [])} -> {len(expected)}")
    if changed:
        if not overwrite:
            raise ValueError(f"{folder / MANIFEST}: predicted with other settings ({'; '.join(changed)}); pass "
                             "--overwrite to replace this scan's results, or choose another --out")
        return None, [], {}
    done, sizes = _with_journals(folder, record)
    kept = [ref for ref in done if all(_view_path(folder, sub, ref).is_file() for sub in _VIEW_FILES)]
    return record, kept, {view: size for view, size in sizes.items() if int(view) in kept}


def _with_journals(folder: Path, record: dict) -> tuple[list[int], dict[str, list[int]]]:
    """The views a scan's manifest and its journals of the same settings list as done, and their sizes."""
    done, sizes = list(record.get("done", [])), dict(record.get("sizes", {}))
    for path in sorted(folder.glob(_JOURNAL.format(rank="*"))):
        journal = read_record(path)
        if journal.get("settings") == record.get("settings"):
            done += journal.get("done", [])
            sizes.update(journal.get("sizes", {}))
    return done, sizes


def _merge_journals(out: Path, expected: dict[str, list[int]]) -> None:
    """Each scan's journals merged into its manifest, then removed (rank 0, once every process is done)."""
    for scan, views in expected.items():
        record = read_record(out / scan / MANIFEST)
        done, sizes = _with_journals(out / scan, record)
        _write_manifest(out, scan, record["settings"], views, done, sizes)
        _remove_journals(out / scan)


def _write_journal(folder: Path, me: int, world: int, settings: dict, views: list[int],
                   sizes: dict[str, list[int]]) -> None:
    write_record(folder / _JOURNAL.format(rank=me), {
        "command": "predict", "rank": me, "world": world, "settings": settings, "done": sorted(views),
        "sizes": _sizes_of(sizes, views)})


def _sizes_of(sizes: dict[str, list[int]], views: list[int]) -> dict[str, list[int]]:
    """The recorded sizes of ``views``, in their order (views not yet predicted have none)."""
    return {str(view): sizes[str(view)] for view in views if str(view) in sizes}


def _remove_journals(folder: Path) -> None:
    for path in folder.glob(_JOURNAL.format(rank="*")):
        path.unlink(missing_ok=True)


def _write_manifest(out: Path, scan: str, settings: dict, expected: list[int], done: list[int],
                    sizes: dict[str, list[int]]) -> None:
    (out / scan).mkdir(parents=True, exist_ok=True)
    write_record(out / scan / MANIFEST, {
        "command": "predict", "geomvs": _version(), "settings": settings, "views": expected,
        "done": sorted(set(done)), "complete": set(done) >= set(expected),
        "sizes": _sizes_of(sizes, expected),  # one order, however run
    })


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("geomvs")
    except PackageNotFoundError:
        return "unknown"


def _view_path(folder: Path, sub: str, view: int) -> Path:
    return folder / sub / f"{view:08d}{_VIEW_FILES[sub]}"


def _view_files(folder: Path) -> list[Path]:
    """The files of the output layout in a scan folder (what predict writes per view)."""
    return sorted(path for sub, suffix in _VIEW_FILES.items() if (folder / sub).is_dir()
                  for path in (folder / sub).iterdir()
                  if path.is_file() and path.name.endswith(suffix) and _view_of(path) is not None)


def _remove_outputs(out: Path, scan: str) -> None:
    """Remove what predict and fuse wrote for ``scan`` (the layout's files only; anything else stays)."""
    folder = out / scan
    if (folder / "gipuma_input").is_dir():  # written by fuse --gipuma-input from these results
        shutil.rmtree(folder / "gipuma_input")
    masks = sorted((folder / "mask").glob("*.png")) if (folder / "mask").is_dir() else []
    _remove_journals(folder)
    for path in [*_view_files(folder), *masks, folder / "pair.txt", folder / MANIFEST, folder / FUSION_RECORD,
                 out / f"{scan}.ply", out / f"{scan}_cloud.png"]:
        path.unlink(missing_ok=True)


def _write_view(out: Path, scan: str, ref: int, batch: dict, depth_map: torch.Tensor, conf_map: torch.Tensor,
                stage_maps: list[torch.Tensor], depth_units: str) -> None:
    """One reference view's files of the output layout (see the module docstring).

    The preview is image | depth | confidence; a sample with ground truth (``depth`` and ``mask`` of the reference
    view at the maps' size, as the demo's) adds the ground truth, the error and the within-2-intervals mask.
    ``stage_maps`` (the estimator's stage confidences, coarsest first; may be empty) get a preview of their own.
    """
    folder = out / scan
    for sub in _VIEW_FILES:
        (folder / sub).mkdir(parents=True, exist_ok=True)
    write_pfm(_view_path(folder, "depth_est", ref), depth_map)
    write_pfm(_view_path(folder, "confidence", ref), conf_map)
    proj = batch["proj_matrices"]["stage3"][0, 0].double()
    values = batch["depth_values"][0]
    interval = float(values[1] - values[0])
    write_cam_txt(_view_path(folder, "cams", ref), proj[0].numpy(), proj[1, :3, :3].numpy(),
                  [float(values[0]), interval, len(values), float(values[-1])])
    image = np.round(batch["imgs"][0, 0].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    atomic_write_bytes(_view_path(folder, "images", ref), iio.imwrite("<bytes>", image, extension=".jpg"))
    truth = batch.get("depth")
    if isinstance(truth, torch.Tensor) and tuple(truth.shape[-2:]) == tuple(depth_map.shape):
        panels = error_panels(image, truth[0], depth_map, conf_map, mask=batch["mask"][0].bool(), interval=interval,
                              units=depth_units)
    else:
        panels = depth_panels(image, depth_map, conf_map, units=depth_units)
    save_panels(_view_path(folder, "preview", ref), panels)
    if stage_maps:
        save_panels(folder / "preview" / f"{ref:08d}{_STAGES_PREVIEW}", stage_confidence_panels(stage_maps, conf_map))


def _scan_folder(out: Path, scan: str) -> Path:
    """``out / scan``, refused unless it is a folder directly under ``out`` (a scan name is a plain name)."""
    folder = out / scan
    if scan in ("", ".", "..") or folder.resolve().parent != out.resolve():
        raise ValueError(f"scan {scan!r}: expected a plain folder name, which would write under {out}")
    return folder


def fuse_scan(
    scan_dir: str | Path, *, method: str = "geometric", progress: bool | str = True, **options
) -> FusedCloud:
    """Fuse one scan folder written by :func:`predict_dataset` (view by view, never all in memory).

    As the official fusion does, each view's masks are written as PNGs (``{scan}/mask/{ref:08d}_photo.png``,
    ``_geo.png``, ``_final.png``; white: kept) and their shares logged (debug level, one line per view, then
    a summary per scan). Views that keep under 1 % of their pixels get one warning naming the mask that
    removes most of them, the likely cause of a thin cloud.

    Args:
        scan_dir: ``{out}/{scan}``.
        method: ``"geometric"``, ``"dynamic"`` (TransMVSNet's dynamic fusion) or ``"gipuma"`` (fusibile's,
            :func:`geomvs.fusibile.fusibile_fusion`: every predicted view checked against every other).
        progress: show a progress bar, labelled "fuse {scan}" (a string replaces "fuse").
        **options: the options of :func:`geomvs.fusion.iter_fused_views` (thresholds, ``min_views``...), or with
            ``"gipuma"`` those of :func:`geomvs.fusibile.fusibile_fusion` (``prob_threshold``, ``disp_threshold``,
            ``num_consistent``).

    Returns:
        The fused :class:`~geomvs.fusion.FusedCloud`.
    """
    folder = Path(scan_dir)
    pairs: Sequence[ViewPair] = read_pair_txt(folder / "pair.txt")
    predicted = {entry.ref_view for entry in pairs}
    # Only views with a depth map can serve as sources.
    usable = [(e.ref_view, [s for s in e.src_views if s in predicted]) for e in pairs]

    def load(view: int) -> FusionView:
        camera = read_cam_txt(folder / "cams" / f"{view:08d}_cam.txt", depth_range=False)
        image = iio.imread(folder / "images" / f"{view:08d}.jpg")
        return FusionView(
            torch.from_numpy(np.ascontiguousarray(read_pfm(folder / "depth_est" / f"{view:08d}.pfm"))),
            torch.from_numpy(camera.intrinsic).float(),
            torch.from_numpy(camera.extrinsic).float(),
            torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1),
            torch.from_numpy(np.ascontiguousarray(read_pfm(folder / "confidence" / f"{view:08d}.pfm"))),
        )

    label = f"{progress if isinstance(progress, str) else 'fuse'} {folder.name}" if progress else False
    (folder / "mask").mkdir(exist_ok=True)
    shares: dict[int, dict[str, float]] = {}

    def record(fused) -> None:
        masks = {"photo": fused.photo_mask, "geo": fused.geo_mask, "final": fused.mask}
        for name, mask in masks.items():
            save_png(folder / "mask" / f"{fused.view:08d}_{name}.png", mask.astype(np.uint8) * 255)
        shares[fused.view] = {name: float(mask.mean()) for name, mask in masks.items()}
        log.debug("%s, ref-view %d: photo / geo / final mask %.4f / %.4f / %.4f", folder, fused.view,
                  *shares[fused.view].values())

    if method == "gipuma":  # every predicted view against every other, as fusibile
        cloud = fusibile_fusion(load, sorted(predicted), progress=label, on_view=record, **options)
        _explain(folder, shares, method, options)
        return cloud
    points, colors, views = [], [], []
    for fused in iter_fused_views(load, usable, method=method, progress=label, **options):
        record(fused)
        points.append(fused.points)
        colors.append(fused.colors)
        views.append(np.full(len(fused.points), fused.view, dtype=np.int32))
    _explain(folder, shares, method, options)
    if not points:
        return FusedCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.int32))
    return FusedCloud(np.concatenate(points), np.concatenate(colors), np.concatenate(views))


def _explain(folder: Path, shares: dict[int, dict[str, float]], method: str, options: dict) -> None:
    """Log a scan's mask shares, and warn about the views that keep almost nothing, naming the likely cause."""
    if not shares:
        return
    mean = {name: float(np.mean([share[name] for share in shares.values()])) for name in ("photo", "geo", "final")}
    log.info("%s: pixels kept: photometric %.1f %%, geometric %.1f %%, both %.1f %% (mean of %d views; masks in "
             "%s)", folder.name, *(100 * mean[name] for name in mean), len(shares), folder / "mask")
    thin = sorted(view for view, share in shares.items() if share["final"] < 0.01)
    if not thin:
        return
    photo = float(np.mean([shares[view]["photo"] for view in thin]))
    geo = float(np.mean([shares[view]["geo"] for view in thin]))
    threshold, needed = (("prob_threshold", "num_consistent") if method == "gipuma" else
                         ("conf_threshold", "min_views"))
    if photo <= geo:
        cause = (f"the photometric mask keeps {100 * photo:.1f} % there: {threshold} "
                 f"{options.get(threshold)} is high for this confidence, or the depth maps are unsure")
    else:
        cause = (f"the {method} consistency keeps {100 * geo:.1f} % there: the views disagree (wrong depth, cameras "
                 f"or pair.txt), or {needed} {options.get(needed)} asks more views than agree")
    log.warning("%s: view(s) %s keep under 1 %% of their pixels; %s", folder.name,
                ", ".join(map(str, thin)), cause)


class FuseResult(NamedTuple):
    """What :func:`fuse_output` did.

    Attributes:
        written: the PLY files, one per fused scan (those already fused with the same settings included).
        empty: scans where no pixel passed the filters: no PLY written.
    """

    written: list[Path]
    empty: list[str]


def fuse_output(
    out_dir: str | Path, *, method: str = "geometric", overwrite: bool = False, progress: bool | str = True,
    **options,
) -> FuseResult:
    """Fuse every scan folder under ``out_dir`` into ``{out_dir}/{scan}.ply``.

    Every scan is checked before any is fused: one whose ``manifest.json`` says predict did not finish, or whose
    depth maps are not all of the run the manifest records (mixed or missing), is refused. A folder without a
    manifest (another tool's output in the official layout) is fused as it is. Each fused scan gets a record
    (``{scan}/fusion.json``: the method and options); a rerun with the same settings keeps its PLY, one with other
    settings is refused unless ``overwrite``. ``{out}/.geomvs.lock`` keeps a second run out meanwhile.

    Under ``torch.distributed`` (call it from every process) rank 0 holds the lock and checks every scan, and
    each process fuses every ``world_size``-th scan to fuse (writing its PLY, picture, masks and record); every
    process returns the whole result.

    Args:
        out_dir: the folder :func:`predict_dataset` wrote.
        method: ``"geometric"``, ``"dynamic"`` or ``"gipuma"`` (see :func:`fuse_scan`).
        overwrite: replace PLY files fused with other settings (or by something else).
        progress: show progress bars, labelled "fuse {scan}" (a string replaces "fuse").
        **options: the options of :func:`geomvs.fusion.iter_fused_views`.

    Raises:
        FileNotFoundError: no scan folder in ``out_dir``.
        ValueError: an unfinished or mixed scan; a PLY of other settings without ``overwrite``; the lock held.
    """
    out = Path(out_dir)
    scans = sorted({p.parent for p in out.glob("*/pair.txt")} | {p.parent for p in out.glob(f"*/{MANIFEST}")})
    if not scans:
        raise FileNotFoundError(f"{out}: expected scan folders with pair.txt (the output of predict), found none")
    settings = as_json({"method": method, **options})
    world, me = world_size(), rank()
    with contextlib.ExitStack() as held:

        def check() -> tuple[list[Path], list[tuple[Path, Path, dict | None]]]:
            held.enter_context(output_lock(out, "fuse"))
            kept, todo = [], []
            for scan in scans:  # every scan checked before any is fused
                predictions = _finished_predictions(scan)
                ply, record = out / f"{scan.name}.ply", read_record(scan / FUSION_RECORD)
                if ply.exists():
                    same = record is not None and record.get("settings") == settings
                    if same and record.get("predictions") == predictions:
                        log.info("%s: already fused with these settings, kept", ply)
                        kept.append(ply)
                        continue
                    if not overwrite:
                        what = "not fused from these depth maps by geomvs fuse"
                        if record is not None and not same:
                            what = f"fused with other settings ({'; '.join(differences(record['settings'], settings))})"
                        raise ValueError(f"{ply}: {what}; pass --overwrite to replace it, or fuse another --out")
                todo.append((scan, ply, predictions))
            return kept, todo

        kept, todo = lead_decides(check)  # rank 0 holds the lock and checks; every process gets its verdict
        fused = {}  # scan -> its PLY, or None where no pixel passed
        for scan, ply, predictions in todo[me::world]:  # this process's share of the scans
            fused[scan] = _fuse_one(scan, ply, predictions, method=method, settings=settings,
                                    progress=progress if me == 0 else False, options=options)
        for share in gather(fused):  # also a barrier: rank 0 holds the lock until every scan is fused
            fused.update(share)
    written = kept + [fused[scan] for scan, _, _ in todo if fused[scan] is not None]
    return FuseResult(written, [scan.name for scan, _, _ in todo if fused[scan] is None])


def _fuse_one(scan: Path, ply: Path, predictions: dict | None, *, method: str, settings: dict,
              progress: bool | str, options: dict) -> Path | None:
    """Fuse one checked scan into ``ply`` with its picture and record; None (and none of them) when empty."""
    out = scan.parent
    cloud = fuse_scan(scan, method=method, progress=progress, **options)
    if len(cloud.points) == 0:
        for path in (ply, out / f"{scan.name}_cloud.png", scan / FUSION_RECORD):
            path.unlink(missing_ok=True)  # an earlier cloud of other settings must not pass for this one
        return None
    write_ply(ply, cloud.points, cloud.colors)
    _save_cloud_picture(out / f"{scan.name}_cloud.png", scan, cloud)
    write_record(scan / FUSION_RECORD, {"command": "fuse", "geomvs": _version(), "settings": settings,
                                        "predictions": predictions, "points": len(cloud.points)})
    log.info("%s: %d points", ply, len(cloud.points))
    return ply


_PICTURE_POINTS = 500_000
"""At most this many points (an even subsample) are drawn in a cloud's picture: seconds, not minutes, on DTU."""


def _save_cloud_picture(path: Path, folder: Path, cloud: FusedCloud) -> None:
    """The fused cloud seen by the scan's first reference camera, and shaded from an oblique one (PNG)."""
    first = read_pair_txt(folder / "pair.txt")[0].ref_view
    camera = read_cam_txt(_view_path(folder, "cams", first), depth_range=False)
    height, width = read_pfm(_view_path(folder, "depth_est", first)).shape[:2]
    step = max(1, -(-len(cloud.points) // _PICTURE_POINTS))
    scale = max(1.0, 320 / width)  # small synthetic views drawn large enough to read
    save_panels(path, cloud_panels(cloud.points[::step], cloud.colors[::step], camera.intrinsic, camera.extrinsic,
                                   height, width, scale=scale))


def _finished_predictions(folder: Path) -> dict | None:
    """The settings of the predict run a scan folder holds (None: no manifest, another tool's output).

    Raises:
        ValueError: predict did not finish the scan, or its depth maps are not all of that run.
    """
    record = read_record(folder / MANIFEST)
    if record is None:
        log.info("%s: no %s (another tool's output): fused as it is", folder, MANIFEST)
        return None
    done, expected = set(record.get("done", [])), record.get("views", [])
    if not record.get("complete") or not done >= set(expected):
        raise ValueError(f"{folder / MANIFEST}: predict did not finish this scan ({len(done & set(expected))} of "
                         f"{len(expected)} views); rerun the same geomvs predict command to finish it")
    foreign = [path for path in _view_files(folder) if _view_of(path) not in done]
    if foreign:
        raise ValueError(f"{foreign[0]}: not of the predict run {folder / MANIFEST} records (mixed outputs); rerun "
                         "geomvs predict with --overwrite")
    for view in sorted(done):
        for sub in ("depth_est", "confidence", "cams", "images"):
            if not _view_path(folder, sub, view).is_file():
                raise ValueError(f"{_view_path(folder, sub, view)}: missing, though {folder / MANIFEST} lists view "
                                 f"{view} as predicted; rerun geomvs predict with --overwrite")
    return record.get("settings")


def _view_of(path: Path) -> int | None:
    """The view number of an output file (``00000012.pfm``, ``00000012_cam.txt`` -> 12)."""
    stem = path.name[:8]
    return int(stem) if stem.isdigit() else None
