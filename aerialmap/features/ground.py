"""Ground models: the bare-earth elevation under a point cloud, and which points lie on it.

Two methods, selected by :class:`GroundConfig` ``method``:

``lowest``
    The papers' feature: the lowest elevation found within ``search_radius_m`` of each cell centre of the
    output grid (minimum over the cells whose centres lie within the disk). Fast and simple; biased low on
    slopes (by ``slope * radius``) and blind to buildings wider than the search diameter.

``smrf`` (default)
    A simple morphological filter after Pingel et al. (2013), on a raster of its own (``cell_size_m``,
    snapped to the global lattice so that tiles agree), with low-outlier rejection and a refinement of
    the surface from the ground points:

    1. per-cell minimum elevation ``zmin``; *low outliers* (points more than ``low_outlier_m`` below the
       third-lowest cell minimum within ``low_outlier_window_m``: multipath, noise) are rejected; the test
       is repeated on the points left (up to ``LOW_OUTLIER_ROUNDS`` times, until it finds no more), so a
       cluster of low points whose depths differ is peeled deepest first;
    2. empty cells are filled (nearest cell, then harmonic relaxation);
    3. progressive opening with square windows of half-width r = 1 .. ``max_window_m / cell_size_m``
       cells; a cell is an object when the opening at r lowers the surface of the opening at r - 1 by more
       than ``slope * r * cell_size_m + opening_offset_m``;
    4. the ground cells' ``zmin`` form a provisional surface; object and empty cells are interpolated;
    5. refinement: a point is ground when within ``elevation_threshold_m + elevation_scaler * slope`` of the
       surface (bilinear, slope = local gradient of the surface); the surface is rebuilt as the mean of
       the ground points per cell (moved to the cell centre along the gradient), gaps interpolated
       (harmonic, then, from rebuild ``biharmonic_from_pass`` on, thin-plate within
       ``biharmonic_fill_m`` of the ground: :func:`fill_gaps_biharmonic` carries the slopes around a gap
       on into it); this repeats ``refine_passes`` times. The surface grows back over terrain the
       openings cut off (hill tops, embankment crowns) but not up walls; the final classification
       accepts points from ``below_factor`` times the tolerance below the surface, and its tolerance's
       constant part is measured (:func:`noise_band`: ``noise_band_k`` times the RMS of the points just
       under the surface around each cell, within ``[noise_band_min_m, elevation_threshold_m]``); the
       final band is measured, applied and the surface rebuilt ``final_passes`` times (the band settles
       as the low vegetation that the growth band took into the cell means leaves them);
    6. the last surface is the DTM, sampled bilinearly at the cell centres of the requested grid.

Raster work uses scipy.ndimage (distance transforms, labels) and compiled kernels (openings, gradients,
relaxation, thin-plate solves); per-point work is compiled passes over the points (binning, the outlier
test, the refinement's point test, which most points pass or fail on bounds without interpolating;
from the second pass on only the cells whose decisions may have changed are tested again). The gap
fills (:func:`fill_gaps`, :func:`fill_gaps_biharmonic`) are in :mod:`aerialmap.features.ground_fill`.
The kernels run on all numba threads, split so that every cell's and point's arithmetic is the serial
one (points sorted by cell are cut into runs that share no cell): the same bits for any thread count.
A cell's result depends only on points within :func:`required_halo_m` of it (up to the interpolation of
gaps wider than that), so tiles processed with that halo and cropped match the whole-survey run.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np

from ..errors import InputError
from ..grid import Grid
from ._ground_kernels import (
    MIN_BLOCK_POINTS,
    below_surface_sums,
    bilinear,
    box_sum_rows,
    cell_blocks,
    cell_drift,
    cell_minimum_of,
    cell_runs,
    flag_below_minimum,
    gradients,
    height_above,
    near_surface_state,
    near_surface_sums,
    opening_objects,
    point_bounds,
    resample_separable,
    third_lowest,
)
from .ground_config import (  # noqa: F401 - the settings, public here before (ground_config: without numba)
    LOW_OUTLIER_ROUNDS,
    GroundConfig,
    GroundMethod,
    _cells,
    required_halo_m,
)
from .ground_fill import BIHARMONIC_WINDOW, _FillCache, fill_gaps
from .ground_fill import fill_gaps_biharmonic as fill_gaps_biharmonic  # re-exported: public here before

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class GroundModel:
    """Result of the ground filter on its own raster.

    Attributes
    ----------
    grid : Grid
        The filter's raster (cell ``cell_size_m``, on the global lattice).
    dtm : (rows, cols) float64
        Ground elevation at the cell centres of ``grid``, filled everywhere.
    ground : (n,) bool
        Per point: on the ground.
    low_outlier : (n,) bool
        Per point: rejected as a low outlier.
    """

    grid: Grid
    dtm: np.ndarray
    ground: np.ndarray
    low_outlier: np.ndarray


# ---------------------------------------------------------------------------------------------- helpers
def _check_points(x, y, z) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return _checked_points(x, y, z)[:3]


def _checked_points(x, y, z) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, ...]]:
    """``x, y, z`` as C-ordered float64 (refused when not 1-D of one length, empty or not finite) and their
    bounds ``(xmin, ymin, xmax, ymax, zmin, zmax)``, from one parallel pass."""
    x = np.ascontiguousarray(x, dtype=np.float64)  # the parallel kernels take C-ordered arrays
    y = np.ascontiguousarray(y, dtype=np.float64)
    z = np.ascontiguousarray(z, dtype=np.float64)
    if not (x.ndim == y.ndim == z.ndim == 1) or not (x.shape == y.shape == z.shape):
        raise InputError(f"x, y, z must be 1-D arrays of one length, got shapes {x.shape}, {y.shape}, "
                         f"{z.shape}")
    if x.size == 0:
        raise InputError("ground model needs at least one point; the input holds none")
    finite, bounds = point_bounds(x, y, z, max(1, min(64, x.size // 65_536)))
    if not finite:
        raise InputError("point coordinates contain NaN or infinity; remove those points first")
    return x, y, z, tuple(float(v) for v in bounds)


def cell_minimum(idx: np.ndarray, z: np.ndarray, size: int) -> np.ndarray:
    """Minimum of ``z`` per flat cell index (``+inf`` for empty cells)."""
    out = np.full(size, np.inf)
    np.minimum.at(out, idx, z)
    return out


def _origins(grid: Grid) -> tuple[float, float, float]:
    """``(col_origin, row_origin, 1 / cell)`` mapping world coordinates to fractional cell positions."""
    return grid.col0 + 0.5, grid.row0 + 0.5, 1.0 / grid.cell_size


def sample_bilinear(raster: np.ndarray, grid: Grid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a raster (values at cell centres) at points; clamped at the edges.

    Parameters
    ----------
    raster : (grid.rows, grid.cols) array
        Values at the cell centres of ``grid``.
    grid : Grid
        The raster's grid.
    x, y : (n,) arrays
        Point coordinates.

    Returns
    -------
    (n,) float64
    """
    raster = np.ascontiguousarray(raster, dtype=np.float64)
    if raster.shape != grid.shape or grid.size == 0:
        raise InputError(f"raster shape {raster.shape} does not match its grid {grid.shape} (or is empty)")
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise InputError(f"x and y must be 1-D arrays of one length, got shapes {x.shape}, {y.shape}")
    return bilinear(raster, x, y, *_origins(grid))


def _axis_weights(f: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f = np.clip(f, 0.0, n - 1.0)
    i0 = np.minimum(f.astype(np.int64), max(n - 2, 0))
    i1 = np.minimum(i0 + 1, n - 1)
    return i0, i1, f - i0


def resample_to(raster: np.ndarray, src: Grid, dst: Grid) -> np.ndarray:
    """Bilinear values of ``raster`` (on ``src``) at the cell centres of ``dst`` (separable, exact), clamped at
    the edges of ``src``: the DTM of any grid from the ground model's raster, or from a crop of it (the batch
    reads a tile's DTM from its ground block so: the same bits as the whole-survey run)."""
    xc, _ = dst.cell_to_world(np.zeros(1), np.arange(dst.cols))
    _, yc = dst.cell_to_world(np.arange(dst.rows), np.zeros(1))
    c0, c1, tc = _axis_weights(xc / src.cell_size - (src.col0 + 0.5), src.cols)
    r0, r1, tr = _axis_weights((src.row0 + 0.5) - yc / src.cell_size, src.rows)
    return resample_separable(np.ascontiguousarray(raster, dtype=np.float64), r0, r1, tr, c0, c1, tc)


def _flat_index(grid: Grid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:meth:`Grid.flat_index` in one pass, as int32 (``-1`` outside the grid; rasters stay below 2**31
    cells, ``MAX_RASTER_CELLS``)."""
    from .._grid_kernels import flat_cell_index

    out = np.empty(np.size(x), dtype=np.int32)
    flat_cell_index(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                    float(grid.cell_size), int(grid.row0), int(grid.col0), int(grid.rows), int(grid.cols), out)
    return out


MAX_RASTER_CELLS = 400_000_000


def _check_raster_size(grid: Grid) -> Grid:
    if grid.size > MAX_RASTER_CELLS:
        raise InputError(f"the ground raster would have {grid.rows} x {grid.cols} cells of "
                         f"{grid.cell_size} m; the points span too wide an area (far-away outliers?): "
                         f"tile the survey ('aerialmap run') or remove stray points")
    return grid


def _raster_grid(x: np.ndarray, y: np.ndarray, cell: float, extent: Grid | None,
                 bounds: tuple[float, ...] | None = None) -> Grid:
    """The filter's raster over the points (``bounds`` of :func:`_checked_points`, when known) and ``extent``."""
    xmin, ymin, xmax, ymax = bounds[:4] if bounds is not None else (x.min(), y.min(), x.max(), y.max())
    g = Grid.from_bounds(float(xmin), float(ymin), float(xmax), float(ymax), cell)
    if extent is not None:
        g = g.union(Grid.from_bounds(extent.xmin, extent.ymin, extent.xmax - 1e-9 * cell,
                                     extent.ymax - 1e-9 * cell, cell))
    return _check_raster_size(g.with_crs(extent.crs if extent is not None else None))


# ---------------------------------------------------------------------------------------------- smrf
def _point_blocks(idx: np.ndarray, grid: Grid) -> np.ndarray:
    """Runs of points that share no cell of ``grid`` (one per numba thread for points sorted by cell, as
    ``aerialmap classify`` passes them; fewer, down to one, otherwise): the per-point passes that sum or
    take minima per cell run them in parallel with each cell's arithmetic in the serial order."""
    return cell_blocks(idx, int(grid.size), int(grid.cols), int(numba.get_num_threads()), MIN_BLOCK_POINTS)


def _low_outliers(idx: np.ndarray, zmin: np.ndarray, z: np.ndarray, grid: Grid, config: GroundConfig,
                  blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: far below the third-lowest cell minimum of its window (empty cells do not count).

    ``zmin`` is the cell minimum over all points. Returns ``(outlier, zmin)``, the second the cell minimum
    over the points that are not outliers. Up to :data:`LOW_OUTLIER_ROUNDS` rounds, until one finds
    none (clusters of low points are peeled deepest first); each is one compiled pass over the points that
    flags the outliers and takes the minima of the others (no point-sized temporaries: they cost page
    faults); ``blocks`` are the runs of points that share no cell (:func:`_point_blocks`).
    """
    outlier = np.zeros(z.size, dtype=bool)
    win = 2 * _cells(config.low_outlier_window_m / 2, grid.cell_size) + 1
    for _ in range(LOW_OUTLIER_ROUNDS):
        zmin = zmin.reshape(grid.shape)
        occupied = np.isfinite(zmin)
        # third-lowest value of the window, the cell itself included (so two others must agree)
        third = third_lowest(zmin, win // 2)
        bad = occupied & np.isfinite(third) & (zmin < third - config.low_outlier_m)
        if not bad.any():
            break
        ref = np.where(bad, third, -np.inf).ravel()
        n_new, zmin_kept = flag_below_minimum(idx, z, ref, float(config.low_outlier_m), outlier, grid.size,
                                                blocks)
        if n_new == 0:
            break
        zmin = zmin_kept
    return outlier, zmin.reshape(grid.shape)


def _object_cells(zfill: np.ndarray, config: GroundConfig, cell: float) -> np.ndarray:
    """Progressive morphological opening: cells lowered by more than the slope allows are objects.

    Square windows of half-width ``r = 1 .. max_window_m / cell`` (edges: ``mode="nearest"``); a cell is an
    object when the opening at ``r`` lowers the opening at ``r - 1`` by more than
    ``slope * r * cell + opening_offset_m`` (compiled, see :func:`opening_objects`).
    """
    n_win = _cells(config.max_window_m, cell)
    thresholds = np.array([config.slope * (r * cell) + config.opening_offset_m for r in range(1, n_win + 1)])
    return opening_objects(np.ascontiguousarray(zfill, dtype=np.float64), thresholds, numba.get_num_threads())


def _refine(x, y, z, keep: np.ndarray, idx: np.ndarray, surface: np.ndarray, grid: Grid,
            config: GroundConfig, blocks: np.ndarray, *, want_ground: bool = True,
            z_scale: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Classify points against the surface, rebuild the surface from the ground points, repeat.

    A point is ground when kept and within ``elevation_threshold_m + elevation_scaler * slope`` of the
    surface (bilinear at the point). The new surface is the mean elevation of the ground points per cell
    (moved from their mean position to the cell centre along the current surface's gradient), gaps
    interpolated. Always ``refine_passes`` rebuilds: stopping once the ground set no longer changes would
    be a test over the whole raster and make a tile's result depend on its extent. Returns
    ``(ground, dtm)``; ``ground`` is empty unless ``want_ground`` (only the last pass's flags are kept).

    Work that a pass would repeat is kept (the same results bit for bit): a cell whose points all lie
    well inside or outside the new band, or whose decisions lay further from the bounds than the surface
    and the band moved since, keeps its sums (:func:`near_surface_sums`), the fills keep what
    depends only on an unchanged mask, and the harmonic fill skips the gaps that the thin-plate fill
    solves whole (:class:`_FillCache`).
    """
    origins = _origins(grid)
    if z_scale is None:  # the largest |z|
        z_scale = max(abs(float(z.min())), abs(float(z.max())))
    # idx is the flat cell index of x, y (see _smrf): with cell numbers this small a point lies within 0.5 cell
    # (plus rounding) of its cell's centre, so the kernel may take its square from idx
    idx_exact = max(abs(grid.row0), abs(grid.col0)) + grid.rows + grid.cols < 2**40
    fills = _FillCache()
    # the cell sums and z bands of the last pass: cells whose decisions cannot change are not retested
    sums, bands = near_surface_state(grid.size)
    # and each cell's least slack of a decision, with the surface and band it was tested on: a cell whose
    # slack exceeds how far the surface and band moved since keeps its decisions too
    slack = np.full(grid.size, -np.inf)
    last = None  # (surface_tol, below, margin) of the last pass
    runs = cell_runs(idx, blocks, z.size // 4)  # listed when points sorted by cell share runs
    n_pass = config.refine_passes + config.final_passes
    for it in range(n_pass):
        final = it >= config.refine_passes
        # the final classification also accepts points further below the refined surface: nothing but
        # noise lies under the ground, and the low-outlier test has removed that
        below = config.below_factor if final else 1.0
        # the surface's gradient per metre (for the tolerance) and per cell (to move cell means)
        g_r_m, g_c_m, g_r, g_c = gradients(surface, float(grid.cell_size))
        slope = np.hypot(g_r_m, g_c_m)
        tol = config.elevation_threshold_m + config.elevation_scaler * slope
        if final and config.noise_band_k > 0:
            # the final band from the ground's own noise measured around each cell (tighter on smooth,
            # precise ground, where the points just above it are low vegetation, not ground)
            tol = (noise_band(surface, tol, x, y, z, keep, idx, grid, config, blocks, runs, z_scale)
                   + config.elevation_scaler * slope)
        # bound on the rounding of a bilinear value: points this close to a bound are interpolated
        margin = 1e-9 * (1.0 + z_scale + float(np.abs(surface).max()) + (1.0 + below) * float(tol.max()))
        ground = np.zeros(z.size if want_ground and it == n_pass - 1 else 0, dtype=bool)
        surface_tol = np.stack([surface, tol], axis=-1)
        if last is not None and last[1] == below:
            drift = cell_drift(surface_tol, last[0], below, 2.0 * (margin + last[2]))
        else:
            drift = np.full(grid.size, np.inf)
        near_surface_sums(surface_tol, x, y, z, keep, idx, *origins, below, margin, idx_exact, ground, blocks,
                          runs, sums, bands, slack, drift)
        last = (surface_tol, below, margin)
        cnt = sums[:, 0]
        if not cnt.any():
            return np.zeros(z.size if want_ground else 0, dtype=bool), surface
        has = cnt > 0
        n = np.where(has, cnt, 1.0)
        # the mean of a cell's points sits at their mean position: move it to the centre along the slope
        mean = (sums[:, 1] - g_r.ravel() * sums[:, 2] - g_c.ravel() * sums[:, 3]) / n
        mean = mean.reshape(grid.shape)
        known = has.reshape(grid.shape)
        if it >= config.biharmonic_from_pass:  # harmonic fill, then thin-plate fill
            surface = fills.rebuild(mean, known, config.relax_iterations,
                                    reach=_cells(config.biharmonic_fill_m, grid.cell_size),
                                    origin=(grid.row0, grid.col0), shift=BIHARMONIC_WINDOW // 2 * (it % 2))
        else:
            surface = fills.harmonic(mean, known, config.relax_iterations)
    return ground, surface


NOISE_MIN_POINTS = 5  # fewer points under the surface in a window: no measure of noise, the fixed band


def _box(a: np.ndarray, grid: Grid, half: int) -> np.ndarray:
    """Sum over the ``(2 half + 1)^2`` square around each cell (zero outside), in a fixed order."""
    a = box_sum_rows(np.ascontiguousarray(a.reshape(grid.shape), dtype=np.float64), half)
    return box_sum_rows(np.ascontiguousarray(a.T), half).T


def noise_band(surface: np.ndarray, tol: np.ndarray, x, y, z, keep: np.ndarray, idx: np.ndarray, grid: Grid,
               config: GroundConfig, blocks: np.ndarray, runs: tuple | None = None,
               z_scale: float | None = None) -> np.ndarray:
    """Per cell, the constant part of the final band from the ground's measured noise.

    The noise is the root mean square of ``d = z - surface`` over the kept points that lie under the
    surface and within its tolerance ``tol`` (nothing but the ground's noise lies there: vegetation and
    objects are above it), pooled over the ``noise_window_m`` square around the cell (the same cells in the
    same order wherever the raster starts: tiles agree). The band is ``noise_band_k`` times that, within
    ``[noise_band_min_m, elevation_threshold_m]``; ``elevation_threshold_m`` where fewer than
    :data:`NOISE_MIN_POINTS` points measure it (water, large roofs). ``runs`` (:func:`cell_runs`) and
    ``z_scale`` (the largest ``|z|``) save the pass over ``idx`` and over ``z`` when the caller has them.
    """
    # points well above the surface (vegetation, roofs) or below its band are not interpolated (bounds
    # per cell from the 3 x 3 cells around it, widened by a bound on the rounding: the same sums)
    if z_scale is None:
        z_scale = max(abs(float(z.min())), abs(float(z.max())))
    margin = 1e-9 * (1.0 + z_scale + float(np.abs(surface).max()) + float(tol.max()))
    idx_exact = max(abs(grid.row0), abs(grid.col0)) + grid.rows + grid.cols < 2**40
    s2, cnt = below_surface_sums(np.stack([surface, tol], axis=-1), x, y, z, keep, idx, *_origins(grid), blocks,
                                 margin, idx_exact, runs)
    half = _cells(config.noise_window_m / 2, grid.cell_size)
    s2, cnt = _box(s2, grid, half), _box(cnt, grid, half)
    enough = cnt >= NOISE_MIN_POINTS
    sigma = np.sqrt(np.where(enough, s2, 0.0) / np.where(enough, cnt, 1.0))
    band = np.clip(config.noise_band_k * sigma, config.noise_band_min_m, config.elevation_threshold_m)
    return np.where(enough, band, config.elevation_threshold_m)


def _smrf(x, y, z, config: GroundConfig, extent: Grid | None, *, want_ground: bool = True,
          bounds: tuple[float, ...] | None = None) -> GroundModel:
    """The ``smrf`` filter; ``want_ground=False`` leaves ``ground`` empty (the DTM alone is wanted);
    ``bounds``: those of :func:`_checked_points`, when known."""
    c = config.cell_size_m
    grid = _raster_grid(x, y, c, extent, bounds)
    idx = _flat_index(grid, x, y)
    blocks = _point_blocks(idx, grid)
    outlier, zmin = _low_outliers(idx, cell_minimum_of(idx, z, grid.size, blocks), z, grid, config, blocks)
    keep = ~outlier
    occupied = np.isfinite(zmin)
    if not occupied.any():
        raise InputError("every point was rejected as a low outlier; check the elevations")
    zfill = fill_gaps(zmin, occupied, iterations=config.relax_iterations)
    objects = _object_cells(zfill, config, c)
    ground_cells = occupied & ~objects
    if not ground_cells.any():
        ground_cells = occupied
    surface = fill_gaps(zmin, ground_cells, iterations=config.relax_iterations)
    z_scale = max(abs(bounds[4]), abs(bounds[5])) if bounds is not None else None
    ground, dtm = _refine(x, y, z, keep, idx, surface, grid, config, blocks, want_ground=want_ground,
                          z_scale=z_scale)
    return GroundModel(grid=grid, dtm=dtm, ground=ground, low_outlier=outlier)


# ---------------------------------------------------------------------------------------------- lowest
def _disk_minimum(a: np.ndarray, radius_cells: float) -> np.ndarray:
    """Minimum over the cells whose centres lie within ``radius_cells`` (disk), as 1-D row minima."""
    from scipy import ndimage  # here, not at the top: its import (0.2+ s) then runs in the ground thread
    rmax = int(math.floor(radius_cells))
    out = np.full(a.shape, np.inf)
    pad = np.pad(a, ((rmax, rmax), (0, 0)), mode="constant", constant_values=np.inf)
    by_half: dict[int, list[int]] = {}
    for dy in range(-rmax, rmax + 1):
        h = int(math.floor(math.sqrt(max(radius_cells * radius_cells - dy * dy, 0.0)) + 1e-9))
        by_half.setdefault(h, []).append(dy)
    for h, dys in by_half.items():
        rowmin = ndimage.minimum_filter1d(pad, size=2 * h + 1, axis=1, mode="constant", cval=np.inf)
        for dy in dys:
            np.minimum(out, rowmin[rmax + dy: rmax + dy + a.shape[0]], out=out)
    return out


def _lowest_surface(x, y, z, grid: Grid, config: GroundConfig) -> np.ndarray:
    """The papers' ground: lowest elevation within ``search_radius_m`` of each cell centre of ``grid``."""
    inside = _flat_index(grid, x, y)
    sel = inside >= 0
    zmin = np.full(grid.shape, np.inf)
    if sel.any():
        zmin = cell_minimum(inside[sel], z[sel], grid.size).reshape(grid.shape)
    low = _disk_minimum(zmin, config.search_radius_m / grid.cell_size)
    known = np.isfinite(low)
    if not known.any():
        # no point within the search distance of any cell: use the points' minimum around the grid
        return np.full(grid.shape, float(z.min()))
    return fill_gaps(np.where(known, low, 0.0), known, iterations=0)


def _lowest(x, y, z, config: GroundConfig, extent: Grid | None,
            bounds: tuple[float, ...] | None = None) -> GroundModel:
    grid = _raster_grid(x, y, config.cell_size_m, extent, bounds)
    dtm = _lowest_surface(x, y, z, grid, config)
    zp = sample_bilinear(dtm, grid, x, y)
    ground = (z - zp) <= config.lowest_threshold_m
    return GroundModel(grid=grid, dtm=dtm, ground=ground, low_outlier=np.zeros(z.size, dtype=bool))


# ---------------------------------------------------------------------------------------------- public
def ground_model(x, y, z, config: GroundConfig | None = None, *, extent: Grid | None = None,
                 want_ground: bool = True) -> GroundModel:
    """Run the configured ground filter on points; returns its raster, DTM and per-point ground flags.

    Parameters
    ----------
    x, y, z : (n,) arrays
        Point coordinates (projected CRS, metres).
    config : GroundConfig, optional
        Method and options; defaults to ``GroundConfig()``.
    extent : Grid, optional
        A grid the filter's raster must also cover (the raster always covers the points).
    want_ground : bool
        False: the DTM alone is wanted (``smrf``: ``ground`` left empty, and its last pass does not
        classify every point again, only the cells whose decisions may have changed; the same DTM).

    Returns
    -------
    GroundModel
    """
    config = config or GroundConfig()
    x, y, z, bounds = _checked_points(x, y, z)
    if config.method == "lowest":
        return _lowest(x, y, z, config, extent, bounds)
    return _smrf(x, y, z, config, extent, want_ground=want_ground, bounds=bounds)


def classify_ground(x, y, z, config: GroundConfig | None = None) -> np.ndarray:
    """Per point: is it ground? (``ground_model(...).ground``)."""
    return ground_model(x, y, z, config).ground


def ground_surface(x, y, z, grid: Grid, config: GroundConfig | None = None) -> np.ndarray:
    """Ground elevation at the cell centres of ``grid``, filled everywhere.

    Parameters
    ----------
    x, y, z : (n,) arrays
        Points (those around ``grid`` too, when the grid is a tile with a halo).
    grid : Grid
        Output grid (usually the 0.3 m feature grid).
    config : GroundConfig, optional
        Method and options.

    Returns
    -------
    (grid.rows, grid.cols) float64
    """
    config = config or GroundConfig()
    x, y, z, bounds = _checked_points(x, y, z)
    if grid.size == 0:
        return np.zeros(grid.shape)
    if config.method == "lowest":
        return _lowest_surface(x, y, z, _check_raster_size(grid), config)
    model = _smrf(x, y, z, config, grid, want_ground=False, bounds=bounds)
    return resample_to(model.dtm, model.grid, grid)


def height_above_ground(x, y, z, dtm: np.ndarray, grid: Grid, *, dtype=np.float64) -> np.ndarray:
    """Height of each point above the DTM (bilinear at the point), float64 (or ``dtype``, e.g. float32).

    Parameters
    ----------
    x, y, z : (n,) arrays
        Points.
    dtm : (grid.rows, grid.cols) array
        Ground elevation at the cell centres of ``grid`` (from :func:`ground_surface`).
    grid : Grid
        The DTM's grid.
    """
    raster = np.ascontiguousarray(dtm, dtype=np.float64)
    if raster.shape != grid.shape or grid.size == 0:
        raise InputError(f"raster shape {raster.shape} does not match its grid {grid.shape} (or is empty)")
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    z = np.ascontiguousarray(z, dtype=np.float64)
    if not (x.shape == y.shape == z.shape) or x.ndim != 1:
        raise InputError(f"x, y and z must be 1-D arrays of one length, got shapes {x.shape}, {y.shape}, {z.shape}")
    return height_above(raster, x, y, z, *_origins(grid), np.empty(x.shape[0], dtype=dtype))


def ground_mask(x, y, z, dtm: np.ndarray, grid: Grid, *, threshold: float = 0.5) -> np.ndarray:
    """Per point: within ``threshold`` metres (above or below) of the bilinearly interpolated DTM."""
    if not (threshold >= 0):
        raise InputError(f"ground threshold must be >= 0 metres, got {threshold!r}")
    return np.abs(height_above_ground(x, y, z, dtm, grid)) <= threshold


def filter_scores(truth_ground: np.ndarray, pred_ground: np.ndarray) -> dict:
    """ISPRS filter-test figures (Sithole & Vosselman 2004) of a ground classification.

    Parameters
    ----------
    truth_ground, pred_ground : (n,) bool
        Reference and predicted ground flags per point.

    Returns
    -------
    dict
        ``type1_percent`` (reference ground rejected, % of reference ground), ``type2_percent`` (objects
        accepted as ground, % of reference objects; None without objects), ``total_error_percent`` (% of
        all points), ``kappa`` (Cohen's, in [-1, 1]), and the counts ``points``, ``ground_points``,
        ``object_points``.
    """
    t = np.asarray(truth_ground, dtype=bool).ravel()
    p = np.asarray(pred_ground, dtype=bool).ravel()
    if t.shape != p.shape:
        raise InputError(f"truth and prediction differ in size ({t.size} vs {p.size})")
    n = t.size
    if n == 0:
        raise InputError("no points to score")
    a = int(np.sum(t & p))  # ground kept
    b = int(np.sum(t & ~p))  # type I
    c = int(np.sum(~t & p))  # type II
    d = n - a - b - c
    po = (a + d) / n
    pe = ((a + b) * (a + c) + (c + d) * (b + d)) / (n * n)
    kappa = (po - pe) / (1 - pe) if pe < 1 else 1.0

    def pct(num: int, den: int) -> float | None:
        return round(100.0 * num / den, 3) if den else None

    return {"type1_percent": pct(b, a + b), "type2_percent": pct(c, c + d),
            "total_error_percent": pct(b + c, n), "kappa": round(float(kappa), 4),
            "points": n, "ground_points": a + b, "object_points": c + d}
