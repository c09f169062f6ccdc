"""The batch job over survey tiles: train once, classify every tile with a halo, price, mosaic, route.

:func:`run_job` (``aerialmap run CONFIG.yaml``) and :func:`classify_tiles_tool` (``aerialmap classify`` of
many tiles) put together the modules of the batch: :mod:`~aerialmap.batch.housekeeping` (lock, checks,
leftovers of a killed run), :mod:`~aerialmap.batch.training` (the model, trained once),
:mod:`~aerialmap.batch.work` (tile tasks, ground blocks, units of tiles), :mod:`~aerialmap.batch.execute`
(local cores or a Dask cluster), :mod:`~aerialmap.batch.mosaic` (the mosaics) and
:mod:`~aerialmap.batch.routes` (the routes, planned by the plan job).

Resuming
--------
Every output is written under a temporary name and renamed; each tile's sidecar (written last) holds a
hash of the files it reads, the model and the settings. A rerun skips tiles whose sidecar matches, removes
temporary files left by a killed run, and rebuilds only what changed (``force`` recomputes everything).
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path

from ..errors import AerialmapError, ConfigError
from .config import JobConfig, find_tiles
from .execute import SCHEDULER_ENV, TileFunction, default_scheduler, execute, resolve_scheduler
from .housekeeping import (
    check_crs,
    check_model_classes,
    check_output_dir,
    remove_later,
    remove_partial_files,
    run_lock,
    wait_removals,
)
from .mosaic import MOSAIC_FORMAT, build_mosaics, mosaic_kinds, mosaic_preview
from .report import JobProgress, RunReport, TileRecord, as_progress
from .routes import check_routes, plan_routes
from .tiles import CRS_FIX_CLI, TileIndex, build_index
from .tilework import LasSpec, TileTask, is_complete, tile_codes
from .training import obtain_model
from .work import (
    GROUND_BLOCK_POINTS,
    MIN_UNITS,
    UNIT_POINTS,
    WORK_DIR,
    from_file_spec,
    make_tasks,
    make_units,
    plan_ground_pass,
    unit_groups,
)

log = logging.getLogger(__name__)

# names the runner's importers use (tests, scripts): defined in the modules above
__all__ = ["GROUND_BLOCK_POINTS", "MIN_UNITS", "MOSAIC_FORMAT", "SCHEDULER_ENV", "UNIT_POINTS", "WORK_DIR",
           "check_output_dir", "classify_tiles_tool", "default_scheduler", "make_tasks", "run_job", "run_tiles"]


# the in-process scheduler takes one ground block rather than two when two would filter more than this times
# the points (one block then runs beside its units' reading and PCA only); 1 km tiles of the bench strip: 1.15
SYNC_MAX_HALO_SHARE = 1.3


def run_tiles(index: TileIndex, tasks: list[TileTask], report: RunReport, progress: JobProgress, *,
              force: bool, scheduler: str, workers: int | None, memory_limit: str | None,
              tile_function: TileFunction | None, unit_points: int = 0, early=None) -> list[TileRecord]:
    """Skip complete tiles, run the others (in units of up to ``unit_points`` points of neighbouring small
    tiles, :func:`make_units`), fill the report; returns the records in tile order."""
    records: dict[str, TileRecord] = {}
    for b in index.bad:
        records[b.name] = TileRecord(name=b.name, path=str(b.path), status="bad", points=b.count,
                                     error=b.error)
    todo = []
    progress.tiles(len(tasks) + len(index.bad))
    for b in index.bad:
        progress.tile_done(records[b.name])
    for t in tasks:
        done = None if force else is_complete(t)
        if done is not None:
            rec = replace(done, status="skipped", seconds=0.0)
            records[t.tile.name] = rec
            progress.tile_done(rec)
        else:
            todo.append(t)

    def on_result(task: TileTask, res: dict) -> None:
        rec = TileRecord.from_dict(res)
        records[task.tile.name] = rec
        progress.tile_done(rec)

    t0 = time.perf_counter()
    if todo:
        store_root = Path(next(iter(todo[0].stores.values()))[0]).parent.parent
        shutil.rmtree(store_root / "ground", ignore_errors=True)  # ground blocks of an interrupted run
        # sync or one local worker on two cores: two blocks at least, so that the second block's ground runs
        # beside the first one's tiles
        cores = os.cpu_count() or 1
        one_local = scheduler == "local" and (workers or cores) == 1 and cores >= 2
        parallel = 2 if scheduler == "sync" or one_local else (workers or cores)
        pending = {t.tile.name for t in todo}
        if tile_function is not None or unit_points <= 0:
            groups = [[t] for t in todo]
        else:  # the units holding a pending tile, computed whole (see unit_groups)
            groups = [g for g in unit_groups(tasks, unit_points=unit_points)
                      if any(t.tile.name in pending for t in g)]
        members = [t for g in groups for t in g]
        # sync: two blocks unless their halos overlap so much that one block filters far fewer points (the
        # compact LiDAR HD copies: 7.79 M points in two blocks for 5.28 M; docs/batch.md, fourth round)
        planned, stores, grounds, block_of = plan_ground_pass(
            members, index, store_root, parallel=parallel, groups=groups,
            max_halo_share=SYNC_MAX_HALO_SHARE if scheduler == "sync" else None)
        by_name = {t.tile.name: t for t in planned}
        units = make_units([[by_name[t.tile.name] for t in g] for g in groups], pending)
        report.workers = execute(units, scheduler=scheduler, workers=workers, memory_limit=memory_limit,
                                 tile_function=tile_function, on_result=on_result, stores=stores,
                                 grounds=grounds, block_of=block_of, early=early,
                                 on_ground=lambda d: report.blocks.append(
                                     {k: d.get(k) for k in ("name", "ok", "points", "seconds", "peak_rss",
                                                            "error", "started", "ended")}))
        remove_later(store_root)  # the stores and blocks are not outputs
    else:
        report.workers = 0
        if early is not None:
            early.close()
    report.stages["tiles"] = time.perf_counter() - t0
    order = [t.tile.name for t in tasks] + [b.name for b in index.bad]
    report.tiles = [records[n] for n in order]
    return report.tiles


def run_job(cfg: JobConfig, *, scheduler: str | None = None, workers: int | None = None, force: bool = False,
            write_las: bool | None = None, progress=None, tile_function: TileFunction | None = None,
            early=None) -> RunReport:
    """Run a batch job: index, model, tiles, mosaics, routes; writes ``report.json`` and returns the report.

    Parameters
    ----------
    cfg : JobConfig
        The validated job.
    scheduler : str, optional
        ``auto``, ``local``, ``sync`` or a Dask scheduler address (default: ``$AERIALMAP_SCHEDULER``, else
        ``cfg.run.scheduler``, ``auto`` unless set: ``sync`` on 2 cores or fewer, else ``local``).
    workers : int, optional
        Local workers (default: ``cfg.run.workers``, else all cores).
    force : bool
        Recompute every tile (and retrain) even when its outputs are up to date.
    write_las : bool, optional
        Write tiles back as LAZ (default: ``cfg.output.write_las``).
    progress : JobProgress or callable(str), optional
        Progress reporting.
    tile_function : callable, optional
        Runs each task instead of :func:`~aerialmap.batch.tilework.process_tile` (a wrapper around it, for
        instrumentation or fault injection in tests).
    early : EarlyReads, optional
        LAZ files being decoded since before the job started (:mod:`aerialmap.io.early`; the command's,
        for a run in this process); the job closes it.

    Returns
    -------
    RunReport
        Check ``report.ok``; failed tiles are in ``report.failed`` and the summary.
    """
    try:
        return _run_job(cfg, scheduler=scheduler, workers=workers, force=force, write_las=write_las,
                        progress=progress, tile_function=tile_function, early=early)
    finally:
        if early is not None:
            early.close()


def _run_job(cfg: JobConfig, *, scheduler, workers, force, write_las, progress, tile_function, early
             ) -> RunReport:
    prog = as_progress(progress)
    t_start = time.perf_counter()
    out_dir = Path(cfg.output.dir)
    workers = workers or cfg.run.workers
    scheduler = resolve_scheduler(scheduler or default_scheduler(cfg.run.scheduler), workers)
    write_las = cfg.output.write_las if write_las is None else write_las
    report = RunReport(scheduler=scheduler)
    with run_lock(out_dir):
        remove_partial_files(out_dir)
        prog.stage("indexing tiles")
        t0 = time.perf_counter()
        ti = cfg.tiling
        index = build_index(cfg.tile_paths(), crs=cfg.crs, footprint=ti.footprint, tile_size_m=ti.tile_size_m,
                            tile_origin=ti.tile_origin, fingerprint=ti.fingerprint)
        report.stages["index"] = time.perf_counter() - t0
        check_crs(index, "set 'crs: EPSG:XXXX' in the job config")
        if cfg.routes and index.tiles:
            check_routes(cfg.routes, index)
        if not index.tiles:
            report.tiles = [TileRecord(name=b.name, path=str(b.path), status="bad", error=b.error)
                            for b in index.bad]
            report.errors.append("no usable tile")
            report.seconds = time.perf_counter() - t_start
            report.write(out_dir / "report.json")
            return report
        t0 = time.perf_counter()
        from_file = from_file_spec(cfg.pipeline_config()) if cfg.train.classes_from_file else None
        model_path = None if from_file else obtain_model(cfg, index, out_dir, force=force, progress=prog)
        if model_path is not None and cfg.train.model is not None:
            check_model_classes(model_path, cfg)
        report.stages["train"] = time.perf_counter() - t0
        vehicle = None
        if cfg.vehicle is not None:
            from ..cost import load_vehicle

            vehicle = load_vehicle(cfg.vehicle)
        las = None
        if write_las:
            from ..classes import load_class_list
            from ..pipeline import load_model

            lists = [cfg.pipeline_config().class_list(), load_class_list("asprs"), load_class_list("default")]
            names = lists[0].names if from_file else load_model(model_path).class_names
            codes = tile_codes(names, lists)
            o = cfg.output

            def las(name: str) -> LasSpec:
                return LasSpec(path=str(out_dir / "las" / f"{name}.laz"), codes=codes,
                               unknown_code=o.unknown_code, keep_codes=tuple(o.las_keep_codes))
        tasks = make_tasks(index, model_path, out_dir, tile_dir=lambda n: out_dir / "tiles" / n,
                           vehicle=vehicle, probabilities=cfg.output.probabilities, dtm=cfg.output.dtm,
                           geometry=cfg.output.geometry, las=las, classes_from_file=from_file)
        prog.stage(f"classifying {len(tasks)} tile(s)")
        kinds = mosaic_kinds(cost=vehicle is not None, probabilities=cfg.output.probabilities,
                             dtm=cfg.output.dtm, geometry=cfg.output.geometry)
        records = run_tiles(index, tasks, report, prog, force=force, scheduler=scheduler, workers=workers,
                            memory_limit=cfg.run.memory_limit, tile_function=tile_function,
                            unit_points=cfg.run.unit_points, early=early)
        prog.stage("mosaics")
        t0 = time.perf_counter()
        try:
            kept: list[str] = []
            report.outputs.update(build_mosaics(tasks, records, out_dir, kinds, kept, force=force))
            report.warnings += kept
        except AerialmapError as err:
            report.errors.append(f"mosaic: {err}")
        if model_path is not None:
            report.outputs["model"] = str(model_path)
        if any(k.endswith("_mosaic") for k in report.outputs):
            from ..io.stac import write_items

            try:  # the STAC catalog of the products: OUT/catalog.json, OUT/stac/
                report.outputs["stac_catalog"] = str(write_items(out_dir, report.outputs))
            except AerialmapError as err:
                report.errors.append(f"stac: {err}")
        report.stages["mosaic"] = time.perf_counter() - t0
        if cfg.routes and "cost_mosaic" in report.outputs:
            prog.stage(f"planning {len(cfg.routes)} route(s)")
            t0 = time.perf_counter()
            plan_routes(cfg, Path(report.outputs["cost_mosaic"]), out_dir, report,
                        tiles_failed=any(t.status == "error" for t in report.tiles))
            report.stages["routes"] = time.perf_counter() - t0
        report.seconds = time.perf_counter() - t_start
        report.outputs["report"] = str(out_dir / "report.json")
        report.write(out_dir / "report.json")
        wait_removals()
    return report


def classify_tiles_tool(las_paths: list, model_path, out_dir, *, crs=None, probabilities: bool = False,
                        geometry: bool = True, classes_from_file: bool = False, class_list: str = "asprs",
                        preview: bool = True, progress=None, scheduler: str | None = None,
                        workers: int | None = None, force: bool = False, raise_on_failure: bool = True,
                        early=None) -> dict:
    """Apply a trained model to many tiles with halos: per tile and as mosaics, the products of one tile.

    What :func:`aerialmap.jobs.classify.classify_tool` writes for one tile (classes, DTM, probabilities when
    asked, a PNG preview of the classes), here per tile (``DIR/<tile>/``) and as mosaics (VRT and COG, as
    :func:`run_job` makes them), plus the preview of the class mosaic and ``report.json``.

    Parameters
    ----------
    las_paths : list of path
        Tiles (files or globs).
    model_path : path
        Model written by ``aerialmap train``.
    out_dir : path
        Output folder: per tile ``<tile>/classes.tif``, ``<tile>/dtm.tif`` (and ``probabilities.tif``);
        mosaics ``classes.vrt`` + ``classes.tif``, ``dtm.vrt`` + ``dtm.tif`` (and ``probabilities.*``);
        ``classes.png`` and ``report.json``.
    crs : optional
        CRS of the tiles when their headers have none (or a wrong one).
    probabilities : bool
        Also write the class probabilities (one band per class), per tile and as a mosaic.
    geometry : bool
        Also write the geometry layer (``geometry.tif``), per tile and as a mosaic.
    classes_from_file, class_list :
        No model (``model_path`` None): the tiles' own ASPRS classes mapped through ``class_list``
        (as :func:`aerialmap.jobs.classify.classify_tool`; no probabilities then).
    preview : bool
        Write ``classes.png``, a preview of the class mosaic.
    progress : callable(str) or JobProgress, optional
        Progress messages.
    scheduler, workers : optional
        As for :func:`run_job` (default: ``$AERIALMAP_SCHEDULER``, else ``auto``).
    force : bool
        Recompute tiles whose outputs are up to date.
    raise_on_failure : bool
        Raise :class:`~aerialmap.batch.report.BatchError` after writing the mosaic and report when a tile
        failed (the CLI then exits non-zero).
    early : EarlyReads, optional
        As for :func:`run_job` (closed here).

    Returns
    -------
    dict with ``mosaic`` (DIR/classes.tif), ``vrt``, ``dtm`` (DIR/dtm.tif), ``probabilities``
    (DIR/probabilities.tif or None), ``preview`` (DIR/classes.png or None), ``tiles`` (tiles in the
    mosaic), ``failed`` and ``report``.
    """
    try:
        return _classify_tiles(las_paths, model_path, out_dir, crs=crs, probabilities=probabilities,
                               geometry=geometry, classes_from_file=classes_from_file, class_list=class_list,
                               preview=preview, progress=progress, scheduler=scheduler, workers=workers,
                               force=force, raise_on_failure=raise_on_failure, early=early)
    finally:
        if early is not None:
            early.close()


def _classify_tiles(las_paths, model_path, out_dir, *, crs, probabilities, geometry, classes_from_file, class_list,
                    preview, progress, scheduler, workers, force, raise_on_failure, early) -> dict:
    from ..classes import load_class_list
    from ..pipeline import PipelineConfig, load_model

    if classes_from_file and model_path is not None:
        raise ConfigError("give either a model (--model) or --classes-from-file, not both")
    if not classes_from_file and model_path is None:
        raise ConfigError("give a model (--model FILE, from aerialmap train) or --classes-from-file")
    prog = as_progress(progress)
    scheduler = resolve_scheduler(scheduler or default_scheduler(), workers)
    out = Path(out_dir)
    t_start = time.perf_counter()
    report = RunReport(scheduler=scheduler)
    from_file = None
    if classes_from_file:
        cl = load_class_list(class_list)  # a clear error for a bad class list before any work
        from_file = from_file_spec(PipelineConfig(classes=class_list))
        class_names, class_colors = cl.names, cl.colors
        probabilities = False
    else:
        from ..models import resolve_model

        model_path = resolve_model(model_path)  # a file, or a built-in model's name
        model = load_model(model_path)  # a clear error for a bad model before any work
        class_names, class_colors = model.class_names, model.class_colors
    tiles = find_tiles([str(p) for p in las_paths])  # a missing tile: its error before the folder is made
    with run_lock(out):
        remove_partial_files(out)
        index = build_index(tiles, crs=crs, crs_fix=CRS_FIX_CLI)
        if not index.tiles:
            raise AerialmapError(f"no usable tile among {len(las_paths)}: {index.bad[0].error}")
        check_crs(index, "pass --crs EPSG:XXXX")
        # the DTM as for one tile (classify_tool always writes it); no vehicle: no cost
        tasks = make_tasks(index, model_path, out, tile_dir=lambda n: out / n, probabilities=probabilities,
                           dtm=True, geometry=geometry, classes_from_file=from_file)
        prog.stage(f"classifying {len(tasks)} tile(s)")
        kinds = mosaic_kinds(cost=False, probabilities=probabilities, dtm=True, geometry=geometry)
        records = run_tiles(index, tasks, report, prog, force=force, scheduler=scheduler, workers=workers,
                            memory_limit=None, tile_function=None, unit_points=UNIT_POINTS, early=early)
        prog.stage("mosaics")
        t0 = time.perf_counter()
        kept: list[str] = []
        outputs = build_mosaics(tasks, records, out, kinds, kept, force=force)
        report.warnings += kept
        report.outputs.update(outputs)
        if preview and "classes_mosaic" in outputs:
            tif, png = Path(outputs["classes_mosaic"]), out / "classes.png"
            # drawn again only when the mosaic is newer (a rerun that changed nothing leaves it)
            if not png.is_file() or png.stat().st_mtime_ns < tif.stat().st_mtime_ns:
                n = sum(r.status in ("ok", "skipped") for r in records)
                mosaic_preview(tif, png, class_names, class_colors,
                               title=f"classes: mosaic of {n} tiles")
            report.outputs["classes_preview"] = str(png)
        report.stages["mosaic"] = time.perf_counter() - t0
        report.seconds = time.perf_counter() - t_start
        report.write(out / "report.json")
        wait_removals()
    if raise_on_failure:
        report.raise_for_failures(out / "report.json")
    n_ok = sum(r.status in ("ok", "skipped") for r in records)
    return {"mosaic": outputs.get("classes_mosaic", str(out / "classes.tif")),
            "vrt": outputs.get("classes_vrt"), "dtm": outputs.get("dtm_mosaic"),
            "geometry": outputs.get("geometry_vrt"),
            "probabilities": outputs.get("probabilities_mosaic"),
            "preview": report.outputs.get("classes_preview"), "tiles": n_ok, "failed": len(report.failed),
            "report": str(out / "report.json")}

