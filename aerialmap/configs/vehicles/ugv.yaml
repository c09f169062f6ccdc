# Default wheeled ground vehicle: the aerial paper's costs (road 40, grass 100, tree 180, building impassable).
# Costs are per metre travelled; names cover both class lists shipped (configs/classes/default and asprs).
name: ugv
description: wheeled UGV (the costs of the aerial-lidar paper)
classes:
  road: 40
  ground: 40
  grass: 100
  low_vegetation: 100
  tree: 180
  building: impassable
  water: impassable
# Unclassified cells (too few lidar returns): priced cautiously, above grass, so routes prefer known ground
# but are not cut by isolated gaps. Use "nodata" to leave them unknown (planners then avoid them).
unknown: 150
# Cells are priced by their expected cost wherever class probabilities exist (probabilities.tif beside the
# class raster); set expected_cost: false to price the most probable class only.
# A cell is impassable when its classes that are (buildings, water) have a probability of 0.3 or more: a
# 30 % chance of a wall is a wall. Chosen under leave one LiDAR HD tile out (docs/safety.md): at 0.5, 11 of
# 575 routes ran into a real building (roof edges under trees predicted as tree at P(building) 0.3-0.5).
impassable_probability: 0.3
# Body: a Clearpath Husky A200-class UGV (0.99 x 0.67 x 0.39 m, 0.13 m ground clearance) carrying a sensor
# mast to 1.0 m. radius_m is half its width (inflation keeps the body off walls); 0.13 m clearance is
# answered at the geometry layer's nearest height edge (0.1 m); its 0.33 m wheels climb steps up to 0.15 m
# (a 0.4 m kerb is impassable), slopes up to 25 degrees.
radius_m: 0.35
clearance_m: 0.13
height_m: 1.0
max_step_m: 0.15
max_slope_deg: 25
# Returns below 0.5 m with ground seen beside them are grass, driven through; 3 returns in a 3 x 3 window
# make an obstacle (a single noise return never does).
grass_height_m: 0.5
obstacle_min_points: 3
# No-return areas (water, glass roofs, shadows) wider than 1 m are impassable; narrower gaps cost 'unknown'.
unknown_max_gap_m: 1.0
