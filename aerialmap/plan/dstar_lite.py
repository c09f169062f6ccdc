"""D* Lite (Koenig and Likhachev 2002), incremental replanning on the 8-connected cost grid.

The search runs backwards from the goal, so ``g[s]`` is the cost from ``s`` to the goal and the vehicle can
move (:meth:`DStarLite.move_to`) and see costs change (:meth:`DStarLite.update_cells`) without throwing the
search away: the next :meth:`DStarLite.plan` repairs only the part of the search tree the changes touched.
The inner loops (priority queue with decrease-key, ``ComputeShortestPath``, repairs) are compiled with numba
in :mod:`aerialmap.plan._kernels`.

The heuristic is the octile distance times the smallest finite cell cost times the cell size, a consistent
lower bound of the move costs. If a change lowers the smallest cost, every queued key is recomputed for the
new heuristic (and ``km`` restarts at 0), which keeps the search exact.

Cells of zero cost would make ``g`` flat over a region, and the path extraction (which follows the cheapest
neighbour) could wander in circles there. Inside the search such cells therefore cost a tiny positive amount
(see :func:`_zero_stand_in`), so ties break towards fewer moves; the reported path cost is computed with the
true zero.
"""

from __future__ import annotations

import logging

import numpy as np

from ..errors import InputError, NoPathFound
from . import _kernels
from .graph import check_cell, check_cell_size, prepare_cost

log = logging.getLogger(__name__)

__all__ = ["DStarLite", "dstar_plan"]

# Shrinks the heuristic by a relative 1e-12 so that rounding never makes it overestimate a move.
_H_SLACK = 1.0 - 1e-12


def _zero_stand_in(positive: np.ndarray, extent: int) -> float:
    """Cost used in the search for zero-cost cells.

    Large enough that a move onto it still changes ``g`` in floating point anywhere on the map
    (``g`` is at most about ``max cost x (rows + cols)`` along typical paths, resolved at 2e-16 relative),
    small enough to stay far below every positive cost, so it only breaks ties between zero-cost moves.
    """
    if positive.size == 0:
        return 1e-9
    return float(min(1e-13 * float(positive.max()) * max(extent, 1), 1e-6 * float(positive.min())))


class DStarLite:
    """Incremental shortest paths from a moving start to a fixed goal on an 8-connected cost grid.

    Parameters
    ----------
    cost : (rows, cols) array
        Cost per metre of each cell; ``+inf`` impassable, NaN (no data) is treated as impassable. Copied.
    start, goal : (row, col)
        Cells of the vehicle and of the goal.
    cell_size : float
        Cell edge in metres.

    Notes
    -----
    Memory is 48 bytes per cell (cost, g, rhs, heap keys and cells, heap index): 0.73 GB for 4000 x 4000.

    Examples
    --------
    >>> import numpy as np
    >>> d = DStarLite(np.ones((3, 3)), (0, 0), (2, 2), cell_size=1.0)
    >>> path, c = d.plan()
    >>> path.tolist(), round(c, 6)
    ([[0, 0], [1, 1], [2, 2]], 2.828427)
    """

    def __init__(self, cost: np.ndarray, start, goal, *, cell_size: float) -> None:
        c = prepare_cost(cost)
        self.shape: tuple[int, int] = c.shape
        self.cell_size = check_cell_size(cell_size)
        self._start = check_cell(start, self.shape, "start")
        self.goal: tuple[int, int] = check_cell(goal, self.shape, "goal")
        rows, cols = self.shape
        n = rows * cols
        positive = c[np.isfinite(c) & (c > 0)]
        self._zero = _zero_stand_in(positive, rows + cols)
        zero = c == 0
        self._has_zero = bool(zero.any())
        c[zero] = self._zero
        self._cost = c.ravel()
        self._g = np.full(n, np.inf)
        self._rhs = np.full(n, np.inf)
        self._hk1 = np.empty(n, dtype=np.float64)
        self._hk2 = np.empty(n, dtype=np.float64)
        self._hnode = np.empty(n, dtype=np.int64 if n >= 2**31 else np.int32)
        self._pos = np.full(n, -1, dtype=np.int64 if n >= 2**31 else np.int32)
        self._hsize = np.zeros(1, dtype=np.int64)
        self._km = 0.0
        self._last = self._flat(self._start)
        self._cmin = self._min_cost()
        self._hscale = self._cmin * self.cell_size * _H_SLACK
        self.expanded_total = 0
        self.last_expanded = 0
        g = self._flat(self.goal)
        self._rhs[g] = 0.0
        _kernels.update_vertex(self._g, self._rhs, self._hk1, self._hk2, self._hnode, self._pos, self._hsize,
                               g, self._flat(self._start), cols, self._hscale, self._km)

    # ------------------------------------------------------------------ helpers
    def _flat(self, cell: tuple[int, int]) -> int:
        return cell[0] * self.shape[1] + cell[1]

    def _min_cost(self) -> float:
        finite = self._cost[np.isfinite(self._cost)]
        return float(finite.min()) if finite.size else 0.0

    def _true_cost(self, flat: np.ndarray) -> float:
        """Path cost with the true zero costs (the search uses a tiny positive stand-in)."""
        vals = self._cost[flat]
        vals = np.where(vals == self._zero, 0.0, vals)
        cols = self.shape[1]
        r, c = flat // cols, flat % cols
        diag = (np.diff(r) != 0) & (np.diff(c) != 0)
        step = np.where(diag, _kernels.SQRT2 * self.cell_size, self.cell_size)
        return float(np.cumsum((vals[:-1] + vals[1:]) * 0.5 * step)[-1]) if len(flat) > 1 else 0.0

    @property
    def start(self) -> tuple[int, int]:
        """The vehicle's current cell."""
        return self._start

    @property
    def cost(self) -> np.ndarray:
        """The current cost map (``inf`` where impassable or no data), read-only.

        A view without copying, unless the map has zero-cost cells (then a copy with their true zeros).
        """
        c = self._cost.reshape(self.shape)
        if self._has_zero:
            return np.where(c == self._zero, 0.0, c)
        v = c.view()
        v.flags.writeable = False
        return v

    def cost_to_goal(self, cell) -> float:
        """Current ``g`` value of ``cell``: its cost to the goal if the search settled it, else ``inf``."""
        r, c = check_cell(cell, self.shape, "cell")
        return float(self._g[r * self.shape[1] + c])

    # ------------------------------------------------------------------ the algorithm
    def plan(self) -> tuple[np.ndarray, float]:
        """Compute (or repair) the shortest path from the current start to the goal.

        Returns
        -------
        path : (K, 2) int64 array
            Cells ``(row, col)`` from the start to the goal.
        cost : float
            Total cost of the path (sum of the move costs, in the order start to goal).

        Raises
        ------
        NoPathFound
            If the start or goal cell is impassable, or the goal cannot be reached from the start.
        """
        rows, cols = self.shape
        s = self._flat(self._start)
        g = self._flat(self.goal)
        if not np.isfinite(self._cost[s]):
            raise NoPathFound(f"start cell {self._start} is impassable; start from a passable cell")
        if not np.isfinite(self._cost[g]):
            raise NoPathFound(f"goal cell {self.goal} is impassable; choose a passable goal")
        n = _kernels.compute_shortest_path(self._cost, rows, cols, self.cell_size, self._hscale, self._km,
                                           self._g, self._rhs, self._hk1, self._hk2, self._hnode, self._pos,
                                           self._hsize, s, g)
        self.last_expanded = int(n)
        self.expanded_total += int(n)
        log.debug("D* Lite expanded %d cells (queue %d)", n, int(self._hsize[0]))
        if not np.isfinite(self._rhs[s]):
            raise NoPathFound(f"no path from {self._start} to {self.goal}: the goal is walled off by "
                              "impassable cells; remove obstacles or pick another goal")
        flat = _kernels.descend(self._cost, rows, cols, self.cell_size, self._g, s, g)
        if flat.size == 0:  # pragma: no cover - would mean an inconsistent search
            raise NoPathFound(f"path extraction from {self._start} to {self.goal} failed")
        path = np.stack([flat // cols, flat % cols], axis=1)
        return path, self._true_cost(flat)

    def update_cells(self, rows, cols, new_costs) -> None:
        """Change the cost of some cells; the next :meth:`plan` repairs the search incrementally.

        Parameters
        ----------
        rows, cols : int array-likes
            Cells to change (same length).
        new_costs : float array-like
            New cost per metre of each cell (``inf`` or NaN make it impassable); a scalar applies to all.
        """
        r = np.atleast_1d(np.asarray(rows, dtype=np.int64)).ravel()
        c = np.atleast_1d(np.asarray(cols, dtype=np.int64)).ravel()
        if r.shape != c.shape:
            raise InputError(f"rows and cols must have the same length, got {r.size} and {c.size}")
        v = np.asarray(new_costs, dtype=np.float64)
        v = np.full(r.shape, float(v)) if v.ndim == 0 else v.ravel().copy()
        if v.shape != r.shape:
            raise InputError(f"new_costs must be a scalar or one value per cell ({r.size}), got {v.size}")
        v[np.isnan(v)] = np.inf
        if np.any(v == 0):
            v[v == 0] = self._zero
            self._has_zero = True
        if np.any(v < 0):
            raise InputError("new costs must be >= 0, +inf (impassable) or NaN (no data)")
        if r.size == 0:
            return
        if r.min() < 0 or c.min() < 0 or r.max() >= self.shape[0] or c.max() >= self.shape[1]:
            raise InputError(f"cells to update must lie inside the {self.shape[0]}x{self.shape[1]} cost map")
        flat = r * self.shape[1] + c
        s = self._flat(self._start)
        fin = v[np.isfinite(v)]
        if fin.size and fin.min() < self._cmin:
            self._cmin = float(fin.min())
            self._hscale = self._cmin * self.cell_size * _H_SLACK
            self._km = 0.0
            self._last = s
            _kernels.rekey_all(self._g, self._rhs, self._hk1, self._hk2, self._hnode, self._pos, self._hsize,
                               s, self.shape[1], self._hscale)
        _kernels.apply_cell_changes(self._cost, self.shape[0], self.shape[1], self.cell_size, self._hscale,
                                    self._km, self._g, self._rhs, self._hk1, self._hk2, self._hnode,
                                    self._pos, self._hsize, s, self._flat(self.goal), flat, v)

    def move_to(self, cell) -> None:
        """The vehicle moved to ``cell``: the start changes and ``km`` grows by ``h(last, cell)``.

        Any cell may be given (not only a neighbour); the next :meth:`plan` plans from it.
        """
        new = check_cell(cell, self.shape, "cell")
        nf = self._flat(new)
        self._km += self._hscale * _kernels.octile(self._last, nf, self.shape[1])
        self._last = nf
        self._start = new


def dstar_plan(cost: np.ndarray, start, goal, *, cell_size: float) -> tuple[np.ndarray, float]:
    """One-shot D* Lite plan (the registry's ``dstar`` planner).

    Parameters
    ----------
    cost : (rows, cols) array
        Cost per metre; ``inf`` impassable, NaN treated as impassable.
    start, goal : (row, col)
        End cells.
    cell_size : float
        Cell edge in metres.

    Returns
    -------
    path : (K, 2) int64 array
        Cells from ``start`` to ``goal``.
    cost : float
        Total path cost under the contract's 8-connected move cost.
    """
    return DStarLite(cost, start, goal, cell_size=cell_size).plan()
