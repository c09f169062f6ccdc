"""The final band of the ground filter from the ground's measured noise (issue 17).

The constant part of the final band is ``noise_band_k`` times the root mean square of the points just under
the surface, pooled over ``noise_window_m`` (within ``[noise_band_min_m, elevation_threshold_m]``), instead of
a fixed ``elevation_threshold_m``: tight on smooth, precise ground, where the returns a few centimetres to
decimetres above it are low vegetation, wide on rough ground. Its kernels against numpy oracles, the band
against the known noise of synthetic planes, a scene with known ground of both kinds, and the tile halo.
"""

from __future__ import annotations

import numpy as np
import pytest

from aerialmap.features import ground
from aerialmap.features._ground_kernels import below_surface_sums, box_sum_rows, cell_blocks
from aerialmap.features.ground import GroundConfig, filter_scores, ground_model, required_halo_m
from aerialmap.grid import Grid

X0, Y0 = 600_000.0, 5_400_000.0


@pytest.mark.parametrize("n_blocks", [1, 3])
def test_below_surface_sums_equal_numpy(n_blocks):
    rng = np.random.default_rng(2)
    rows, cols, n = 23, 31, 20_000
    surface = 5.0 + rng.normal(0.0, 0.5, (rows, cols))
    tol = rng.uniform(0.1, 0.4, (rows, cols))
    fr = rng.uniform(-0.5, rows - 0.5, n)
    fc = rng.uniform(-0.5, cols - 0.5, n)
    idx = (np.clip(np.floor(fr + 0.5), 0, rows - 1) * cols + np.clip(np.floor(fc + 0.5), 0, cols - 1)).astype(np.int32)
    order = np.argsort(idx, kind="stable")
    fr, fc, idx = fr[order], fc[order], idx[order]
    # world coordinates of the fractional positions: fr = row_origin - y, fc = x - col_origin (cell 1 m)
    grid = Grid(col0=10, row0=50, rows=rows, cols=cols, cell_size=1.0)
    x, y = fc + 10.5, 50.5 - fr
    s = ground.sample_bilinear(surface, grid, x, y)
    t = ground.sample_bilinear(tol, grid, x, y)
    z = s + rng.normal(0.0, 0.25, n)
    keep = rng.random(n) > 0.1
    blocks = cell_blocks(idx, rows * cols, cols, n_blocks, 100)
    s2, cnt = below_surface_sums(np.stack([surface, tol], axis=-1), x, y, z, keep, idx, 10.5, 50.5, 1.0,
                                 blocks)
    d = z - s
    sel = keep & (d < 0) & (d >= -t)
    assert sel.sum() > 1000 and (keep & (d < -t)).any()  # both sides of the tolerance occur
    np.testing.assert_allclose(cnt, np.bincount(idx[sel], minlength=rows * cols))
    np.testing.assert_allclose(s2, np.bincount(idx[sel], d[sel] ** 2, minlength=rows * cols), rtol=1e-9, atol=1e-12)
    # the bounds shortcut (points surely outside the band are not interpolated) sums the same points in the
    # same order: the same bits
    fast = below_surface_sums(np.stack([surface, tol], axis=-1), x, y, z, keep, idx, 10.5, 50.5, 1.0, blocks,
                              1e-9 * 10.0, True)
    assert np.array_equal(fast[0], s2) and np.array_equal(fast[1], cnt)


def test_box_sums_do_not_depend_on_where_the_raster_starts():
    rng = np.random.default_rng(4)
    a = rng.normal(0.0, 1.0, (40, 57))
    half = 5
    whole = box_sum_rows(a, half)
    direct = np.array([[a[r, max(c - half, 0):c + half + 1].sum() for c in range(a.shape[1])]
                       for r in range(a.shape[0])])
    np.testing.assert_allclose(whole, direct, rtol=1e-12, atol=1e-12)
    crop = box_sum_rows(np.ascontiguousarray(a[:, 13:]), half)
    # cells at least `half` from the crop's edge see the same cells in the same order: the same bits
    assert np.array_equal(crop[:, half:], whole[:, 13 + half:])


def _plane(sigma, seed=0, n=24_000, size=60.0, slope=0.1):
    rng = np.random.default_rng(seed)
    x = X0 + rng.uniform(0, size, n)
    y = Y0 + rng.uniform(0, size, n)
    return x, y, 100.0 + slope * (x - X0) + rng.normal(0.0, sigma, n)


@pytest.mark.parametrize(("sigma", "expect"), [(0.05, 0.10), (0.01, 0.08), (0.2, GroundConfig().elevation_threshold_m)])
def test_noise_band_is_k_times_the_measured_noise_within_its_bounds(sigma, expect, monkeypatch):
    # a sloping plane with Gaussian noise: the RMS of the points under the surface is sigma (the
    # surface's own error from ~15 points per cell adds about 3 %); 2 sigma, or the floor / the cap (the
    # threshold, 0.33 m)
    x, y, z = _plane(sigma)
    seen = []
    real = ground.noise_band

    def spy(*args):
        band = real(*args)
        seen.append(band)
        return band

    monkeypatch.setattr(ground, "noise_band", spy)
    ground_model(x, y, z)
    assert len(seen) == GroundConfig().final_passes  # measured again in each final pass
    for band in seen:  # on a plane with noise alone the band stays where it is (no drift from pass to pass)
        inner = band[10:-10, 10:-10]  # away from the raster's edge (one-sided gradients there)
        assert np.median(inner) == pytest.approx(expect, rel=0.08)
        assert inner.min() >= 0.08 - 1e-12 and inner.max() <= GroundConfig().elevation_threshold_m + 1e-12


def smooth_grass_and_rough_ground(seed=0, grass_share=0.12):
    """80 x 60 m at 8 points/m2: the west half smooth precise ground (noise 0.02 m) where ``grass_share``
    of the returns come from grass 0.12 to 0.3 m above it (not ground, as a producer's class 3); the east
    half rough ground (noise 0.09 m, a scree or ploughed field), all ground."""
    rng = np.random.default_rng(seed)
    n = 38_400
    x = X0 + rng.uniform(0, 80.0, n)
    y = Y0 + rng.uniform(0, 60.0, n)
    u = x - X0
    rough = u >= 40.0
    zg = 100.0 + 0.02 * u + 0.3 * np.sin((y - Y0) / 15.0)
    z = zg + rng.normal(0.0, 1.0, n) * np.where(rough, 0.09, 0.02)
    truth = np.ones(n, dtype=bool)
    grass = ~rough & (rng.random(n) < grass_share)
    z[grass] = zg[grass] + rng.uniform(0.12, 0.3, int(grass.sum()))
    truth[grass] = False
    return x, y, z, truth, rough


def test_noise_band_rejects_low_vegetation_on_smooth_ground_and_keeps_rough_ground():
    x, y, z, truth, rough = smooth_grass_and_rough_ground()
    band = ground_model(x, y, z, GroundConfig(final_passes=1)).ground
    fixed = ground_model(x, y, z, GroundConfig(noise_band_k=0.0)).ground
    tight = ground_model(x, y, z, GroundConfig(noise_band_k=0.0, elevation_threshold_m=0.08)).ground
    smooth = ~rough
    # the fixed band (the threshold, 0.33 m) takes the grass for ground; the measured band rejects most of it
    grass = smooth & ~truth
    assert fixed[grass].mean() > 0.9
    assert band[grass].mean() < 0.25  # measured 0.11 (the slope term of the band takes the rest)
    # on the rough half the measured band widens (2 x 0.09 m): the ground stays ground, where a band as
    # tight as the smooth half's floor would reject a seventh of it (measured: 1.5 % and 15 %)
    assert 1.0 - band[rough].mean() < 0.03
    assert 1.0 - tight[rough].mean() > 0.1
    s_band, s_fixed = filter_scores(truth, band), filter_scores(truth, fixed)
    # measured total error: 1.43 % (measured band, one final pass), 5.85 % (fixed 0.33 m), 8.87 % (fixed 0.08 m)
    assert s_band["total_error_percent"] < 0.5 * s_fixed["total_error_percent"]
    assert s_band["total_error_percent"] < filter_scores(truth, tight)["total_error_percent"]


@pytest.mark.parametrize("seed", [0, 1])
def test_iterated_noise_band_rejects_dense_grass_that_one_measure_takes_for_ground(seed):
    # 30 % of the smooth half's returns are grass 0.12 to 0.3 m up: the growth passes' 0.33 m band takes
    # it into the cell means, the surface rides on it and the noise measured under that surface is the
    # grass's spread, not the ground's. Each further final pass measures under the surface rebuilt from
    # the last band's ground (lower, tighter) until the band settles. Measured total error (seeds 0, 1):
    # 3 final passes (default) 2.00 / 1.87 %, 2 passes 4.36 / 4.44 %, one pass 9.69 / 9.89 %, a fixed
    # 0.3 m band 14.82 / 15.09 %, fixed 0.12 m 5.99 / 5.95 % (cuts 6 % of the rough ground), fixed 0.08 m
    # 7.56 / 7.64 % (cuts 15 %)
    x, y, z, truth, rough = smooth_grass_and_rough_ground(seed, grass_share=0.3)
    grass = ~rough & ~truth
    iterated = ground_model(x, y, z).ground
    s = filter_scores(truth, iterated)
    assert s["total_error_percent"] < 2.5
    assert iterated[grass].mean() < 0.12  # measured 0.074 / 0.067
    assert 1.0 - iterated[rough].mean() < 0.025  # the rough ground stays ground (measured 1.7 %)
    once = filter_scores(truth, ground_model(x, y, z, GroundConfig(final_passes=1)).ground)
    assert once["total_error_percent"] > 2 * s["total_error_percent"]
    for fixed in (0.3, 0.12, 0.08):
        g = ground_model(x, y, z, GroundConfig(noise_band_k=0.0, elevation_threshold_m=fixed, final_passes=1)).ground
        assert filter_scores(truth, g)["total_error_percent"] > 2 * s["total_error_percent"]


def test_noise_band_widens_the_halo_by_its_window():
    # the band pools over a window: a tile needs that much more halo (tests/test_ground.py checks that a
    # tile with the halo equals the whole run, with the defaults, so with this band)
    cfg = GroundConfig()
    off = GroundConfig(noise_band_k=0.0)
    assert required_halo_m(cfg) - required_halo_m(off) >= cfg.final_passes * (cfg.noise_window_m / 2 + cfg.cell_size_m)
    # each further final pass measures the noise again around the surface the pass before rebuilt
    one, two = GroundConfig(final_passes=1), GroundConfig(final_passes=2)
    assert required_halo_m(two) - required_halo_m(one) >= one.noise_window_m / 2 + 4 * one.cell_size_m
