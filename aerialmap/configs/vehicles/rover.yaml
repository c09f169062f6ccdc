# A small planetary rover (cost per metre travelled). Class names cover every rover label set shipped:
# ai4mars (soil/bedrock/sand/big_rock), marsdata (ground/rock), the embedded texture scene and the multi-sensor
# scene (rock/sand/mixed), and the two-class navigability target; and the aerial class lists (default: road,
# grass, tree, building; asprs: ground, low_vegetation, tree, building, water), so 'aerialmap costmap --vehicle
# rover' also prices an aerial class raster. Known by name as 'rover'.
name: rover
description: planetary rover on camera-classified terrain (loose sand is slow and risky, big rocks impassable)
classes:
  soil: 1
  bedrock: 1.5
  sand: 4
  big_rock: impassable
  ground: 1
  rock: impassable
  regolith: 1
  gravel: 2
  brick: impassable
  grass: 1.5
  mixed: 2
  navigable: 1
  not_navigable: impassable
  road: 1
  tree: impassable
  building: impassable
  low_vegetation: 2
  water: impassable
unknown: 3
expected_cost: false
radius_m: 0.0
