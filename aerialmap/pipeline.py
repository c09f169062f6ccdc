"""The in-memory steps of the aerial path that the jobs share: settings (:class:`PipelineConfig`), feature
cubes and truth labels of a cloud, the training data of several files, and the inference chain
(:func:`classify_cloud_strips`: points -> classes, probabilities, DTM and geometry layer, strip by strip).

The jobs that read and write files are :mod:`aerialmap.jobs.train` (``train_tool``) and
:mod:`aerialmap.jobs.classify` (``classify_tool``); the batch tiles, the evaluations and the demo call the
same steps.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import Field

from .classes import ClassList, load_class_list
from .classify.context import CellModel, ModelConfig
from .classify.labels import labels_from_asprs
from .config import StrictModel
from .errors import ConfigError, LabelError, ModelError
from .features.stack import FeatureConfig, FeatureCube, compute_features
from .features.terrain import TerrainLayer
from .grid import Grid
from .io.cellmodel import read_cell_model_state
from .io.labels import labels_from_polygons, labels_from_raster
from .io.pointcloud import PointCloud

log = logging.getLogger(__name__)

Progress = Callable[[str], None]


class PipelineConfig(StrictModel):
    """Settings of the aerial classification: class list, features and model.

    Attributes
    ----------
    classes : str
        Class list: a shipped name (``aerialmap/configs/classes``: ``asprs`` is ground, low_vegetation, tree,
        building and water by their ASPRS codes; ``default`` is road, grass, tree and building) or a YAML
        file.
    features : FeatureConfig
        How the per-cell features are computed.
    model : ModelConfig
        The classifier and its context retraining.
    """

    classes: str = "asprs"
    features: FeatureConfig = Field(default_factory=FeatureConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)

    def class_list(self) -> ClassList:
        return load_class_list(self.classes)


@dataclass
class Timings:
    """Seconds per named stage; ``hook(name)`` is called as each stage ends (e.g. to sample memory)."""

    stages: dict[str, float] = field(default_factory=dict)
    hook: Callable[[str], None] | None = None

    def add(self, name: str, t0: float) -> float:
        t = time.perf_counter()
        self.stages[name] = self.stages.get(name, 0.0) + (t - t0)
        if self.hook:
            self.hook(name)
        return time.perf_counter()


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


def require_two_classes(present: list[str], fix: str) -> None:
    """:class:`LabelError` ending with ``fix`` unless at least two classes have labelled cells."""
    if len(present) < 2:
        found = f"only class '{present[0]}' has" if present else "no class has"
        raise LabelError(f"{found} labelled cells with features, and a model needs at least two classes; {fix}")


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


def training_data(cubes: list[FeatureCube], labels: list[np.ndarray], classes: ClassList, *,
                  drop_absent: bool = True) -> tuple[list[FeatureCube], list[np.ndarray], list[str], list[str]]:
    """What training on several files needs: cubes on their common feature names and, with ``drop_absent``
    (truth from a generic ASPRS mapping), the labels renumbered to the classes that have cells.

    Returns ``(cubes, labels, class names, class colours)``; :func:`aerialmap.jobs.train.train_tool` and the
    leave-one-out evaluation both train through it.

    Raises
    ------
    LabelError
        The files share no feature, or fewer than two classes have labelled cells.
    """
    common = [n for n in cubes[0].names if all(n in c.names for c in cubes[1:])]
    if not common:
        raise LabelError("the training files share no feature; check them")
    cubes = [c.select(common) for c in cubes]
    names, colors = list(classes.names), list(classes.colors)
    if drop_absent:
        labels, keep = drop_absent_classes(labels, cubes, len(names))
        require_two_classes([names[i] for i in keep],
                            f"train on tiles that hold other classes too (check that their ASPRS codes match "
                            f"the class list '{classes.name}'), or give labels with --labels")
        names, colors = [names[i] for i in keep], [colors[i] for i in keep]
    return cubes, labels, names, colors


def model_features(cloud: PointCloud, model: CellModel, *, grid: Grid | None = None,
                   dtm: np.ndarray | None = None) -> FeatureCube:
    """The feature cube of a cloud as ``model`` was trained (its cell size, groups and settings).

    Raises
    ------
    ModelError
        The data lacks features the model needs (e.g. colour).
    """
    cube = features_for(cloud, model.feature_config, grid=grid, groups=model.groups, dtm=dtm)
    missing = [n for n in model.feature_names if n not in cube.names]
    if missing:
        raise ModelError(f"the data lacks features the model needs ({', '.join(missing[:4])}...); e.g. a model "
                         f"trained with colour needs coloured points: retrain without those feature groups")
    return cube


def classify_cloud(cloud: PointCloud, model: CellModel, *, grid: Grid | None = None,
                   timings: Timings | None = None, dtm: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, FeatureCube]:
    """Classes ``(rows, cols)`` (-1 unknown), probabilities and the feature cube of a cloud."""
    t0 = time.perf_counter()
    cube = model_features(cloud, model, grid=grid, dtm=dtm)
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
    With ``include_ground=False`` the ground model's own reach is left out (for a DTM computed beforehand,
    given on the tile's grid): two more cells then, for the bilinear heights of the points near its edge.
    """
    fc = model.feature_config
    ctx_cells = (model.context_window // 2) * model.context_iterations
    base = fc.halo_m()
    if not include_ground:
        from .features.ground_config import required_halo_m

        base -= float(required_halo_m(fc.ground)) - 2 * fc.cell_size
    # window features of the cells used by the context means must be exact too: add the feature halo once
    return base + (ctx_cells + 1) * fc.cell_size


@dataclass
class ClassifiedGrid:
    """Result of classifying a whole cloud strip by strip: classes, probabilities, DTM and the geometry
    layer (:class:`~aerialmap.features.terrain.TerrainLayer`, None when not asked for) on ``grid``;
    ``probs`` is None for classes taken from the file's own codes."""

    grid: Grid
    classes: np.ndarray
    probs: np.ndarray | None
    dtm: np.ndarray
    geometry: TerrainLayer | None = None


def classify_cloud_strips(cloud: PointCloud, model: CellModel, *, grid: Grid | None = None,
                          max_cells: int = 262_144, progress: Progress | None = None,
                          timings: Timings | None = None, release: bool = False,
                          geometry: bool = True,
                          geometry_sink: Callable[[TerrainLayer], Future | None] | None = None,
                          dtm: np.ndarray | Callable[[], np.ndarray] | None = None,
                          fields_only: bool = False) -> ClassifiedGrid:
    """Classify a large cloud strip by strip, holding only a few numbers per cell for the whole grid.

    The points are sorted by cell once; the ground model (whole grid) runs in a thread beside the PCA
    kernel. Each strip of rows then gets its per-cell channels and, in one compiled pass, its window
    features, their scaling and the first layer of every network of the chain
    (:func:`~aerialmap.classify.context.projection_weights`); the feature cube itself never exists for the
    whole grid. The context chain finally runs on those projections. The result equals
    :func:`classify_cloud` on the whole grid (tested). With ``release`` the cloud's arrays are dropped once
    sorted (the caller's cloud is emptied), which saves a copy of the points. With ``geometry`` the
    geometry layer (:func:`aerialmap.features.terrain.terrain_layer`) is computed from the same sorted
    heights once the coordinates are dropped; with ``geometry_sink`` it is handed to that callable as soon
    as computed (e.g. to write it in a thread while the features are computed) and not kept in the result,
    so the peak memory of the classification does not hold it; when the sink returns a future (that
    write), it is awaited before the context chain allocates its arrays, so the two never coexist.
    ``dtm``: the ground elevation at the cell centres of ``grid`` when computed beforehand (the batch's
    ground pass over the survey); the ground model is then not run. ``dtm`` may also be a callable that
    returns it (e.g. waiting on that ground pass): it is called in the ground thread, after the points are
    read and sorted, so the sort and the PCA kernel run meanwhile. ``fields_only``: the intensity and
    return groups the model reads are computed whenever their fields exist (a batch tile, whose survey has
    them; :func:`~aerialmap.features.stack.available_groups`).
    """
    from .classify.context import chain_stages, project_features, projection_weights, run_chain_projected
    from .features.stack import (
        available_groups,
        cell_order,
        channel_layout,
        pca_rows,
        project_rows,
        raw_rows,
        sort_points,
        window_names,
        window_rows,
    )

    fc = model.feature_config
    g = grid or grid_for(cloud, fc.cell_size)
    t0 = time.perf_counter()
    groups = available_groups(cloud, model.groups, fields_only=fields_only)
    names = window_names(fc, channel_layout(groups)[0])
    missing = [n for n in model.feature_names if n not in names]
    if missing:
        raise ModelError(f"the data lacks features the model needs ({', '.join(missing[:4])}...); e.g. a model "
                         f"trained with colour needs coloured points: retrain without those feature groups")
    take = np.array([names.index(n) for n in model.feature_names], dtype=np.int64)
    part, order, start = cell_order(cloud, g)
    release = release or part is not cloud  # a subset (points outside the grid dropped) is ours
    cloud = part
    # the geometry layer's "last" band reads the return numbers even when the model does not
    extra = ("returns",) if (geometry and "returns" not in groups and cloud.return_number is not None
                             and cloud.number_of_returns is not None) else ()
    sp = sort_points(cloud, g, fc, tuple(groups) + extra, None, release=release, order=(order, start))
    sp.groups = tuple(groups)
    del order, cloud
    has_points = np.diff(sp.start).reshape(g.shape) > 0
    if timings:
        t0 = timings.add("sort", t0)
    # the ground model (mostly serial) runs in a thread meanwhile the PCA kernel (parallel, without the
    # GIL) works on the same sorted points, so both cores stay busy
    with ThreadPoolExecutor(max_workers=1) as pool:
        if dtm is None:
            ground = pool.submit(_ground_and_hag, sp.x, sp.y, sp.z, g, fc.ground, geometry or "height" in groups)
        else:
            ground = pool.submit(_hag_of, sp.x, sp.y, sp.z, dtm, g, geometry or "height" in groups)
        pca = None
        if "pca" in groups:
            pca = np.empty(g.shape + (3,), dtype=np.float32)
            pca_rows(sp, fc, 0, g.rows, pca, 0)
            if timings:
                t0 = timings.add("pca", t0)
        if not ground.done() and len(sp.x) >= WARM_UP_POINTS:
            _warm_up(sp, model, geometry)  # meanwhile: the later steps' kernels
        dtm, sp.hag = ground.result()
    if timings:
        t0 = timings.add("ground (rest)", t0)
    sp.x = sp.y = sp.z = None  # done with the coordinates (PCA computed): the cell channels read attributes
    layer = sunk = None
    if geometry:
        from .features.terrain import terrain_layer

        # the return numbers are sorted when the model uses return features (the default models do)
        layer = terrain_layer(sp.hag, sp.start, dtm, g, return_number=sp.return_number,
                              number_of_returns=sp.number_of_returns)
        if "height" not in groups:
            sp.hag = None
        if extra:
            sp.return_number = sp.number_of_returns = None
        if timings:
            t0 = timings.add("geometry", t0)
        if geometry_sink is not None:
            sunk = geometry_sink(layer)
            layer = None
    stages = chain_stages(model)
    width = sum(st.b.size for st in stages)
    # projections in row-strip blocks: small blocks fit the memory the sorted coordinates leave behind
    pieces: list[tuple[int, np.ndarray]] = []
    valid = np.zeros(g.shape, dtype=bool)
    half = max(fc.window, fc.local_window) // 2
    rows_per = max(1, min(g.rows, max_cells // max(1, g.cols)))
    n_strips = -(-g.rows // rows_per)
    identity = np.array_equal(take, np.arange(len(names)))
    fused = fc.local_window in (0, 1) or fc.local_window >= fc.window  # else: the cube path
    scale, shift, w, b = projection_weights(model, stages)
    # buffers reused by every strip: fresh large allocations cost more than the arithmetic
    raw_buf = np.empty((rows_per + 2 * half, g.cols, len(channel_layout(groups)[0])), dtype=np.float32)
    val_buf = None if fused else np.empty((rows_per, g.cols, len(names)), dtype=np.float32)
    for i, lo in enumerate(range(0, g.rows, rows_per)):
        hi = min(g.rows, lo + rows_per)
        lo2, hi2 = max(0, lo - half), min(g.rows, hi + half)
        raw = raw_rows(sp, fc, lo2, hi2, out=raw_buf[:hi2 - lo2], pca=pca)
        piece = np.empty((hi - lo, g.cols, width), dtype=np.float32)
        pieces.append((lo, piece))
        if fused:
            # window features, scaling and first layers in one pass: H numbers per cell are written
            # (the kernel also clears ``valid`` where a projection is not finite)
            project_rows(raw, fc, lo - lo2, hi - lo2, len(names) > 2 * raw.shape[2], take, scale, shift, w, b, piece,
                         valid[lo:hi])
        else:
            values, _ = window_rows(raw, fc, lo - lo2, hi - lo2, out=val_buf[:hi - lo], valid=valid[lo:hi])
            flat = values.reshape(-1, values.shape[2])
            project_features(model, flat if identity else flat[:, take], stages=stages,
                             out=piece.reshape(-1, width))
            valid[lo:hi] &= np.isfinite(piece).all(axis=2)
        if progress and n_strips > 1 and (i + 1) % max(1, n_strips // 10) == 0:
            progress(f"features of strip {i + 1}/{n_strips}")
    del raw_buf, val_buf, raw
    del sp, pca
    if timings:
        t0 = timings.add("features", t0)
    if isinstance(sunk, Future):
        sunk.result()  # the layer's memory is released before the chain's arrays are allocated
        if timings:
            t0 = timings.add("geometry (wait)", t0)
    classes, probs = run_chain_projected(model, pieces, valid, valid & has_points, stages=stages)
    if timings:
        timings.add("classify", t0)
    return ClassifiedGrid(g, classes, probs, dtm, layer)


#: clouds from this many points on load the kernels of the later steps while the ground filter runs
WARM_UP_POINTS = 1_000_000
_warm = {"done": False}


def _warm_up(sp, model: CellModel, geometry: bool) -> None:
    """Load the compiled kernels of the steps after the ground model (cell channels, window projection,
    context chain, geometry layer) and the writers' libraries while the ground filter still runs in its
    thread and a core would otherwise wait: :func:`classify_cloud_strips` runs on a tiny synthetic cloud
    with the same fields and dtypes (so the same kernel signatures), its result dropped. numba loads a
    kernel's machine code from its cache at the first call (tens of milliseconds each); done once per
    process."""
    if _warm["done"]:
        return
    _warm["done"] = True
    from .features.stack import warm_intensity_table
    from .io import preview, raster  # noqa: F401  (GDAL and Pillow, imported by the writes anyway)

    if sp.intensity is not None and sp.intensity.dtype == np.uint16:
        warm_intensity_table()  # the intensity table of large clouds (computed once, kept)
    rng = np.random.default_rng(0)
    n, side = 2_000, 4.0
    g = sp.grid
    x = g.xmin + rng.uniform(0.0, side, n)
    y = g.ymin + rng.uniform(0.0, side, n)

    def like(a, values):
        return None if a is None else values.astype(a.dtype)

    tiny = PointCloud(x=x, y=y, z=rng.uniform(0.0, 3.0, n), crs=g.crs,
                      intensity=like(sp.intensity, rng.integers(1, 1000, n)),
                      rgb=like(sp.rgb, rng.integers(1, 60000, (n, 3))),
                      return_number=like(sp.return_number, rng.integers(1, 3, n)),
                      number_of_returns=like(sp.number_of_returns, np.full(n, 2)))
    tg = Grid.from_points(tiny.x, tiny.y, model.feature_config.cell_size, g.crs)
    try:
        classify_cloud_strips(tiny, model, grid=tg, dtm=np.zeros(tg.shape), geometry=geometry, fields_only=True)
    except Exception:  # noqa: BLE001 - only a head start: the real run loads what it needs (and says what fails)
        log.debug("warm-up of the later kernels failed", exc_info=True)


def _ground_and_hag(x, y, z, grid: Grid, config, need_hag: bool):
    """The DTM of the grid and, if needed, the height above it of every point."""
    from .features.ground import ground_surface, height_above_ground

    dtm = ground_surface(x, y, z, grid, config)
    # float32 heights (as the training path): half the memory, far below the survey's precision
    return dtm, (height_above_ground(x, y, z, dtm, grid, dtype=np.float32) if need_hag else None)


def _hag_of(x, y, z, dtm: np.ndarray, grid: Grid, need_hag: bool):
    """``(dtm, heights above it)`` for a DTM computed beforehand (as :func:`_ground_and_hag` returns them);
    ``dtm`` may be a callable returning it."""
    from .features.ground import height_above_ground

    if callable(dtm):
        dtm = dtm()
    if dtm.shape != grid.shape:
        raise ModelError(f"the given DTM has shape {dtm.shape}, the grid {grid.shape}")

    return dtm, (height_above_ground(x, y, z, dtm, grid, dtype=np.float32) if need_hag else None)


def classes_from_file(x: np.ndarray, y: np.ndarray, classification: np.ndarray | None, grid: Grid,
                      classes: ClassList, *, window: int = 5, min_valid: int = 3) -> np.ndarray:
    """Class raster from the points' own ASPRS codes, mapped through the class list (no model).

    Each cell takes the majority class of its points whose code the class list maps
    (:func:`~aerialmap.classify.labels.labels_from_asprs`); a cell with none takes the majority class of
    the labelled cells of its ``window`` x ``window`` window when at least ``min_valid`` of them are
    labelled (as a model classifies cells from their window), else stays unknown (-1).
    """
    labels = labels_from_asprs(x, y, classification, grid, classes).astype(np.int16)
    k = len(classes.names)
    empty = labels < 0
    if not empty.any() or empty.all():
        return labels
    from scipy import ndimage

    votes = np.empty((k,) + labels.shape, dtype=np.float32)
    for i in range(k):
        votes[i] = ndimage.uniform_filter((labels == i).astype(np.float32), size=window, mode="constant")
    n_lab = votes.sum(axis=0) * window * window
    fill = empty & (n_lab >= min_valid - 1e-3)
    labels[fill] = np.argmax(votes[:, fill], axis=0).astype(np.int16)
    return labels


def classes_from_file_grid(cloud: PointCloud, classes: ClassList, cell_size: float, *, geometry: bool = True,
                           grid: Grid | None = None, ground=None, timings: Timings | None = None,
                           dtm: np.ndarray | Callable[[], np.ndarray] | None = None,
                          fields_only: bool = False) -> ClassifiedGrid:
    """Classes from the file's own codes (:func:`classes_from_file`), the DTM and the geometry layer of a
    cloud on its own grid (or on ``grid``); ``ground``: the :class:`~aerialmap.features.ground.GroundConfig`
    (default: that of the default features); ``dtm``: the ground on ``grid`` computed beforehand (the
    ground model is then not run). ``probs`` is None."""
    from .features.ground import ground_surface
    from .features.terrain import terrain_from_points

    t0 = time.perf_counter()
    g = grid or grid_for(cloud, cell_size)
    if grid is not None:
        inside = g.contains_point(cloud.x, cloud.y)
        if not inside.all():
            cloud = cloud.subset(inside)
    cls = classes_from_file(cloud.x, cloud.y, cloud.classification, g, classes)
    if timings:
        t0 = timings.add("classes", t0)
    if dtm is None:
        dtm = ground_surface(cloud.x, cloud.y, cloud.z, g, ground or FeatureConfig(cell_size=cell_size).ground)
    if timings:
        t0 = timings.add("ground", t0)
    layer = terrain_from_points(cloud.x, cloud.y, cloud.z, dtm, g, return_number=cloud.return_number,
                                number_of_returns=cloud.number_of_returns) if geometry else None
    if timings:
        timings.add("geometry", t0)
    return ClassifiedGrid(g, cls, None, dtm, layer)


def load_model(path) -> CellModel:
    """The cell model of a model file (:func:`aerialmap.io.cellmodel.read_cell_model_state`, then
    :meth:`~aerialmap.classify.context.CellModel.from_state`): the one reader the jobs and the batch use."""
    return CellModel.from_state(read_cell_model_state(path))
