"""OMPL planning in the continuous plane: exact segment integrals, paths around obstacles, supported planners."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("ompl")

from aerialmap.errors import ConfigError, NoPathFound  # noqa: E402
from aerialmap.grid import Grid  # noqa: E402
from aerialmap.plan import get_planner, path_cost  # noqa: E402
from aerialmap.plan.dstar_lite import dstar_plan  # noqa: E402
from aerialmap.plan.ompl_planner import ALGORITHMS, ompl_solve, segment_cells, segment_cost  # noqa: E402
from aerialmap.plan.route import plan_route  # noqa: E402


def wall_map():
    """30 x 30, cost 40, a wall across column 15 with one gap at rows 24..27."""
    cost = np.full((30, 30), 40.0)
    cost[:24, 15] = np.inf
    cost[28:, 15] = np.inf
    cost[10:14, 20:23] = 180.0
    return cost


def test_segment_integral_hand_checked():
    cost = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, np.inf]])
    # Centre of (0,0) to centre of (0,2): half a cell of 1, a full cell of 2, half a cell of 3.
    assert segment_cost(cost, (0.5, 0.5), (2.5, 0.5)) == pytest.approx(0.5 * 1 + 2 + 0.5 * 3)
    assert segment_cells(cost, (0.5, 0.5), (2.5, 0.5)).tolist() == [[0, 0], [0, 1], [0, 2]]
    # Diagonal through the corner (1, 1): half a diagonal in (0, 0) and half in (1, 1).
    d = math.sqrt(2) * 0.5
    assert segment_cost(cost, (0.5, 0.5), (1.5, 1.5)) == pytest.approx(d * 1 + d * 5)
    # Crossing the impassable cell (1, 2) or leaving the grid is infinite.
    assert segment_cost(cost, (0.5, 1.5), (2.5, 1.5)) == math.inf
    assert segment_cost(cost, (0.5, 0.5), (3.5, 0.5)) == math.inf


def test_finds_path_around_obstacle_and_never_enters_impassable_cells():
    cost = wall_map()
    start, goal = (5, 3), (5, 27)
    res = ompl_solve(cost, start, goal, cell_size=0.5, time_limit=1.0)
    p = res.path
    assert tuple(p[0]) == start and tuple(p[-1]) == goal
    assert np.all(np.abs(np.diff(p, axis=0)).max(axis=1) == 1)
    assert np.all(np.isfinite(cost[p[:, 0], p[:, 1]]))
    assert np.all((p[p[:, 1] == 15, 0] >= 24) & (p[p[:, 1] == 15, 0] <= 27)), "crosses the wall at its gap"
    # Every continuous segment avoids impassable cells too.
    for a, b in zip(res.states[:-1], res.states[1:], strict=True):
        assert math.isfinite(segment_cost(cost, a, b))
    opt = dstar_plan(cost, start, goal, cell_size=0.5)[1]
    assert res.cost == pytest.approx(path_cost(cost, p, cell_size=0.5))
    assert opt * (1 - 1e-12) <= res.cost <= 1.5 * opt
    # The continuous objective is any-angle, so it is below the grid cost of its own resampled path.
    assert res.continuous_cost <= res.cost * 1.0001


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_supported_algorithms_work(algorithm):
    cost = wall_map()
    # FMT* and BFMT* are not anytime: they need time to process their whole sample set.
    limits = (3.0, 10.0) if algorithm in ("FMT", "BFMT") else (0.3, 1.0, 4.0)
    # the planners are time-limited by design: on a starved CPU, give them more time rather than fail
    for i, limit in enumerate(limits):
        try:
            res = ompl_solve(cost, (5, 3), (5, 27), cell_size=1.0, time_limit=limit, algorithm=algorithm)
            break
        except NoPathFound:
            if i == len(limits) - 1:
                raise
    assert np.all(np.isfinite(cost[res.path[:, 0], res.path[:, 1]]))
    assert res.algorithm == algorithm and res.cost >= dstar_plan(cost, (5, 3), (5, 27), cell_size=1.0)[1] * 0.999


def test_unsupported_and_no_path():
    cost = wall_map()
    with pytest.raises(ConfigError, match="deadlocks"):
        ompl_solve(cost, (5, 3), (5, 27), cell_size=1.0, algorithm="PRMstar")
    with pytest.raises(ConfigError, match="time_limit"):
        ompl_solve(cost, (5, 3), (5, 27), cell_size=1.0, time_limit=0)
    cost[:, 15] = np.inf
    with pytest.raises(NoPathFound, match="found no path"):
        get_planner("ompl")(cost, (5, 3), (5, 27), cell_size=1.0, time_limit=0.2)


def test_route_with_ompl_planner():
    cost = wall_map()
    grid = Grid(0, 100, 30, 30, 1.0, "EPSG:32633")
    pts = [grid.cell_to_world(5, 3), grid.cell_to_world(5, 27), grid.cell_to_world(20, 27)]
    route = plan_route(cost, grid, [(float(x), float(y)) for x, y in pts], planner="ompl",
                       planner_options={"time_limit": 1.0})
    assert route.planner == "ompl" and len(route.legs) == 2
    assert tuple(route.path_rc[-1]) == (20, 27)
    assert np.all(np.isfinite(cost[route.path_rc[:, 0], route.path_rc[:, 1]]))
