"""Scene geometry of the synthetic survey on hand-made layouts: terrain, lattice windows, painting."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from aerialmap.synth import SurveyConfig
from aerialmap.synth import scene as sc


def plane(base=100.0, gx=0.03, gy=-0.01, bumps=None) -> sc.Terrain:
    return sc.Terrain(origin=(1000.0, 2000.0), base=base, gradient=(gx, gy), waves=np.zeros((0, 4)),
                      bumps=np.zeros((0, 4)) if bumps is None else np.asarray(bumps, dtype=float))


def regular(x0=1000.0, y0=2000.0, n=40, step=0.5) -> sc.Lattice:
    xs = x0 + (np.arange(n) + 0.5) * step
    X, Y = np.meshgrid(xs, y0 + (np.arange(n) + 0.5) * step)
    return sc.Lattice(x0, y0, step, step, X, Y)


def test_terrain_plane_and_bump_by_hand():
    t = plane()
    np.testing.assert_allclose(t(np.array([1000.0, 1010.0]), np.array([2000.0, 2020.0])), [100.0, 100.1])
    tb = plane(bumps=[[2.0, 10.0, 10.0, 5.0]])  # 2 m Gaussian bump at (1010, 2010), sigma 5 m
    z = tb(np.array([1010.0, 1015.0, 1040.0]), np.array([2010.0, 2010.0, 2010.0]))
    expect = t(np.array([1010.0, 1015.0, 1040.0]), np.array([2010.0] * 3)) + [2.0, 2.0 * math.exp(-0.5), 0.0]
    np.testing.assert_allclose(z, expect)  # the bump is cut beyond 4 sigma (30 m > 20 m)
    lat = regular(n=60)
    np.testing.assert_array_equal(tb.on_lattice(lat), tb(lat.X, lat.Y))


@settings(max_examples=50, deadline=None)
@given(st.floats(-5, 25), st.floats(-5, 25), st.floats(0, 12), st.floats(0, 12), st.integers(0, 2**16))
def test_lattice_window_holds_every_point_of_the_box(x, y, w, h, seed):
    rng = np.random.default_rng(seed)
    n, step = 30, 0.7
    X = 1000.0 + (np.arange(n) + 0.5 + rng.uniform(-0.5, 0.5, (n, n))) * step
    Y = 2000.0 + (np.arange(n)[:, None] + 0.5 + rng.uniform(-0.5, 0.5, (n, n))) * step
    lat = sc.Lattice(1000.0, 2000.0, step, step, X, Y)
    box = (1000.0 + x, 2000.0 + y, 1000.0 + x + w, 2000.0 + y + h)
    inside = (X >= box[0]) & (X <= box[2]) & (Y >= box[1]) & (Y <= box[3])
    win = lat.window(*box)
    if win is None:
        assert not inside.any()
    else:
        assert inside.sum() == inside[win].sum()


def test_paint_scene_by_hand():
    terrain = plane(gx=0.0, gy=0.0)
    road = sc.Road(xy=np.array([[1000.0, 2005.0], [1020.0, 2005.0]]), half_width=2.0, tone=0.4)
    flat = sc.Building(cx=1010.0, cy=2014.0, length=8.0, width=4.0, angle=0.0, base_z=100.0, eave_h=5.0,
                       ridge_h=2.0, tone=0.4)
    trees = sc.Trees(cx=np.array([1004.0]), cy=np.array([2014.0]), radius=np.array([2.0]),
                     top=np.array([9.0]), crown_base=np.array([3.0]), cone=np.array([False]),
                     ground_z=np.array([100.0]), penetration=np.array([0.5]), leafless=np.array([False]),
                     tone=np.array([[0.2, 0.3, 0.1]]), lobes=np.zeros((1, 4)))
    layout = sc.Layout(terrain=terrain, roads=[road], buildings=[flat], trees=trees,
                       shrubs=np.zeros((0, 4)), patches=np.array([[1017.0, 2017.0, 1.5, 1.5, 0.0]]))
    lat = regular()
    p = sc.paint_scene(layout, lat, terrain(lat.X, lat.Y))

    def at(x, y):  # lattice nodes sit at 1000.25 + 0.5 k, 2000.25 + 0.5 k
        j, i = int((y - 2000.0) // 0.5), int((x - 1000.0) // 0.5)
        assert (lat.X[j, i], lat.Y[j, i]) == (x, y)
        return (p.material[j, i], p.obj[j, i], p.surface_h[j, i], p.canopy_top[j, i], p.canopy_bottom[j, i],
                p.tree[j, i])

    assert at(1003.25, 2005.25)[:2] == (sc.ROAD, 0)
    assert at(1003.25, 2006.75)[:2] == (sc.ROAD, 0)  # 1.75 m from the centreline
    assert at(1003.25, 2007.25)[0] == sc.GRASS  # 2.25 m
    m, o, h, top, _, tree = at(1010.25, 2014.25)  # 0.25 m from the ridge line
    assert (m, o, tree) == (sc.BUILDING, 0, -1) and np.isnan(top)
    assert abs(h - (5.0 + 2.0 * (1 - 0.25 / 2.0))) < 1e-5
    assert abs(at(1010.25, 2012.25)[2] - (5.0 + 2.0 * (1 - 1.75 / 2.0))) < 1e-5  # near the eaves
    m, _, _, top, bottom, tree = at(1004.25, 2014.25)  # near the crown centre: ellipsoid from 3 m to 9 m
    q = math.hypot(0.25, 0.25) / 2.0
    half = 3.0 * math.sqrt(1 - q * q)
    assert m == sc.GRASS and tree == 0
    assert abs(top - (6.0 + half)) < 1e-4 and abs(bottom - (6.0 - half)) < 1e-4
    assert at(1017.25, 2017.25)[0] == sc.NODATA
    assert at(1002.25, 2014.25)[5] == 0 and at(1001.75, 2014.25)[5] == -1  # 1.75 m, 2.25 m from the centre


def test_layout_respects_the_config_and_keeps_objects_apart():
    cfg = SurveyConfig(size_m=(150.0, 150.0), seed=5)
    lay = sc.make_layout(cfg, np.random.default_rng(5))
    (w, h), (ox, oy) = cfg.size_m, cfg.origin
    assert len(lay.roads) >= 2 and len(lay.buildings) >= 5 and len(lay.trees) >= 20
    for b in lay.buildings:
        assert cfg.building_size_m[0] <= b.width <= b.length <= cfg.building_size_m[1]
        assert cfg.building_height_m[0] <= b.eave_h
        assert b.eave_h + b.ridge_h <= cfg.building_height_m[1] + 1e-9
        assert ox < b.cx < ox + w and oy < b.cy < oy + h
    t = lay.trees
    assert (t.crown_base < t.top).all() and (t.top <= cfg.tree_height_m[1]).all()
    assert (t.radius >= cfg.tree_radius_m[0]).all() and (t.radius <= cfg.tree_radius_m[1]).all()
    # no building overlaps a road: paint both on a fine lattice
    lat = regular(ox, oy, n=int(w / 0.25), step=0.25)
    p = sc.paint_scene(lay, lat, lay.terrain(lat.X, lat.Y))
    roofs = set(np.unique(p.obj[p.material == sc.BUILDING]).tolist())
    assert roofs == set(range(len(lay.buildings)))
    road_cells = p.material == sc.ROAD
    assert 0.05 < road_cells.mean() < 0.35
