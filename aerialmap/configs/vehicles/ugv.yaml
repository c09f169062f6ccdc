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
expected_cost: false
radius_m: 0.0
max_slope_deg: null
