# A batch job for `aerialmap run example.yaml` (every key: docs/batch.md).
# Relative paths are relative to this file's folder.

# The tiles: a folder (its *.las / *.laz), a glob, or a list of files and globs.
tiles: tiles/*.laz
# crs: EPSG:2154            # set when the headers have no (or a wrong) CRS; overrides every header

# Classes, features and network, as for `aerialmap train --config` (or a path to such a YAML file).
pipeline:
  classes: asprs
  features:
    cell_size: 0.3
  model:
    preset: default
    context_iterations: 2

# Where the model comes from: trained once on the tiles' own ASPRS classes (here two of them), or
# `labels: labels.geojson` (polygons with a `class` property), or `model: model.pt` (already trained).
train:
  truth: asprs
  tiles: ["*_627755_*"]

# Vehicle profile for the cost rasters: a name from configs/vehicles or a YAML file.
vehicle: ugv

output:
  dir: out                  # tiles/<tile>/{classes,cost}.tif, classes.{vrt,tif}, cost.{vrt,tif}, report.json
  probabilities: false      # per-tile class probability rasters (and their mosaic)
  dtm: false                # per-tile ground elevation rasters (and their mosaic)
  write_las: false          # las/<tile>.laz with every point's classification from its cell (--write-las)
  las_keep_codes: [7, 18]   # noise codes left as they are
  unknown_code: 1           # code of points in unclassified cells

# Routes over the cost mosaic, through waypoints in the map CRS.
routes:
  - name: north_south
    waypoints: [[770520.0, 6277590.0], [770630.0, 6277510.0]]
    planner: dstar
    margin_m: 50

tiling:
  footprint: auto           # auto | header | lattice: the cells each tile owns in the mosaic
  fingerprint: stat         # stat (size + mtime) | content (SHA-256): how unchanged inputs are recognised

run:
  scheduler: auto           # auto (sync on 2 cores or fewer, else local) | local (a Dask cluster on all cores) | sync (this process) | tcp://host:8786
  # workers: 4
  # memory_limit: 4GB
