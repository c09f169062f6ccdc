"""The batch job over survey tiles: train once, classify every tile with a halo, price, mosaic, route.

Execution
---------
Tiles are independent tasks (:class:`~aerialmap.batch.tilework.TileTask`) run by Dask distributed: by
default on a ``LocalCluster`` of worker *processes* on this machine (one thread each, all cores), or on an
existing cluster given by its scheduler address. Dask rather than ``concurrent.futures``: one code path for
one machine and many; a worker that dies (killed, out of memory) is restarted by its nanny and its tasks
are rescheduled on the others, whereas a dead ``ProcessPoolExecutor`` worker breaks the whole pool; and
per-worker memory limits come for free. ``scheduler="sync"`` runs the tasks in this process, one by one.

Resuming
--------
Every output is written under a temporary name and renamed; each tile's sidecar (written last) holds a
hash of the files it reads, the model and the settings. A rerun skips tiles whose sidecar matches, removes
temporary files left by a killed run, and rebuilds only what changed (``force`` recomputes everything).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Protocol

import numpy as np

from ..errors import AerialmapError, ConfigError, ModelError, WaypointError
from ..grid import Grid
from ..util import write_json_atomic
from .config import JobConfig, find_tiles
from .mosaic import mosaic, mosaic_preview
from .report import RunReport, TileRecord
from .tiles import CRS_FIX_CLI, TileIndex, build_index, footprint_grid, work_grid
from .tilework import LasSpec, TileTask, is_complete, process_tile, sha256_file, task_key, tile_codes

log = logging.getLogger(__name__)

TileFunction = Callable[[TileTask], dict]

SCHEDULER_ENV = "AERIALMAP_SCHEDULER"
# temporary names of aerialmap.util.atomic_path: ".<name>.<8 random chars>.part<suffix>"
_PARTIAL = re.compile(r"\..+\.[A-Za-z0-9_]{8}\.part(\.[A-Za-z0-9]+)?")


def default_scheduler(configured: str | None = None) -> str:
    """The scheduler when none is given on the command line.

    ``$AERIALMAP_SCHEDULER`` (e.g. a cluster address), else ``configured`` (the job config's), else ``local``.
    """
    return os.environ.get(SCHEDULER_ENV) or configured or "local"


class JobProgress(Protocol):
    """What the runner reports while it works (the CLI draws rich progress bars from it)."""

    def stage(self, name: str) -> None: ...

    def tiles(self, total: int) -> None: ...

    def tile_done(self, record: TileRecord) -> None: ...


class _MessageProgress:
    """Adapts a ``callable(str)`` (the CLI's stage printer) to :class:`JobProgress`."""

    def __init__(self, show: Callable[[str], None] | None) -> None:
        self.show = show or (lambda msg: None)
        self.total = 0
        self.done = 0

    def stage(self, name: str) -> None:
        self.show(name)

    def tiles(self, total: int) -> None:
        self.total, self.done = total, 0

    def tile_done(self, record: TileRecord) -> None:
        self.done += 1
        extra = f": {record.error}" if record.error else ""
        self.show(f"tile {self.done}/{self.total} {record.name} {record.status}{extra}")


def as_progress(progress) -> JobProgress:
    if progress is not None and hasattr(progress, "tile_done"):
        return progress
    return _MessageProgress(progress)


# ---------------------------------------------------------------------------------------------- housekeeping
def remove_partial_files(root: Path) -> int:
    """Delete temporary files (``.<name>.<random>.part<suffix>``) left under ``root`` by a killed run."""
    n = 0
    if not root.is_dir():
        return 0
    for p in root.rglob(".*.part*"):
        if p.is_file() and _PARTIAL.fullmatch(p.name):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                n += 1
    if n:
        log.info("removed %d partial file(s) left by an interrupted run under %s", n, root)
    return n


@contextlib.contextmanager
def run_lock(out_dir: Path) -> Iterator[None]:
    """Refuse to start when another live run writes to the same folder (a stale lock is taken over)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    lock = out_dir / ".aerialmap-run.lock"
    if lock.exists():
        try:
            pid = int(lock.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            pid = None
        if pid and pid != os.getpid() and _alive(pid):
            raise ConfigError(f"another aerialmap run (pid {pid}) is writing to {out_dir}; wait for it or "
                              f"remove {lock} if it is gone")
    lock.write_text(f"{os.getpid()}\n")
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# ---------------------------------------------------------------------------------------------- execution
def _error_record(task: TileTask, message: str) -> dict:
    return TileRecord(name=task.tile.name, path=str(task.tile.path), status="error", points=task.tile.count,
                      error=message).to_dict()


@contextlib.contextmanager
def dask_client(scheduler: str, *, workers: int | None = None, memory_limit: str | None = None):
    """A Dask client on a new LocalCluster (``scheduler == 'local'``) or on the scheduler at an address."""
    from distributed import Client, LocalCluster

    if scheduler == "local":
        n = workers or os.cpu_count() or 1
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                          memory_limit=memory_limit or "auto", silence_logs=logging.ERROR) as cluster, \
                Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout="20s")
    except (OSError, TimeoutError, ValueError) as err:
        raise ConfigError(f"cannot reach the Dask scheduler at {scheduler} ({err}); start one with "
                          f"'dask scheduler', workers with 'dask worker {scheduler}'") from None
    with client:
        yield client


def execute(tasks: list[TileTask], *, scheduler: str = "local", workers: int | None = None,
            memory_limit: str | None = None, tile_function: TileFunction | None = None,
            on_result: Callable[[TileTask, dict], None]) -> int:
    """Run tile tasks and call ``on_result(task, record_dict)`` as each finishes; returns the worker count.

    A task whose worker died more often than the scheduler allows (``distributed.scheduler.allowed-failures``)
    is reported as failed with the reason; the others go on.
    """
    fn = tile_function or process_tile
    if scheduler == "sync":
        for t in tasks:
            on_result(t, fn(t))
        return 1
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    with dask_client(scheduler, workers=workers, memory_limit=memory_limit) as client:
        n_workers = len(client.scheduler_info().get("workers", {}))
        if not tasks:
            return n_workers
        run_id = uuid.uuid4().hex[:8]
        futures = {client.submit(fn, t, key=f"tile-{t.tile.name}-{run_id}", pure=False): t for t in tasks}
        for fut in as_completed(futures):
            t = futures[fut]
            try:
                res = fut.result()
            except KilledWorker:
                res = _error_record(t, "the workers processing this tile died repeatedly (out of memory? "
                                       "raise the worker memory limit or use smaller tiles)")
            except Exception as err:  # noqa: BLE001 - report any worker-side failure for this tile
                res = _error_record(t, f"{type(err).__name__}: {err}")
            on_result(t, res)
            fut.release()
    return n_workers


# ---------------------------------------------------------------------------------------------- planning
def cost_pad_cells(vehicle, cell_size: float) -> int:
    """Cells around a tile the cost stage reads: the inflation radius plus the widest window of the
    geometry policy (the roof window, the 3 x 3 obstacle window, the slope gradient) and the square of the
    unknown-area opening (twice its side: erosion then dilation)."""
    if vehicle is None:
        return 0
    reach = max(1, vehicle.roof_window // 2)
    if vehicle.unknown_max_gap_m is not None:
        reach += 2 * (int(math.floor(vehicle.unknown_max_gap_m / cell_size + 1e-9)) + 1)
    return int(math.ceil(vehicle.radius_m / cell_size)) + reach + 1


def from_file_spec(pipeline) -> dict:
    """The ``classes_from_file`` settings of tile tasks from a :class:`~aerialmap.pipeline.PipelineConfig`."""
    return {"classes": pipeline.classes, "cell_size": pipeline.features.cell_size,
            "ground": pipeline.features.ground.model_dump(mode="json")}


def make_tasks(index: TileIndex, model_path: Path | None, out_root: Path, *, tile_dir: Callable[[str], Path],
               vehicle=None, probabilities: bool = False, dtm: bool = False, geometry: bool = False,
               las: Callable[[str], LasSpec] | None = None, classes_from_file: dict | None = None
               ) -> list[TileTask]:
    """One task per usable tile of the index, with its grids, neighbours and resume key.

    With ``classes_from_file`` (:func:`from_file_spec`) and no model, tiles take their points' own classes;
    the halo then covers the ground model and the 5 x 5 label window."""
    from ..classify.context import CellModel
    from ..pipeline import model_halo_m

    if classes_from_file is not None:
        from ..features.ground import GroundConfig, required_halo_m

        cell = float(classes_from_file["cell_size"])
        halo = float(required_halo_m(GroundConfig.model_validate(classes_from_file["ground"]))) + 3 * cell
        digest, model_path = "", ""
    else:
        model = CellModel.load(model_path)
        digest = sha256_file(model_path)
        cell = model.feature_config.cell_size
        halo = model_halo_m(model)
    survey = index.survey_grid(cell)
    cpad = cost_pad_cells(vehicle, cell)
    pad = int(math.ceil(halo / cell - 1e-9)) + cpad
    tasks = []
    for t in index.tiles:
        tg = footprint_grid(t, survey)
        wg = work_grid(tg, survey, pad)
        neigh = tuple(index.touching(wg.bounds))
        task = TileTask(tile=t, neighbours=neigh, crs=index.crs, tile_grid=tg.to_dict(),
                        work_grid=wg.to_dict(), survey_grid=survey.to_dict(), cost_pad=cpad,
                        model_path=str(model_path), model_hash=digest, out_dir=str(tile_dir(t.name)),
                        vehicle=vehicle, probabilities=probabilities, dtm=dtm, geometry=geometry,
                        las=las(t.name) if las else None, classes_from_file=classes_from_file)
        tasks.append(replace(task, key=task_key(task)))
    return tasks


def run_tiles(index: TileIndex, tasks: list[TileTask], report: RunReport, progress: JobProgress, *,
              force: bool, scheduler: str, workers: int | None, memory_limit: str | None,
              tile_function: TileFunction | None) -> list[TileRecord]:
    """Skip complete tiles, run the others, fill the report; returns the records in tile order."""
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
    report.workers = execute(todo, scheduler=scheduler, workers=workers, memory_limit=memory_limit,
                             tile_function=tile_function, on_result=on_result) if todo else 0
    report.stages["tiles"] = time.perf_counter() - t0
    order = [t.tile.name for t in tasks] + [b.name for b in index.bad]
    report.tiles = [records[n] for n in order]
    return report.tiles


# how mosaics are written (creation options, tags); in the mosaic sidecar, so older mosaics are rebuilt
MOSAIC_FORMAT = 2


def mosaic_kinds(*, cost: bool, probabilities: bool, dtm: bool, geometry: bool = False) -> dict[str, str]:
    """The mosaics of a batch and their overview resampling: classes, then cost, probabilities, DTM,
    geometry."""
    kinds = {"classes": "nearest"}
    if cost:
        kinds["cost"] = "nearest"
    if probabilities:
        kinds["probabilities"] = "average"
    if dtm:
        kinds["dtm"] = "average"
    if geometry:
        kinds["geometry"] = "average"
    return kinds


def build_mosaics(tasks: list[TileTask], records: list[TileRecord], out_dir: Path, kinds: dict[str, str]
                  ) -> dict[str, str]:
    """VRT + COG per output kind over the finished tiles; skipped when its sidecar shows nothing changed."""
    good = {r.name for r in records if r.status in ("ok", "skipped")}
    done = [t for t in tasks if t.tile.name in good]
    side = out_dir / ".mosaic.json"
    try:
        previous = json.loads(side.read_text())
    except (OSError, ValueError):
        previous = {}
    state = dict(previous)
    outputs: dict[str, str] = {}
    for kind, resampling in kinds.items():
        srcs = [t.outputs()[kind] for t in done if kind in t.outputs()]
        srcs = [p for p in srcs if p.is_file()]
        if not srcs:
            continue
        key = {"format": MOSAIC_FORMAT, "tiles": [[t.tile.name, t.key] for t in done]}
        vrt, tif = out_dir / f"{kind}.vrt", out_dir / f"{kind}.tif"
        if previous.get(kind) != key or not vrt.is_file() or not tif.is_file():
            mosaic(srcs, out_dir, kind, resampling=resampling)
            state[kind] = key
            write_json_atomic(side, state)
        outputs[f"{kind}_vrt"], outputs[f"{kind}_mosaic"] = str(vrt), str(tif)
    return outputs


# ---------------------------------------------------------------------------------------------- training
def _train_key(cfg: JobConfig, paths: list[Path], index: TileIndex) -> str:
    import hashlib

    from .tiles import file_fingerprint

    doc = {"pipeline": cfg.pipeline_config().model_dump(mode="json"),
           "tiles": [[str(p), file_fingerprint(p, mode=cfg.tiling.fingerprint)] for p in paths],
           "truth": cfg.train.truth, "crs": index.crs,
           "labels": None if cfg.train.labels is None else [str(cfg.train.labels),
                                                            sha256_file(cfg.train.labels)]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def training_tiles(cfg: JobConfig, index: TileIndex) -> list[Path]:
    """The usable tiles matching ``train.tiles`` (names, stems or globs), all tiles when it is absent."""
    import fnmatch

    if not cfg.train.tiles:
        return [t.path for t in index.tiles]
    chosen = []
    for t in index.tiles:
        if any(fnmatch.fnmatch(t.path.name, pat) or fnmatch.fnmatch(t.name, pat) or t.path.stem == pat
               for pat in cfg.train.tiles):
            chosen.append(t.path)
    if not chosen:
        raise ConfigError(f"train.tiles {cfg.train.tiles} matches no usable tile; check the names (the run "
                          f"report lists the tiles)")
    return chosen


def obtain_model(cfg: JobConfig, index: TileIndex, out_dir: Path, *, force: bool,
                 progress: JobProgress) -> Path:
    """The model file: ``train.model``, or trained once into ``out_dir/model.pt`` (kept while unchanged)."""
    from ..pipeline import train_tool

    if cfg.train.model is not None:
        from ..models import resolve_model

        try:
            return resolve_model(cfg.train.model)  # a file, or a built-in model's name
        except ModelError as err:
            raise ModelError(f"train.model: {err}") from None
    paths = training_tiles(cfg, index)
    key = _train_key(cfg, paths, index)
    model_path, side = out_dir / "model.pt", out_dir / "model.json"
    if not force and model_path.is_file():
        with contextlib.suppress(OSError, ValueError):
            if json.loads(side.read_text()).get("key") == key:
                progress.stage("model up to date: not retrained")
                return model_path
    progress.stage(f"training on {len(paths)} tile(s)")
    train_tool(paths, model_path, config=cfg.pipeline_config(), truth=cfg.train.truth,
               labels_path=cfg.train.labels, crs=index.crs, progress=progress.stage)
    write_json_atomic(side, {"key": key, "tiles": [str(p) for p in paths]})
    return model_path


# ---------------------------------------------------------------------------------------------- routes
def read_cost_window(cost_tif: Path, bbox: tuple[float, float, float, float]) -> tuple[np.ndarray, Grid]:
    """The part of a cost mosaic inside ``bbox`` (whole cells), as in-memory cost (+inf, NaN) and its grid."""
    from ..io.raster import read_cost_raster

    cost, g, meta = read_cost_raster(cost_tif, bounds=bbox)
    if g.size == 0:
        raise AerialmapError(f"the route's window {_extent_text(bbox)} (waypoints and margin) does not "
                             f"overlap the cost mosaic ({_extent_text(meta['raster_grid'].bounds)}); fix the "
                             f"waypoints")
    return cost, g


def _extent_text(bounds: tuple[float, float, float, float]) -> str:
    xmin, ymin, xmax, ymax = bounds
    return f"x {xmin:.3f}..{xmax:.3f}, y {ymin:.3f}..{ymax:.3f}"


def waypoint_outside(route, bounds: tuple[float, float, float, float], what: str, note: str, *,
                     grid: Grid | None = None) -> str | None:
    """The one-line error of the first waypoint of ``route`` outside ``bounds``, or None.

    ``what`` names the extent (``"the survey"``), ``note`` says where it comes from (quoted after the
    extent: ``"the tiles' header bounds"``). The bounds are inclusive (header bounds of points); with
    ``grid`` (a raster's, of those bounds) a waypoint must be in one of its cells, as the planner needs.
    """
    xmin, ymin, xmax, ymax = bounds
    for i, (x, y) in enumerate(route.waypoints):
        inside = bool(grid.contains_point(x, y)) if grid is not None else (xmin <= x <= xmax
                                                                           and ymin <= y <= ymax)
        if not inside:
            return (f"route {route.name}: waypoint {i + 1} ({x:.3f}, {y:.3f}) is outside {what} "
                    f"({_extent_text(bounds)}, {note}); fix it in the job config's routes (map CRS "
                    f"coordinates, x first)")
    return None


def check_routes(routes: list, index: TileIndex) -> None:
    """Fail before any tile is processed when a route's waypoint lies outside the survey extent.

    The extent is the union of the usable tiles' header bounds (the cost mosaic covers it), so a typo in
    a waypoint costs seconds, not the whole run. Raises :class:`~aerialmap.errors.WaypointError` naming the
    first such waypoint, the extent and the fix (and how many other routes have one).
    """
    problems = [m for r in routes
                if (m := waypoint_outside(r, index.extent, "the survey", "the tiles' header bounds")) is not None]
    if problems:
        more = f" ({len(problems) - 1} more route(s) have such waypoints)" if len(problems) > 1 else ""
        raise WaypointError(problems[0] + more)


def plan_routes(cfg: JobConfig, cost_tif: Path, out_dir: Path, report: RunReport) -> None:
    """Plan every route of the config over the cost mosaic; failures go to ``report.errors``."""
    import rasterio

    from ..io.vector import write_route_geojson
    from ..plan.route import plan_route

    with rasterio.open(cost_tif) as src:
        full = Grid.from_transform(src.transform, (src.height, src.width))
    for r in cfg.routes:
        wp = np.asarray(r.waypoints, dtype=np.float64)
        m = r.margin_m
        bbox = (wp[:, 0].min() - m, wp[:, 1].min() - m, wp[:, 0].max() + m, wp[:, 1].max() + m)
        try:
            # the survey extent was checked before the tiles; tiles that failed can leave holes at its edge
            off = waypoint_outside(r, full.bounds, "the cost mosaic", "without the tiles that failed",
                                   grid=full)
            if off is not None:
                raise WaypointError(off.removeprefix(f"route {r.name}: "))
            cost, grid = read_cost_window(cost_tif, bbox)
            route = plan_route(cost, grid, wp, planner=r.planner)
        except AerialmapError as err:
            report.errors.append(f"route {r.name}: {err}")
            report.routes.append({"name": r.name, "status": "error", "error": str(err)})
            continue
        path = write_route_geojson(out_dir / "routes" / f"{r.name}.geojson", route, grid.crs)
        report.routes.append({"name": r.name, "status": "ok", "path": str(path), "cost": float(route.cost),
                              "length_m": float(route.length_m)})


# ---------------------------------------------------------------------------------------------- tools
def run_job(cfg: JobConfig, *, scheduler: str | None = None, workers: int | None = None, force: bool = False,
            write_las: bool | None = None, progress=None, tile_function: TileFunction | None = None
            ) -> RunReport:
    """Run a batch job: index, model, tiles, mosaics, routes; writes ``report.json`` and returns the report.

    Parameters
    ----------
    cfg : JobConfig
        The validated job.
    scheduler : str, optional
        ``local``, ``sync`` or a Dask scheduler address (default: ``$AERIALMAP_SCHEDULER``, else
        ``cfg.run.scheduler``).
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

    Returns
    -------
    RunReport
        Check ``report.ok``; failed tiles are in ``report.failed`` and the summary.
    """
    from ..cost import load_vehicle

    prog = as_progress(progress)
    t_start = time.perf_counter()
    out_dir = Path(cfg.output.dir)
    scheduler = scheduler or default_scheduler(cfg.run.scheduler)
    workers = workers or cfg.run.workers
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
        report.stages["train"] = time.perf_counter() - t0
        vehicle = load_vehicle(cfg.vehicle)
        las = None
        if write_las:
            from ..classes import load_class_list
            from ..classify.context import CellModel

            lists = [cfg.pipeline_config().class_list(), load_class_list("asprs"), load_class_list("default")]
            names = lists[0].names if from_file else CellModel.load(model_path).class_names
            codes = tile_codes(names, lists)
            o = cfg.output

            def las(name: str) -> LasSpec:
                return LasSpec(path=str(out_dir / "las" / f"{name}.laz"), codes=codes,
                               unknown_code=o.unknown_code, keep_codes=tuple(o.las_keep_codes))
        tasks = make_tasks(index, model_path, out_dir, tile_dir=lambda n: out_dir / "tiles" / n,
                           vehicle=vehicle, probabilities=cfg.output.probabilities, dtm=cfg.output.dtm,
                           geometry=cfg.output.geometry, las=las, classes_from_file=from_file)
        prog.stage(f"classifying {len(tasks)} tile(s)")
        records = run_tiles(index, tasks, report, prog, force=force, scheduler=scheduler, workers=workers,
                            memory_limit=cfg.run.memory_limit, tile_function=tile_function)
        prog.stage("mosaics")
        t0 = time.perf_counter()
        kinds = mosaic_kinds(cost=vehicle is not None, probabilities=cfg.output.probabilities,
                             dtm=cfg.output.dtm, geometry=cfg.output.geometry)
        try:
            report.outputs.update(build_mosaics(tasks, records, out_dir, kinds))
        except AerialmapError as err:
            report.errors.append(f"mosaic: {err}")
        if model_path is not None:
            report.outputs["model"] = str(model_path)
        report.stages["mosaic"] = time.perf_counter() - t0
        if cfg.routes and "cost_mosaic" in report.outputs:
            prog.stage(f"planning {len(cfg.routes)} route(s)")
            t0 = time.perf_counter()
            plan_routes(cfg, Path(report.outputs["cost_mosaic"]), out_dir, report)
            report.stages["routes"] = time.perf_counter() - t0
        report.seconds = time.perf_counter() - t_start
        report.outputs["report"] = str(out_dir / "report.json")
        report.write(out_dir / "report.json")
    return report


def classify_tiles_tool(las_paths: list, model_path, out_dir, *, crs=None, probabilities: bool = False,
                        geometry: bool = True, classes_from_file: bool = False, class_list: str = "asprs",
                        preview: bool = True, progress=None, scheduler: str | None = None,
                        workers: int | None = None, force: bool = False, raise_on_failure: bool = True) -> dict:
    """Apply a trained model to many tiles with halos: per tile and as mosaics, the products of one tile.

    What :func:`aerialmap.pipeline.classify_tool` writes for one tile (classes, DTM, probabilities when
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
        (as :func:`aerialmap.pipeline.classify_tool`; no probabilities then).
    preview : bool
        Write ``classes.png``, a preview of the class mosaic.
    progress : callable(str) or JobProgress, optional
        Progress messages.
    scheduler, workers : optional
        As for :func:`run_job` (default: ``$AERIALMAP_SCHEDULER``, else ``local``).
    force : bool
        Recompute tiles whose outputs are up to date.
    raise_on_failure : bool
        Raise :class:`~aerialmap.batch.report.BatchError` after writing the mosaic and report when a tile
        failed (the CLI then exits non-zero).

    Returns
    -------
    dict with ``mosaic`` (DIR/classes.tif), ``vrt``, ``dtm`` (DIR/dtm.tif), ``probabilities``
    (DIR/probabilities.tif or None), ``preview`` (DIR/classes.png or None), ``tiles`` (tiles in the
    mosaic), ``failed`` and ``report``.
    """
    from ..classes import load_class_list
    from ..classify.context import CellModel
    from ..pipeline import PipelineConfig

    if classes_from_file and model_path is not None:
        raise ConfigError("give either a model (--model) or --classes-from-file, not both")
    if not classes_from_file and model_path is None:
        raise ConfigError("give a model (--model FILE, from aerialmap train) or --classes-from-file")
    prog = as_progress(progress)
    scheduler = scheduler or default_scheduler()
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
        model = CellModel.load(model_path)  # a clear error for a bad model before any work
        class_names, class_colors = model.class_names, model.class_colors
    with run_lock(out):
        remove_partial_files(out)
        index = build_index(find_tiles([str(p) for p in las_paths]), crs=crs, crs_fix=CRS_FIX_CLI)
        if not index.tiles:
            raise AerialmapError(f"no usable tile among {len(las_paths)}: {index.bad[0].error}")
        # the DTM as for one tile (classify_tool always writes it); no vehicle: no cost
        tasks = make_tasks(index, model_path, out, tile_dir=lambda n: out / n, probabilities=probabilities,
                           dtm=True, geometry=geometry, classes_from_file=from_file)
        prog.stage(f"classifying {len(tasks)} tile(s)")
        records = run_tiles(index, tasks, report, prog, force=force, scheduler=scheduler, workers=workers,
                            memory_limit=None, tile_function=None)
        prog.stage("mosaics")
        t0 = time.perf_counter()
        outputs = build_mosaics(tasks, records, out, mosaic_kinds(cost=False, probabilities=probabilities,
                                                                  dtm=True, geometry=geometry))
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
    if raise_on_failure:
        report.raise_for_failures(out / "report.json")
    n_ok = sum(r.status in ("ok", "skipped") for r in records)
    return {"mosaic": outputs.get("classes_mosaic", str(out / "classes.tif")),
            "vrt": outputs.get("classes_vrt"), "dtm": outputs.get("dtm_mosaic"),
            "geometry": outputs.get("geometry_mosaic"),
            "probabilities": outputs.get("probabilities_mosaic"),
            "preview": report.outputs.get("classes_preview"), "tiles": n_ok, "failed": len(report.failed),
            "report": str(out / "report.json")}
