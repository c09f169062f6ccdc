"""Assembles the feature cube of a point cloud on a grid: the stage ``points -> grid -> features``."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import Field

from ..config import StrictModel
from ..errors import InputError
from ..grid import Grid
from ..io.pointcloud import PointCloud
from .color import has_colour, rgb_scale
from .geometry import PCA_NAMES, pca_moments, pca_open3d
from .ground_config import GroundConfig, required_halo_m  # the filter itself (numba) is imported when run

log = logging.getLogger(__name__)

FeatureGroup = Literal["height", "color", "intensity", "pca", "returns"]
ALL_GROUPS: tuple[str, ...] = ("height", "color", "intensity", "pca", "returns")

GROUP_CHANNELS: dict[str, tuple[str, ...]] = {
    "height": ("height", "height_top", "band_0", "band_1", "band_2", "band_3"),
    "color": ("hue_sin", "hue_cos", "saturation", "value"),
    "intensity": ("intensity",),
    "pca": PCA_NAMES,
    "returns": ("multi_return", "return_ratio"),
}


class FeatureConfig(StrictModel):
    """How per-cell features are computed. Stored with every model, so tiles are treated like training.

    Attributes
    ----------
    cell_size : float
        Edge of a grid cell in metres (of the map CRS).
    groups : list of str
        Feature groups: ``height`` (above the ground model), ``color`` (HSV, hue as sine and cosine),
        ``intensity``, ``pca`` (scatter-ness, linear-ness and surface-ness of the local 3-D neighbourhood),
        ``returns`` (multiple-return share and return ratio).
    ground : GroundConfig
        The ground model that heights are measured from.
    pca_method : {"radius", "moments", "open3d"}
        Neighbourhood of the PCA features: the exact ball of ``pca_radius_m`` around every point (default),
        per-cell moment sums over the cells the ball covers (faster, 2.5-D, less accurate), or open3d's
        KD-tree (slow; a reference).
    pca_radius_m : float
        Radius of the PCA neighbourhood in metres.
    window : int
        Side in cells of the window over which every feature's mean and standard deviation are taken.
    min_valid : int
        A window needs at least this many cells with points for its cell to get features (else the cell is
        unclassified).
    """

    cell_size: float = Field(default=0.3, gt=0)
    groups: tuple[FeatureGroup, ...] = ALL_GROUPS
    ground: GroundConfig = Field(default_factory=GroundConfig)
    pca_method: Literal["radius", "moments", "open3d"] = "radius"
    pca_radius_m: float = Field(default=0.6, gt=0)
    window: int = Field(default=5, ge=1)
    min_valid: int = Field(default=3, ge=1)
    height_bands_m: tuple[float, float, float] = Field(
        default=(0.1, 0.5, 1.5), description="heights above ground splitting the points of a cell into four bands; "
                                             "the share of each band is a feature (0.1 m: measured best against "
                                             "0.15 m for low vegetation, docs/accuracy.md)")
    local_window: int = Field(default=1, ge=0, description="also the mean over this smaller window: 1 = the "
                              "cell's own values (0: off, window features only as in the paper)")

    def halo_m(self) -> float:
        """Width of the border a tile needs from its neighbours for its features to be exact."""
        win = (max(self.window, self.local_window) // 2 + 1) * self.cell_size
        return float(required_halo_m(self.ground)) + self.pca_radius_m + win + self.cell_size


@dataclass
class FeatureCube:
    """Per-cell window features of one grid."""

    grid: Grid
    values: np.ndarray  # (rows, cols, F) float32, NaN where invalid
    valid: np.ndarray  # (rows, cols) bool: enough data to classify
    names: list[str]
    has_points: np.ndarray  # (rows, cols) bool: at least one point in the cell
    dtm: np.ndarray | None = None  # (rows, cols) ground elevation at cell centres
    groups: tuple[str, ...] = field(default_factory=tuple)

    @property
    def n_features(self) -> int:
        return len(self.names)

    def crop(self, inner: Grid) -> FeatureCube:
        """The cube restricted to a grid inside this one (used to drop a tile's halo)."""
        rs, cs = inner.window_in(self.grid)
        return FeatureCube(inner, self.values[rs, cs], self.valid[rs, cs], list(self.names),
                           self.has_points[rs, cs], None if self.dtm is None else self.dtm[rs, cs], self.groups)

    def select(self, names: list[str]) -> FeatureCube:
        """The cube with only the named features, in that order."""
        if list(names) == self.names:
            return self
        missing = [n for n in names if n not in self.names]
        if missing:
            raise InputError(f"features {missing} are not available in this data (it has {self.names})")
        idx = [self.names.index(n) for n in names]
        vals = self.values[:, :, idx]
        valid = self.valid & ~np.isnan(vals).any(axis=2)
        return FeatureCube(self.grid, vals, valid, list(names), self.has_points, self.dtm, self.groups)


def available_groups(cloud: PointCloud, groups: tuple[str, ...], *, fields_only: bool = False
                     ) -> tuple[str, ...]:
    """The requested groups that the cloud can provide (no colour, no intensity, no returns drop out).

    With ``fields_only`` the intensity and return groups are kept whenever their fields exist, even if
    every intensity is 0 or every pulse has one return: a batch tile of a survey that has them (a field
    without trees has no multiple returns, yet the survey's model reads those features, as a run on the
    merged file computes them there)."""
    out = []
    for g in groups:
        if g == "color" and not has_colour(cloud.rgb):
            log.info("no colour in the data: colour features dropped")
            continue
        if g == "intensity" and (cloud.intensity is None or (not fields_only and not cloud.intensity.any())):
            log.info("no intensity in the data: reflectance feature dropped")
            continue
        if g == "returns" and (cloud.number_of_returns is None
                               or (not fields_only and not (cloud.number_of_returns > 1).any())):
            log.info("no multiple returns in the data: return features dropped")
            continue
        out.append(g)
    return tuple(out)


@dataclass
class SortedPoints:
    """The points of a cloud sorted by cell of a grid (stable: file order within a cell), holding what the
    per-cell kernels read; attributes a feature group does not need are None.

    Sorting by row-major cell index keeps the relative order of any two points on every grid of the
    lattice (a tile's grid or the whole survey's), so sums over points come out the same on both.
    """

    grid: Grid
    start: np.ndarray  # (grid.size + 1,) int64: the points of cell i are start[i] .. start[i + 1] - 1
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    groups: tuple[str, ...]
    hag: np.ndarray | None = None
    rgb: np.ndarray | None = None
    rgb_scale: float = 255.0
    intensity: np.ndarray | None = None
    return_number: np.ndarray | None = None
    number_of_returns: np.ndarray | None = None
    pca_cache: np.ndarray | None = None  # whole-grid PCA of the non-kernel methods, computed once

    @property
    def counts(self) -> np.ndarray:
        """Points per cell, (rows, cols) float64."""
        return np.diff(self.start).astype(np.float64).reshape(self.grid.shape)


def cell_order(cloud: PointCloud, grid: Grid) -> tuple[PointCloud, np.ndarray, np.ndarray]:
    """``(inside cloud, order, start)``: the points inside ``grid`` and their stable order by cell (counting
    sort; ``start`` has the offset of every cell's points, length ``grid.size + 1``)."""
    from ._pca_kernels import counting_sort

    if len(cloud) >= 2**31:
        raise InputError(f"{len(cloud):,} points in one grid: split the tile (aerialmap run works tile by tile)")
    idx = grid.flat_index(cloud.x, cloud.y)
    inside = idx >= 0
    if not inside.any():
        raise InputError("no points inside the grid")
    if not inside.all():
        cloud = cloud.subset(inside)
        idx = idx[inside]
    order, start = counting_sort(idx, grid.size)
    return cloud, order, start


def sort_points(cloud: PointCloud, grid: Grid, config: FeatureConfig, groups: tuple[str, ...],
                dtm: np.ndarray | None, *, release: bool = False,
                order: tuple[np.ndarray, np.ndarray] | None = None) -> SortedPoints:
    """Sort the points inside ``grid`` by cell and derive the per-point values of the feature groups.

    ``dtm`` gives the heights above ground (``None``: set ``hag`` later, e.g. when the ground model runs
    meanwhile). ``order``: ``(order, start)`` from :func:`cell_order` when already known (``cloud`` must
    then be its inside cloud). With ``release`` the cloud's arrays are dropped as soon as their sorted copies
    exist (the caller's cloud is emptied), so sorting a large cloud needs one extra array at a time.
    """
    from ._sort_kernels import gather

    if order is None:
        part, perm, start = cell_order(cloud, grid)
        release = release or part is not cloud  # a subset is ours
        cloud = part
    else:
        perm, start = order

    def take(name: str) -> np.ndarray | None:
        a = getattr(cloud, name)
        if a is None:
            return None
        a = np.ascontiguousarray(a)
        out = gather(a, perm)
        if release:
            setattr(cloud, name, _released(name))
        return out

    sp = SortedPoints(grid, start, take("x"), take("y"), take("z"), tuple(groups))
    if "height" in groups and dtm is not None:
        from .ground import height_above_ground

        sp.hag = height_above_ground(sp.x, sp.y, sp.z, dtm, grid, dtype=np.float32)
    if "color" in groups:
        sp.rgb_scale = rgb_scale(cloud.rgb)
        sp.rgb = take("rgb")
    if "intensity" in groups:
        sp.intensity = take("intensity")
    if "returns" in groups:
        nr = take("number_of_returns")
        rn = take("return_number")
        sp.number_of_returns = nr
        sp.return_number = rn if rn is not None else np.ones_like(nr)
    if release:
        for name in cloud._array_fields():
            setattr(cloud, name, _released(name))
    return sp


def _released(name: str) -> np.ndarray | None:
    """What a released cloud holds: no coordinates (an empty cloud), no attributes."""
    return np.zeros(0) if name in ("x", "y", "z") else None


def pca_rows(sp: SortedPoints, config: FeatureConfig, row_lo: int, row_hi: int, out: np.ndarray, at: int) -> None:
    """PCA channels of rows ``row_lo .. row_hi - 1`` into ``out[..., at:at + 3]`` (rows relative to row_lo)."""
    from ._pca_kernels import radius_features_rows

    g = sp.grid
    if config.pca_method == "radius":
        reach = int(np.ceil(config.pca_radius_m / g.cell_size))
        radius_features_rows(sp.x, sp.y, sp.z, sp.start, row_lo, row_hi, g.rows, g.cols, reach,
                             float(config.pca_radius_m), 3, out, at, float(g.cell_size), float(g.xmin), float(g.ymin))
    else:
        out[:, :, at:at + 3] = _pca_other(sp, config)[row_lo:row_hi]


def channel_layout(groups: tuple[str, ...]) -> tuple[list[str], dict[str, int]]:
    """Channel names of the raw per-cell features of ``groups`` and the offset of each group (-1 = absent)."""
    names: list[str] = []
    offsets: dict[str, int] = {}
    for g in ALL_GROUPS:
        if g in groups:
            offsets[g] = len(names)
            names += list(GROUP_CHANNELS[g])
        else:
            offsets[g] = -1
    return names, offsets


_EMPTY_U16 = np.zeros(0, dtype=np.uint16)
_EMPTY_U8 = np.zeros(0, dtype=np.uint8)
_NO_LUT = np.zeros(0)


def raw_rows(sp: SortedPoints, config: FeatureConfig, row_lo: int, row_hi: int, *,
             out: np.ndarray | None = None, pca: np.ndarray | None = None) -> np.ndarray:
    """Raw per-cell channels of grid rows ``row_lo .. row_hi - 1``: (rows, cols, channels) float32, NaN where
    a cell has no value (no point; for PCA also no point with enough neighbours). ``out``: a buffer to fill;
    ``pca``: the whole grid's PCA channels when computed beforehand (:func:`pca_rows`)."""
    from ._cell_kernels import cell_channels, log1p_table

    names, off = channel_layout(sp.groups)
    g = sp.grid
    shape = (row_hi - row_lo, g.cols, len(names))
    out = np.empty(shape, dtype=np.float32) if out is None else out
    if out.shape != shape:
        raise InputError(f"raw feature buffer has shape {out.shape}, expected {shape}")
    hag = sp.hag if sp.hag is not None else np.zeros(0)
    rgb = sp.rgb if sp.rgb is not None else np.zeros((0, 3), dtype=np.uint16)
    inten = sp.intensity if sp.intensity is not None else _EMPTY_U16
    rn = sp.return_number if sp.return_number is not None else _EMPTY_U8
    nr = sp.number_of_returns if sp.number_of_returns is not None else _EMPTY_U8
    lut = log1p_table() if inten.dtype == np.uint16 and inten.size > 65536 else _NO_LUT
    cell_channels(sp.start, row_lo, row_hi, g.cols, hag, np.asarray(config.height_bands_m, dtype=np.float64),
                  rgb, float(sp.rgb_scale), inten, rn, nr, out, off["height"], off["color"], off["intensity"],
                  off["returns"], lut)
    if off["pca"] >= 0:
        if pca is not None:
            out[:, :, off["pca"]:off["pca"] + 3] = pca[row_lo:row_hi]
        else:
            pca_rows(sp, config, row_lo, row_hi, out, off["pca"])
    return out


def _pca_other(sp: SortedPoints, config: FeatureConfig) -> np.ndarray:
    """PCA features of the whole grid by the ``moments`` or ``open3d`` method (cached on ``sp``)."""
    if sp.pca_cache is None:
        g = sp.grid
        if config.pca_method == "moments":
            sp.pca_cache = pca_moments(sp.x, sp.y, sp.z, None, g, radius_m=config.pca_radius_m, start=sp.start)
        else:
            idx = np.repeat(np.arange(g.size, dtype=np.int64), np.diff(sp.start))
            sp.pca_cache = pca_open3d(sp.x, sp.y, sp.z, idx, g, radius_m=config.pca_radius_m)
    return sp.pca_cache


def prepare_points(cloud: PointCloud, grid: Grid, config: FeatureConfig, *, groups: tuple[str, ...] | None = None,
                   dtm: np.ndarray | None = None, release: bool = False) -> tuple[SortedPoints, np.ndarray]:
    """The points inside ``grid`` sorted by cell and the ground model computed from them (unless ``dtm`` is
    given), with the heights above ground: ready for the kernels."""
    groups = available_groups(cloud, config.groups if groups is None else groups)
    if not groups:
        raise InputError("no feature group can be computed from this data; check the 'groups' setting")
    if len(cloud) == 0:
        raise InputError("no points inside the grid")
    from .ground import ground_surface, height_above_ground

    sp = sort_points(cloud, grid, config, groups, None, release=release)
    if dtm is None:
        dtm = ground_surface(sp.x, sp.y, sp.z, grid, config.ground)
    if "height" in groups:
        sp.hag = height_above_ground(sp.x, sp.y, sp.z, dtm, grid, dtype=np.float32)
    return sp, dtm


def window_rows(raw: np.ndarray, config: FeatureConfig, row_lo: int, row_hi: int, *,
                out: np.ndarray | None = None, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Window features of rows ``row_lo .. row_hi - 1`` of ``raw`` (which holds the rows around them).

    Returns ``(values (rows, cols, F') float32, valid (rows, cols) bool)``: the window mean and std of every
    channel and, with ``local_window``, the finer-scale values (the cell's own where it has every channel,
    else the window mean); names from :func:`window_names`. ``out`` and ``valid``: buffers to fill.
    """
    from ._cell_kernels import window_features

    nf = raw.shape[2]
    local = bool(config.local_window) and config.local_window < config.window
    n_out = (3 if local else 2) * nf
    values = np.empty((row_hi - row_lo, raw.shape[1], n_out), dtype=np.float32) if out is None else out
    valid = np.empty((row_hi - row_lo, raw.shape[1]), dtype=np.bool_) if valid is None else valid
    cell_at = 2 * nf if local and config.local_window == 1 else -1
    window_features(raw, config.window // 2, float(config.min_valid), row_lo, row_hi, values, 0, nf, cell_at, valid)
    if local and config.local_window > 1:
        fine = np.empty((row_hi - row_lo, raw.shape[1], nf), dtype=np.float32)
        fine_ok = np.empty_like(valid)
        window_features(raw, config.local_window // 2, 1.0, row_lo, row_hi, fine, 0, -1, -1, fine_ok)
        np.copyto(values[:, :, 2 * nf:], np.where(np.isnan(fine), values[:, :, :nf], fine))
    return values, valid


def project_rows(raw: np.ndarray, config: FeatureConfig, row_lo: int, row_hi: int, with_cell: bool, take: np.ndarray,
                 scale: np.ndarray, shift: np.ndarray, w: np.ndarray, b: np.ndarray, out: np.ndarray,
                 valid: np.ndarray) -> None:
    """The window features of :func:`window_rows`, scaled and projected onto ``w`` in one pass (no cube).

    Rows ``row_lo .. row_hi - 1`` of ``raw`` (which holds the rows around them); ``with_cell``: the features
    include the cells' own values (``local_window`` 1). Model feature ``j`` is window feature ``take[j]``,
    scaled as ``clip(v * scale[j] + shift[j], -1, 1)``; ``out`` (rows, cols, H) receives ``x @ w + b`` per
    cell, NaN where a cell is invalid, and ``valid`` (rows, cols) is cleared there too (a projection that is
    not finite included). The window statistics are those of :func:`window_rows` bit for bit.
    """
    from ._cell_kernels import window_project

    window_project(raw, config.window // 2, float(config.min_valid), row_lo, row_hi, with_cell, take, scale, shift,
                   w, b, out, valid)


def warm_intensity_table() -> None:
    """Compute the 16-bit intensity table of :func:`raw_rows` now (once per process) rather than at first use."""
    from ._cell_kernels import log1p_table

    log1p_table()


def window_names(config: FeatureConfig, channels: list[str]) -> list[str]:
    """Feature names of the window features of raw ``channels`` (see :func:`window_rows`)."""
    out = [f"{n}_mean" for n in channels] + [f"{n}_std" for n in channels]
    if bool(config.local_window) and config.local_window < config.window:
        suffix = "cell" if config.local_window == 1 else f"mean{config.local_window}"
        out += [f"{n}_{suffix}" for n in channels]
    return out


def compute_features(cloud: PointCloud, grid: Grid, config: FeatureConfig, *,
                     groups: tuple[str, ...] | None = None, dtm: np.ndarray | None = None) -> FeatureCube:
    """Window features (mean and std over ``config.window``) of a point cloud on ``grid``.

    Parameters
    ----------
    cloud : PointCloud
        The points (of a tile and its halo).
    grid : Grid
        Feature grid covering the points to use.
    config : FeatureConfig
        Feature settings.
    groups : tuple of str, optional
        Feature groups to compute instead of ``config.groups`` (a model asks for exactly its own).
    dtm : (rows, cols) array, optional
        Ground elevation at the cell centres of ``grid``, when already known (else estimated here).

    Returns
    -------
    FeatureCube with names ``<channel>_mean`` and ``<channel>_std``.
    """
    if abs(grid.cell_size - config.cell_size) > 1e-9:
        raise InputError(f"grid cell size {grid.cell_size} differs from the configured {config.cell_size}")
    sp, dtm = prepare_points(cloud, grid, config, groups=groups, dtm=dtm)
    raw = raw_rows(sp, config, 0, grid.rows)
    values, valid = window_rows(raw, config, 0, grid.rows)
    names = channel_layout(sp.groups)[0]
    cnt = sp.counts
    del raw, sp
    used = tuple(g for g in ALL_GROUPS if any(c in names for c in GROUP_CHANNELS[g]))
    return FeatureCube(grid, values, valid, window_names(config, names), cnt > 0, dtm, used)
