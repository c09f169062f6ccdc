"""aerialmap: a-priori cost maps for ground vehicles from aerial lidar, and route planning over them."""

__version__ = "0.1.0"
