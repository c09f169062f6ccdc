"""Sampling-based planning with OMPL (2.x nanobind bindings) in the continuous plane over a cost raster.

The plane is the raster in cell units (``x`` along columns, ``y`` along rows; cell ``(r, c)`` covers
``[c, c + 1) x [r, r + 1)``). A state is valid when its cell is passable; a motion (straight segment) is valid
when every cell it crosses is passable, checked exactly by a grid traversal (Amanatides and Woo) rather than
by sampling, so a returned path never cuts through an impassable cell. The optimisation objective is the
line integral of the raster cost along the path, in the same units as the grid planners (cost per metre
times metres), with the smallest cell cost times the distance as its admissible heuristic.

The continuous solution is resampled to the grid cells it crosses (corner cells are dropped in favour of a
diagonal move when that is not more expensive) and its cost re-evaluated with the exact 8-connected grid cost,
so it compares directly with D* Lite.

What works with ompl 2.0.1's bindings (tested in tests/test_plan_ompl.py, compared in docs/planning.md): a
Python subclass of ``ompl.base.OptimizationObjective`` overriding ``motionCost`` and ``motionCostHeuristic``,
and of ``ompl.base.MotionValidator`` overriding ``checkMotion``, with the single-threaded asymptotically
optimal planners ``RRTstar``, ``InformedRRTstar``, ``SORRTstar``, ``BITstar``, ``FMT`` and ``BFMT``. ``FMT``
and ``BFMT`` are not anytime planners: they fail when the time limit ends before their fixed sample set
(one sample per 8 cells here, at least 1000) is processed. Not offered: ``PRMstar`` and ``PRM`` deadlock
with a Python objective (they grow the roadmap in a second thread that needs the GIL); ``AORRTC`` crashes
the process (segmentation fault) when it runs after other planners in the same process; overriding
``stateCost`` of ``StateCostIntegralObjective`` has no effect (the C++ side never calls the Python
override, so costs come out as the plain path length).
"""

from __future__ import annotations

import functools
import logging
import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..errors import ConfigError, NoPathFound
from .graph import check_cell_size, check_endpoints, path_cost, prepare_cost

log = logging.getLogger(__name__)

__all__ = ["ALGORITHMS", "OmplResult", "ompl_plan", "ompl_solve", "segment_cost", "segment_cells"]

#: Planners of ``ompl.geometric`` that work with the Python objective and motion validator.
ALGORITHMS = ("RRTstar", "InformedRRTstar", "SORRTstar", "BITstar", "FMT", "BFMT")
#: Planners that do not, and why.
UNSUPPORTED = {"PRMstar": "deadlocks with a Python objective (roadmap grown in a second thread)",
               "PRM": "deadlocks with a Python objective (roadmap grown in a second thread)",
               "AORRTC": "crashes the process when run after other planners with these bindings"}


@njit(cache=True)
def _traverse(cost, x0, y0, x1, y1, cells_out):
    """Walk the cells crossed by segment (x0, y0)-(x1, y1) in cell units.

    Returns ``(integral, n)``: the line integral of ``cost`` along the segment (``inf`` if it leaves the grid
    or crosses an impassable cell) and the number of cells written to ``cells_out`` (stops when full).
    """
    rows, cols = cost.shape
    cx = int(math.floor(x0))
    cy = int(math.floor(y0))
    ex = int(math.floor(x1))
    ey = int(math.floor(y1))
    dx = x1 - x0
    dy = y1 - y0
    length = math.hypot(dx, dy)
    stepx = 1 if dx > 0 else -1
    stepy = 1 if dy > 0 else -1
    tmx = ((cx + (1 if dx > 0 else 0)) - x0) / dx if dx != 0.0 else np.inf
    tmy = ((cy + (1 if dy > 0 else 0)) - y0) / dy if dy != 0.0 else np.inf
    tdx = 1.0 / abs(dx) if dx != 0.0 else np.inf
    tdy = 1.0 / abs(dy) if dy != 0.0 else np.inf
    t = 0.0
    total = 0.0
    n = 0
    cap = cells_out.shape[0]
    while True:
        if cx < 0 or cx >= cols or cy < 0 or cy >= rows:
            return np.inf, n
        c = cost[cy, cx]
        if not (c < np.inf):
            return np.inf, n
        if n < cap:
            cells_out[n, 0] = cy
            cells_out[n, 1] = cx
            n += 1
        tn = min(tmx, tmy, 1.0)
        total += c * (tn - t) * length
        if tn >= 1.0 or (cx == ex and cy == ey):
            if tn < 1.0:
                total += c * (1.0 - tn) * length
            break
        t = tn
        if tmx < tmy:
            cx += stepx
            tmx += tdx
        elif tmy < tmx:
            cy += stepy
            tmy += tdy
        else:
            cx += stepx
            cy += stepy
            tmx += tdx
            tmy += tdy
    return total, n


_NO_CELLS = np.empty((0, 2), dtype=np.int64)
_FMT_MAX_SAMPLES = 20_000


def segment_cost(cost: np.ndarray, p0, p1) -> float:
    """Line integral of ``cost`` (cells of size 1) along the segment ``p0 -> p1`` given as (x=col, y=row).

    ``inf`` when the segment leaves the grid or crosses an impassable cell.
    """
    c = np.ascontiguousarray(cost, dtype=np.float64)
    total, _ = _traverse(c, float(p0[0]), float(p0[1]), float(p1[0]), float(p1[1]), _NO_CELLS)
    return float(total)


def segment_cells(cost: np.ndarray, p0, p1) -> np.ndarray:
    """``(row, col)`` of the cells the segment ``p0 -> p1`` (x=col, y=row) crosses, in order."""
    c = np.ascontiguousarray(cost, dtype=np.float64)
    n_max = int(abs(math.floor(p1[0]) - math.floor(p0[0])) + abs(math.floor(p1[1]) - math.floor(p0[1]))) + 2
    out = np.empty((n_max, 2), dtype=np.int64)
    _, n = _traverse(c, float(p0[0]), float(p0[1]), float(p1[0]), float(p1[1]), out)
    return out[:n].copy()


def _to_cells(cost: np.ndarray, pts: np.ndarray, cell_size: float) -> np.ndarray:
    """Resample a polyline (x=col, y=row) to a chain of 8-connected cells."""
    chain: list[tuple[int, int]] = []
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        for r, c in segment_cells(cost, a, b):
            cell = (int(r), int(c))
            if chain and chain[-1] == cell:
                continue
            if len(chain) >= 2 and chain[-2] == cell:  # the polyline doubled back
                chain.pop()
                continue
            if len(chain) >= 2:
                pr, pc = chain[-2]
                if max(abs(pr - cell[0]), abs(pc - cell[1])) == 1:
                    # A corner cell between two diagonal neighbours: take the diagonal unless it costs more.
                    mid = chain[-1]
                    diag = (cost[pr, pc] + cost[cell]) * 0.5 * math.sqrt(2.0)
                    via = (cost[pr, pc] + cost[mid]) * 0.5 + (cost[mid] + cost[cell]) * 0.5
                    if diag <= via:
                        chain.pop()
            chain.append(cell)
    return np.asarray(chain, dtype=np.int64).reshape(-1, 2)


@functools.cache
def _ompl_classes():
    """The Python subclasses of OMPL's motion validator and objective (defined once per process)."""
    from ompl import base as ob

    class CellMotionValidator(ob.MotionValidator):
        """A segment is valid when every cell it crosses is passable (exact traversal)."""

        def __init__(self, si, cost: np.ndarray) -> None:
            super().__init__(si)
            self.cost = cost

        def checkMotion(self, s1, s2, *_):  # noqa: N802 - OMPL's name
            total, _n = _traverse(self.cost, s1[0], s1[1], s2[0], s2[1], _NO_CELLS)
            return total < np.inf

    class CostIntegralObjective(ob.OptimizationObjective):
        """Line integral of the raster cost along a motion, in cost-per-metre x metres."""

        def __init__(self, si, cost: np.ndarray, cell_size: float, cmin: float) -> None:
            super().__init__(si)
            self.cost = cost
            self.cell_size = cell_size
            self.hscale = cmin * cell_size

        def stateCost(self, state):  # noqa: N802
            return ob.Cost(0.0)

        def motionCost(self, s1, s2):  # noqa: N802
            total, _n = _traverse(self.cost, s1[0], s1[1], s2[0], s2[1], _NO_CELLS)
            return ob.Cost(total * self.cell_size)

        def motionCostHeuristic(self, s1, s2):  # noqa: N802
            return ob.Cost(self.hscale * math.hypot(s1[0] - s2[0], s1[1] - s2[1]))

    return CellMotionValidator, CostIntegralObjective


@dataclass(frozen=True, eq=False)
class OmplResult:
    """Outcome of :func:`ompl_solve`.

    Attributes
    ----------
    path : (K, 2) int array
        Grid cells ``(row, col)`` from start to goal.
    cost : float
        Exact 8-connected grid cost along ``path``.
    states : (M, 2) float array
        The continuous solution in cell units ``(x=col, y=row)``.
    continuous_cost : float
        The objective (cost line integral, metres) of ``states``.
    algorithm : str
        OMPL planner used.
    solve_time : float
        Seconds spent in ``solve``.
    """

    path: np.ndarray
    cost: float
    states: np.ndarray
    continuous_cost: float
    algorithm: str
    solve_time: float


def ompl_solve(cost: np.ndarray, start, goal, *, cell_size: float, time_limit: float = 1.0,
               algorithm: str = "InformedRRTstar", seed: int | None = 0) -> OmplResult:
    """Plan from ``start`` to ``goal`` with an OMPL planner minimising the cost line integral.

    Parameters
    ----------
    cost : (rows, cols) array
        Cost per metre; ``inf`` impassable, NaN treated as impassable.
    start, goal : (row, col)
        End cells (the continuous problem goes from cell centre to cell centre).
    cell_size : float
        Cell edge in metres.
    time_limit : float
        Seconds the planner may run (it keeps improving its solution until then).
    algorithm : str
        One of :data:`ALGORITHMS`.
    seed : int or None
        Seed of OMPL's random generator (set once per process, the first time; None leaves it alone).

    Returns
    -------
    OmplResult

    Raises
    ------
    ConfigError
        For an unknown or unsupported algorithm, or a non-positive time limit.
    NoPathFound
        If an end cell is impassable or no exact solution was found within ``time_limit``.
    """
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    if algorithm not in ALGORITHMS:
        why = f" ({UNSUPPORTED[algorithm]})" if algorithm in UNSUPPORTED else ""
        raise ConfigError(f"OMPL planner {algorithm!r} is not supported{why}; choose one of: "
                          f"{', '.join(ALGORITHMS)}")
    if not (isinstance(time_limit, (int, float)) and math.isfinite(time_limit) and time_limit > 0):
        raise ConfigError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
    c = prepare_cost(cost)
    s = check_cell_size(cell_size)
    rows, cols = c.shape
    (sr, sc), (gr, gc) = check_endpoints(c, start, goal)
    finite = c[np.isfinite(c)]
    cmin = float(finite.min())
    ou.setLogLevel(ou.LOG_WARN if log.isEnabledFor(logging.DEBUG) else ou.LOG_NONE)
    if seed is not None and ou.RNG.getSeed() != seed:
        try:
            ou.RNG.setSeed(int(seed))
        except RuntimeError:  # OMPL allows seeding only before its first random generator exists
            log.debug("OMPL random seed already fixed at %d", ou.RNG.getSeed())

    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, 0.0)
    bounds.setHigh(0, float(cols))
    bounds.setLow(1, 0.0)
    bounds.setHigh(1, float(rows))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)

    def valid(state) -> bool:
        x, y = state[0], state[1]
        if not (0.0 <= x < cols and 0.0 <= y < rows):
            return False
        return bool(np.isfinite(c[int(y), int(x)]))

    si.setStateValidityChecker(valid)
    motion_cls, objective_cls = _ompl_classes()
    motion = motion_cls(si, c)
    si.setMotionValidator(motion)
    si.setup()
    st = space.allocState()
    st[0], st[1] = sc + 0.5, sr + 0.5
    gl = space.allocState()
    gl[0], gl[1] = gc + 0.5, gr + 0.5
    pdef = ob.ProblemDefinition(si)
    pdef.setStartAndGoalStates(st, gl, 0.25)
    objective = objective_cls(si, c, s, cmin)
    pdef.setOptimizationObjective(objective)
    planner = getattr(og, algorithm)(si)
    if algorithm in ("FMT", "BFMT"):
        # FMT* draws a fixed sample set up front; narrow gaps need it dense enough: ~1 sample per 8 cells.
        planner.setNumSamples(int(min(max(rows * cols // 8, 1000), _FMT_MAX_SAMPLES)))
    planner.setProblemDefinition(pdef)
    planner.setup()
    t0 = time.perf_counter()
    planner.solve(float(time_limit))
    elapsed = time.perf_counter() - t0
    if not pdef.hasExactSolution():
        raise NoPathFound(f"OMPL {algorithm} found no path from {(sr, sc)} to {(gr, gc)} in {time_limit:g} "
                          "s; the goal may be walled off, or give the planner more time (--time-limit)")
    sol = pdef.getSolutionPath()
    states = np.array([(sol.getState(i)[0], sol.getState(i)[1]) for i in range(sol.getStateCount())])
    cont = float(sol.cost(objective).value())
    cells = _to_cells(c, states, s)
    if len(cells) == 0 or tuple(cells[0]) != (sr, sc) or tuple(cells[-1]) != (gr, gc):
        raise NoPathFound(f"OMPL {algorithm} returned a path that does not join {(sr, sc)} and {(gr, gc)}")
    total = path_cost(c, cells, cell_size=s)
    log.debug("OMPL %s: %d states, continuous cost %.3f, grid cost %.3f, %.2f s", algorithm, len(states),
              cont, total, elapsed)
    return OmplResult(path=cells, cost=total, states=states, continuous_cost=cont, algorithm=algorithm,
                      solve_time=elapsed)


def ompl_plan(cost: np.ndarray, start, goal, *, cell_size: float, time_limit: float = 1.0,
              algorithm: str = "InformedRRTstar", seed: int | None = 0) -> tuple[np.ndarray, float]:
    """The registry's ``ompl`` planner: :func:`ompl_solve` returning ``(path, grid cost)``."""
    r = ompl_solve(cost, start, goal, cell_size=cell_size, time_limit=time_limit, algorithm=algorithm,
                   seed=seed)
    return r.path, r.cost
