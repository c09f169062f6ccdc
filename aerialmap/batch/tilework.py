"""The work on one tile, as run on a batch worker: read with halo, classify, price, write, record.

A :class:`TileTask` is small, picklable data (paths, grids as dicts, the neighbouring tiles, settings), so
the same task runs in this process, in a local worker process or on a Dask worker of another machine that
sees the same file system. :func:`process_tile` never raises for a bad tile: it returns a
:class:`~aerialmap.batch.report.TileRecord` (as a dict) with status ``error`` and the reason.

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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import aerialmap

from ..classify.context import CellModel
from ..errors import AerialmapError, PointCloudError
from ..features.terrain import TerrainLayer
from ..grid import Grid
from ..io.pointcloud import PointCloud
from ..pipeline import Timings, classify_cloud_strips
from ..util import write_json_atomic
from .report import TileRecord
from .tiles import Tile, TileIndex, read_halo

log = logging.getLogger(__name__)

SIDECAR = "tile.json"
# what a tile writes (files, tags); part of the resume key, so tiles written before a change are redone
TILE_FORMAT = 3  # 3: geometry.tif (issue 16)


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
    return CellModel.load(path)


def classify_on_grid(cloud: PointCloud, out_grid: Grid, work: Grid, model: CellModel, *,
                     timings: Timings | None = None, geometry: bool = True
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, TerrainLayer | None]:
    """Classify on ``work`` (the tile padded by the halo, clipped to the survey) and crop to ``out_grid``.

    The work grid is the tile padded by the halo and clipped to the survey extent, so edge tiles see the
    raster edges a whole-survey run sees (the ground filter fills the empty cells of its raster, so a grid
    padded past the data would change the ground near the survey edge).
    Returns ``(classes, probabilities, dtm, geometry layer or None)`` on ``out_grid``; the cloud's arrays
    are released on the way.
    """
    inside = work.contains_point(cloud.x, cloud.y)
    if not inside.all():
        cloud = cloud.subset(inside)
    if len(cloud) == 0:
        raise PointCloudError("no points in the tile or its halo; the tile is empty")
    res = classify_cloud_strips(cloud, model, grid=work, timings=timings, release=True, geometry=geometry)
    rs, cs = out_grid.window_in(work)
    layer = res.geometry.crop(out_grid) if res.geometry is not None else None
    return res.classes[rs, cs], res.probs[rs, cs], res.dtm[rs, cs], layer


def _classes_from_file_on_grid(cloud: PointCloud, out_grid: Grid, work: Grid, spec: dict,
                               timings: Timings | None):
    """The file's own classes, the DTM and the geometry layer on ``work``, cropped to ``out_grid``;
    returns ``(classes, None, dtm, layer, class names, class colours)``."""
    from ..classes import load_class_list
    from ..features.ground import GroundConfig
    from ..pipeline import classes_from_file_grid

    if len(cloud) == 0 or not work.contains_point(cloud.x, cloud.y).any():
        raise PointCloudError("no points in the tile or its halo; the tile is empty")
    cl = load_class_list(spec["classes"])
    res = classes_from_file_grid(cloud, cl, float(spec["cell_size"]), grid=work,
                                 ground=GroundConfig.model_validate(spec["ground"]), timings=timings)
    rs, cs = out_grid.window_in(work)
    return res.classes[rs, cs], None, res.dtm[rs, cs], res.geometry.crop(out_grid), cl.names, cl.colors


def process_tile(task: TileTask) -> dict:
    """Process one tile; returns its :class:`TileRecord` as a dict (status ``ok`` or ``error``)."""
    t_start = time.perf_counter()
    rec = TileRecord(name=task.tile.name, path=str(task.tile.path), status="ok", points=task.tile.count)
    try:
        _run(task, rec)
    except (AerialmapError, MemoryError, OSError, ValueError) as err:
        rec.status = "error"
        rec.error = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
        log.warning("tile %s failed: %s", task.tile.name, rec.error)
    except Exception as err:  # noqa: BLE001 - a failing tile must never stop the batch
        rec.status = "error"
        rec.error = f"{type(err).__name__}: {err}"
        log.error("tile %s failed unexpectedly:\n%s", task.tile.name, traceback.format_exc())
    rec.seconds = round(time.perf_counter() - t_start, 3)
    return rec.to_dict()


def _run(task: TileTask, rec: TileRecord) -> None:
    from ..io.raster import write_class_raster, write_cost_map, write_probability_raster, write_raster

    timings = Timings()
    t0 = time.perf_counter()
    tile_grid = Grid.from_dict(task.tile_grid)
    work = Grid.from_dict(task.work_grid)
    survey = Grid.from_dict(task.survey_grid)
    index = TileIndex(tiles=list(task.neighbours), crs=task.crs)
    cloud, _used, problems = read_halo(index, work.bounds, crs=task.crs)
    if task.tile.name in problems:
        raise PointCloudError(problems[task.tile.name])
    rec.warnings += [f"halo from tile {n} missing ({e.splitlines()[0][:120]}); cells near it may differ"
                     for n, e in problems.items()]
    rec.halo_points = len(cloud)
    t0 = timings.add("read", t0)
    cost_grid = tile_grid.pad(task.cost_pad).clip(survey)
    if task.classes_from_file is not None:
        classes, probs, dtm, layer, names, colors = _classes_from_file_on_grid(cloud, cost_grid, work,
                                                                               task.classes_from_file, timings)
    else:
        model = load_model_cached(task.model_path, task.model_hash)
        classes, probs, dtm, layer = classify_on_grid(cloud, cost_grid, work, model, timings=timings,
                                                      geometry=task.geometry or task.vehicle is not None)
        names, colors = model.class_names, model.class_colors
    del cloud
    t0 = time.perf_counter()
    rs, cs = tile_grid.window_in(cost_grid)
    out = task.outputs()
    tags = {"tile": task.tile.name, "source": str(task.tile.path)}
    write_class_raster(out["classes"], classes[rs, cs], tile_grid, names, colors, tags=tags)
    if task.vehicle is not None:
        from ..cost import cost_from_classes

        profile = task.vehicle
        cost = cost_from_classes(classes, names, profile, cell_size=cost_grid.cell_size,
                                 probabilities=probs if profile.expected_cost is not False else None,
                                 dtm=dtm if profile.max_slope_deg is not None else None, geometry=layer)
        t0 = timings.add("cost", t0)
        # the tags of aerialmap costmap's cost rasters (docs/formats.md); the class raster is the sibling
        write_cost_map(out["cost"], cost[rs, cs], tile_grid, vehicle=profile, class_names=names,
                       classes_file=out["classes"], tags=tags)
    if task.probabilities and probs is not None:
        write_probability_raster(out["probabilities"], probs[rs, cs], tile_grid, names, tags=tags)
    if task.geometry:
        from ..io.raster import write_geometry_raster

        write_geometry_raster(out["geometry"], layer.crop(tile_grid), tags=tags)
    if task.dtm:
        write_raster(out["dtm"], dtm[rs, cs].astype(np.float32), tile_grid, nodata=None,
                     resampling="average", description="ground elevation", tags=tags)
    t0 = timings.add("write", t0)
    if task.las is not None:
        from ..io.lasout import write_classified_las

        write_classified_las(task.tile.path, task.las.path, classes[rs, cs], tile_grid,
                             np.asarray(task.las.codes), unknown_code=task.las.unknown_code,
                             keep_codes=task.las.keep_codes)
        timings.add("las", t0)
    rec.cells = tile_grid.size
    rec.unclassified_cells = int((classes[rs, cs] < 0).sum())
    rec.stages = {k: round(v, 3) for k, v in timings.stages.items()}
    rec.outputs = {k: str(v) for k, v in out.items()}
    write_json_atomic(Path(task.out_dir) / SIDECAR, {"key": task.key, "record": rec.to_dict()})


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

