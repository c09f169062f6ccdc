"""Route-level scores of a predicted cost map against the cost map of the true classes.

What a vehicle pays for a wrong map: ``pairs`` seeded random start/goal pairs are drawn on truly passable
cells at least ``min_distance_m`` apart and connected on the true map; a route is planned on the predicted
cost map with a planner of the registry (``dstar`` by default) and priced on the true cost map (the
8-connected move cost of the planning contract, :func:`aerialmap.plan.graph.path_cost`). The best price
comes from :class:`skimage.graph.MCP_Geometric` on the true cost (the same graph as our planners, see
``docs/architecture.md``, "Planning contract"), one search from each start.

* **regret** = price on the true map / best price on the true map - 1, over the routes the predicted map
  connects and whose true price is finite (a route that enters a cell the true map makes impassable, a
  truly impassable class or, with a vehicle radius, the band around it, costs ``+inf``; it is counted in
  ``infinite_price``, and as an intrusion if it runs 1 m or more through truly impassable classes);
* **intrusion** = a route running ``intrusion_m`` (1 m) or more through cells that are truly impassable
  (``true_impassable``); a path step's length is shared half and half between the two cells it joins;
* **unreachable** = pairs the predicted map cannot connect (start or goal predicted impassable, or no path);
  they are neither regrets nor intrusions, and the percentages of intrusions are of the routes planned.

:func:`route_scores` is a pure stage: arrays in, a :class:`RouteScores` out (with the routes kept, for a
picture).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ..errors import InputError, NoPathFound
from .graph import check_cell_size, path_cost, prepare_cost
from .registry import get_planner

__all__ = ["RoutePairsError", "ScoredRoute", "RouteScores", "draw_pairs", "intrusion_length", "route_scores"]


class RoutePairsError(InputError):
    """No start/goal pair can be drawn on a map (no passable cells, or none far enough apart)."""


@dataclass(frozen=True, eq=False)
class ScoredRoute:
    """One start/goal pair and what happened to it.

    Attributes
    ----------
    start, goal : tuple of int
        Cells ``(row, col)``.
    path_rc : (K, 2) int array or None
        The route planned on the predicted map (None when the predicted map cannot connect the pair).
    best_rc : (K, 2) int array
        The best route on the true map.
    price : float
        Cost of ``path_rc`` on the true map (``inf`` if it touches a truly impassable cell, NaN if
        unreachable).
    best_price : float
        Cost of the best route on the true map.
    intrusion_m : float
        Length of ``path_rc`` inside truly impassable cells (NaN if unreachable).
    """

    start: tuple[int, int]
    goal: tuple[int, int]
    path_rc: np.ndarray | None
    best_rc: np.ndarray
    price: float
    best_price: float
    intrusion_m: float

    @property
    def reachable(self) -> bool:
        return self.path_rc is not None

    @property
    def regret(self) -> float:
        """``price / best_price - 1`` (``inf`` through an impassable cell, NaN if unreachable)."""
        if not self.reachable:
            return math.nan
        return self.price / self.best_price - 1.0 if self.best_price > 0 else 0.0


@dataclass(frozen=True, eq=False)
class RouteScores:
    """Scores of a predicted cost map over seeded random routes (see the module docstring).

    Attributes
    ----------
    pairs : int
        Pairs drawn.
    routes : list of ScoredRoute
        Every pair, in the order drawn.
    intrusion_m : float
        The intrusion threshold in metres.
    planner : str
        Planner used on the predicted map.
    min_distance_m : float
        Minimum straight-line distance between a start and its goal.
    """

    pairs: int
    routes: list[ScoredRoute] = field(default_factory=list)
    intrusion_m: float = 1.0
    planner: str = "dstar"
    min_distance_m: float = 20.0

    @property
    def planned(self) -> list[ScoredRoute]:
        return [r for r in self.routes if r.reachable]

    @property
    def unreachable(self) -> int:
        return self.pairs - len(self.planned)

    @property
    def intrusions(self) -> int:
        return sum(1 for r in self.planned if r.intrusion_m >= self.intrusion_m - 1e-9)

    def regrets(self) -> np.ndarray:
        """Regret of every planned route with a finite price on the true map."""
        v = np.array([r.regret for r in self.planned], dtype=np.float64)
        return v[np.isfinite(v)]

    def to_dict(self) -> dict:
        """The ``routes`` block of ``metrics.json`` (percentages; None where nothing was planned or priced)."""
        planned = self.planned
        reg = self.regrets()
        n_plan = len(planned)
        n_inf = sum(1 for r in planned if not math.isfinite(r.price))
        pct = lambda a, b: round(100.0 * a / b, 3) if b else None  # noqa: E731
        return {
            "pairs": self.pairs,
            "planner": self.planner,
            "min_distance_m": self.min_distance_m,
            "planned": n_plan,
            "unreachable": self.unreachable,
            "unreachable_percent": pct(self.unreachable, self.pairs),
            "median_regret_percent": round(100.0 * float(np.median(reg)), 3) if reg.size else None,
            "mean_regret_percent": round(100.0 * float(np.mean(reg)), 3) if reg.size else None,
            "regret_routes": int(reg.size),
            "infinite_price": n_inf,
            "infinite_price_percent": pct(n_inf, n_plan),
            "obstacle_intrusions": self.intrusions,
            "obstacle_intrusion_percent": pct(self.intrusions, n_plan),
            "intrusion_threshold_m": self.intrusion_m,
            "mean_intrusion_m": round(float(np.mean([r.intrusion_m for r in planned])), 3) if n_plan else None,
        }


def intrusion_length(path_rc: np.ndarray, impassable: np.ndarray, *, cell_size: float) -> float:
    """Length (metres) of a path inside ``impassable`` cells.

    Every step between two neighbouring cells (``cell_size`` straight, ``sqrt(2) * cell_size`` diagonal) is
    shared half and half between the two cells it joins, as in the move cost of the planning contract.
    """
    s = check_cell_size(cell_size)
    p = np.asarray(path_rc, dtype=np.int64).reshape(-1, 2)
    if len(p) < 2:
        return 0.0
    step = np.hypot(*np.diff(p, axis=0).T) * s
    inside = np.asarray(impassable, dtype=bool)[p[:, 0], p[:, 1]].astype(np.float64)
    return float((step * (inside[:-1] + inside[1:]) / 2.0).sum())


def draw_pairs(true_cost: np.ndarray, passable: np.ndarray, *, cell_size: float, pairs: int, seed: int,
               min_distance_m: float = 20.0) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Seeded random ``(start, goal)`` cells on ``passable`` cells, ``min_distance_m`` apart, connected.

    Connected means joined by a path of finite ``true_cost`` cells (8-connected). A start is drawn
    uniformly among passable cells whose component reaches ``min_distance_m`` away; its goal uniformly among
    the passable cells of the same component at least that far.

    Raises
    ------
    RoutePairsError
        When no pair can be drawn (no passable cell, or no two connected ones far enough apart).
    """
    s = check_cell_size(cell_size)
    finite = np.isfinite(prepare_cost(true_cost))
    ok = np.asarray(passable, dtype=bool) & finite
    rows, cols = ok.shape
    extent = f"{rows * s:.0f} m x {cols * s:.0f} m"
    if not ok.any():
        raise RoutePairsError(f"no truly passable cell on the {extent} map to draw route pairs on; evaluate a "
                              f"map with passable ground, or pass --route-pairs 0 to skip the route scores")
    comp, _ = ndimage.label(finite, structure=np.ones((3, 3), dtype=bool))
    comp = np.where(ok, comp, 0)
    idx = np.flatnonzero(ok)
    r_all, c_all, k_all = idx // cols, idx % cols, comp.ravel()[idx]
    # components whose bounding box is shorter than the distance cannot hold a pair: skip their cells
    labels = np.unique(k_all)
    lo_r = ndimage.minimum(r_all, k_all, labels)
    hi_r = ndimage.maximum(r_all, k_all, labels)
    lo_c = ndimage.minimum(c_all, k_all, labels)
    hi_c = ndimage.maximum(c_all, k_all, labels)
    diag = np.hypot(np.asarray(hi_r) - lo_r, np.asarray(hi_c) - lo_c) * s
    big = np.isin(k_all, labels[diag >= min_distance_m - 1e-9])
    r_all, c_all, k_all = r_all[big], c_all[big], k_all[big]
    rng = np.random.default_rng(seed)
    out: list[tuple[tuple[int, int], tuple[int, int]]] = []
    d2 = (min_distance_m / s) ** 2
    misses = 0
    while len(out) < pairs and r_all.size and misses < 50 * max(pairs, 20):
        i = int(rng.integers(r_all.size))
        far = (k_all == k_all[i]) & ((r_all - r_all[i]) ** 2 + (c_all - c_all[i]) ** 2 >= d2 - 1e-9)
        cand = np.flatnonzero(far)
        if not cand.size:
            misses += 1
            continue
        j = int(cand[rng.integers(cand.size)])
        out.append(((int(r_all[i]), int(c_all[i])), (int(r_all[j]), int(c_all[j]))))
    if pairs > 0 and not out:
        raise RoutePairsError(f"no two connected passable cells lie {min_distance_m:g} m apart on the {extent} "
                              f"map, so no route pair can be drawn; evaluate a larger map, or pass "
                              f"--route-pairs 0 to skip the route scores")
    return out


def route_scores(pred_cost: np.ndarray, true_cost: np.ndarray, true_impassable: np.ndarray, *,
                 cell_size: float, pairs: int, seed: int, min_distance_m: float = 20.0, planner: str = "dstar",
                 intrusion_m: float = 1.0) -> RouteScores:
    """Plan seeded random routes on the predicted cost map and price them on the true one.

    Parameters
    ----------
    pred_cost : (rows, cols) array
        Predicted cost per metre (``+inf`` impassable, NaN no data, treated as impassable).
    true_cost : (rows, cols) array
        Cost per metre of the true classes, same profile.
    true_impassable : (rows, cols) bool array
        Cells whose true class is impassable for the profile (the intrusion test; start and goal cells are
        drawn outside them and on finite ``true_cost``).
    cell_size : float
        Cell edge in metres.
    pairs : int
        Number of start/goal pairs (0 gives an empty score).
    seed : int
        Seed of the draw.
    min_distance_m : float
        Minimum straight-line distance between start and goal.
    planner : str
        Planner of :mod:`aerialmap.plan.registry` used on the predicted map.
    intrusion_m : float
        A route with at least this length inside truly impassable cells is an intrusion.

    Returns
    -------
    RouteScores

    Raises
    ------
    InputError
        Maps of different shapes. :class:`RoutePairsError` when no pair can be drawn.
    """
    from skimage.graph import MCP_Geometric

    s = check_cell_size(cell_size)
    pred = prepare_cost(pred_cost)
    true = prepare_cost(true_cost)
    imp = np.asarray(true_impassable, dtype=bool)
    if pred.shape != true.shape or imp.shape != true.shape:
        raise InputError(f"predicted cost {pred.shape}, true cost {true.shape} and impassable mask {imp.shape} "
                         f"must have the same shape")
    if pairs < 0:
        raise InputError(f"route pairs must be 0 or more, got {pairs}")
    plan = get_planner(planner)
    if pairs == 0:
        return RouteScores(0, [], intrusion_m, planner, min_distance_m)
    drawn = draw_pairs(true, ~imp, cell_size=s, pairs=pairs, seed=seed, min_distance_m=min_distance_m)
    routes: list[ScoredRoute] = []
    for start, goal in drawn:
        mcp = MCP_Geometric(true, sampling=(s, s))
        acc, _ = mcp.find_costs([start], [goal])
        best = float(acc[goal])
        best_rc = np.asarray(mcp.traceback(goal), dtype=np.int64)
        try:
            path, _ = plan(pred, start, goal, cell_size=s)
        except NoPathFound:
            routes.append(ScoredRoute(start, goal, None, best_rc, math.nan, best, math.nan))
            continue
        path = np.asarray(path, dtype=np.int64)
        routes.append(ScoredRoute(start, goal, path, best_rc, path_cost(true, path, cell_size=s), best,
                                  intrusion_length(path, imp, cell_size=s)))
    return RouteScores(len(drawn), routes, intrusion_m, planner, min_distance_m)
