"""Imported once by the planner workers' fork server: loads the planners and compiles their kernels there,
so every worker forked from it (at start and after a time-limit restart) is ready at once."""

from __future__ import annotations

import numpy as np

from ..grid import Grid
from ..io import raster  # noqa: F401 - imported for the workers
from ..plan.dstar_lite import DStarLite
from ..plan.route import plan_route


def warm_up() -> None:
    """Run every compiled planner path once on a tiny map."""
    grid = Grid(0, 7, 8, 8, 1.0)
    cost = np.ones(grid.shape)
    for planner in ("dstar", "wavefront"):
        plan_route(cost, grid, [(0.5, 0.5), (7.5, 7.5)], planner=planner)
    d = DStarLite(cost, (0, 0), (7, 7), cell_size=1.0)
    d.plan()
    d.update_cells([3, 4], [3, 4], [np.inf, 2.0])
    d.move_to((1, 1))
    d.plan()


try:
    warm_up()
except Exception:  # noqa: BLE001 - a broken planner is reported by the workers on their first request
    import logging

    logging.getLogger(__name__).exception("planner warm-up in the fork server failed")
