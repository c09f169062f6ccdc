"""Batch processing of survey tiles: tile index, halo reads, local or Dask execution, mosaics, reports.

Entry points: :func:`aerialmap.batch.runner.run_job` (``aerialmap run CONFIG.yaml``) and
:func:`aerialmap.batch.runner.classify_tiles_tool` (``aerialmap classify TILES... --model M --out DIR``).
"""
