"""Cost maps for ground vehicles: classes (or class probabilities) -> cost per metre, by vehicle profile.

A :class:`VehicleProfile` (YAML in ``configs/vehicles/``) gives the cost of every class a vehicle may meet,
the cost of unknown cells, and what the vehicle cannot do: with the geometry layer
(:mod:`aerialmap.features.terrain`) a cell is impassable whatever its class where returns stand between the
vehicle's clearance and its height, where the ground steps more than ``max_step_m``, where it is steeper
than ``max_slope_deg``, or where returns above the vehicle's height hide the ground (a roof; canopy, which
the laser sees through, stays passable at its class price) (:func:`geometry_impassable`); large areas
without returns are impassable (``unknown_max_gap_m``); cells closer than ``radius_m`` to an impassable cell
are impassable. Where class probabilities exist, cells are priced by their expected cost
(docs/safety.md). :func:`cost_from_classes` is a pure function
over arrays, which every path calls (the costmap job :func:`aerialmap.jobs.costmap.costmap_tool`, the batch
tiles, the demo, the evaluation's route scores, the rover path).

Conventions (``docs/architecture.md``): cost in memory is float64 per metre, ``+inf`` impassable, ``NaN`` no
data; on disk see :mod:`aerialmap.io.raster`.
"""

from __future__ import annotations

import logging
import math
import warnings
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, PrivateAttr, field_validator, model_validator

from .config import StrictModel, find_named_config, load_yaml
from .errors import ConfigError, InputError
from .features.terrain import TerrainLayer, slope_degrees

log = logging.getLogger(__name__)

Impassable = Literal["impassable"]


def _check_cost(value, what: str):
    if value == "impassable":
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{what} must be a positive number or 'impassable', got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{what} must be a positive finite number or 'impassable', got {value!r}")
    return float(value)


class VehicleProfile(StrictModel):
    """What a ground vehicle pays to cross each class, and what it cannot cross.

    Parameters
    ----------
    name : str
        Profile name, written into the cost raster's metadata (tag ``vehicle``).
    description : str
        Free text.
    classes : dict
        Cost per metre of each class by class name: a positive number or ``"impassable"``.
    default : number or "impassable", optional
        Cost of classes of the class raster that ``classes`` does not list. Without it such a class is an
        error (a class silently priced at some default is a planning hazard).
    unknown : number, "impassable" or "nodata"
        Cost of unknown (unclassified) cells; ``"nodata"`` leaves them as no data (NaN), which planners treat
        as impassable.
    expected_cost : bool, optional
        Price cells by the expected cost under the class probabilities instead of the most probable class.
        Unset (the default): expected cost wherever probabilities are given, the most probable class
        elsewhere; ``true``: the same, with a warning when none are given; ``false``: always the most
        probable class.
    impassable_probability : float
        With ``expected_cost``: a cell whose total probability of impassable classes exceeds this is
        impassable.
    radius_m : float
        Vehicle radius in metres; cells whose centre lies within this distance of an impassable cell's centre
        become impassable (inflation by a disk of ``radius_m / cell_size`` cells).
    max_slope_deg : float, optional
        Cells of the ground surface (DTM) steeper than this are impassable.
    clearance_m, height_m : float
        Ground clearance and overall height (m): with the geometry layer, returns between the two above
        the ground (a wall, a fence, a trunk, a parked car) make a cell impassable; returns above
        ``height_m`` (canopy, a bridge) are passed under unless they hide the ground (a roof).
    max_step_m : float, optional
        Highest ground step (m) between neighbouring cells the vehicle climbs (geometry ``step`` band);
        unset: no step limit.
    grass_height_m : float
        Returns between ``clearance_m`` and this height block a cell only where no ground-level return is
        seen in its 3 x 3 window (a kerb, a rock, a low wall): elsewhere they are grass the vehicle drives
        through. Above it, returns are obstacles whatever is seen around them.
    obstacle_min_points : int
        Returns in the vehicle's band needed in a cell's 3 x 3 window (with one in the cell) to call it an
        obstacle, so that single noise returns never block.
    roof_window : int
        Side (cells, odd) of the window that must hold no ground-level return for returns above the vehicle
        to count as a roof.
    roof_deep_share : float
        ... and in whose 3 x 3 window fewer than this share of the overhead returns' count are "deep"
        returns (1 m or more below their cell's top; canopy has them, a roof does not) ...
    roof_last_share : float, optional
        ... or in whose 5 x 5 window at least this share of the returns above ground level end their
        pulse (a roof stops the laser, canopy splits its pulses; needs return numbers, unset: not used).
    unknown_max_gap_m : float, optional
        Widest gap of unknown cells (no class: no returns, water, glass) a route may cross, in metres: unknown
        cells in areas holding a square of ``floor(gap / cell) + 1`` cells are impassable, narrower gaps cost
        ``unknown``. Unset: every unknown cell costs ``unknown``.
    """

    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    description: str = ""
    classes: dict[str, float | Impassable]
    default: float | Impassable | None = None
    unknown: float | Literal["impassable", "nodata"] = "nodata"
    expected_cost: bool | None = None
    impassable_probability: float = Field(default=0.5, ge=0.0, le=1.0)
    radius_m: float = Field(default=0.0, ge=0.0, allow_inf_nan=False)
    max_slope_deg: float | None = Field(default=None, gt=0.0, le=90.0)
    clearance_m: float = Field(default=0.15, ge=0.0, allow_inf_nan=False)
    height_m: float = Field(default=1.5, gt=0.0, allow_inf_nan=False)
    max_step_m: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    grass_height_m: float = Field(default=0.5, ge=0.0, allow_inf_nan=False)
    obstacle_min_points: int = Field(default=3, ge=1)
    roof_window: int = Field(default=5, ge=1)
    roof_deep_share: float = Field(default=0.1, ge=0.0, le=1.0)
    roof_last_share: float | None = Field(default=0.8, gt=0.0, le=1.0)
    unknown_max_gap_m: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)

    _source: str = PrivateAttr(default="<in memory>")

    @field_validator("classes", mode="before")
    @classmethod
    def _class_costs(cls, v):
        if not isinstance(v, dict) or not v:
            raise ValueError("give a mapping of class name to cost, with at least one class")
        return {str(k): _check_cost(c, f"cost of class '{k}'") for k, c in v.items()}

    @field_validator("default", mode="before")
    @classmethod
    def _default_cost(cls, v):
        return None if v is None else _check_cost(v, "default")

    @field_validator("unknown", mode="before")
    @classmethod
    def _unknown_cost(cls, v):
        return v if v == "nodata" else _check_cost(v, "unknown")

    @model_validator(mode="after")
    def _geometry(self) -> VehicleProfile:
        if self.height_m <= self.clearance_m:
            raise ValueError(f"height_m ({self.height_m}) must be above clearance_m ({self.clearance_m}): the "
                             f"vehicle's height above the ground, then its ground clearance")
        if self.roof_window % 2 == 0:
            raise ValueError(f"roof_window must be an odd number of cells, got {self.roof_window}")
        return self

    @property
    def source(self) -> str:
        """The file the profile was loaded from (``<in memory>`` when built in Python)."""
        return self._source

    def class_costs(self, class_names: list[str]) -> np.ndarray:
        """Cost of each class of ``class_names`` (in order), ``+inf`` for impassable ones.

        Raises
        ------
        ConfigError
            A class is neither listed in the profile nor covered by ``default``.
        """
        import difflib

        out = np.empty(len(class_names), dtype=np.float64)
        unused = [n for n in self.classes if n not in class_names]
        for i, name in enumerate(class_names):
            cost = self.classes.get(name, self.default)
            if cost is None:
                raise ConfigError(
                    f"vehicle profile '{self.name}' ({self.source}) has no cost for class '{name}'; add "
                    f"'{name}: <cost or impassable>' under 'classes' or set 'default'")
            if name not in self.classes:
                near = difflib.get_close_matches(name, unused, n=1, cutoff=0.75)
                if near:  # a misspelt class would otherwise be priced at the default without a word
                    warnings.warn(f"vehicle profile '{self.name}' ({self.source}): class '{name}' is priced at "
                                  f"the default {cost}; the profile lists '{near[0]}', which no class of the map "
                                  f"has: if that is '{name}' misspelt, correct it", stacklevel=2)
            out[i] = np.inf if cost == "impassable" else float(cost)
        return out

    def unknown_cost(self) -> float:
        """Cost of unknown cells: a number, ``+inf`` (impassable) or ``NaN`` (no data)."""
        if self.unknown == "nodata":
            return float("nan")
        if self.unknown == "impassable":
            return float("inf")
        return float(self.unknown)


def load_vehicle(name_or_path: str | Path) -> VehicleProfile:
    """Load a vehicle profile shipped in ``configs/vehicles`` (``ugv``, ``small_robot``, ...) or a YAML file.

    Raises
    ------
    ConfigError
        Unknown name, unreadable file, unknown key or invalid value (the message names the key and file).
    """
    path = find_named_config("vehicles", str(name_or_path))
    profile = load_yaml(path, VehicleProfile)
    profile._source = str(path)
    return profile


# ---------------------------------------------------------------------------------------------- array stages
def inflate_impassable(cost: np.ndarray, *, radius_cells: float) -> np.ndarray:
    """Mark impassable (``+inf``) every cell whose centre is within ``radius_cells`` of an impassable cell.

    A binary dilation with the disk ``{(dr, dc): sqrt(dr**2 + dc**2) <= radius_cells}`` (up to a 7 x 7
    disk), beyond that a Euclidean distance transform so the time does not grow with the radius; both
    give the same cells (the transform's distances are the square roots of the same integers).
    """
    out = np.array(cost, dtype=np.float64, copy=True)
    _inflate_in_place(out, radius_cells)
    return out


DILATE_MAX_RADIUS = 3  # disks up to 7 x 7 cells by dilation (faster than the distance transform there)


def _inflate_in_place(out: np.ndarray, radius_cells: float) -> None:
    if radius_cells < 1.0:
        return
    imp = np.isposinf(out)
    if not imp.any() or imp.all():
        return
    from scipy import ndimage  # imported where used: importing this module costs no 0.3 s for it

    lim = radius_cells + 1e-9
    reach = int(math.floor(lim))
    if reach <= DILATE_MAX_RADIUS:
        d = np.arange(-reach, reach + 1, dtype=np.float64)
        disk = np.sqrt(d[:, None] ** 2 + d[None, :] ** 2) <= lim
        out[ndimage.binary_dilation(imp, structure=disk)] = np.inf
    else:
        out[ndimage.distance_transform_edt(~imp) <= lim] = np.inf


def _check_classes(classes: np.ndarray, n_classes: int) -> np.ndarray:
    c = np.asarray(classes)
    if c.ndim != 2:
        raise InputError(f"class raster must be 2-D (rows, cols), got shape {c.shape}")
    if not np.issubdtype(c.dtype, np.integer):
        raise InputError(f"class raster must hold integer class indices, got dtype {c.dtype}")
    bad = (c < -1) | (c >= n_classes)
    if bad.any():
        v = int(c[bad][0])
        raise InputError(f"class raster holds index {v}, outside 0..{n_classes - 1} (and -1 for unknown); "
                         f"is the class list the one it was classified with?")
    return c


def _expected_cost(probabilities: np.ndarray, costs: np.ndarray, unknown: np.ndarray,
                   threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Expected cost over the passable classes (renormalised), impassable mask, no-probability mask."""
    p = np.asarray(probabilities, dtype=np.float64)
    imp_k = np.isposinf(costs)
    p_imp = p[..., imp_k].sum(axis=-1)
    p_pass = p[..., ~imp_k].sum(axis=-1)
    weighted = p[..., ~imp_k] @ costs[~imp_k]
    with np.errstate(invalid="ignore", divide="ignore"):
        expected = weighted / p_pass
    total = p_imp + p_pass
    with np.errstate(invalid="ignore", divide="ignore"):
        frac_imp = p_imp / total
    impassable = (frac_imp > threshold) | (p_pass <= 0)
    no_prob = ~np.isfinite(p).all(axis=-1) | (total <= 0)
    return expected, impassable & ~no_prob & ~unknown, no_prob


def _box3(a: np.ndarray) -> np.ndarray:
    """Sum over the 3 x 3 window of every cell (zeros beyond the raster)."""
    return _box(a, 3)


_BOX_KERNEL = None
#: rasters from this many cells use the numba kernels even in a process that has not imported numba (its
#: import and first kernel load cost about 0.45 s, what the kernels save on some 2 M cells); smaller ones
#: use the numpy paths (the same results) unless numba is already loaded (batch, classify, rover)
NUMBA_MIN_CELLS = 2_000_000


def _use_numba(cells: int) -> bool:
    import sys

    return _BOX_KERNEL is not None or "numba" in sys.modules or cells >= NUMBA_MIN_CELLS


def _box_kernel():
    """The numba box-sum kernel, compiled (or loaded from numba's cache) on first use: numba is imported
    only when a raster is priced, not with the module."""
    global _BOX_KERNEL
    if _BOX_KERNEL is None:
        import numba as nb

        @nb.njit(cache=True, nogil=True)
        def box_sum(x, lo, hi):  # pragma: no cover - compiled
            """Sum of x (NaN as 0) over rows i+lo..i+hi and columns j+lo..j+hi of every cell (zeros beyond),
            by running sums; ``ok`` false when a value is not an integer of at most 2**40 (the running sums
            are exact only for such values; the caller then uses the cumulative-sum path)."""
            r, q = x.shape
            v = np.zeros((r, q), dtype=np.float64)
            for i in range(r):
                for d in range(lo, hi + 1):
                    ii = i + d
                    if 0 <= ii < r:
                        for j in range(q):
                            t = x[ii, j]
                            v[i, j] += t if t == t else 0.0
            ok = True
            out = np.empty((r, q), dtype=np.float64)
            for i in range(r):
                s = 0.0
                for j in range(max(lo, 0), min(hi, q - 1) + 1):  # the window of column 0
                    s += v[i, j]
                for j in range(q):
                    out[i, j] = s
                    t = v[i, j]
                    if t != np.floor(t) or abs(t) > 1099511627776.0:
                        ok = False
                    add, rem = j + 1 + hi, j + lo
                    if add < q:
                        s += v[i, add]
                    if 0 <= rem < q:
                        s -= v[i, rem]
            return out, ok

        _BOX_KERNEL = box_sum
    return _BOX_KERNEL


def _box(a: np.ndarray, k: int) -> np.ndarray:
    """Sum over the ``k`` x ``k`` window of every cell (zeros beyond the raster), exact for counts.

    NaN counts (the tiles a sparse geometry raster does not store) count as zero: through the running sums
    one NaN would otherwise spoil every window below and right of it, a rule no longer local.
    """
    if k > 1 and _use_numba(np.size(a)):
        x = np.asarray(a)
        if x.dtype not in (np.float32, np.float64):
            x = x.astype(np.float64)
        out, ok = _box_kernel()(x, -(k // 2), k - 1 - k // 2)
        if ok:  # integer counts: the running sums are exact, the same as the cumulative sums below
            return out
    return _box_cumsum(a, k)


def _box_cumsum(a: np.ndarray, k: int) -> np.ndarray:
    """:func:`_box` by 2-D cumulative sums (any values)."""
    x = np.asarray(a, dtype=np.float64)
    nan = np.isnan(x)
    if nan.any():
        x = np.where(nan, 0.0, x)
    if k <= 1:
        return x.copy()
    pad = k // 2
    c = np.pad(x, pad).cumsum(axis=0).cumsum(axis=1)
    c = np.pad(c, ((1, 0), (1, 0)))
    r, q = x.shape
    return c[k:k + r, k:k + q] - c[:r, k:k + q] - c[k:k + r, :q] + c[:r, :q]


def geometry_impassable(geometry: TerrainLayer, profile: VehicleProfile, *,
                        reasons: bool = False) -> np.ndarray | dict[str, np.ndarray]:
    """Cells the geometry layer alone says the vehicle cannot enter (before inflation by its radius).

    A cell is impassable where any of these holds (docs/safety.md):

    * **obstacle**: the cell holds a return between ``clearance_m`` and ``height_m`` above the ground and
      its 3 x 3 window holds at least ``obstacle_min_points`` such returns (one noise return never blocks);
      returns below ``grass_height_m`` count only where the window holds no ground-level return (solid: a
      kerb, a rock; grass lets the laser reach the ground);
    * **roof**: returns above ``height_m`` in the cell, no ground-level return in its ``roof_window``
      window, and either fewer deep returns (1 m or more below their cell's top) in its 3 x 3 window than
      ``roof_deep_share`` times the overhead returns there, or (with return numbers) at least
      ``roof_last_share`` of the above-ground returns of its 5 x 5 window the last of their pulse: a solid
      surface with nothing seen beneath. Canopy, which the laser sees through, stays passable (priced by
      its class);
    * **step**: a ground step to a neighbour above ``max_step_m``;
    * **slope**: ground steeper than ``max_slope_deg``.

    Parameters
    ----------
    geometry : TerrainLayer
        The geometry layer of the grid.
    profile : VehicleProfile
        The vehicle.
    reasons : bool
        Return a dict of the four masks (``obstacle``, ``roof``, ``step``, ``slope``) instead of their union.
    """
    g = geometry
    ground = g.ground_count
    ground3 = _box3(ground)
    # returns within the first height edge (0.1 m) of the ground model are the ground itself
    clear, height = max(profile.clearance_m, g.edges_m[0]), profile.height_m
    soft_top = min(max(profile.grass_height_m, clear), height)
    soft = g.between(clear, soft_top)  # low returns: obstacles only where solid
    hard = g.between(soft_top, height)  # higher returns: obstacles wherever they are
    band = hard + np.where(ground3 < 1, soft, 0.0)
    obstacle = (band >= 1) & (_box3(band) >= profile.obstacle_min_points)
    over = g.above(height)
    overhead = over > 0
    solid = _box3(g.deep) < profile.roof_deep_share * _box3(over)
    if profile.roof_last_share is not None and not np.isnan(g.last).all():
        with np.errstate(invalid="ignore"):
            solid |= _box(np.nan_to_num(g.last), 5) >= profile.roof_last_share * _box(g.count - ground, 5)
    roof = overhead & (_box(ground, profile.roof_window) < 1) & solid
    step = np.zeros(g.grid.shape, dtype=bool)
    if profile.max_step_m is not None:
        with np.errstate(invalid="ignore"):
            step = g.step > profile.max_step_m
    slope = np.zeros(g.grid.shape, dtype=bool)
    if profile.max_slope_deg is not None:
        with np.errstate(invalid="ignore"):
            slope = g.slope > profile.max_slope_deg
    if reasons:
        return {"obstacle": obstacle, "roof": roof, "step": step, "slope": slope}
    return obstacle | roof | step | slope


def large_unknown(unknown: np.ndarray, *, max_gap_cells: int) -> np.ndarray:
    """Unknown cells in areas too wide to cross: those covered by a square of ``max_gap_cells + 1`` cells
    lying wholly in unknown cells (a binary opening); narrower gaps and single cells are left out.

    The opening by box sums: the erosion keeps the cells whose square (scipy's origin: offsets
    ``-(side // 2)`` to ``side - 1 - side // 2``) is all unknown, the dilation by the reflected square marks
    the cells one of those squares covers (the same cells as ``ndimage.binary_opening``)."""
    u = np.asarray(unknown, dtype=bool)
    side = int(max_gap_cells) + 1
    if side > min(u.shape):
        return np.zeros_like(u)
    if not u.any():
        return u.copy()
    if side == 1:
        return u.copy()
    if not _use_numba(u.size):
        from scipy import ndimage

        return ndimage.binary_opening(u, structure=np.ones((side, side), dtype=bool))
    box = _box_kernel()
    lo, hi = -(side // 2), side - 1 - side // 2
    core = box(np.ascontiguousarray(u).view(np.uint8), lo, hi)[0] >= side * side
    if not core.any():
        return np.zeros_like(u)
    return box(core.view(np.uint8), -hi, -lo)[0] > 0


def cost_from_classes(classes: np.ndarray, class_names: list[str], profile: VehicleProfile, *,
                      cell_size: float, probabilities: np.ndarray | None = None,
                      dtm: np.ndarray | None = None, geometry: TerrainLayer | None = None) -> np.ndarray:
    """Cost per metre of every cell for a vehicle.

    Parameters
    ----------
    classes : (rows, cols) int array
        Class index into ``class_names``; ``-1`` for unknown cells.
    class_names : list of str
        The class list of ``classes`` (every name must be priced by the profile).
    profile : VehicleProfile
        The vehicle.
    cell_size : float
        Cell edge in metres (for the slope, the unknown gaps and the inflation radius).
    probabilities : (rows, cols, K) array, optional
        Class probabilities (K = ``len(class_names)``): cells are priced by their expected cost unless
        ``profile.expected_cost`` is false. The expected cost is ``sum_k p_k c_k / sum_k p_k`` over the
        passable classes; a cell is impassable when the share of probability on impassable classes exceeds
        ``profile.impassable_probability``. Cells with class ``-1`` or non-finite probabilities get the
        unknown-cell cost.
    dtm : (rows, cols) array, optional
        Ground elevation in metres at cell centres; for ``profile.max_slope_deg`` when no ``geometry``.
    geometry : TerrainLayer, optional
        The geometry layer of the same grid: cells it marks impassable for the vehicle
        (:func:`geometry_impassable`) are impassable whatever their class (its slope band serves the slope
        limit).

    Returns
    -------
    (rows, cols) float64 array
        ``+inf`` impassable, ``NaN`` no data (unknown cells of a profile with ``unknown: nodata``).

    Warns
    -----
    UserWarning
        When the profile asks for expected cost or a slope limit and the input needed is not given (the
        argmax class is used, the slope limit is not applied).
    """
    return _price(classes, class_names, profile, cell_size=cell_size, probabilities=probabilities, dtm=dtm,
                  geometry=geometry, stacklevel=3)[0]


def cost_and_geometry(classes: np.ndarray, class_names: list[str], profile: VehicleProfile, *,
                      cell_size: float, probabilities: np.ndarray | None = None, dtm: np.ndarray | None = None,
                      geometry: TerrainLayer | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`cost_from_classes` and the cells the geometry layer alone makes impassable
    (:func:`geometry_impassable`, before inflation; ``None`` without ``geometry``), computed once."""
    return _price(classes, class_names, profile, cell_size=cell_size, probabilities=probabilities, dtm=dtm,
                  geometry=geometry, stacklevel=3)


def _price(classes, class_names, profile: VehicleProfile, *, cell_size, probabilities, dtm, geometry,
           stacklevel: int) -> tuple[np.ndarray, np.ndarray | None]:
    if not (isinstance(cell_size, (int, float)) and math.isfinite(cell_size) and cell_size > 0):
        raise InputError(f"cell_size must be a positive number of metres, got {cell_size!r}")
    c = _check_classes(classes, len(class_names))
    costs = profile.class_costs(list(class_names))
    unknown = c < 0
    lut = np.append(costs, profile.unknown_cost())  # index -1 -> unknown cost
    cost = lut[c]  # a new array: the rules below mark it in place
    geo = None

    if probabilities is None and profile.expected_cost:
        warnings.warn(f"vehicle profile '{profile.name}' asks for expected cost but no class "
                      f"probabilities were given; pricing the most probable class instead", stacklevel=stacklevel)
    if probabilities is not None and profile.expected_cost is not False:
        p = np.asarray(probabilities)
        if p.shape != c.shape + (len(class_names),):
            raise InputError(f"probabilities have shape {p.shape}, expected "
                             f"{c.shape + (len(class_names),)} (rows, cols, one per class)")
        expected, imp, no_prob = _expected_cost(p, costs, unknown, profile.impassable_probability)
        use = ~unknown & ~no_prob
        cost = np.where(use, expected, cost)
        cost[imp] = np.inf
        cost[no_prob & ~unknown] = profile.unknown_cost()
        unknown = unknown | no_prob

    if profile.unknown_max_gap_m is not None:
        gap = int(math.floor(profile.unknown_max_gap_m / cell_size + 1e-9))
        cost[large_unknown(unknown, max_gap_cells=gap)] = np.inf

    if geometry is not None:
        if geometry.grid.shape != c.shape:
            raise InputError(f"geometry layer shape {geometry.grid.shape} does not match the class raster "
                             f"shape {c.shape}; compute it on the class raster's grid")
        geo = geometry_impassable(geometry, profile)
        cost[geo] = np.inf
    elif profile.max_slope_deg is not None:
        if dtm is None:
            warnings.warn(f"vehicle profile '{profile.name}' limits slope to {profile.max_slope_deg} deg but "
                          f"no ground surface (DTM) was given; the slope limit is not applied", stacklevel=stacklevel)
        else:
            z = np.asarray(dtm, dtype=np.float64)
            if z.shape != c.shape:
                raise InputError(f"DTM shape {z.shape} does not match the class raster shape {c.shape}")
            steep = slope_degrees(z, cell_size=cell_size) > profile.max_slope_deg
            cost[steep] = np.inf

    if profile.radius_m > 0:
        _inflate_in_place(cost, profile.radius_m / cell_size)
    return cost, geo


def cost_reach_cells(profile: VehicleProfile, *, cell_size: float, geometry: bool = False,
                     dtm: bool = False) -> int:
    """How far (cells, chessboard) the inputs of :func:`cost_from_classes` reach into a cell's cost.

    The cost of a cell depends only on the inputs within this many cells of it, so a window of the inputs
    padded by it gives, on its core, the cost of the whole raster (the windowed costmap of a sparse or
    very large class raster). The rules and their neighbourhoods: class prices and expected cost, the cell
    itself; the geometry layer (:func:`geometry_impassable`): obstacles 2 (a 3 x 3 sum of a band masked by
    a 3 x 3 ground sum), roofs ``roof_window // 2`` and the 5 x 5 last-return share, 2; the slope of a DTM
    (without geometry), 1 (central differences); large unknown areas (:func:`large_unknown`, a binary
    opening by a square of ``gap + 1`` cells), ``gap``; then the inflation by ``radius_m`` adds
    ``ceil(radius_m / cell_size)`` to the largest of these.
    """
    local = 0
    if geometry:
        local = max(2, profile.roof_window // 2)
    elif dtm and profile.max_slope_deg is not None:
        local = 1
    if profile.unknown_max_gap_m is not None:
        local = max(local, int(math.floor(profile.unknown_max_gap_m / cell_size + 1e-9)))
    inflate = int(math.ceil(profile.radius_m / cell_size - 1e-9)) if profile.radius_m > 0 else 0
    return local + inflate
