"""The jobs floor: one function per job, built on the in-memory stages, that every edge (CLI, batch,
service) calls; the only callers of :mod:`aerialmap.io` for products (docs/architecture.md).

Moving in: :mod:`aerialmap.jobs.costmap` is here; train and classify (:mod:`aerialmap.pipeline`), the
evaluations (:mod:`aerialmap.evaluate`), the demo (:mod:`aerialmap.demo`) and the rover jobs
(:mod:`aerialmap.rover.evaluate`, :mod:`aerialmap.rover.demo`) are jobs that still live beside it.
"""
