"""The one writer of the class products of a classification: ``classes.tif``, ``dtm.tif``,
``probabilities.tif`` and ``geometry.tif`` (docs/formats.md), used by ``aerialmap classify``
(:func:`aerialmap.jobs.classify.classify_tool`) and by every batch tile
(:mod:`aerialmap.batch.tilework`), so their files, descriptions and tags cannot drift apart.

Every product of one call carries the same tags, :func:`class_product_tags`: the source file, the model
(or the class list of the points' own codes) and, for a batch tile, the tile's name. The sparse rasters of
a file classified by work units (:func:`aerialmap.io.raster.open_sparse_raster`) take the same tags.
"""

from __future__ import annotations

from concurrent.futures import Executor, Future
from pathlib import Path

import numpy as np

from ..grid import Grid

#: the file of each class product in an output folder
PRODUCT_FILES = {"classes": "classes.tif", "dtm": "dtm.tif", "probabilities": "probabilities.tif",
                 "geometry": "geometry.tif"}
#: the band description of the DTM product (dense and sparse)
DTM_DESCRIPTION = "ground elevation"


def class_product_tags(source, *, model=None, classes_from: str | None = None, tile: str | None = None) -> dict:
    """The tags of every class product of one classification: ``tile`` (a batch tile's name; absent for
    ``aerialmap classify`` of a file), ``source`` (the point file), then ``model`` (the model file) or
    ``classes_from`` (the points' own ASPRS codes through the class list ``classes_from``)."""
    t = {} if tile is None else {"tile": str(tile)}
    t["source"] = str(source)
    if model is not None:
        t["model"] = str(model)
    if classes_from is not None:
        t["classes_from"] = f"file (ASPRS codes, class list '{classes_from}')"
    return t


def _done(fn, *args, **kw) -> Future:
    f: Future = Future()
    f.set_result(fn(*args, **kw))
    return f


def write_class_products(out_dir, grid: Grid, *, classes: np.ndarray | None = None, names=(), colors=None,
                         dtm: np.ndarray | None = None, probabilities: np.ndarray | None = None,
                         geometry=None, tags: dict | None = None, crop: Grid | None = None,
                         pool: Executor | None = None) -> dict[str, Future]:
    """Write the class products given (None: not written) into ``out_dir``.

    Parameters
    ----------
    out_dir : path-like
        The output folder (created); the files are :data:`PRODUCT_FILES`, each written under a temporary
        name and renamed (:func:`aerialmap.io.raster.write_raster`).
    grid : Grid
        The grid of ``classes``, ``dtm`` and ``probabilities``.
    classes : (rows, cols) int array, optional
        Class indices into ``names`` (-1 unknown); ``classes.tif`` with ``names`` and ``colors``.
    dtm : (rows, cols) array, optional
        Ground elevation; ``dtm.tif`` (float32, averaged overviews).
    probabilities : (rows, cols, K) array, optional
        Class probabilities, one band per class of ``names``; ``probabilities.tif``.
    geometry : TerrainLayer, optional
        The geometry layer (on its own grid); ``geometry.tif``.
    tags : dict, optional
        The tags of every product (:func:`class_product_tags`), beside each product's own.
    crop : Grid, optional
        Write only this part of ``grid`` (and of the geometry layer's grid), e.g. a batch tile of the
        grid it was computed on.
    pool : Executor, optional
        Write in its threads (GDAL compresses without the GIL); None: here, one after another.

    Returns
    -------
    dict
        Product name -> :class:`~concurrent.futures.Future` of its path; wait on them before using the
        files.
    """
    from ..io.raster import write_class_raster, write_geometry_raster, write_probability_raster, write_raster

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    g = grid if crop is None else crop
    if crop is None:
        def cut(a):
            return a
    else:
        rs, cs = crop.window_in(grid)

        def cut(a):
            return a[rs, cs]
    # the longest first (a pool of two threads then ends with the short ones side by side): the
    # probabilities (K float32 bands that hardly compress), the geometry layer, the DTM, the classes
    writes = []
    if probabilities is not None:
        writes.append(("probabilities", write_probability_raster,
                       (out / PRODUCT_FILES["probabilities"], cut(probabilities), g, list(names)), {"tags": tags}))
    if geometry is not None:
        layer = geometry if crop is None else geometry.crop(crop)
        writes.append(("geometry", write_geometry_raster, (out / PRODUCT_FILES["geometry"], layer),
                       {"tags": tags}))
    if dtm is not None:
        writes.append(("dtm", write_raster, (out / PRODUCT_FILES["dtm"], cut(dtm).astype(np.float32), g),
                       {"nodata": None, "resampling": "average", "description": DTM_DESCRIPTION, "tags": tags}))
    if classes is not None:
        writes.append(("classes", write_class_raster, (out / PRODUCT_FILES["classes"], cut(classes), g,
                                                       list(names), colors), {"tags": tags}))
    submit = _done if pool is None else pool.submit
    return {name: submit(fn, *args, **kw) for name, fn, args, kw in writes}
