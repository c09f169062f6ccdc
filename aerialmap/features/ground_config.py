"""The ground model's settings (:class:`GroundConfig`) and the halo they need (:func:`required_halo_m`),
apart from the filter itself (:mod:`aerialmap.features.ground`, which imports numba and its kernels): a
batch job's configuration and a Dask client planning the tiles read them without loading the filter."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field

from ..config import StrictModel

# rounds of the low-outlier test at most: each runs on the points the rounds before left, and finds the
# deepest points of a cluster that hid each other from the third-lowest test (multipath under glass)
LOW_OUTLIER_ROUNDS = 4

GroundMethod = Literal["lowest", "smrf"]


class GroundConfig(StrictModel):
    """Options of the ground model (the algorithm: the docstring of :mod:`aerialmap.features.ground`).

    Attributes
    ----------
    method : {"smrf", "lowest"}
        Ground model. ``smrf`` measures better on the ISPRS filter test (docs/ground.md).
    search_radius_m : float
        ``lowest``: search distance around each cell centre.
    cell_size_m : float
        ``smrf``: cell of the filter's own ground raster.
    max_window_m : float
        ``smrf``: largest half-width of the opening window; objects up to about twice this wide are removed.
    slope : float
        ``smrf``: terrain slope (rise over run) tolerated by the openings.
    opening_offset_m : float
        ``smrf``: constant added to the openings' slope threshold (tolerates small roughness).
    elevation_threshold_m, elevation_scaler : float
        ``smrf``: a point is ground when within ``elevation_threshold_m + elevation_scaler * slope`` of the
        surface, the slope being the local gradient of that surface.
    lowest_threshold_m : float
        ``lowest``: a point is ground when at most this far above the lowest surface (evaluate-ground).
    low_outlier_m, low_outlier_window_m : float
        ``smrf``: a cell whose lowest point is this far below the third-lowest cell minimum of its window
        is a low outlier (multipath, noise); its low points are rejected.
    relax_iterations : int
        ``smrf``: harmonic relaxation sweeps when interpolating gaps.
    refine_passes : int
        ``smrf``: at most this many rebuilds of the surface from the ground points.
    below_factor : float
        ``smrf``: the final classification accepts points from this many times the tolerance below the
        refined surface to the tolerance above it (1 is symmetric).
    biharmonic_fill_m, biharmonic_from_pass : float, int
        ``smrf``: from rebuild ``biharmonic_from_pass`` (0 is the first) on, the gaps of the rebuilt surface
        within ``biharmonic_fill_m`` of a ground cell are filled with the biharmonic (thin-plate)
        interpolant, which continues the slopes around a gap instead of flattening it (0 m: harmonic only).
    noise_band_k, noise_band_min_m, noise_window_m : float
        ``smrf``: in the final classification the constant part of the band is ``noise_band_k`` times the
        ground's measured noise (root mean square of the points just under the surface, pooled over the
        ``noise_window_m`` square around each cell), within ``[noise_band_min_m, elevation_threshold_m]``:
        tight on smooth, precise ground, where returns a decimetre above it are low vegetation, and up to
        ``elevation_threshold_m`` on rough ground (0: ``elevation_threshold_m`` everywhere, as before).
    final_passes : int
        ``smrf``: passes with the final band (each measures the noise again under the surface that the
        pass before rebuilt from its ground points, then classifies and rebuilds). The first measure is
        taken under the growth passes' surface, which low vegetation within ``elevation_threshold_m``
        lifts; the next ones under a surface without it, until the band settles (1: one measure).

    The defaults are one set for every site (no per-site tuning), chosen on the ISPRS filter test.
    """

    method: GroundMethod = "smrf"
    search_radius_m: float = Field(10.0, gt=0)
    lowest_threshold_m: float = Field(1.0, ge=0)
    cell_size_m: float = Field(1.5, gt=0)
    max_window_m: float = Field(18.0, gt=0)
    slope: float = Field(0.15, ge=0)
    elevation_threshold_m: float = Field(0.33, ge=0)
    elevation_scaler: float = Field(1.0, ge=0)
    low_outlier_m: float = Field(2.5, gt=0)
    low_outlier_window_m: float = Field(5.0, gt=0)
    opening_offset_m: float = Field(0.05, ge=0)
    relax_iterations: int = Field(30, ge=0)
    refine_passes: int = Field(8, ge=0)
    below_factor: float = Field(2.0, ge=0)
    biharmonic_fill_m: float = Field(12.0, ge=0)
    biharmonic_from_pass: int = Field(1, ge=0)
    noise_band_k: float = Field(2.0, ge=0)
    noise_band_min_m: float = Field(0.08, ge=0)
    noise_window_m: float = Field(24.0, gt=0)
    final_passes: int = Field(3, ge=1)


def _cells(r_m: float, cell: float) -> int:
    return max(1, int(math.ceil(r_m / cell - 1e-9)))


def required_halo_m(config: GroundConfig) -> float:
    """Halo (metres) around a tile such that its cropped ground surface equals the whole-survey run.

    ``lowest`` depends on points within ``search_radius_m``; ``smrf`` on points within twice the largest
    opening window, half the outlier window per outlier round, three cells per refinement pass
    (bilinear surface, its gradient, the cell mean; ``refine_passes + final_passes - 1`` of them), half the
    noise window and a cell per final pass (each pools the noise around the surface the pass before
    rebuilt) and a margin. Gaps in the data wider than the halo
    (lakes, missing strips) are interpolated from what the halo holds and may differ slightly.
    """
    if config.method == "lowest":
        return float(config.search_radius_m + 1.0)
    c = config.cell_size_m
    reach = 2 * _cells(config.max_window_m, c)
    reach += LOW_OUTLIER_ROUNDS * _cells(config.low_outlier_window_m / 2, c)
    reach += 3 * (config.refine_passes + config.final_passes - 1) + 8
    if config.noise_band_k > 0:  # the final band pools the noise over a window (and its bilinear at a point)
        reach += config.final_passes * (_cells(config.noise_window_m / 2, c) + 1)
    return float(reach * c)
