# Small wheeled robot (about 0.5 m wide): keeps to paved or bare ground, cannot push through trees, cannot
# climb much, and keeps its body clear of walls (inflation by its radius).
name: small_robot
description: small wheeled robot, 0.25 m radius, low clearance
classes:
  road: 20
  ground: 30
  grass: 120
  low_vegetation: 120
  tree: impassable
  building: impassable
  water: impassable
unknown: impassable
expected_cost: true
impassable_probability: 0.3
radius_m: 0.25
max_slope_deg: 15
# body: 0.05 m clearance, 0.5 m tall; climbs 0.05 m steps; no-return gaps up to 0.6 m
clearance_m: 0.05
height_m: 0.5
max_step_m: 0.05
unknown_max_gap_m: 0.6
