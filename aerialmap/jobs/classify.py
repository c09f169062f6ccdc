"""The classify job: read one LAS/LAZ file, classify it (a model, or the points' own ASPRS codes) and write
its products: classes.tif, dtm.tif, geometry.tif, probabilities.tif and the classes.png preview.

``aerialmap classify`` of one file is a thin wrapper over :func:`classify_tool`. The in-memory steps are
those of :mod:`aerialmap.pipeline` (:func:`~aerialmap.pipeline.classify_cloud_strips`, the inference chain
over row strips; :func:`~aerialmap.pipeline.classes_from_file_grid`); this module reads the inputs and writes
the products through :mod:`aerialmap.io`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..classes import load_class_list
from ..errors import ConfigError, CRSError
from ..features import ground as _ground  # noqa: F401 - numba and the filter load with the job (while a helper decodes)
from ..features.terrain import TerrainLayer
from ..io.pointcloud import PendingRead, read_points
from ..pipeline import Progress, Timings, classes_from_file_grid, classify_cloud_strips, load_model


def read_geometry(path) -> TerrainLayer:
    """The geometry layer of a ``geometry.tif`` written by :func:`classify_tool` (or a batch tile)."""
    from ..io.raster import read_geometry_raster

    bands, grid, names, edges, _tags = read_geometry_raster(path)
    return TerrainLayer(grid, bands, names, edges)


def classify_tool(las_path, model_path, out_dir, *, crs=None, preview: bool = True, probabilities: bool = True,
                  geometry: bool = True, classes_from_file: bool = False, class_list: str = "asprs",
                  cell_size: float = 0.3, progress: Progress | None = None, timings: Timings | None = None,
                  units: bool | None = None, reading: PendingRead | None = None) -> dict:
    """Classify one tile: writes classes.tif, dtm.tif, geometry.tif, probabilities.tif and classes.png.

    With a model (``model_path``) the cells are classified by it; with ``classes_from_file`` (and no model)
    the class raster comes from the points' own ASPRS codes through ``class_list``
    (:func:`~aerialmap.pipeline.classes_from_file`; no probabilities then), on a grid of ``cell_size``.
    ``geometry`` writes the geometry layer (:mod:`aerialmap.features.terrain`), ``probabilities`` the class
    probabilities (one band per class; what ``aerialmap costmap`` prices by expected cost). ``timings``
    collects the seconds of every stage (read, sort, pca, ground, geometry, features, classify, write).

    With a model, a file whose points cover a small share of their bounding box (corridors, patches far
    apart, stray far-off points), or whose grid does not fit in memory, is classified by work units
    (:func:`unit_plan`, :mod:`aerialmap.features.occupancy`): the same classes and probabilities as the
    whole grid on every cell, with memory following the largest unit and work the occupied blocks; the
    rasters are then sparse tiled GeoTIFFs (:func:`aerialmap.io.raster.open_sparse_raster`) in which only
    the occupied blocks are stored and the rest reads as nodata. ``units``: None decides so, True always
    uses work units, False never (the whole grid, refused when it does not fit).

    ``reading``: the read of ``las_path`` already started (:func:`aerialmap.io.pointcloud.start_read`, with
    this ``crs`` and ``classification=classes_from_file``), e.g. by the command before it imported this
    module, so that a helper process decodes the file meanwhile; the result is the same.
    """
    try:
        return _classify_tool(las_path, model_path, out_dir, crs=crs, preview=preview,
                              probabilities=probabilities, geometry=geometry, classes_from_file=classes_from_file,
                              class_list=class_list, cell_size=cell_size, progress=progress, timings=timings,
                              units=units, reading=reading)
    finally:
        if reading is not None:
            reading.close()  # a read not taken (an error before it): its helper process is stopped


def _classify_tool(las_path, model_path, out_dir, *, crs, preview: bool, probabilities: bool, geometry: bool,
                   classes_from_file: bool, class_list: str, cell_size: float, progress: Progress | None,
                   timings: Timings | None, units: bool | None, reading: PendingRead | None) -> dict:
    if classes_from_file and model_path is not None:
        raise ConfigError("give either a model (--model) or --classes-from-file, not both")
    if not classes_from_file and model_path is None:
        raise ConfigError("give a model (--model FILE, from aerialmap train) or --classes-from-file to use the "
                          "points' own ASPRS classes")
    t0 = time.perf_counter()
    if model_path is not None:
        from ..models import resolve_model

        model_path = resolve_model(model_path)  # a file, or a built-in model's name ('aerialmap models')
    model = load_model(model_path) if model_path is not None else None
    cls_list = load_class_list(class_list) if classes_from_file else None
    if reading is not None:
        cloud = reading.result(warn_missing_crs=False)
    else:
        cloud = read_points(las_path, crs=crs, classification=classes_from_file, warn_missing_crs=False)
    if cloud.crs is None:
        raise CRSError(f"{las_path} has no CRS in its header; pass --crs EPSG:XXXX (the CRS the survey was "
                       f"delivered in) so that the rasters are georeferenced")
    n_points = len(cloud)
    if progress:
        progress(f"read {n_points:,} points")
    if timings:
        t0 = timings.add("read", t0)
    out = Path(out_dir)
    geometry_done = []
    work = unit_work(model, cls_list, class_list, cell_size, las_path, model_path, geometry, timings)
    plan = unit_plan(cloud, cell_size=work.cell_size, halo_m=work.halo_m, reach=work.reach, units=units)
    if plan is not None:
        return _classify_by_units(cloud, plan, work, out, model=model, las_path=las_path,
                                  probabilities=probabilities and model is not None, geometry=geometry,
                                  preview=preview, progress=progress, timings=timings)
    from .products import write_class_products

    tags = work.class_tags  # every product's (jobs.products.class_product_tags)
    with ExitStack() as gdal:
        gdal_env: list = []

        def small_cache() -> None:
            """From the first raster written on: GDAL's block cache of io.raster.windowed_io (its default,
            5 % of the memory, kept a copy of the tiles written and staged). Entered once, in this thread,
            for the writer threads too (GDAL's cache size is process-wide); left when the job ends."""
            if not gdal_env:
                from ..io.raster import windowed_io

                gdal_env.append(gdal.enter_context(windowed_io()))

        if model is not None:
            # the geometry layer is written in a thread while the features are computed, then dropped: the
            # peak memory of the classification never holds it
            with ThreadPoolExecutor(max_workers=1) as early:
                def sink(layer: TerrainLayer) -> Future:
                    small_cache()
                    geometry_done.append(write_class_products(out, layer.grid, geometry=layer, tags=tags,
                                                              pool=early)["geometry"])
                    return geometry_done[-1]

                res = classify_cloud_strips(cloud, model, progress=progress, release=True, timings=timings,
                                            geometry=geometry, geometry_sink=sink if geometry else None)
                del cloud
        else:
            res = classes_from_file_grid(cloud, cls_list, cell_size, geometry=geometry, timings=timings)
            probabilities = False
            del cloud
        names, colors = work.names, work.colors
        t0 = time.perf_counter()
        from ..io.preview import class_preview  # GDAL and matplotlib load after the peak of the work

        small_cache()
        classes = res.classes
        written = {"geometry": str(geometry_done[0].result())} if geometry_done else {}
        # the DTM and the classes are written in two threads (GDAL works without the GIL) while this thread
        # draws the preview, then writes the probabilities (the longest): from this thread their large
        # buffers (the staged raster, the overviews) reuse the memory the chain has freed, where a writer
        # thread's were fresh memory (glibc gives each thread its own arena): +0.1-0.15 GB at the job's peak
        with ThreadPoolExecutor(max_workers=2) as pool:
            done = write_class_products(out, res.grid, classes=classes, names=names, colors=colors, dtm=res.dtm,
                                        geometry=res.geometry, tags=tags, pool=pool)
            if preview:
                class_preview(out / "classes.png", classes, names, colors,
                              title=f"classes: {Path(las_path).name}")
            if probabilities:
                done.update(write_class_products(out, res.grid, names=names, probabilities=res.probs, tags=tags))
            for k, f in done.items():
                path = f.result()
                if k in ("probabilities", "geometry"):
                    written[k] = str(path)
        res.geometry = None
        if timings:
            timings.add("write", t0)
    counts = {n: int((classes == i).sum()) for i, n in enumerate(names)}
    return {"classes": str(out / "classes.tif"), "dtm": str(out / "dtm.tif"), **written, "points": n_points,
            "cells": res.grid.size, "unclassified_cells": int((classes < 0).sum()), "class_cells": counts}


#: work units are considered only for grids of at least this many cells (smaller ones: the whole grid)
UNITS_MIN_CELLS = 16_000_000
#: ... and used when they compute at most this share of the whole grid's cells, or when it does not fit
UNITS_SHARE = 0.5
#: at most this many 256 x 256 tiles in a sparse raster (17 G cells, e.g. 39 x 39 km at 0.3 m): the tile
#: tables of an empty one take 16 B per tile and band
MAX_SPARSE_TILES = 1 << 18


def unit_plan(cloud, *, cell_size: float, halo_m: float, reach: int, units: bool | None = None):
    """The work units of a cloud (:class:`~aerialmap.features.occupancy.WorkPlan`, points indexed) on the
    grid of ``cell_size``, each with a halo of ``halo_m`` and its blocks those within ``reach`` cells of a
    point, or None for the whole grid.

    ``units=None``: work units when the grid has at least :data:`UNITS_MIN_CELLS` cells and either they
    compute at most :data:`UNITS_SHARE` of its cells or the whole grid does not fit in memory
    (:func:`~aerialmap.grid.check_grid_budget`); units are split further while larger than the memory
    allows. True: always work units; False: never (None returned).
    """
    from ..errors import ResourceError
    from ..features.occupancy import BLOCK_CELLS, index_points, occupied_blocks, plan_work_units
    from ..grid import BYTES_PER_CELL, Grid, check_grid_budget
    from ..util import available_memory

    if units is False or len(cloud) == 0:
        return None
    grid = Grid.from_points(cloud.x, cloud.y, cell_size, cloud.crs, check_memory=False)
    if units is None and grid.size < UNITS_MIN_CELLS:
        return None
    fits = True
    try:
        check_grid_budget(grid, len(cloud))
    except ResourceError:
        fits = False
    if -(-grid.rows // BLOCK_CELLS) * -(-grid.cols // BLOCK_CELLS) > MAX_SPARSE_TILES:
        # the sparse rasters' tile tables alone would be large (or beyond GeoTIFF's limits): the extent is
        # refused as the whole grid is, in one line
        check_grid_budget(grid, len(cloud))
        return None
    if units is None and fits:
        # dense at a glance: the blocks of a sample of the points (a subset of the occupied ones) already
        # cover more than the share, so the whole grid, without reading every point's cell
        k = max(1, len(cloud) // 1_000_000)
        if len(occupied_blocks(cloud.x[::k], cloud.y[::k], grid, reach=0)) * BLOCK_CELLS ** 2 > \
                UNITS_SHARE * grid.size:
            return None
    blocks = occupied_blocks(cloud.x, cloud.y, grid, reach=reach)
    if units is None and fits and len(blocks) * BLOCK_CELLS ** 2 > UNITS_SHARE * grid.size:
        return None  # dense: the whole grid, without planning
    halo = int(np.ceil(halo_m / cell_size - 1e-9))
    plan = plan_work_units(blocks, grid, halo=halo, max_cells=max(BLOCK_CELLS ** 2,
                                                                 available_memory() // BYTES_PER_CELL))
    if units is None and fits and plan.work_cells > UNITS_SHARE * grid.size:
        return None
    return index_points(plan, cloud.x, cloud.y)


@dataclass(frozen=True)
class UnitWork:
    """What classifying by units needs of a job (:func:`unit_work`): the grid's cell, the halos (the whole one, for the
    ground model; ``small_m``, for the features and the labels from a DTM given), the reach of a point
    (cells), the ground settings, the class list, ``run(points, grid, dtm) -> ClassifiedGrid`` and the order
    in which the whole-grid job hands the points to the ground model."""

    cell_size: float
    halo_m: float
    small_m: float
    reach: int
    ground: object
    names: list
    colors: list
    class_tags: dict  # the tags of every product (jobs.products.class_product_tags)
    run: Callable
    sorted_ground: bool = True  # the ground model gets the points sorted by cell (else in file order)


def unit_work(model, cls_list=None, class_list: str = "", cell_size: float = 0.3, las_path="", model_path="",
              geometry: bool = True, timings: Timings | None = None) -> UnitWork:
    """The :class:`UnitWork` of ``model`` (or, without one, of the class list ``cls_list`` applied to the
    points' own codes on cells of ``cell_size``)."""
    from .products import class_product_tags

    if model is not None:
        from ..pipeline import model_halo_m

        fc = model.feature_config

        def run(sub, grid, dtm):
            return classify_cloud_strips(sub, model, grid=grid, release=True, timings=timings, geometry=geometry,
                                         dtm=dtm, fields_only=True)

        return UnitWork(fc.cell_size, model_halo_m(model), model_halo_m(model, include_ground=False),
                         max(fc.window, fc.local_window) // 2, fc.ground, model.class_names, model.class_colors,
                         class_product_tags(las_path, model=model_path), run)
    from ..features.ground_config import required_halo_m
    from ..features.stack import FeatureConfig

    ground = FeatureConfig(cell_size=cell_size).ground  # as classes_from_file_grid

    def run_file(sub, grid, dtm):
        return classes_from_file_grid(sub, cls_list, cell_size, grid=grid, geometry=geometry, timings=timings,
                                      dtm=dtm)

    # the batch's halos of the file's own classes: the ground model and the 5 x 5 label window
    return UnitWork(cell_size, float(required_halo_m(ground)) + 3 * cell_size, 5 * cell_size, 2, ground,
                     cls_list.names, cls_list.colors,
                     class_product_tags(las_path, classes_from=class_list),
                     run_file, sorted_ground=False)


def _classify_by_units(cloud, plan, work: UnitWork, out: Path, *, model, las_path, probabilities: bool,
                       geometry: bool, preview: bool, progress: Progress | None, timings: Timings | None) -> dict:
    """:func:`classify_tool` by work units: each unit's ground on its grid (core and the whole halo), its
    classes on its core padded by the small halo from that DTM, its core blocks written into sparse
    rasters of the whole grid."""
    from contextlib import ExitStack

    from ..errors import ModelError, ResourceError
    from ..features.stack import available_groups
    from ..grid import check_grid_budget
    from ..io.preview import class_preview
    from ..io.raster import (
        class_codes,
        open_sparse_class_raster,
        open_sparse_geometry_raster,
        open_sparse_probability_raster,
        open_sparse_raster,
    )
    from .products import DTM_DESCRIPTION, PRODUCT_FILES

    grid = plan.grid
    # the feature groups are those of the whole file (a unit of single returns still computes the return
    # features, as the whole grid does there): refused as the whole grid would refuse them
    dropped = [g for g in model.groups if g not in available_groups(cloud, model.groups)] if model else []
    if dropped:
        raise ModelError(f"the data lacks features the model needs (the {', '.join(dropped)} group); e.g. a "
                         f"model trained with colour needs coloured points: retrain without those feature groups")
    for i, u in enumerate(plan.units):  # before any work: a unit larger than memory is refused in one line
        try:
            check_grid_budget(u.grid, plan.candidate_count(u))
        except ResourceError as err:
            raise ResourceError(f"work unit {i + 1} of {len(plan.units)} (the file's occupied blocks, each with "
                                f"a {plan.halo * grid.cell_size:g} m halo): {err}") from None
    names, colors = work.names, work.colors
    k = len(names)
    n_points = len(cloud)
    if progress:
        progress(f"{len(plan.units)} work unit(s) over {plan.occupied_blocks} occupied blocks: "
                 f"{plan.work_cells:,} cells computed instead of {grid.size:,}")
    step = max(1, -(-max(grid.shape) // 640))  # the preview's thinning (io.preview.thinned, 640 px)
    thin = np.full((-(-grid.rows // step), -(-grid.cols // step)), -1, dtype=np.int16)
    counts = np.zeros(k, dtype=np.int64)
    tags = work.class_tags  # those of the whole grid's products (jobs.products)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, str] = {}
    with ExitStack() as stack:
        w_cls = stack.enter_context(open_sparse_class_raster(out / PRODUCT_FILES["classes"], grid, names,
                                                             colors, tags=tags))
        w_dtm = stack.enter_context(open_sparse_raster(out / PRODUCT_FILES["dtm"], grid, nodata=float("nan"),
                                                       description=DTM_DESCRIPTION, tags=tags,
                                                       resampling="average"))
        w_prob = stack.enter_context(open_sparse_probability_raster(out / PRODUCT_FILES["probabilities"], grid,
                                                                    names, tags=tags)) if probabilities else None
        w_geo = None

        def write_unit(u, small, res) -> None:
            """Write a unit's core blocks (in the writer thread, one unit after another)."""
            for rs, cs, lr, lc in core_windows(plan, u, small):
                cls = res.classes[lr, lc]
                w_cls.write(class_codes(cls, k), rs, cs)
                counts[:] += np.bincount(cls[cls >= 0].ravel().astype(np.int64), minlength=k)[:k]
                w_dtm.write(res.dtm[lr, lc].astype(np.float32), rs, cs)
                if w_prob is not None:
                    w_prob.write(np.moveaxis(res.probs[lr, lc], -1, 0), rs, cs)
                if w_geo is not None:
                    w_geo.write(np.moveaxis(res.geometry.bands[lr, lc], -1, 0), rs, cs)
                first_r, first_c = -(-rs.start // step) * step, -(-cs.start // step) * step
                if first_r < rs.stop and first_c < cs.stop:
                    thin[first_r // step:-(-rs.stop // step), first_c // step:-(-cs.stop // step)] = \
                        cls[first_r - rs.start::step, first_c - cs.start::step]

        writer = stack.enter_context(ThreadPoolExecutor(max_workers=1))
        written_unit = None
        for i, u, small, res in classified_units(cloud, plan, work, timings=timings):
            t0 = time.perf_counter()
            if geometry and w_geo is None:
                layer = res.geometry
                w_geo = stack.enter_context(open_sparse_geometry_raster(out / PRODUCT_FILES["geometry"], grid,
                                                                        list(layer.names), layer.edges_m, tags))
            if written_unit is not None:
                written_unit.result()
            written_unit = writer.submit(write_unit, u, small, res)
            del res
            if timings:
                timings.add("write (wait)", t0)
            if progress:
                progress(f"unit {i + 1}/{len(plan.units)}: {u.grid.rows:,} x {u.grid.cols:,} cells")
        if written_unit is not None:
            written_unit.result()
        if probabilities:
            written["probabilities"] = str(out / "probabilities.tif")
        if geometry:
            written["geometry"] = str(out / "geometry.tif")
    if preview:
        class_preview(out / "classes.png", thin, names, colors, title=f"classes: {Path(las_path).name}")
    classified = int(counts.sum())
    return {"classes": str(out / "classes.tif"), "dtm": str(out / "dtm.tif"), **written, "points": n_points,
            "cells": grid.size, "unclassified_cells": grid.size - classified,
            "class_cells": {n: int(c) for n, c in zip(names, counts)}, "units": len(plan.units),
            "work_cells": plan.work_cells}


def _core_grid(plan, unit, pad: int):
    """The bounding box of a unit's core blocks padded by ``pad`` cells, clipped to the whole grid."""
    from ..grid import Grid

    g, b = plan.grid, plan.block
    r0 = max(0, int(unit.blocks[:, 0].min()) * b - pad)
    r1 = min(g.rows, (int(unit.blocks[:, 0].max()) + 1) * b + pad)
    c0 = max(0, int(unit.blocks[:, 1].min()) * b - pad)
    c1 = min(g.cols, (int(unit.blocks[:, 1].max()) + 1) * b + pad)
    return Grid(g.col0 + c0, g.row0 - r0, r1 - r0, c1 - c0, g.cell_size, g.crs)


def classified_units(cloud, plan, work: UnitWork, *, timings: Timings | None = None):
    """Classify ``cloud`` unit by unit: yields ``(i, unit, grid, ClassifiedGrid)``, ``grid`` the unit's core
    padded by ``work.small_m`` (what the result covers); take each core block with :func:`core_windows`.

    Two passes, as the batch's tiles: the ground model on the unit's grid (core and the whole halo, the
    points in the order the whole-grid job hands them over), then ``work.run`` (the features and the
    chain, or the file's own classes) on the smaller grid from that DTM. The next unit's ground runs in a
    thread meanwhile. The cells of the core blocks equal those of the whole grid (tests/test_sparse_extent).
    """
    from ..features.ground import ground_surface

    small_pad = int(np.ceil(work.small_m / work.cell_size - 1e-9))

    def ground_of(u):
        """The unit's small grid, its DTM there and the indices of its points (a thread's work)."""
        idx = plan.points_of(u, cloud.x, cloud.y)
        x, y, z = cloud.x[idx], cloud.y[idx], cloud.z[idx]
        if work.sorted_ground:  # by cell, as the whole grid's job hands them over
            order = np.argsort(u.grid.flat_index(x, y), kind="stable")
            dtm = ground_surface(x[order], y[order], z[order], u.grid, work.ground)
            del order
        else:
            dtm = ground_surface(x, y, z, u.grid, work.ground)
        small = _core_grid(plan, u, small_pad)
        rs, cs = small.window_in(u.grid)
        return small, np.ascontiguousarray(dtm[rs, cs]), idx[small.contains_point(x, y)]

    if not plan.units:
        return
    with ThreadPoolExecutor(max_workers=1) as pool:
        nxt = pool.submit(ground_of, plan.units[0])
        for i, u in enumerate(plan.units):
            t0 = time.perf_counter()
            small, dtm, idx = nxt.result()
            if i + 1 < len(plan.units):
                nxt = pool.submit(ground_of, plan.units[i + 1])
            sub = cloud.subset(idx)
            del idx
            if timings:
                timings.add("ground (rest)", t0)
            res = work.run(sub, small, dtm)
            del sub, dtm
            yield i, u, small, res


def core_windows(plan, unit, grid):
    """Per core block of ``unit``: ``(rows, cols)`` slices in the whole grid and ``(rows, cols)`` in ``grid``
    (a grid holding the unit's core, e.g. that of :func:`classified_units`). Every cell of the occupied
    blocks is in exactly one unit's core blocks."""
    r0, c0 = plan.grid.row0 - grid.row0, grid.col0 - plan.grid.col0
    for br, bc in unit.blocks:
        rs, cs = plan.block_window(int(br), int(bc))
        yield rs, cs, slice(rs.start - r0, rs.stop - r0), slice(cs.start - c0, cs.stop - c0)
