"""Tool functions of the aerial path: the core of each CLI command minus argument parsing.

The CLI, the batch runner and the service call these; each reads its inputs through :mod:`aerialmap.io`,
runs the pure stages (features -> model -> classes) and writes its outputs atomically.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import Field

from .classes import ClassList, load_class_list
from .classify.context import CellModel, ModelConfig, train_cell_model
from .classify.labels import labels_from_asprs, labels_from_polygons, labels_from_raster
from .config import StrictModel
from .errors import ConfigError, LabelError, ModelError
from .features.stack import FeatureConfig, FeatureCube, compute_features
from .grid import Grid
from .io.pointcloud import PointCloud, read_points

log = logging.getLogger(__name__)

Progress = Callable[[str], None]


class PipelineConfig(StrictModel):
    """Settings of the aerial classification: class list, features and model."""

    classes: str = "asprs"
    features: FeatureConfig = Field(default_factory=FeatureConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)

    def class_list(self) -> ClassList:
        return load_class_list(self.classes)


@dataclass
class Timings:
    stages: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, t0: float) -> float:
        t = time.perf_counter()
        self.stages[name] = self.stages.get(name, 0.0) + (t - t0)
        return t


def grid_for(cloud: PointCloud, cell_size: float) -> Grid:
    return Grid.from_points(cloud.x, cloud.y, cell_size, cloud.crs)


def features_for(cloud: PointCloud, config: FeatureConfig, *, grid: Grid | None = None,
                 groups: tuple[str, ...] | None = None, dtm: np.ndarray | None = None) -> FeatureCube:
    """Feature cube of a cloud on its own snapped grid (or on ``grid``)."""
    g = grid or grid_for(cloud, config.cell_size)
    return compute_features(cloud, g, config, groups=groups, dtm=dtm)


def truth_labels(cloud: PointCloud, grid: Grid, classes: ClassList, *, truth: str | None = None,
                 labels_path: str | Path | None = None) -> np.ndarray:
    """Label raster from the file's own ASPRS classes (``truth='asprs'``) or a polygon/raster label file."""
    if labels_path is not None:
        suffix = Path(labels_path).suffix.lower()
        if suffix in (".geojson", ".json"):
            return labels_from_polygons(labels_path, grid, classes.names)
        if suffix in (".tif", ".tiff"):
            return labels_from_raster(labels_path, grid, classes.names)
        raise ConfigError(f"labels file {labels_path}: expected .geojson (polygons) or .tif (label raster)")
    if truth == "asprs":
        return labels_from_asprs(cloud.x, cloud.y, cloud.classification, grid, classes)
    raise ConfigError(f"unknown truth '{truth}': use --truth asprs or --labels FILE")


def train_tool(las_paths: list, out_model, *, config: PipelineConfig | None = None, truth: str | None = "asprs",
               labels_path=None, crs=None, progress: Progress | None = None) -> CellModel:
    """Train a cell model on LAS/LAZ files and write it to ``out_model``."""
    config = config or PipelineConfig()
    classes = config.class_list()
    cubes, labels = [], []
    for path in las_paths:
        if progress:
            progress(f"features of {Path(path).name}")
        cloud = read_points(path, crs=crs)
        cube = features_for(cloud, config.features)
        cubes.append(cube)
        labels.append(truth_labels(cloud, cube.grid, classes, truth=truth, labels_path=labels_path))
    common = _common_names(cubes)
    cubes = [c.select(common) for c in cubes]
    names, colors = classes.names, classes.colors
    if labels_path is None:
        # a generic ASPRS mapping lists classes a survey may not have (water...): train on those present
        labels, keep = drop_absent_classes(labels, cubes, len(names))
        if len(keep) < len(names):
            absent = [n for i, n in enumerate(names) if i not in keep]
            warnings.warn(f"class(es) {', '.join(absent)} have no cells in the training data and are left out "
                          f"of the model", stacklevel=2)
            names, colors = [names[i] for i in keep], [colors[i] for i in keep]
    model = train_cell_model(cubes, labels, names, class_colors=colors, config=config.model,
                             feature_config=config.features, progress=progress)
    model.info["trained_on"] = [str(p) for p in las_paths]
    model.save(out_model)
    return model


def drop_absent_classes(labels: list[np.ndarray], cubes: list[FeatureCube], n_classes: int
                        ) -> tuple[list[np.ndarray], list[int]]:
    """Renumber labels to the classes that have valid labelled cells; returns the labels and kept indices."""
    counts = np.zeros(n_classes, dtype=np.int64)
    for lab, cube in zip(labels, cubes):
        m = (lab >= 0) & cube.valid
        counts += np.bincount(lab[m].astype(np.int64), minlength=n_classes)[:n_classes]
    keep = [i for i in range(n_classes) if counts[i] > 0]
    remap = np.full(n_classes + 1, -1, dtype=np.int16)
    remap[keep] = np.arange(len(keep))
    out = [np.where(lab >= 0, remap[np.clip(lab, 0, n_classes - 1)], -1).astype(np.int16) for lab in labels]
    return out, keep


def _common_names(cubes: list[FeatureCube]) -> list[str]:
    names = [n for n in cubes[0].names if all(n in c.names for c in cubes[1:])]
    if not names:
        raise LabelError("the training files share no feature; check them")
    return names


def classify_cloud(cloud: PointCloud, model: CellModel, *, grid: Grid | None = None,
                   timings: Timings | None = None, dtm: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, FeatureCube]:
    """Classes ``(rows, cols)`` (-1 unknown), probabilities and the feature cube of a cloud."""
    t0 = time.perf_counter()
    groups = model.groups
    cube = features_for(cloud, model.feature_config, grid=grid, groups=groups, dtm=dtm)
    missing = [n for n in model.feature_names if n not in cube.names]
    if missing:
        raise ModelError(f"the data lacks features the model needs ({', '.join(missing[:4])}...); e.g. a model "
                         f"trained with colour needs coloured points: retrain without those feature groups")
    if timings:
        t0 = timings.add("features", t0)
    classes, probs = model.predict_cube(cube)
    if timings:
        timings.add("classify", t0)
    return classes, probs, cube


def model_halo_m(model: CellModel, *, include_ground: bool = True) -> float:
    """Border (metres) a tile needs from its neighbours so its classes equal those of a whole-survey run.

    The feature windows and neighbourhoods (``FeatureConfig.halo_m``) plus, for every context iteration, one
    more context window (each iteration's neighbour mean reaches ``context_window // 2`` cells further).
    With ``include_ground=False`` the ground model's own reach is left out (for a DTM computed beforehand).
    """
    fc = model.feature_config
    ctx_cells = (model.context_window // 2) * model.context_iterations
    base = fc.halo_m()
    if not include_ground:
        from .features.ground import required_halo_m

        base -= float(required_halo_m(fc.ground))
    # window features of the cells used by the context means must be exact too: add the feature halo once
    return base + (ctx_cells + 1) * fc.cell_size


def tile_grid(bounds: tuple[float, float, float, float], cell_size: float, crs: str | None) -> Grid:
    """Grid of a tile from its header bounds (on the global lattice; neighbouring tiles share edges)."""
    return Grid.from_bounds(*bounds, cell_size, crs)


def classify_tile(cloud: PointCloud, tile: Grid, model: CellModel, *, halo_m: float | None = None,
                  timings: Timings | None = None) -> tuple[np.ndarray, np.ndarray, FeatureCube]:
    """Classify one tile from its points plus a halo of its neighbours' points, cropped to ``tile``.

    ``cloud`` holds the tile's points and every neighbour point within ``halo_m`` (default
    :func:`model_halo_m`) of the tile; the work grid is ``tile`` padded by the halo, so the result for each
    cell equals that of classifying the whole survey at once.
    """
    halo = model_halo_m(model) if halo_m is None else halo_m
    pad = int(np.ceil(halo / tile.cell_size))
    work = tile.pad(pad)
    inside = work.contains_point(cloud.x, cloud.y)
    if not inside.all():
        cloud = cloud.subset(inside)
    classes, probs, cube = classify_cloud(cloud, model, grid=work, timings=timings)
    rs, cs = tile.window_in(work)
    return classes[rs, cs], probs[rs, cs], cube.crop(tile)


@dataclass
class ClassifiedGrid:
    """Result of classifying a whole cloud strip by strip: classes, probabilities and DTM on ``grid``."""

    grid: Grid
    classes: np.ndarray
    probs: np.ndarray
    dtm: np.ndarray


def classify_cloud_strips(cloud: PointCloud, model: CellModel, *, grid: Grid | None = None,
                          max_cells: int = 1_500_000, progress: Progress | None = None,
                          timings: Timings | None = None) -> ClassifiedGrid:
    """Classify a large cloud in row strips with halos, so the feature memory is bounded by ``max_cells``.

    The ground model is computed once over the whole grid (as :func:`classify_cloud` does); every strip is
    classified on its rows padded by the feature and context halo and cropped, so the result equals
    :func:`classify_cloud` on the whole grid.
    """
    from .features.ground import ground_surface

    g = grid or grid_for(cloud, model.feature_config.cell_size)
    pad = int(np.ceil(model_halo_m(model, include_ground=False) / g.cell_size))
    t0 = time.perf_counter()
    full = g.pad(pad)
    dtm_g = ground_surface(cloud.x, cloud.y, cloud.z, g, model.feature_config.ground)
    # beyond the grid there are no points; edge values match the DTM's clamped bilinear sampling
    dtm_full = np.pad(dtm_g, pad, mode="edge")
    if timings:
        timings.add("ground", t0)
    k = model.n_classes
    classes = np.full(g.shape, -1, dtype=np.int16)
    probs = np.full(g.shape + (k,), np.nan, dtype=np.float32)
    rows_per = max(1, max_cells // max(1, g.cols + 2 * pad) - 2 * pad)
    # sort the points by row once, so each strip takes a contiguous slice instead of a full-cloud mask
    r_all, _ = full.world_to_cell(cloud.x, cloud.y)
    order = np.argsort(r_all, kind="stable")
    r_sorted = r_all[order]
    n_strips = -(-g.rows // rows_per)
    for i, r0 in enumerate(range(0, g.rows, rows_per)):
        nr = min(rows_per, g.rows - r0)
        tile = Grid(g.col0, g.row0 - r0, nr, g.cols, g.cell_size, g.crs)
        work = tile.pad(pad)
        a, b = np.searchsorted(r_sorted, [r0, r0 + nr + 2 * pad])
        part = cloud.subset(order[a:b])
        rs, cs = work.window_in(full)
        c, p, _ = classify_cloud(part, model, grid=work, dtm=dtm_full[rs, cs], timings=timings)
        ts, tc = tile.window_in(work)
        classes[r0:r0 + nr] = c[ts, tc]
        probs[r0:r0 + nr] = p[ts, tc]
        if progress and n_strips > 1:
            progress(f"classified strip {i + 1}/{n_strips}")
    return ClassifiedGrid(g, classes, probs, dtm_g)


def classify_tool(las_path, model_path, out_dir, *, crs=None, preview: bool = True, probabilities: bool = False,
                  progress: Progress | None = None) -> dict:
    """Apply a trained model to one tile: writes classes.tif, dtm.tif and classes.png into ``out_dir``."""
    from .io.preview import class_preview
    from .io.raster import write_class_raster, write_raster

    model = CellModel.load(model_path)
    cloud = read_points(las_path, crs=crs)
    res = classify_cloud_strips(cloud, model, progress=progress)
    classes = res.classes
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_class_raster(out / "classes.tif", classes, res.grid, model.class_names, model.class_colors,
                       tags={"source": str(las_path), "model": str(model_path)})
    write_raster(out / "dtm.tif", res.dtm.astype(np.float32), res.grid, nodata=None, resampling="average",
                 description="ground elevation")
    if probabilities:
        from .io.raster import write_probability_raster

        write_probability_raster(out / "probabilities.tif", res.probs, res.grid, model.class_names)
    if preview:
        class_preview(out / "classes.png", classes, model.class_names, model.class_colors,
                      title=f"classes: {Path(las_path).name}")
    counts = {n: int((classes == i).sum()) for i, n in enumerate(model.class_names)}
    return {"classes": str(out / "classes.tif"), "points": len(cloud), "cells": res.grid.size,
            "unclassified_cells": int((classes < 0).sum()), "class_cells": counts}
