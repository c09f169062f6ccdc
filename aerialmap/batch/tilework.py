"""The work on one tile or one unit of tiles, as run on a batch worker: read with halo, classify, price,
write, record; and the point stores and ground blocks of the survey's ground pass.

A :class:`TileTask` is small, picklable data (paths, grids as dicts, the neighbouring tiles, settings), so
the same task runs in this process, in a local worker process or on a Dask worker of another machine that
sees the same file system; a :class:`UnitTask` is several neighbouring tiles computed together.
:func:`process_tile` and :func:`process_unit` never raise for a bad tile: they return
:class:`~aerialmap.batch.report.TileRecord` dicts with status ``error`` and the reason.

Outputs of a tile go to its own folder, each written under a temporary name and renamed; the sidecar
``tile.json`` is written last and holds the resume key (a hash of the input files the tile reads, the
model and the settings), so a tile is complete exactly when its sidecar holds the current key.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import aerialmap

from ..classify.context import CellModel
from ..errors import AerialmapError, PointCloudError
from ..features.terrain import TerrainLayer
from ..grid import Grid
from ..io.pointcloud import PointCloud
from ..pipeline import Timings, classify_cloud_strips, load_model
from ..util import write_json_atomic
from .report import TileRecord, peak_rss
from .tiles import Tile, TileIndex, read_halo, read_halo_stores, store_status, write_store

log = logging.getLogger(__name__)

SIDECAR = "tile.json"
# what a tile writes (files, tags); part of the resume key, so tiles written before a change are redone
TILE_FORMAT = 5  # 3: geometry.tif (issue 16); 4: the DTM from the survey's ground pass (issue 19);
# 5: every product carries aerialmap classify's tags (jobs.products) and the tile's name (issue 18)


@dataclass(frozen=True)
class LasSpec:
    """Settings of the LAZ write-back of a tile."""

    path: str
    codes: tuple[int, ...]  # ASPRS code per model class index
    unknown_code: int = 1
    keep_codes: tuple[int, ...] = (7, 18)


@dataclass(frozen=True)
class TileTask:
    """Everything a worker needs to process one tile.

    Attributes
    ----------
    tile : Tile
        The tile.
    neighbours : tuple of Tile
        Every tile whose header bounds touch the work grid (the tile itself included).
    crs : str or None
        Survey CRS (WKT) used for every tile read.
    tile_grid, work_grid, survey_grid : dict
        :meth:`Grid.to_dict` of the tile's own cells, the grid it is computed on (padded by the halo and
        clipped to the survey) and the survey grid.
    cost_pad : int
        Cells around the tile grid that the cost stage needs (inflation radius, slope).
    model_path, model_hash : str
        The model file and the SHA-256 of its content (empty with ``classes_from_file``).
    out_dir : str
        The tile's output folder.
    vehicle : VehicleProfile or None
        Vehicle for the cost raster (None: classes only).
    probabilities, dtm, geometry : bool
        Also write probability / ground / geometry rasters (the cost uses the geometry layer whenever
        there is a vehicle, written or not).
    las : LasSpec or None
        LAZ write-back.
    classes_from_file : dict or None
        No model: the classes from the points' own ASPRS codes; ``{"classes": class list name or file,
        "cell_size": m, "ground": GroundConfig as a dict}``.
    stores : dict
        Tile name -> ``(folder, key)`` of the point store of every neighbour (empty: read the LAZ files).
    ground : dict or None
        The DTM from the survey's ground pass: ``{"file": the ground block's raster (.npy), "grid": the
        ground cells this tile takes from it}``; None: the tile runs the ground model on its work grid.
    key : str
        Resume key (see :func:`task_key`).
    """

    tile: Tile
    neighbours: tuple[Tile, ...]
    crs: str | None
    tile_grid: dict
    work_grid: dict
    survey_grid: dict
    cost_pad: int
    model_path: str
    model_hash: str
    out_dir: str
    vehicle: object | None = None
    probabilities: bool = False
    dtm: bool = False
    geometry: bool = False
    las: LasSpec | None = None
    classes_from_file: dict | None = None
    stores: dict | None = None
    ground: dict | None = None
    key: str = ""

    def outputs(self) -> dict[str, Path]:
        """The files the task writes (besides the sidecar)."""
        d = Path(self.out_dir)
        out = {"classes": d / "classes.tif"}
        if self.vehicle is not None:
            out["cost"] = d / "cost.tif"
        if self.probabilities:
            out["probabilities"] = d / "probabilities.tif"
        if self.dtm:
            out["dtm"] = d / "dtm.tif"
        if self.geometry:
            out["geometry"] = d / "geometry.tif"
        if self.las is not None:
            out["las"] = Path(self.las.path)
        return out


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def task_key(task: TileTask) -> str:
    """Hash of what a tile's outputs depend on: input files read, model, grids and output settings."""
    veh = task.vehicle.model_dump(mode="json") if task.vehicle is not None else None
    doc = {
        "tile": [task.tile.name, task.tile.fingerprint],
        "neighbours": sorted([t.name, t.fingerprint] for t in task.neighbours),
        "crs": task.crs, "tile_grid": task.tile_grid, "work_grid": task.work_grid,
        "survey_grid": task.survey_grid, "cost_pad": task.cost_pad, "model": task.model_hash, "vehicle": veh,
        "probabilities": task.probabilities, "dtm": task.dtm, "geometry": task.geometry,
        "classes_from_file": task.classes_from_file,
        "ground": None if task.ground is None else task.ground["grid"],
        "las": None if task.las is None else [task.las.path, list(task.las.codes), task.las.unknown_code,
                                              list(task.las.keep_codes)],
        "version": aerialmap.__version__, "format": TILE_FORMAT,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def is_complete(task: TileTask) -> TileRecord | None:
    """The stored record when the tile's sidecar holds ``task.key`` and every output exists, else None."""
    side = Path(task.out_dir) / SIDECAR
    try:
        doc = json.loads(side.read_text())
    except (OSError, ValueError):
        return None
    if doc.get("key") != task.key or not all(p.is_file() for p in task.outputs().values()):
        return None
    return TileRecord.from_dict(doc.get("record", {}))


@functools.lru_cache(maxsize=4)
def load_model_cached(path: str, digest: str) -> CellModel:
    """A model loaded once per worker process (keyed by path and content hash)."""
    return load_model(path)


def classify_on_grid(cloud: PointCloud, out_grid: Grid, work: Grid, model: CellModel, *,
                     timings: Timings | None = None, geometry: bool = True,
                     dtm: np.ndarray | Callable[[], np.ndarray] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, TerrainLayer | None]:
    """Classify on ``work`` (the tile padded by the halo, clipped to the survey) and crop to ``out_grid``.

    The work grid is the tile padded by the halo and clipped to the survey extent, so edge tiles see the
    raster edges a whole-survey run sees (the ground filter fills the empty cells of its raster, so a grid
    padded past the data would change the ground near the survey edge).
    ``dtm``: the ground on ``work`` from the survey's ground pass (else the ground model runs here, and
    ``work`` must then hold its halo), or a callable returning it (called once the points are sorted,
    beside the PCA kernel: :func:`~aerialmap.pipeline.classify_cloud_strips`).
    Returns ``(classes, probabilities, dtm, geometry layer or None)`` on ``out_grid``; the cloud's arrays
    are released on the way.
    """
    inside = work.contains_point(cloud.x, cloud.y)
    if not inside.all():
        cloud = cloud.subset(inside)
    if len(cloud) == 0:
        raise PointCloudError("no points in the tile or its halo; the tile is empty")
    res = classify_cloud_strips(cloud, model, grid=work, timings=timings, release=True, geometry=geometry,
                                dtm=dtm, fields_only=True)
    rs, cs = out_grid.window_in(work)
    layer = res.geometry.crop(out_grid) if res.geometry is not None else None
    return res.classes[rs, cs], res.probs[rs, cs], res.dtm[rs, cs], layer


def _classes_from_file_on_grid(cloud: PointCloud, out_grid: Grid, work: Grid, spec: dict,
                               timings: Timings | None, dtm: np.ndarray | None = None):
    """The file's own classes, the DTM and the geometry layer on ``work``, cropped to ``out_grid``;
    returns ``(classes, None, dtm, layer, class names, class colours)``."""
    from ..classes import load_class_list
    from ..features.ground_config import GroundConfig
    from ..pipeline import classes_from_file_grid

    if len(cloud) == 0 or not work.contains_point(cloud.x, cloud.y).any():
        raise PointCloudError("no points in the tile or its halo; the tile is empty")
    cl = load_class_list(spec["classes"])
    res = classes_from_file_grid(cloud, cl, float(spec["cell_size"]), grid=work,
                                 ground=GroundConfig.model_validate(spec["ground"]), timings=timings, dtm=dtm)
    rs, cs = out_grid.window_in(work)
    return res.classes[rs, cs], None, res.dtm[rs, cs], res.geometry.crop(out_grid), cl.names, cl.colors


@functools.lru_cache(maxsize=1)
def _worker_setup() -> None:
    """Once per worker process: keep freed memory for reuse, as the CLI does
    (:func:`aerialmap.util.keep_freed_memory`: fresh pages cost more than the arithmetic on them)."""
    from ..util import keep_freed_memory

    keep_freed_memory()


@dataclass(frozen=True)
class UnitTask:
    """Neighbouring tiles of one ground block computed together: one read, one classification on the
    union of their work grids (so small tiles do not each pay their own halo and per-call costs), then
    each tile's outputs cropped, priced and written as :func:`process_tile` writes them. The outputs are
    those of the tiles computed one by one (every cell of a tile sees its whole halo in both cases).

    Attributes
    ----------
    name : str
        Unit name (for logs, the scheduler and the records' ``unit``).
    tasks : tuple of TileTask
        The tiles, each with its own grids, outputs and resume key.
    work_grid : dict
        The union of the tiles' work grids (within the survey).
    ground : dict or None
        As :class:`TileTask` ``ground``, for ``work_grid``.
    skip : tuple of str
        Tiles computed but not written (complete already: a unit is always computed whole, so that a
        tile's outputs never depend on which of its unit's tiles a rerun had to redo).
    """

    name: str
    tasks: tuple[TileTask, ...]
    work_grid: dict
    ground: dict | None = None
    skip: tuple[str, ...] = ()

    @property
    def written(self) -> tuple[TileTask, ...]:
        """The tiles whose outputs the unit writes (and whose records it returns), in its order."""
        return tuple(t for t in self.tasks if t.tile.name not in self.skip)

    @classmethod
    def of(cls, task: TileTask) -> UnitTask:
        """The unit of one tile."""
        return cls(name="", tasks=(task,), work_grid=task.work_grid, ground=task.ground)

    @property
    def points(self) -> int:
        return sum(t.tile.count for t in self.tasks)  # for the scheduling order


def process_tile(task: TileTask, ground_ready: Callable[[], object] | None = None) -> dict:
    """Process one tile; returns its :class:`TileRecord` as a dict (status ``ok`` or ``error``)."""
    return process_unit(UnitTask.of(task), ground_ready)[0]


def process_unit(unit: UnitTask, ground_ready: Callable[[], object] | None = None) -> list[dict]:
    """Process the tiles of a unit; returns the :class:`TileRecord` dicts of ``unit.written`` (status
    ``ok`` or ``error``: a failure of the shared read or classification fails every tile of the unit, a
    failure while writing one tile only that tile).

    ``ground_ready``: when the unit's ground block may still be running, a callable that returns once it
    is done (the in-process scheduler's future): the unit then reads its points, sorts them and runs the
    PCA kernel meanwhile, and takes its DTM from the block's raster in the classification's ground thread
    (:func:`~aerialmap.pipeline.classify_cloud_strips` with a callable ``dtm``). The outputs are the same:
    only the moment the block's raster is read changes."""
    return start_unit(unit, ground_ready)()


def start_unit(unit: UnitTask, ground_ready: Callable[[], object] | None = None) -> Callable[[], list[dict]]:
    """:func:`process_unit` in two steps: computes the unit here (read, ground, features, classes) and
    returns the function that writes its tiles (each tile's rasters, then its sidecar) and returns the
    records; call it once, in any thread (the in-process scheduler writes a unit while it computes the
    next one). The outputs are those of :func:`process_unit`."""
    t_start = time.perf_counter()
    started = time.time()
    _worker_setup()
    recs = [TileRecord(name=t.tile.name, path=str(t.tile.path), status="ok", points=t.tile.count,
                       unit=unit.name) for t in unit.tasks]
    what = unit.name or unit.tasks[0].tile.name
    write = None
    try:
        write = _run_unit(unit, recs, ground_ready)
    except Exception as err:  # noqa: BLE001 - a failing tile must never stop the batch
        _fail(recs, err, what)

    def finish() -> list[dict]:
        nonlocal write
        w, write = write, None  # the unit's outputs are freed once written
        if w is not None:
            try:
                w()
            except Exception as err:  # noqa: BLE001 - as above
                _fail(recs, err, what)
            del w
        seconds = time.perf_counter() - t_start
        ended = time.time()
        n = max(1, sum(r.cells for r in recs))
        for r in recs:  # the unit's time shared by cells
            r.seconds = round(seconds * (r.cells / n if r.cells else 1.0 / len(recs)), 3)
            r.peak_rss = peak_rss()
            r.started, r.ended = round(started, 3), round(ended, 3)
        return [r.to_dict() for t, r in zip(unit.tasks, recs, strict=True) if t.tile.name not in unit.skip]

    return finish


def _fail(recs: list[TileRecord], err: BaseException, what: str) -> None:
    if isinstance(err, (AerialmapError, MemoryError, OSError, ValueError)):
        msg = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
        log.warning("tile %s failed: %s", what, msg)
    else:
        msg = f"{type(err).__name__}: {err}"
        log.error("tile %s failed unexpectedly:\n%s", what, traceback.format_exc())
    for r in recs:
        if r.status == "ok" and not r.outputs:
            r.status, r.error = "error", msg


def _run_unit(unit: UnitTask, recs: list[TileRecord], ground_ready: Callable[[], object] | None
              ) -> Callable[[], None] | None:
    """Compute the unit into ``recs``; returns the function writing its tiles (None: written already)."""
    timings = Timings()
    t0 = time.perf_counter()
    first = unit.tasks[0]
    work = Grid.from_dict(unit.work_grid)
    survey = Grid.from_dict(first.survey_grid)
    neighbours = {n.name: n for t in unit.tasks for n in t.neighbours}
    stores = {k: v for t in unit.tasks for k, v in (t.stores or {}).items()}
    index = TileIndex(tiles=list(neighbours.values()), crs=first.crs)
    if stores:
        cloud, _used, problems = read_halo_stores(index, work, stores)
    else:
        cloud, _used, problems = read_halo(index, work.bounds, crs=first.crs)
    own = [t.tile.name for t in unit.tasks if t.tile.name in problems]
    if own:
        if len(unit.tasks) == 1:
            raise PointCloudError(problems[own[0]])
        for t, r in zip(unit.tasks, recs, strict=True):  # the unit again without the unreadable tiles
            if t.tile.name in own:
                r.status, r.error = "error", f"PointCloudError: {problems[t.tile.name].splitlines()[0]}"
        rest = [(t, r) for t, r in zip(unit.tasks, recs, strict=True)
                if t.tile.name not in own and t.tile.name not in unit.skip]
        for t, r in rest:
            done = process_tile(t, ground_ready)
            r.__dict__.update(TileRecord.from_dict({**done, "unit": r.unit}).__dict__)
        return None
    dtm = None
    ground_problems: dict[str, str] = {}
    if unit.ground is not None:
        def take_dtm() -> np.ndarray:  # with ground_ready: in the classification's ground thread
            if ground_ready is not None:
                ground_ready()
            raster, found = tile_dtm(unit.ground, work)
            ground_problems.update(found)
            return raster

        # the block done: its raster now, as before; else once the points are sorted
        dtm = take_dtm() if ground_ready is None else take_dtm
    t0 = timings.add("read", t0)
    cost_grids = [Grid.from_dict(t.tile_grid).pad(t.cost_pad).clip(survey) for t in unit.tasks]
    out_grid = cost_grids[0]
    for g in cost_grids[1:]:
        out_grid = out_grid.union(g)
    halo_points = len(cloud)
    geometry = any(t.geometry or t.vehicle is not None for t in unit.tasks)
    if first.classes_from_file is not None:
        if callable(dtm):
            dtm = dtm()
        classes, probs, dtm, layer, names, colors = _classes_from_file_on_grid(cloud, out_grid, work,
                                                                               first.classes_from_file, timings,
                                                                               dtm)
    else:
        model = load_model_cached(first.model_path, first.model_hash)
        classes, probs, dtm, layer = classify_on_grid(cloud, out_grid, work, model, timings=timings,
                                                      geometry=geometry, dtm=dtm)
        names, colors = model.class_names, model.class_colors
    del cloud
    problems = {**ground_problems, **problems}
    shared = dict(timings.stages)
    cells = sum(Grid.from_dict(t.tile_grid).size for t in unit.tasks)

    def write() -> None:
        # the tiles' rasters are written two at a time (GDAL compresses without the GIL)
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=2) as pool:
            for t, r, cg in zip(unit.tasks, recs, cost_grids, strict=True):
                if r.status != "ok" or t.tile.name in unit.skip:
                    continue
                r.warnings += [f"halo from tile {n} missing ({e.splitlines()[0][:120]}); cells near it may "
                               f"differ" for n, e in problems.items()]
                r.halo_points = halo_points
                share = Grid.from_dict(t.tile_grid).size / max(1, cells)
                r.stages = {k: v * share for k, v in shared.items()}
                rs, cs = cg.window_in(out_grid)
                crop = (classes[rs, cs], None if probs is None else probs[rs, cs], dtm[rs, cs],
                        None if layer is None else layer.crop(cg))
                try:
                    _write_tile(t, r, cg, *crop, names, colors, pool)
                except Exception as err:  # noqa: BLE001 - this tile only
                    r.outputs = {}
                    _fail([r], err, t.tile.name)

    return write


def _write_tile(task: TileTask, rec: TileRecord, cost_grid: Grid, classes: np.ndarray, probs, dtm: np.ndarray,
                layer, names: list[str], colors, pool) -> None:
    """Price and write one tile from its crop (``cost_grid``: the tile padded by the cost halo); the
    sidecar last, once every raster is written."""
    from ..io.raster import write_cost_map
    from ..jobs.products import class_product_tags, write_class_products

    t0 = time.perf_counter()
    tile_grid = Grid.from_dict(task.tile_grid)
    rs, cs = tile_grid.window_in(cost_grid)
    out = task.outputs()
    spec = task.classes_from_file
    # the tags of aerialmap classify's products, and the tile's name
    tags = class_product_tags(task.tile.path, tile=task.tile.name, model=None if spec else task.model_path,
                              classes_from=spec["classes"] if spec else None)
    writes = list(write_class_products(
        task.out_dir, cost_grid, classes=classes, names=names, colors=colors, dtm=dtm if task.dtm else None,
        probabilities=probs if task.probabilities else None, geometry=layer if task.geometry else None,
        tags=tags, crop=tile_grid, pool=pool).values())
    if task.vehicle is not None:
        from ..cost import cost_from_classes

        profile = task.vehicle
        cost = cost_from_classes(classes, names, profile, cell_size=cost_grid.cell_size,
                                 probabilities=probs if profile.expected_cost is not False else None,
                                 dtm=dtm if profile.max_slope_deg is not None else None, geometry=layer)
        t0 = _add(rec, "cost", t0)
        # the tags of aerialmap costmap's cost rasters (docs/formats.md); the class raster is the sibling
        writes.append(pool.submit(write_cost_map, out["cost"], cost[rs, cs], tile_grid, vehicle=profile,
                                  class_names=names, classes_file=out["classes"], tags=tags))
    for w in writes:
        w.result()
    t0 = _add(rec, "write", t0)
    if task.las is not None:
        from ..io.lasout import write_classified_las

        write_classified_las(task.tile.path, task.las.path, classes[rs, cs], tile_grid,
                             np.asarray(task.las.codes), unknown_code=task.las.unknown_code,
                             keep_codes=task.las.keep_codes)
        _add(rec, "las", t0)
    rec.cells = tile_grid.size
    rec.unclassified_cells = int((classes[rs, cs] < 0).sum())
    rec.stages = {k: round(v, 3) for k, v in rec.stages.items()}
    rec.outputs = {k: str(v) for k, v in out.items()}
    write_json_atomic(Path(task.out_dir) / SIDECAR, {"key": task.key, "record": rec.to_dict()})


def _add(rec: TileRecord, stage: str, t0: float) -> float:
    t = time.perf_counter()
    rec.stages[stage] = rec.stages.get(stage, 0.0) + (t - t0)
    return t


# ---------------------------------------------------------------------------------------------- ground pass
@dataclass(frozen=True)
class StoreTask:
    """Decode one tile into its point store (:func:`~aerialmap.batch.tiles.write_store`)."""

    tile: Tile
    folder: str
    key: str
    crs: str | None
    cell_size: float


def run_store(task: StoreTask, pool=None) -> dict:
    """Write a tile's point store unless a complete one holds the key; returns its sidecar (never raises
    for a bad file: the sidecar then holds the error). ``pool``: a
    :class:`~aerialmap.io.pointcloud.DecodePool` decoding the file in a helper process, or the file's
    records decoded ahead on this Dask worker (:class:`~aerialmap.io.early.DecodedRecords`, or None when
    that failed: the file is read here); the returned sidecar then says ``early: true`` when they were
    used."""
    from ..io.early import DecodedRecords
    from ..io.pointcloud import RecordsReader

    _worker_setup()
    reader = RecordsReader(pool) if isinstance(pool, DecodedRecords) else None
    done = store_status(Path(task.folder), task.key)
    if done is not None:
        return done
    doc = write_store(task.tile, Path(task.folder), crs=task.crs, cell_size=task.cell_size, key=task.key,
                      pool=reader if reader is not None else pool)
    return {**doc, "early": True} if reader is not None and reader.used else doc


@dataclass(frozen=True)
class GroundTask:
    """The ground filter over one block of tiles, with its whole halo, once for all of them.

    Attributes
    ----------
    name : str
        Block name (for logs and the scheduler).
    tiles : tuple of Tile
        Every tile whose header bounds touch ``extent``.
    crs : str or None
        Survey CRS.
    extent : dict
        The feature-lattice grid the filter runs on: the block's tiles padded by the ground halo, clipped to
        the survey (as a whole-survey run's grid ends there).
    keep : dict
        The ground-raster cells kept: those the block's tiles take (see :class:`TileTask` ``ground``).
    config : dict
        :class:`~aerialmap.features.ground.GroundConfig` as a dict.
    stores : dict
        Tile name -> ``(folder, key)`` of the point stores.
    out : str
        The block's ground raster (``.npy``; a ``.json`` beside it holds its grid, or the error).
    points : int
        Estimated points read (for the scheduling order).
    """

    name: str
    tiles: tuple[Tile, ...]
    crs: str | None
    extent: dict
    keep: dict
    config: dict
    stores: dict
    out: str
    points: int = 0


def run_ground(task: GroundTask) -> dict:
    """Run the ground filter of a block; writes its kept DTM cells and the sidecar; never raises for bad
    data (the sidecar then holds the error, which the block's tiles report)."""
    _worker_setup()
    t0 = time.perf_counter()
    started = time.time()
    side = Path(task.out).with_suffix(".json")
    try:
        doc = _ground_block(task)
    except (AerialmapError, MemoryError, OSError, ValueError) as err:
        doc = {"ok": False, "error": f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}",
               "problems": {}}
    doc["seconds"] = round(time.perf_counter() - t0, 3)
    doc["started"], doc["ended"] = round(started, 3), round(time.time(), 3)
    doc["peak_rss"] = peak_rss()
    doc["name"] = task.name
    write_json_atomic(side, doc)
    return doc


def _ground_block(task: GroundTask) -> dict:
    from ..features._pca_kernels import counting_sort
    from ..features.ground import GroundConfig, ground_model
    from ..util import atomic_path

    extent = Grid.from_dict(task.extent)
    index = TileIndex(tiles=list(task.tiles), crs=task.crs)
    cloud, _used, problems = read_halo_stores(index, extent, task.stores, fields=("x", "y", "z"))
    if len(cloud) == 0:
        raise PointCloudError("no points in the ground block or its halo")
    # sorted by cell of the feature grid, as a whole-survey run hands its points to the ground model
    idx = extent.flat_index(cloud.x, cloud.y)
    order, _start = counting_sort(idx, extent.size)
    del idx, _start
    x, y, z = cloud.x[order], cloud.y[order], cloud.z[order]
    del cloud, order
    # the DTM alone (as classify's ground_surface): the per-point flags would cost a last pass over every point
    model = ground_model(x, y, z, GroundConfig.model_validate(task.config), extent=extent, want_ground=False)
    n = int(x.size)
    del x, y, z
    keep = Grid.from_dict(task.keep).clip(model.grid)
    rs, cs = keep.window_in(model.grid)
    with atomic_path(task.out) as tmp, open(tmp, "wb") as f:
        np.save(f, np.ascontiguousarray(model.dtm[rs, cs], dtype=np.float64))
    return {"ok": True, "grid": keep.to_dict(), "points": n, "problems": problems}


def ground_cells(work: Grid, ground_cell: float, crs: str | None = None) -> Grid:
    """The ground-raster cells a tile needs for the DTM on its work grid: those under it, plus two on
    every side, so that the bilinear resampling never clamps where the whole-survey raster does not."""
    return Grid.from_bounds(work.xmin, work.ymin, work.xmax - 1e-9 * ground_cell, work.ymax - 1e-9 * ground_cell,
                            ground_cell, crs).pad(2)


def tile_dtm(ground: dict, work: Grid) -> tuple[np.ndarray, dict[str, str]]:
    """The DTM on a tile's work grid from its ground block's raster; ``(dtm, problems of the block's halo)``.

    Raises :class:`~aerialmap.errors.PointCloudError` when the block's ground pass failed."""
    path = Path(ground["file"])
    try:
        doc = json.loads(path.with_suffix(".json").read_text())
    except (OSError, ValueError):
        raise PointCloudError(f"the ground pass of this tile's block left no result ({path}); run again") from None
    if not doc.get("ok"):
        raise PointCloudError(f"ground pass of the tile's block failed: {doc.get('error')}")
    block = Grid.from_dict(doc["grid"])
    need = Grid.from_dict(ground["grid"]).clip(block)
    rs, cs = need.window_in(block)
    raster = np.load(path, mmap_mode="r")[rs, cs]
    from ..features.ground import resample_to

    return resample_to(raster, need, work), dict(doc.get("problems") or {})


def tile_codes(class_names: list[str], class_lists: list) -> tuple[int, ...]:
    """ASPRS code of each model class: from the first class list that names it and gives it codes.

    A class no list maps gets 1 (unclassified), with a warning.
    """
    codes = []
    for n in class_names:
        code = None
        for cl in class_lists:
            if n in cl.names and cl.classes[cl.names.index(n)].asprs:
                code = cl.asprs_code(cl.names.index(n))
                break
        if code is None:
            log.warning("class '%s' has no ASPRS code in the class lists; its points are written as 1", n)
            code = 1
        codes.append(code)
    return tuple(codes)



def dask_setup(worker=None) -> None:
    """Dask's preload hook: ``dask worker --preload aerialmap.batch.tilework`` (and every local worker)
    imports what a unit of tiles imports on its first call (numba and the kernels' modules, GDAL, laspy) and
    loads the compiled kernels (:func:`~aerialmap.batch.warmup.warm_up_worker`: a tiny job) when the worker
    starts, not inside its first tasks, whose start they delayed by 2-3 s on a loaded machine."""
    from .. import cost  # noqa: F401
    from ..features import _pca_kernels, ground  # noqa: F401
    from ..io import lasout, raster  # noqa: F401
    from ..jobs import products  # noqa: F401
    from .warmup import warm_up_worker

    warm_up_worker()
