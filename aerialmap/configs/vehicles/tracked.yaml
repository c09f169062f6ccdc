# Tracked vehicle: grass and low vegetation cost little more than roads, it can force its way between
# trees at a price, climbs steep ground, and needs a wide berth (1 m radius) from buildings and water.
name: tracked
description: tracked vehicle, 1 m radius, high mobility off-road
classes:
  road: 40
  ground: 45
  grass: 55
  low_vegetation: 55
  tree: 150
  building: impassable
  water: impassable
unknown: 80
expected_cost: true
impassable_probability: 0.5
radius_m: 1.0
max_slope_deg: 35
# body: 0.4 m clearance, 2.5 m tall; climbs 0.5 m steps; no-return gaps up to 2 m
clearance_m: 0.4
height_m: 2.5
max_step_m: 0.5
unknown_max_gap_m: 2.0
