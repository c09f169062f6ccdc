"""GeoTIFF output and input through rasterio: cloud-optimised, atomic, georeferenced and styled.

On-disk conventions (documented in docs/formats.md):

* class rasters: uint8, one band, ``CLASS_NODATA`` (255) for unknown cells, a colour table, the class names
  in the dataset tags (``classes`` = comma-separated names in code order, and ``class_<code>`` = name);
* geometry rasters: float32, one band per geometry band (named), NaN nodata, tags ``layer``, ``bands``,
  ``edges_m``; tiled, no overviews (:func:`write_geometry_raster`);
* cost rasters: float32, one band, ``COST_NODATA`` (-9999) for cells with no data, ``COST_IMPASSABLE_ON_DISK``
  (-1) for impassable cells (``+inf`` in memory); tags ``impassable_value`` and ``vehicle``.
"""

from __future__ import annotations

import contextlib
import json
import re
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
import rasterio
from rasterio.errors import RasterioIOError

from ..errors import InputError, MissingPathError
from ..grid import Grid
from ..util import atomic_path

CLASS_NODATA = 255
COST_NODATA = -9999.0
COST_IMPASSABLE_ON_DISK = -1.0


def _describe(dst, colormap, tags, descriptions) -> None:
    """A raster's colour table, tags (non-strings as JSON) and band descriptions, the same for every writer."""
    if colormap:
        dst.write_colormap(1, {int(k): _rgba(v) for k, v in colormap.items()})
    if tags:
        dst.update_tags(**{str(k): (v if isinstance(v, str) else json.dumps(v)) for k, v in tags.items()})
    for i, d in enumerate(descriptions):
        dst.set_band_description(i + 1, d)


def _rgba(color) -> tuple[int, int, int, int]:
    if isinstance(color, str):
        h = color.lstrip("#")
        if len(h) not in (6, 8):
            raise InputError(f"colour {color!r} is not #RRGGBB or #RRGGBBAA")
        vals = [int(h[i:i + 2], 16) for i in range(0, len(h), 2)]
        return (vals[0], vals[1], vals[2], vals[3] if len(vals) == 4 else 255)
    c = tuple(int(v) for v in color)
    return (c[0], c[1], c[2], c[3] if len(c) == 4 else 255)


_STAGED_MAX_BYTES = 1 << 30  # rasters up to this size are staged in memory (see write_raster)


def overview_factors(shape: tuple[int, int], block: int = 256) -> list[int]:
    """Overview levels as GDAL's COG driver makes them: halve until the largest side fits one block."""
    out, side = [], max(shape)
    while side > block:
        out.append(2 ** (len(out) + 1))
        side = -(-side // 2)
    return out


def cog_options(dtype) -> dict[str, str]:
    """GDAL creation options of every cloud-optimised GeoTIFF aerialmap writes (tiles and mosaics).

    DEFLATE at zlib's fastest level (about half the time of its default for some 30 % more bytes, measured
    on class and elevation rasters; DEFLATE opens in every GDAL and QGIS), 256-pixel blocks compressed on
    every core, BigTIFF when needed and, for float rasters, the floating-point predictor (elevation rasters
    shrink by a third).
    """
    opts = {"COMPRESS": "DEFLATE", "LEVEL": "1", "BLOCKSIZE": "256", "BIGTIFF": "IF_SAFER",
            "NUM_THREADS": "ALL_CPUS"}
    if np.dtype(dtype).kind == "f":
        opts["PREDICTOR"] = "3"
    return opts


def tiff_options(dtype, *, predictor: bool = False) -> dict[str, str]:
    """GDAL GTiff creation options of the tiled GeoTIFFs that are not cloud-optimised (the geometry layer
    and its mosaic; the sparse rasters): :func:`cog_options`' compression under the GTiff driver's names;
    blocks are the caller's. ``predictor=False`` drops the floating-point predictor (it costs time and
    bytes on counts, measured on geometry layers)."""
    cog_opts = cog_options(dtype)
    drop = ("BLOCKSIZE", "LEVEL") if predictor else ("BLOCKSIZE", "PREDICTOR", "LEVEL")
    opts = {k: v for k, v in cog_opts.items() if k not in drop}
    opts["ZLEVEL"] = cog_opts["LEVEL"]  # the GTiff driver's name of the DEFLATE level
    return opts


def write_raster(path, data: np.ndarray, grid: Grid, *, nodata=None, colormap: dict | None = None,
                 tags: dict | None = None, resampling: str = "nearest",
                 description: str | list[str] | None = None, cog: bool = True, bands_last: bool = False) -> Path:
    """Write a single-band array as a cloud-optimised GeoTIFF, atomically.

    Parameters
    ----------
    path : path-like
        Output file; written under a temporary name and renamed when complete.
    data : (rows, cols) or (bands, rows, cols) array
        Values; dtype is kept.
    grid : Grid
        Georeferencing (CRS and transform) of ``data``.
    nodata : number, optional
        The nodata value stored in the file.
    colormap : dict, optional
        ``{value: "#RRGGBB" or (r, g, b[, a])}``, written as the band's colour table (uint8 only).
    tags : dict, optional
        Dataset metadata.
    resampling : str
        Overview resampling ("nearest" for classes, "average" for continuous values).
    description : str or list of str, optional
        Band description(s), one per band.
    cog : bool
        False: a tiled, compressed GeoTIFF without overviews written block by block straight from ``data``
        (no copy of the raster in memory; for large analysis layers such as the geometry raster).
    bands_last : bool
        ``data`` is (rows, cols, bands), the bands of a cell side by side (class probabilities as the chain
        computes them): written in strips of rows, without a band-major copy of the whole raster (the
        cloud-optimised file stores the bands of a cell side by side anyway: the file is the same).

    Large rasters are best written inside :func:`windowed_io` (a small GDAL block cache): GDAL's default
    cache (5 % of the machine's memory) keeps a copy of the blocks written, staged and read back.
    """
    shape = data.shape[:2] if bands_last else data.shape[-2:]
    if shape != grid.shape or data.ndim not in ((3,) if bands_last else (2, 3)):
        raise InputError(f"array shape {data.shape} does not match grid shape {grid.shape}")
    bands = data[np.newaxis] if data.ndim == 2 else data
    count = data.shape[2] if bands_last else bands.shape[0]
    p = Path(path)
    cog_opts = cog_options(data.dtype)
    descriptions = [description] if isinstance(description, str) else (description or [])
    base = dict(height=grid.rows, width=grid.cols, count=count, dtype=data.dtype.name, crs=grid.crs,
                transform=grid.transform, nodata=nodata)

    def fill(dst) -> None:
        if bands_last:
            from rasterio.windows import Window

            # strips of one block row: a (bands, 256, cols) copy at a time instead of the whole raster's
            for r0 in range(0, grid.rows, 256):
                r1 = min(grid.rows, r0 + 256)
                dst.write(np.moveaxis(data[r0:r1], -1, 0), window=Window(0, r0, grid.cols, r1 - r0))
        else:
            dst.write(bands)
        _describe(dst, colormap, tags, descriptions)

    with atomic_path(p) as tmp:
        if not cog:
            opts = tiff_options(data.dtype)
            # blocks of 256, or of the raster's side rounded up to 16 (the format's unit) when it is smaller:
            # a 168 x 168 tile is then one 176 x 176 block per band, not a padded 256 x 256 one (2.3x the
            # cells compressed, and decompressed again by every batch mosaic)
            bx, by = (min(256, -(-n // 16) * 16) for n in (grid.cols, grid.rows))
            with rasterio.open(tmp, "w", driver="GTiff", tiled=True, blockxsize=bx, blockysize=by,
                               interleave="band", **base, **opts) as dst:
                fill(dst)
        elif data.nbytes <= _STAGED_MAX_BYTES:
            # staged: an uncompressed tiled GeoTIFF in memory gets its overviews, then one copy compresses
            # it into the cloud-optimised layout. The COG driver alone compresses its overviews into a
            # temporary file and decompresses them again: 1.7x (elevation) to 3.5x (classes) the time.
            from rasterio.enums import Resampling
            from rasterio.io import MemoryFile
            from rasterio.shutil import copy

            with MemoryFile() as mem:
                with mem.open(driver="GTiff", tiled=True, blockxsize=256, blockysize=256, **base) as dst:
                    fill(dst)
                    factors = overview_factors(grid.shape, 256)
                    if factors:
                        dst.build_overviews(factors, Resampling[resampling])
                with mem.open() as src:
                    copy(src, tmp, driver="COG", overviews="FORCE_USE_EXISTING", **cog_opts)
        else:  # very large mosaics: the COG driver's own temporary files rather than a copy in memory
            with rasterio.open(tmp, "w", driver="COG", overview_resampling=resampling, **base, **cog_opts) as dst:
                fill(dst)
    return p


def read_raster(path, *, bounds: tuple[float, float, float, float] | None = None
                ) -> tuple[np.ndarray, Grid, dict]:
    """Read band 1 of a raster: ``(array, grid, meta)`` with meta keys nodata, tags, colormap, dtype and
    raster_grid (the whole raster's grid).

    With ``bounds`` (xmin, ymin, xmax, ymax in the raster's CRS) only the whole cells inside them are read
    and ``grid`` is that window (empty when the bounds miss the raster).
    """
    from rasterio.windows import Window

    p = Path(path)
    if not p.exists():
        raise MissingPathError(f"raster not found: {p} (check the path)")
    try:
        with rasterio.open(p) as src:
            crs = src.crs.to_wkt() if src.crs else None
            full = Grid.from_transform(src.transform, (src.height, src.width), crs)
            grid = full if bounds is None else Grid.from_bounds(*bounds, full.cell_size, full.crs).clip(full)
            if bounds is None:
                data = src.read(1)
            elif grid.size == 0:
                data = np.empty((0, 0), dtype=src.dtypes[0])
            else:
                rs, cs = grid.window_in(full)
                data = src.read(1, window=Window(cs.start, rs.start, grid.cols, grid.rows))
            try:
                cmap = src.colormap(1)
            except ValueError:
                cmap = None
            meta = {"nodata": src.nodata, "tags": src.tags(), "colormap": cmap, "dtype": src.dtypes[0],
                    "raster_grid": full}
    except RasterioIOError as err:
        raise InputError(f"cannot read raster {p}: {err}; is it a GeoTIFF?") from None
    return data, grid, meta


def write_class_raster(path, classes: np.ndarray, grid: Grid, class_names: list[str],
                       colors: list[str] | None = None, tags: dict | None = None) -> Path:
    """Write class indices (``-1`` or ``CLASS_NODATA`` for unknown) as a styled uint8 GeoTIFF."""
    if len(class_names) >= CLASS_NODATA:
        raise InputError(f"at most {CLASS_NODATA - 1} classes fit a uint8 class raster")
    c = np.asarray(classes)
    out = c.astype(np.uint8)
    out[(c < 0) | (c >= len(class_names))] = CLASS_NODATA
    cmap, t = _class_style(class_names, colors, tags)
    return write_raster(path, out, grid, nodata=CLASS_NODATA, colormap=cmap, tags=t, resampling="nearest",
                        description="class")


def class_codes(classes: np.ndarray, n_classes: int) -> np.ndarray:
    """Class indices (``-1`` unknown) as the uint8 codes of a class raster (``CLASS_NODATA`` unknown)."""
    c = np.asarray(classes)
    out = c.astype(np.uint8)
    out[(c < 0) | (c >= n_classes)] = CLASS_NODATA
    return out


def _class_style(class_names: list[str], colors: list[str] | None, tags: dict | None) -> tuple[dict, dict]:
    """Colour table and tags of a class raster."""
    cmap = {CLASS_NODATA: (0, 0, 0, 0)}
    if colors:
        cmap.update({i: c for i, c in enumerate(colors)})
    t = {"classes": ",".join(class_names), **{f"class_{i}": n for i, n in enumerate(class_names)}}
    if tags:
        t.update(tags)
    return cmap, t


def read_class_raster(path) -> tuple[np.ndarray, Grid, list[str], dict]:
    """Read a class raster: ``(classes int16 with -1 for unknown, grid, class_names, meta)``."""
    data, grid, meta = read_raster(path)
    names = meta["tags"].get("classes")
    if not names:
        raise InputError(f"{path} has no 'classes' metadata; is it a class raster written by aerialmap?")
    nd = meta["nodata"]
    cls = data.astype(np.int16)
    if nd is not None:
        cls[data == nd] = -1
    return cls, grid, names.split(","), meta


def cost_on_disk(cost: np.ndarray) -> np.ndarray:
    """A cost map (``+inf`` impassable, NaN no data) as the float32 values of a cost raster on disk."""
    c = np.asarray(cost, dtype=np.float32)
    out = c.copy()
    out[np.isposinf(c)] = COST_IMPASSABLE_ON_DISK
    out[np.isnan(c)] = COST_NODATA
    if np.any((out < 0) & (out != COST_IMPASSABLE_ON_DISK) & (out != COST_NODATA)):
        raise InputError("cost map has negative costs; costs must be >= 0, +inf (impassable) or NaN (no "
                         "data)")
    return out


def _cost_raster_tags(tags: dict | None) -> dict:
    t = {"impassable_value": str(COST_IMPASSABLE_ON_DISK), "units": "cost per metre"}
    if tags:
        t.update(tags)
    return t


def write_cost_raster(path, cost: np.ndarray, grid: Grid, tags: dict | None = None) -> Path:
    """Write a cost map (``+inf`` impassable, NaN no data) as float32 GeoTIFF with the on-disk conventions."""
    out = cost_on_disk(cost)
    return write_raster(path, out, grid, nodata=COST_NODATA, tags=_cost_raster_tags(tags), resampling="nearest",
                        description="cost")


def cost_map_tags(*, vehicle, class_names: list[str], classes_file: str | Path | None = None,
                  tags: dict | None = None) -> dict:
    """The tags of the cost product (:func:`write_cost_map`, :func:`open_sparse_cost_map`) beyond those of
    every cost raster: ``tags`` and then the product's own (which win)."""
    t = {"vehicle": vehicle.name, "vehicle_profile": vehicle.model_dump(mode="json"),
         "classes": ",".join(class_names)}
    if classes_file is not None:
        t["classes_file"] = Path(classes_file).name
    return {**(tags or {}), **t}


def write_cost_map(path, cost: np.ndarray, grid: Grid, *, vehicle, class_names: list[str],
                   classes_file: str | Path | None = None, tags: dict | None = None) -> Path:
    """The cost product of every path (costmap, classify's batch tiles, the demos, the rover): a cost raster
    (:func:`write_cost_raster`) with the tags all aerialmap cost maps carry (docs/formats.md).

    ``vehicle`` (a :class:`aerialmap.cost.VehicleProfile`) gives ``vehicle`` (its name) and
    ``vehicle_profile`` (the whole profile as JSON); ``class_names`` the ``classes`` tag; ``classes_file``
    the sibling class raster's file name (``classes_file``), by which ``aerialmap serve`` pairs the two.
    ``tags`` are added (the product's own tags win over them). The sparse variant of a survey far larger
    than its points is :func:`open_sparse_cost_map` (same tags and values).
    """
    return write_cost_raster(path, cost, grid, tags=cost_map_tags(vehicle=vehicle, class_names=class_names,
                                                                  classes_file=classes_file, tags=tags))


COST_TAGS = ("impassable_value", "vehicle_profile", "vehicle")  # tags only aerialmap's cost rasters carry


def is_cost_raster(tags: dict, description: str | None = None) -> bool:
    """Whether a raster's metadata marks it as a cost raster of :func:`write_cost_raster` (docs/formats.md):
    one of :data:`COST_TAGS`, ``units=cost per metre`` or the band description ``cost``."""
    return any(k in tags for k in COST_TAGS) or tags.get("units") == "cost per metre" or description == "cost"


def read_cost_raster(path, *, bounds: tuple[float, float, float, float] | None = None
                     ) -> tuple[np.ndarray, Grid, dict]:
    """Read a cost map: ``(cost float64 with +inf impassable and NaN no data, grid, meta)``.

    The impassable value is the file's ``impassable_value`` tag (default ``COST_IMPASSABLE_ON_DISK``).
    With ``bounds`` (xmin, ymin, xmax, ymax, map CRS) only the raster's whole cells inside them are read:
    ``grid`` is that window (empty, ``size == 0``, when the bounds miss the raster) and ``meta["raster_grid"]``
    the whole raster's grid.
    """
    data, grid, meta = read_raster(path, bounds=bounds)
    c = data.astype(np.float64)
    imp = float(meta["tags"].get("impassable_value", COST_IMPASSABLE_ON_DISK))
    nd = meta["nodata"]
    if nd is not None:
        c[data == nd] = np.nan
    c[data == imp] = np.inf
    return c, grid, meta


_CLASS_CODE_TAG = re.compile(r"class_\d+")


def not_a_cost_map(meta: Mapping) -> str | None:
    """What a raster is instead of a cost map, judged from its header; ``None`` if it may be a cost map.

    A raster marked as a cost raster (:func:`is_cost_raster`) is a cost map. Otherwise
    it is a class raster if it has per-code class tags (``class_<code>``), or if it is an integer raster with
    a ``classes`` tag or a colour table (class codes, not costs); a probability raster if its ``units`` tag
    says so. Any other raster, e.g. a float cost GeoTIFF made by another tool, is taken as costs per metre.

    Parameters
    ----------
    meta : mapping
        The raster's header with keys ``tags``, ``dtype``, ``colormap`` (as in the ``meta`` of
        :func:`read_raster`) and, optionally, ``description`` (of band 1).

    Returns
    -------
    str or None
        ``"class raster (...)"`` or ``"probability raster"``, for the error message.
    """
    tags = dict(meta.get("tags") or {})
    if is_cost_raster(tags, meta.get("description")):
        return None
    if tags.get("units") == "probability":
        return "probability raster"
    integer = np.dtype(meta.get("dtype") or "float64").kind in "biu"
    names = tags.get("classes")
    if any(_CLASS_CODE_TAG.fullmatch(k) for k in tags) or (integer and names):
        if not names:
            return "class raster (class_<code> tags)"
        shown = names if len(names) <= 60 else names[:57].rsplit(",", 1)[0] + ",..."
        return f"class raster (class codes of {shown})"
    if integer and meta.get("colormap"):
        return "class raster (integer codes with a colour table)"
    return None


def _header(path) -> dict:
    """Tags, dtype and colour table of band 1, without reading the cells (``{}`` if unreadable)."""
    try:
        with rasterio.open(path) as src:
            try:
                cmap = src.colormap(1)
            except ValueError:
                cmap = None
            return {"tags": src.tags(), "dtype": src.dtypes[0], "colormap": cmap,
                    "description": src.descriptions[0]}
    except RasterioIOError:
        return {}  # read_cost_raster names the problem


def read_cost_map(path) -> tuple[np.ndarray, Grid, dict]:
    """Read a cost GeoTIFF for planning: ``(cost float64, +inf impassable, NaN no data; grid; meta)``.

    Like :func:`read_cost_raster`, but a class or probability raster given by mistake
    is refused (see :func:`not_a_cost_map`) rather than planned over as if its codes were costs. The check
    reads only the header, so a large class mosaic fails at once instead of being read as float64 first.

    Raises
    ------
    InputError
        If ``path`` is a class or probability raster, naming it and the command that makes a cost map (or,
        from :func:`read_cost_raster`, if it is not a readable raster).
    MissingPathError
        If ``path`` does not exist.
    """
    what = not_a_cost_map(_header(path)) if Path(path).is_file() else None
    if what is not None:
        make = f"CLASSES.tif --probabilities {path}" if what.startswith("probability") else str(path)
        raise InputError(f"{path} is a {what}, not a cost map; run 'aerialmap costmap {make} --vehicle ugv "
                         "--out cost.tif' first (or your vehicle profile) and plan over cost.tif")
    return read_cost_raster(path)


def write_probability_raster(path, probabilities: np.ndarray, grid: Grid, class_names: list[str],
                             tags: dict | None = None) -> Path:
    """Write class probabilities ``(rows, cols, K)`` (NaN where unknown) as a K-band float32 GeoTIFF.

    Band ``k + 1`` holds class ``k``; band descriptions and the ``classes`` tag carry the class names;
    NaN is the nodata value.
    """
    p = np.asarray(probabilities, dtype=np.float32)
    if p.ndim != 3 or p.shape[-1] != len(class_names):
        raise InputError(f"probabilities must be (rows, cols, {len(class_names)}), got shape {p.shape}")
    t = {"classes": ",".join(class_names), "units": "probability"}
    if tags:
        t.update(tags)
    # written from the (rows, cols, K) layout as it is (no band-major copy: the file is pixel-interleaved)
    return write_raster(path, p, grid, nodata=float("nan"), tags=t, resampling="average",
                        description=list(class_names), bands_last=True)


def read_probability_raster(path) -> tuple[np.ndarray, Grid, list[str]]:
    """Read a probability raster: ``(probabilities (rows, cols, K) float64, grid, class_names)``."""
    p = Path(path)
    if not p.exists():
        raise MissingPathError(f"raster not found: {p} (check the path)")
    try:
        with rasterio.open(p) as src:
            data = src.read().astype(np.float64)
            crs = src.crs.to_wkt() if src.crs else None
            grid = Grid.from_transform(src.transform, (src.height, src.width), crs)
            nd = src.nodata
            names = src.tags().get("classes")
            names = names.split(",") if names else [d or f"class_{i}" for i, d in enumerate(src.descriptions)]
    except RasterioIOError as err:
        raise InputError(f"cannot read raster {p}: {err}; is it a GeoTIFF?") from None
    if nd is not None and not np.isnan(nd):
        data[data == nd] = np.nan
    return np.moveaxis(data, 0, -1), grid, names


GEOMETRY_LAYER_TAG = "geometry"


def write_geometry_raster(path, layer, *, tags: dict | None = None) -> Path:
    """Write a geometry layer (:class:`aerialmap.features.terrain.TerrainLayer`) as a float32 GeoTIFF.

    A tiled, DEFLATE-compressed GeoTIFF without overviews (an analysis layer, not a picture), written
    block by block from the layer's own memory (no copy: the memory of ``aerialmap classify`` stays at its
    target); the batch mosaic of these is cloud-optimised.

    One band per layer band, in order, each described by its name (``count``, ``above_0.1``, ...,
    ``top``, ``deep``, ``step``, ``slope``, ``roughness``); tags ``layer=geometry``, ``bands`` (the names,
    comma-separated) and ``edges_m`` (the height edges, JSON); NaN is the nodata value (``top`` of empty
    cells). ``layer`` is any object with ``grid``, ``bands`` (rows, cols, B), ``names`` and ``edges_m``.
    """
    bands = np.asarray(layer.bands, dtype=np.float32)
    names = list(layer.names)
    if bands.ndim != 3 or bands.shape[-1] != len(names):
        raise InputError(f"geometry bands must be (rows, cols, {len(names)}), got shape {bands.shape}")
    by_band = np.moveaxis(bands, -1, 0)
    if not by_band.flags.c_contiguous:
        by_band = np.ascontiguousarray(by_band)
    t = geometry_tags(names, layer.edges_m, tags)
    return write_raster(path, by_band, layer.grid, nodata=float("nan"), tags=t, resampling="average",
                        description=names, cog=False)


def geometry_tags(names: list[str], edges_m, tags: dict | None = None) -> dict:
    """Tags of a geometry raster (see :func:`write_geometry_raster`)."""
    t = {"layer": GEOMETRY_LAYER_TAG, "bands": ",".join(names), "edges_m": [float(e) for e in edges_m],
         "units": "counts of returns; top, step, roughness in m; slope in degrees"}
    if tags:
        t.update(tags)
    return t


def read_geometry_raster(path) -> tuple[np.ndarray, Grid, list[str], tuple[float, ...], dict]:
    """Read a geometry raster: ``(bands (rows, cols, B) float32, grid, names, edges_m, tags)``.

    ``aerialmap.features.terrain.TerrainLayer(grid, bands, names, edges_m)`` rebuilds the layer.
    """
    p = Path(path)
    if not p.exists():
        raise MissingPathError(f"raster not found: {p} (check the path)")
    try:
        with rasterio.open(p) as src:
            tags = src.tags()
            data = src.read()
            crs = src.crs.to_wkt() if src.crs else None
            grid = Grid.from_transform(src.transform, (src.height, src.width), crs)
    except RasterioIOError as err:
        raise InputError(f"cannot read raster {p}: {err}; is it a GeoTIFF?") from None
    names, edges = geometry_header(p, tags, data.shape[0])
    bands = np.ascontiguousarray(np.moveaxis(data.astype(np.float32, copy=False), 0, -1))
    return bands, grid, names, edges, tags


def geometry_header(path, tags: dict, count: int) -> tuple[list[str], tuple[float, ...]]:
    """The band names and height edges of a geometry raster from its tags and band count (checked)."""
    if tags.get("layer") != GEOMETRY_LAYER_TAG or "edges_m" not in tags or "bands" not in tags:
        raise InputError(f"{path} is not a geometry raster written by aerialmap classify (no 'layer=geometry', "
                         f"'bands' and 'edges_m' tags); write it again with aerialmap classify")
    names = tags["bands"].split(",")
    if len(names) != count:
        raise InputError(f"{path} has {count} bands but its 'bands' tag names {len(names)}; the file is "
                         f"damaged: write it again with aerialmap classify")
    return names, tuple(float(e) for e in json.loads(tags["edges_m"]))


# ---------------------------------------------------------------------------------------------- sparse rasters
SPARSE_BLOCK = 256  # tile edge of the sparse rasters: the blocks of aerialmap.features.occupancy


class SparseRasterWriter:
    """A raster of a large, mostly empty grid written window by window (see :func:`open_sparse_raster`).

    ``write(data, rows, cols)`` stores ``data`` ((rows, cols) or (bands, rows, cols)) at those slices of
    the grid; a window should be whole file tiles (the blocks of
    :mod:`aerialmap.features.occupancy`): each tile is then compressed and stored once.
    """

    def __init__(self, dst, grid: Grid):
        self._dst = dst
        self.grid = grid
        self.windows = 0
        self.blocks: set[tuple[int, int]] = set()  # (block row, block col) of the file tiles written

    def write(self, data: np.ndarray, rows: slice, cols: slice) -> None:
        from rasterio.windows import Window

        a = data[np.newaxis] if data.ndim == 2 else data
        h, w = rows.stop - rows.start, cols.stop - cols.start
        if a.shape[1:] != (h, w) or a.shape[0] != self._dst.count:
            raise InputError(f"window data of shape {data.shape} does not fit {self._dst.count} band(s) of "
                             f"{h} x {w} cells")
        if rows.start < 0 or cols.start < 0 or rows.stop > self.grid.rows or cols.stop > self.grid.cols:
            raise InputError(f"window rows {rows.start}:{rows.stop}, cols {cols.start}:{cols.stop} is outside "
                             f"the {self.grid.rows} x {self.grid.cols} grid")
        self._dst.write(np.ascontiguousarray(a, dtype=self._dst.dtypes[0]),
                        window=Window(cols.start, rows.start, w, h))
        self.windows += 1
        b = SPARSE_BLOCK
        self.blocks.update((i, j) for i in range(rows.start // b, -(-rows.stop // b))
                           for j in range(cols.start // b, -(-cols.stop // b)))


def _halve(a: np.ndarray, resampling: str, nodata) -> np.ndarray:
    """One overview step of (bands, h, w) ``a``: (bands, ceil(h/2), ceil(w/2)). ``nearest`` keeps the
    top-left cell of each 2 x 2 (GDAL's nearest overview at factor 2); ``average`` is the mean of the cells of
    the 2 x 2 that are not nodata (nodata where none is)."""
    if resampling == "nearest":
        return np.ascontiguousarray(a[:, ::2, ::2])
    bands, h, w = a.shape
    v = a.astype(np.float64)
    bad = np.isnan(v) if nodata is None or np.isnan(nodata) else (v == nodata) | np.isnan(v)
    v[bad] = 0.0
    ok = (~bad).view(np.uint8)
    if h % 2 or w % 2:  # the last row / column of the grid: a missing cell counts as nodata
        pad = ((0, 0), (0, h % 2), (0, w % 2))
        v, ok = np.pad(v, pad), np.pad(ok, pad)
    # the four cells of each 2 x 2 added in a fixed order (top-left, top-right, bottom-left, bottom-right)
    s = v[:, 0::2, 0::2] + v[:, 0::2, 1::2] + v[:, 1::2, 0::2] + v[:, 1::2, 1::2]
    n = ok[:, 0::2, 0::2] + ok[:, 0::2, 1::2] + ok[:, 1::2, 0::2] + ok[:, 1::2, 1::2]
    fill = np.nan if nodata is None else nodata
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(n > 0, s / np.maximum(n, 1), fill)
    return out.astype(a.dtype)


def _loaded_libgdal():
    """The GDAL library rasterio loaded (ctypes), or None when it cannot be found."""
    import ctypes
    import glob
    import os

    paths = []
    with contextlib.suppress(OSError), open("/proc/self/maps") as f:  # Linux: the library loaded
        paths = sorted({ln.split()[-1] for ln in f if os.path.basename(ln.split()[-1]).startswith("libgdal")})
    paths += glob.glob(os.path.join(os.path.dirname(rasterio.__file__) + ".libs", "libgdal*"))
    for q in paths:
        with contextlib.suppress(OSError, AttributeError):
            lib = ctypes.CDLL(q)
            lib.GDALOpen.restype = ctypes.c_void_p
            lib.GDALOpen.argtypes = [ctypes.c_char_p, ctypes.c_int]
            lib.GDALBuildOverviews.restype = ctypes.c_int
            lib.GDALBuildOverviews.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int,
                                               ctypes.POINTER(ctypes.c_int), ctypes.c_int, ctypes.c_void_p,
                                               ctypes.c_void_p, ctypes.c_void_p]
            lib.GDALClose.argtypes = [ctypes.c_void_p]
            return lib
    return None


def _empty_overviews(path: Path, factors: list[int]) -> None:
    """Add internal overview directories of ``factors`` to a sparse GeoTIFF without computing them: GDAL's
    resampling ``NONE`` (not offered by rasterio, so called in the GDAL rasterio loaded) under
    ``SPARSE_OK_OVERVIEW`` stores no tile; 2 ms for a 16 667 x 16 667 raster. Without that library, GDAL's
    nearest overviews (every cell of the grid read: about 1 s per band of 278 M cells); their tiles holding
    data are then rewritten by :func:`_sparse_overviews` anyway."""
    import ctypes

    from rasterio.enums import Resampling

    lib = _loaded_libgdal()
    if lib is not None:
        h = lib.GDALOpen(str(path).encode(), 1)  # GA_Update
        if h:
            try:
                err = lib.GDALBuildOverviews(h, b"NONE", len(factors), (ctypes.c_int * len(factors))(*factors),
                                             0, None, None, None)
            finally:
                lib.GDALClose(h)
            if err == 0:
                return
    with rasterio.open(path, "r+") as dst:
        dst.build_overviews(factors, Resampling.nearest)


def _sparse_overviews(path: Path, blocks: set[tuple[int, int]], resampling: str, nodata) -> int:
    """Internal overviews (the factors of :func:`overview_factors`) of the sparse GeoTIFF ``path`` computed
    from its stored tiles only: each level's tiles above the tiles of the level below that hold data, each
    cell from the 2 x 2 cells below it (:func:`_halve`); the other tiles are not stored and read as nodata.
    Work is proportional to the stored tiles, not the grid. Returns the overview tiles written."""
    from rasterio.windows import Window

    with rasterio.open(path) as src:
        shape = (src.height, src.width)
    factors = overview_factors(shape, SPARSE_BLOCK)
    if not factors:
        return 0
    import warnings

    from rasterio.errors import NotGeoreferencedWarning

    b, written = SPARSE_BLOCK, 0
    # an overview directory opened alone has no georeferencing of its own: rasterio warns, harmlessly
    # the small block cache of windowed_io: GDAL's default (5 % of the memory) would keep every tile read
    with _cache_env(WINDOWED_CACHE_MB), rasterio.Env(SPARSE_OK_OVERVIEW="ON"), warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        _empty_overviews(path, factors)
        below = blocks
        for level in range(len(factors)):
            # GTIFF_DIR:1 is the full resolution, GTIFF_DIR:2 the first overview, ...
            with rasterio.open(f"GTIFF_DIR:{level + 1}:{path}") as lo, \
                    rasterio.open(f"GTIFF_DIR:{level + 2}:{path}", "r+") as hi:
                if (hi.height, hi.width) != (-(-lo.height // 2), -(-lo.width // 2)):
                    raise InputError(f"overview {level + 1} of {path} is {hi.height} x {hi.width} cells, not "
                                     f"half of {lo.height} x {lo.width}")
                above = {(i // 2, j // 2) for i, j in below}
                keep = set()
                for i, j in sorted(above):
                    r0, c0 = 2 * b * i, 2 * b * j
                    a = lo.read(window=Window(c0, r0, min(2 * b, lo.width - c0), min(2 * b, lo.height - r0)))
                    o = _halve(a, resampling, nodata)
                    empty = np.isnan(o).all() if nodata is None or np.isnan(nodata) else (o == nodata).all()
                    if empty:
                        continue
                    hi.write(o, window=Window(b * j, b * i, o.shape[2], o.shape[1]))
                    keep.add((i, j))
                    written += 1
            below = keep
    return written


@contextlib.contextmanager
def open_sparse_raster(path, grid: Grid, *, count: int = 1, dtype="float32", nodata=None,
                       colormap: dict | None = None, tags: dict | None = None,
                       description: str | list[str] | None = None, resampling: str = "nearest",
                       overviews: bool = True) -> Iterator[SparseRasterWriter]:
    """Open a tiled GeoTIFF of ``grid`` whose tiles never written are not stored (GDAL ``SPARSE_OK``).

    The file is written under a temporary name and renamed when the ``with`` block ends without error
    (nothing half-written otherwise). Tiles of 256 x 256 cells, DEFLATE (floating-point predictor for
    float rasters, as :func:`cog_options`), band-interleaved, BigTIFF when needed; the tiles not written
    take no space and read as ``nodata`` (so give a nodata value). Memory and time follow the windows
    written, not the grid: this is the writer of the rasters of a survey whose points cover a small share
    of their bounding box (``aerialmap classify`` by work units). Not the cloud-optimised layout (GDAL
    builds it from every cell of the grid, empty or not: seconds per 100 M cells), but internal overviews
    (the levels of :func:`overview_factors`, ``resampling`` "nearest" or "average" as the dense writers)
    computed from the stored tiles only (:func:`_sparse_overviews`), whose empty tiles are not stored
    either; ``overviews=False`` leaves them out.
    """
    p = Path(path)
    opts = tiff_options(dtype, predictor=True)
    descriptions = [description] if isinstance(description, str) else (description or [])
    with atomic_path(p) as tmp:
        with rasterio.open(tmp, "w", driver="GTiff", height=grid.rows, width=grid.cols, count=count,
                           dtype=np.dtype(dtype).name, crs=grid.crs, transform=grid.transform, nodata=nodata,
                           tiled=True, blockxsize=SPARSE_BLOCK, blockysize=SPARSE_BLOCK, interleave="band",
                           SPARSE_OK="TRUE", **opts) as dst:
            _describe(dst, colormap, tags, descriptions)
            writer = SparseRasterWriter(dst, grid)
            yield writer
        if overviews:
            _sparse_overviews(tmp, writer.blocks, resampling, nodata)


def open_sparse_class_raster(path, grid: Grid, class_names: list[str], colors: list[str] | None = None,
                             tags: dict | None = None):
    """:func:`open_sparse_raster` of a class raster (the styling of :func:`write_class_raster`); write the
    codes of :func:`class_codes`. Tiles not written read as unknown."""
    if len(class_names) >= CLASS_NODATA:
        raise InputError(f"at most {CLASS_NODATA - 1} classes fit a uint8 class raster")
    cmap, t = _class_style(class_names, colors, tags)
    return open_sparse_raster(path, grid, dtype="uint8", nodata=CLASS_NODATA, colormap=cmap, tags=t,
                              description="class")


def open_sparse_probability_raster(path, grid: Grid, class_names: list[str], tags: dict | None = None):
    """:func:`open_sparse_raster` of a probability raster (bands and tags of
    :func:`write_probability_raster`); write (K, rows, cols) float32 windows."""
    t = {"classes": ",".join(class_names), "units": "probability"}
    if tags:
        t.update(tags)
    return open_sparse_raster(path, grid, count=len(class_names), dtype="float32", nodata=float("nan"), tags=t,
                              description=list(class_names), resampling="average")


def open_sparse_geometry_raster(path, grid: Grid, names: list[str], edges_m, tags: dict | None = None):
    """:func:`open_sparse_raster` of a geometry raster (bands and tags of :func:`write_geometry_raster`,
    read back by :func:`read_geometry_raster`); write (B, rows, cols) float32 windows. No overviews, as the
    dense ``geometry.tif`` (an analysis layer, not drawn; its 17 bands would cost most of a corridor's time)."""
    return open_sparse_raster(path, grid, count=len(names), dtype="float32", nodata=float("nan"),
                              tags=geometry_tags(list(names), edges_m, tags), description=list(names),
                              resampling="average", overviews=False)


class SparseCostWriter:
    """Writes windows of a cost map (``+inf`` impassable, NaN no data) into a sparse cost raster."""

    def __init__(self, writer: SparseRasterWriter):
        self._w = writer
        self.grid = writer.grid

    @property
    def windows(self) -> int:
        return self._w.windows

    def write(self, cost: np.ndarray, rows: slice, cols: slice) -> None:
        self._w.write(cost_on_disk(cost), rows, cols)


@contextlib.contextmanager
def open_sparse_cost_map(path, grid: Grid, *, vehicle, class_names: list[str],
                         classes_file: str | Path | None = None, tags: dict | None = None
                         ) -> Iterator[SparseCostWriter]:
    """:func:`open_sparse_raster` of the cost product: the values, nodata and tags of :func:`write_cost_map`
    (read back by :func:`read_cost_raster`); write float cost windows (``+inf`` impassable, NaN no data).
    Tiles not written read as no data."""
    t = _cost_raster_tags(cost_map_tags(vehicle=vehicle, class_names=class_names, classes_file=classes_file,
                                        tags=tags))
    with open_sparse_raster(path, grid, dtype="float32", nodata=COST_NODATA, tags=t, description="cost") as w:
        yield SparseCostWriter(w)


def stored_blocks(path) -> tuple[tuple[int, int], np.ndarray] | None:
    """The blocks of band 1 of a tiled GeoTIFF that the file stores: ``((block_rows, block_cols), mask)``
    with ``mask[i, j]`` true where block row ``i``, column ``j`` is stored (GDAL's ``BLOCK_OFFSET_j_i``;
    the others read as nodata). ``None`` for a striped (untiled) file."""
    p = Path(path)
    try:
        with rasterio.open(p) as src:
            if not src.profile.get("tiled"):
                return None
            by, bx = src.block_shapes[0]
            nby, nbx = -(-src.height // by), -(-src.width // bx)
            ds = src
            mask = np.array([[bool(ds.get_tag_item(f"BLOCK_OFFSET_{j}_{i}", "TIFF", bidx=1)) for j in range(nbx)]
                             for i in range(nby)], dtype=bool).reshape(nby, nbx)
    except RasterioIOError as err:
        raise InputError(f"cannot read raster {p}: {err}; is it a GeoTIFF?") from None
    return (by, bx), mask


class RasterWindowReader:
    """An open raster read window by window (see :func:`open_raster_windows`): ``grid`` (the whole raster),
    ``count``, ``dtype``, ``nodata``, ``tags``, ``descriptions``; ``read(rows, cols)`` -> (count, h, w)."""

    def __init__(self, src, path: Path):
        self._src = src
        self.path = path
        crs = src.crs.to_wkt() if src.crs else None
        self.grid = Grid.from_transform(src.transform, (src.height, src.width), crs)
        self.count, self.dtype, self.nodata = src.count, src.dtypes[0], src.nodata
        self.tags = src.tags()
        self.descriptions = list(src.descriptions)

    def read(self, rows: slice, cols: slice) -> np.ndarray:
        from rasterio.windows import Window

        return self._src.read(window=Window(cols.start, rows.start, cols.stop - cols.start,
                                            rows.stop - rows.start))


#: GDAL's block cache (MB) while rasters are read and written window by window, and while a job writes its
#: rasters from memory: its default, 5 % of the machine's memory, holds decompressed tiles already used
#: (1.2 GB of a 1.4 GB peak on the corridor's costmap) and a copy of the tiles written
WINDOWED_CACHE_MB = 64


def _cache_env(mb: int):
    """``rasterio.Env`` with GDAL's block cache at ``mb`` MB (rasterio hands an integer GDAL_CACHEMAX to
    GDALSetCacheMax64, which counts bytes: 64 would be a cache of 64 bytes)."""
    return rasterio.Env(GDAL_CACHEMAX=int(mb) << 20)


def windowed_io():
    """The GDAL settings of window-by-window work and of writing large rasters from memory (a block cache
    of :data:`WINDOWED_CACHE_MB`): ``with windowed_io(): ...``. The cache size is process-wide in GDAL:
    enter it in one thread around the work of all (e.g. a job's writer threads)."""
    return _cache_env(WINDOWED_CACHE_MB)


@contextlib.contextmanager
def open_raster_windows(path) -> Iterator[RasterWindowReader]:
    """Open a raster to read windows of it (a large or sparse raster not read whole)."""
    p = Path(path)
    if not p.exists():
        raise MissingPathError(f"raster not found: {p} (check the path)")
    try:
        src = rasterio.open(p)
    except RasterioIOError as err:
        raise InputError(f"cannot read raster {p}: {err}; is it a GeoTIFF?") from None
    with src:
        yield RasterWindowReader(src, p)


def raster_grid(path) -> Grid:
    """The grid of a raster, from its header (no cell read)."""
    with open_raster_windows(path) as r:
        return r.grid
