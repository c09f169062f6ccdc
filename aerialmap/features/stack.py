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
from .color import has_colour, intensity_feature, rgb_to_hsv_features
from .geometry import PCA_NAMES, pca_moments, pca_open3d, pca_radius
from .ground import GroundConfig, ground_surface, height_above_ground, required_halo_m
from .window import window_mean_std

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
    """How per-cell features are computed. Stored with every model, so tiles are treated like training."""

    cell_size: float = Field(default=0.3, gt=0)
    groups: tuple[FeatureGroup, ...] = ALL_GROUPS
    ground: GroundConfig = Field(default_factory=GroundConfig)
    pca_method: Literal["radius", "moments", "open3d"] = "radius"
    pca_radius_m: float = Field(default=0.6, gt=0)
    window: int = Field(default=5, ge=1)
    min_valid: int = Field(default=3, ge=1)
    height_bands_m: tuple[float, float, float] = Field(
        default=(0.15, 0.5, 1.5), description="heights above ground splitting the points of a cell into four bands; "
                                              "the share of each band is a feature")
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


def available_groups(cloud: PointCloud, groups: tuple[str, ...]) -> tuple[str, ...]:
    """The requested groups that the cloud can provide (no colour, no intensity, no returns drop out)."""
    out = []
    for g in groups:
        if g == "color" and not has_colour(cloud.rgb):
            log.info("no colour in the data: colour features dropped")
            continue
        if g == "intensity" and (cloud.intensity is None or not cloud.intensity.any()):
            log.info("no intensity in the data: reflectance feature dropped")
            continue
        if g == "returns" and (cloud.number_of_returns is None or not (cloud.number_of_returns > 1).any()):
            log.info("no multiple returns in the data: return features dropped")
            continue
        out.append(g)
    return tuple(out)


def _cell_mean(idx: np.ndarray, values: np.ndarray, cnt: np.ndarray, n_cells: int) -> np.ndarray:
    s = np.bincount(idx, weights=values, minlength=n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, s / np.where(cnt > 0, cnt, 1.0), np.nan).astype(np.float32)


def raw_cell_features(cloud: PointCloud, grid: Grid, config: FeatureConfig, *,
                      groups: tuple[str, ...] | None = None, dtm: np.ndarray | None = None
                      ) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
    """Per-cell (not yet windowed) features: ``(raw (rows, cols, F), names, counts, dtm)``.

    Points outside ``grid`` are used for neighbourhoods (ground, PCA) only where they fall in the grid;
    pass a grid that covers the cloud (the tile plus its halo).
    """
    groups = available_groups(cloud, config.groups if groups is None else groups)
    if not groups:
        raise InputError("no feature group can be computed from this data; check the 'groups' setting")
    inside = grid.contains_point(cloud.x, cloud.y)
    if not inside.all():
        cloud = cloud.subset(inside)
    if len(cloud) == 0:
        raise InputError("no points inside the grid")
    idx = grid.bin_points(cloud.x, cloud.y)
    n_cells = grid.size
    cnt = np.bincount(idx, minlength=n_cells).astype(np.float64)
    chans: list[np.ndarray] = []
    names: list[str] = []
    if dtm is None:
        dtm = ground_surface(cloud.x, cloud.y, cloud.z, grid, config.ground)
    if "height" in groups:
        hag = height_above_ground(cloud.x, cloud.y, cloud.z, dtm, grid).astype(np.float64)
        chans.append(_cell_mean(idx, hag, cnt, n_cells))
        top = np.full(n_cells, -np.inf)
        np.maximum.at(top, idx, hag)
        chans.append(np.where(cnt > 0, top, np.nan).astype(np.float32))
        band = np.searchsorted(np.asarray(config.height_bands_m), hag, side="right")
        for b in range(4):
            chans.append(_cell_mean(idx, (band == b).astype(np.float64), cnt, n_cells))
        names += list(GROUP_CHANNELS["height"])
        del hag
    if "color" in groups:
        hsv = rgb_to_hsv_features(cloud.rgb)
        for j in range(4):
            chans.append(_cell_mean(idx, hsv[:, j].astype(np.float64), cnt, n_cells))
        names += list(GROUP_CHANNELS["color"])
        del hsv
    if "intensity" in groups:
        chans.append(_cell_mean(idx, intensity_feature(cloud.intensity).astype(np.float64), cnt, n_cells))
        names += list(GROUP_CHANNELS["intensity"])
    if "pca" in groups:
        fn = {"radius": pca_radius, "moments": pca_moments, "open3d": pca_open3d}[config.pca_method]
        pca = fn(cloud.x, cloud.y, cloud.z, idx, grid, radius_m=config.pca_radius_m).reshape(n_cells, 3)
        for j in range(3):
            chans.append(pca[:, j])
        names += list(GROUP_CHANNELS["pca"])
    if "returns" in groups:
        nr = cloud.number_of_returns.astype(np.float64)
        rn = cloud.return_number.astype(np.float64) if cloud.return_number is not None else np.ones_like(nr)
        chans.append(_cell_mean(idx, (nr > 1).astype(np.float64), cnt, n_cells))
        chans.append(_cell_mean(idx, np.where(nr > 0, rn / np.maximum(nr, 1), 1.0), cnt, n_cells))
        names += list(GROUP_CHANNELS["returns"])
    raw = np.stack([c.reshape(n_cells) for c in chans], axis=1).reshape(grid.rows, grid.cols, len(chans))
    return raw, names, cnt.reshape(grid.shape), dtm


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
    raw, names, cnt, dtm = raw_cell_features(cloud, grid, config, groups=groups, dtm=dtm)
    nf = len(names)
    local = bool(config.local_window) and config.local_window < config.window
    values = np.empty(raw.shape[:2] + ((3 if local else 2) * nf,), dtype=np.float32)
    mean, _, valid = window_mean_std(raw, size=config.window, min_valid=config.min_valid,
                                     out_mean=values[:, :, :nf], out_std=values[:, :, nf:2 * nf])
    all_names = [f"{n}_mean" for n in names] + [f"{n}_std" for n in names]
    if local:
        # a finer scale keeps class edges sharp; where its window is empty it falls back to the wide mean
        if config.local_window == 1:
            # the cell's own values (no filtering needed), where the cell has every channel
            fine = np.where(np.isnan(raw).any(axis=2, keepdims=True), np.float32(np.nan), raw)
        else:
            fine, _, _ = window_mean_std(raw, size=config.local_window, min_valid=1)
        np.copyto(values[:, :, 2 * nf:], np.where(np.isnan(fine), mean, fine))
        suffix = "cell" if config.local_window == 1 else f"mean{config.local_window}"
        all_names += [f"{n}_{suffix}" for n in names]
    del raw
    used = tuple(g for g in ALL_GROUPS if any(c in names for c in GROUP_CHANNELS[g]))
    return FeatureCube(grid, values, valid, all_names, cnt > 0, dtm, used)
