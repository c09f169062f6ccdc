"""Route planning over cost maps: D* Lite (incremental), the rover wavefront, OMPL, multi-waypoint routes.

See :mod:`aerialmap.plan.graph` for the grid graph all planners share and :mod:`aerialmap.plan.registry` for
choosing a planner by name.
"""

from .graph import path_cost, path_length
from .registry import get_planner, planner_names

__all__ = ["get_planner", "planner_names", "path_cost", "path_length"]
