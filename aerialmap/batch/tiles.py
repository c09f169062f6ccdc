"""The tile index of a survey, built from the LAS/LAZ headers only (no point is read).

Each tile has its header bounds (the extent of its points) and a *footprint*: the area whose cells it owns in
the mosaic. Footprints come from a regular tile lattice when the headers fit one (national surveys are tiled
on 1 km or 500 m lattices; a tile whose points stop short of its edge still owns its full square), else
from the header bounds. A tile is processed on its footprint padded by a halo, clipped to the survey extent
(the union of the header bounds), reading by bounding box the points of every tile the padded box touches.
Clipping to the survey extent makes the work grid of an edge tile end where a whole-survey run's grid ends,
so the ground filter sees the same raster edges in both cases.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import AerialmapError, PointCloudError
from ..grid import Grid
from ..io.pointcloud import PointCloud, crs_equal, crs_name, iter_points, normalise_crs, read_info
from ..io.remote import as_source, fingerprint, is_url

log = logging.getLogger(__name__)

Bounds = tuple[float, float, float, float]

COMMON_TILE_SIZES = (25.0, 50.0, 100.0, 125.0, 200.0, 250.0, 500.0, 1000.0, 2000.0, 2500.0, 5000.0, 10000.0)
_EPS = 1e-6  # metres


@dataclass(frozen=True)
class Tile:
    """One usable tile of the index.

    Attributes
    ----------
    name : str
        Unique name (the file stem, made unique with its parent folder when needed).
    path : Path
        The LAS/LAZ file.
    count : int
        Points in the header.
    bounds : (xmin, ymin, xmax, ymax)
        Header bounds of the points.
    footprint : (xmin, ymin, xmax, ymax)
        The area the tile owns in the mosaic (contains ``bounds``).
    fingerprint : str
        Identifies the file's content (size + mtime, or a content hash) for resuming.
    """

    name: str
    path: Path
    count: int
    bounds: Bounds
    footprint: Bounds
    fingerprint: str


@dataclass(frozen=True)
class BadTile:
    """A tile left out of the job, with the reason."""

    name: str
    path: Path
    error: str
    count: int = 0


@dataclass
class TileIndex:
    """The usable tiles of a survey, the ones left out, the survey CRS and extent."""

    tiles: list[Tile]
    bad: list[BadTile] = field(default_factory=list)
    crs: str | None = None
    lattice: tuple[float, float, float] | None = None  # (tile size, origin x, origin y) when used

    @property
    def extent(self) -> Bounds:
        """Union of the header bounds of the usable tiles."""
        if not self.tiles:
            raise AerialmapError("no usable tile in the index; check the tiles listed in the run report")
        b = np.array([t.bounds for t in self.tiles])
        return (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max()))

    def survey_grid(self, cell_size: float) -> Grid:
        """The grid a whole-survey run would use (snapped bounds of all points)."""
        return Grid.from_bounds(*self.extent, cell_size, self.crs)

    def by_name(self, name: str) -> Tile:
        for t in self.tiles:
            if t.name == name:
                return t
        raise KeyError(name)

    def touching(self, bbox: Bounds) -> list[Tile]:
        """Tiles whose header bounds intersect ``bbox`` (the candidates for a halo read)."""
        return [t for t in self.tiles if _intersects(t.bounds, bbox)]


def _intersects(a: Bounds, b: Bounds) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def file_fingerprint(path: Path, *, mode: str = "stat") -> str:
    """``size:mtime_ns`` of a file, or ``sha256:<hex>`` of its content when ``mode == 'content'``; a URL's
    server ETag and length."""
    if is_url(path):
        return fingerprint(path)
    st = path.stat()
    if mode == "content":
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        return f"sha256:{h.hexdigest()}"
    return f"{st.st_size}:{st.st_mtime_ns}"


def unique_names(paths: list[Path]) -> list[str]:
    """File stems, prefixed by parent folder names where two tiles share a stem."""
    stems = [p.stem for p in paths]
    counts = Counter(stems)
    out = []
    for p, s in zip(paths, stems, strict=True):
        out.append(s if counts[s] == 1 else f"{p.parent.name}_{s}")
    if len(set(out)) != len(out):  # same stem and same parent name: fall back to a short path hash
        out = [f"{n}_{hashlib.sha1(str(p).encode()).hexdigest()[:6]}"
               for n, p in zip(out, paths, strict=True)]
    return out


# ---------------------------------------------------------------------------------------------- lattice
def _lattice_cell(b: Bounds, size: float, ox: float, oy: float) -> tuple[int, int] | None:
    """The lattice cell holding the bounds, None when they straddle cells."""
    # a tile whose points reach its east/north edge exactly still belongs to the cell west/south of it
    i0 = math.floor((b[0] - ox + _EPS) / size)
    i1 = math.floor((b[2] - ox - _EPS) / size)
    j0 = math.floor((b[1] - oy + _EPS) / size)
    j1 = math.floor((b[3] - oy - _EPS) / size)
    if i0 != i1 or j0 != j1:
        return None
    return (i0, j0)


def fits_lattice(bounds: list[Bounds], size: float, origin: tuple[float, float]) -> bool:
    """Every bounds inside one lattice cell and no two in the same cell."""
    cells = [_lattice_cell(b, size, *origin) for b in bounds]
    return all(c is not None for c in cells) and len(set(cells)) == len(cells)


def _spacings(values: np.ndarray) -> list[float]:
    u = np.unique(np.round(values, 2))
    d = np.round(np.diff(u), 2)
    d = d[d > 0]
    if d.size == 0:
        return []
    common = Counter(d.tolist()).most_common(1)[0][0]
    return [float(common)]


def infer_lattice(bounds: list[Bounds], *, size: float | None = None,
                  origin: tuple[float, float] | None = None) -> tuple[float, float, float] | None:
    """A regular tile lattice ``(size, origin_x, origin_y)`` the header bounds fit, or None.

    Candidate sizes are ``size`` if given, else the most common spacing of the tiles' west and south edges
    and the usual survey tile sizes (25 m .. 10 km); candidate origins are ``origin`` if given, else (0, 0)
    and the south-west corner of the survey. The smallest size at least as large as every tile wins.
    """
    if not bounds:
        return None
    b = np.array(bounds, dtype=np.float64)
    extent = max(float((b[:, 2] - b[:, 0]).max()), float((b[:, 3] - b[:, 1]).max()))
    if size is not None:
        sizes = [float(size)]
    else:
        sizes = sorted({s for s in _spacings(b[:, 0]) + _spacings(b[:, 1]) + list(COMMON_TILE_SIZES)
                        if s >= extent - 1e-6})
    origins = [origin] if origin is not None else [(0.0, 0.0), (float(b[:, 0].min()), float(b[:, 1].min()))]
    for s in sizes:
        for o in origins:
            if fits_lattice(bounds, s, o):
                return (s, float(o[0]), float(o[1]))
    return None


def lattice_footprint(b: Bounds, lattice: tuple[float, float, float]) -> Bounds:
    s, ox, oy = lattice
    cell = _lattice_cell(b, s, ox, oy)
    if cell is None:
        raise AerialmapError(f"tile bounds {b} do not fit the tile lattice of {s} m; use footprint: header")
    i, j = cell
    return (ox + i * s, oy + j * s, ox + (i + 1) * s, oy + (j + 1) * s)


# ---------------------------------------------------------------------------------------------- index
# how to override the tiles' CRS, by entry point ({crs}: the CRS to give); see build_index
CRS_FIX_JOB = "set 'crs: {crs}' in the job config"
CRS_FIX_CLI = "pass --crs {crs}"


def build_index(paths: list[Path], *, crs=None, footprint: str = "auto", tile_size_m: float | None = None,
                tile_origin: tuple[float, float] | None = None, fingerprint: str = "stat",
                crs_fix: str = CRS_FIX_JOB) -> TileIndex:
    """Tile index of LAS/LAZ files from their headers.

    Unreadable files, files with no points and files whose CRS differs from the survey's (the most common
    CRS of the headers, or ``crs`` when given, which then overrides every header) become :class:`BadTile`
    entries with a one-line reason; the batch reports them and goes on.

    Parameters
    ----------
    paths : list of Path
        Tile files.
    crs : optional
        CRS for every tile (overrides the headers).
    footprint : {"auto", "header", "lattice"}
        See :class:`aerialmap.batch.config.TilingSpec`.
    tile_size_m, tile_origin : optional
        Lattice settings.
    fingerprint : {"stat", "content"}
        How files are fingerprinted for resuming.
    crs_fix : str
        How the caller's user overrides the CRS, for the error of an other-CRS tile: :data:`CRS_FIX_JOB`
        (``aerialmap run``) or :data:`CRS_FIX_CLI` (``aerialmap classify``); ``{crs}`` is filled in.
    """
    paths = [as_source(p) for p in paths]
    names = unique_names(paths)
    override = normalise_crs(crs)
    good: list[tuple[str, Path, object]] = []
    bad: list[BadTile] = []
    for name, p in zip(names, paths, strict=True):
        try:
            info = read_info(p, crs=override)  # bounds in the frame the points are read in (feet -> metres)
        except AerialmapError as err:
            bad.append(BadTile(name, p, str(err)))
            continue
        if info.count == 0:
            bad.append(BadTile(name, p, f"{p} holds no points; remove it from the tiles"))
            continue
        good.append((name, p, info))
    survey_crs = override or _majority_crs([i.crs for _, _, i in good])
    usable = []
    for name, p, info in good:
        if override is None and not crs_equal(info.crs, survey_crs):
            bad.append(BadTile(name, p, _crs_mismatch(p, info.crs, survey_crs, crs_fix), count=info.count))
            continue
        usable.append((name, p, info))
    lattice = None
    if footprint in ("auto", "lattice") and usable:
        lattice = infer_lattice([i.bounds for _, _, i in usable], size=tile_size_m, origin=tile_origin)
        if lattice is None and footprint == "lattice":
            raise AerialmapError(f"the tiles do not fit a lattice of {tile_size_m} m (each tile inside one "
                                 f"cell, one tile per cell); fix tile_size_m/tile_origin or use footprint: "
                                 f"header")
    tiles = []
    for name, p, info in usable:
        fp = lattice_footprint(info.bounds, lattice) if lattice else info.bounds
        tiles.append(Tile(name=name, path=p, count=info.count, bounds=info.bounds, footprint=fp,
                          fingerprint=file_fingerprint(p, mode=fingerprint)))
    if lattice:
        log.info("tile footprints on a %.6g m lattice (origin %.6g, %.6g)", *lattice)
    return TileIndex(tiles=tiles, bad=bad, crs=survey_crs, lattice=lattice)


def _crs_mismatch(path: Path, tile_crs: str | None, survey_crs: str | None, crs_fix: str) -> str:
    """One line: the tile's CRS against the survey's, and the fix (reproject, or override the CRS)."""
    survey = crs_name(survey_crs)
    if tile_crs is None:
        return (f"{path} has no CRS, the survey has '{survey}'; "
                f"{crs_fix.format(crs=_crs_arg(survey_crs))} if its points are in that CRS too")
    target = f"reproject it to {survey}" if survey_crs is not None else "reproject it"
    return (f"{path} has CRS '{crs_name(tile_crs)}', the survey has '{survey}'; {target}, or "
            f"{crs_fix.format(crs=_crs_arg(survey_crs))} if its header is wrong")


def _crs_arg(crs: str | None) -> str:
    """The CRS as a user gives it (``EPSG:2154``), or a placeholder when it has no EPSG code."""
    name = crs_name(crs) if crs is not None else ""
    return name if name.startswith("EPSG:") else "EPSG:XXXX"


def _majority_crs(crss: list[str | None]) -> str | None:
    groups: list[list[str | None]] = []
    for c in crss:
        for g in groups:
            if crs_equal(g[0], c):
                g.append(c)
                break
        else:
            groups.append([c])
    if not groups:
        return None
    return max(groups, key=len)[0]


# ---------------------------------------------------------------------------------------------- grids
def footprint_grid(tile: Tile, survey: Grid) -> Grid:
    """The cells a tile owns: its footprint (half-open) on the survey lattice, clipped to the survey grid."""
    s = survey.cell_size
    xmin, ymin, xmax, ymax = tile.footprint
    # half-open footprint: the cell starting exactly at xmax / ymax belongs to the next tile
    g = Grid.from_bounds(xmin, ymin, max(xmin, xmax - 1e-7 * s), max(ymin, ymax - 1e-7 * s), s, survey.crs)
    return g.clip(survey)


def work_grid(tile_grid: Grid, survey: Grid, pad_cells: int) -> Grid:
    """The grid a tile is computed on: its own grid padded by ``pad_cells``, clipped to the survey grid."""
    return tile_grid.pad(pad_cells).clip(survey)


def halo_bbox(grid: Grid) -> Bounds:
    """Bounding box of a (work) grid's cells, for reading the points of it from every tile."""
    return grid.bounds


def read_halo(index: TileIndex, bbox: Bounds, *, crs=None, chunk_size: int | None = None,
              skip: set[str] | None = None) -> tuple[PointCloud, list[str], dict[str, str]]:
    """The points of every tile inside ``bbox``; unreadable neighbours are reported, not fatal.

    Returns
    -------
    cloud : PointCloud
        Points with ``bbox[0] <= x < bbox[2]``, ``bbox[1] <= y < bbox[3]`` from all tiles touching it.
    used : list of str
        Names of the tiles that contributed.
    problems : dict
        Tile name -> one-line error, for each tile that could not be read (its points are missing).
    """
    kw = {} if chunk_size is None else {"chunk_size": chunk_size}
    parts: list[PointCloud] = []
    used: list[str] = []
    problems: dict[str, str] = {}
    for t in index.touching(bbox):
        if skip and t.name in skip:
            continue
        try:
            got = [c for c in iter_points(t.path, bbox=bbox, crs=crs or index.crs, **kw) if len(c)]
        except PointCloudError as err:
            problems[t.name] = str(err)
            continue
        if got:
            parts += got
            used.append(t.name)
    if not parts:
        return PointCloud(x=np.zeros(0), y=np.zeros(0), z=np.zeros(0), crs=crs or index.crs), used, problems
    cloud = parts[0] if len(parts) == 1 else PointCloud.concat(parts)
    return cloud, used, problems


# ---------------------------------------------------------------------------------------------- point store
# Every tile is decoded once into a store of plain arrays (one file, read memory-mapped), its points sorted
# by bucket of BUCKET_CELLS x BUCKET_CELLS cells of the survey lattice (file order kept inside a bucket), so
# that the halo of a neighbour is read as a few contiguous runs instead of decoding the neighbour's file.
BUCKET_CELLS = 32
STORE_FORMAT = 3  # 2: one file (points.bin) of every field and the bucket offsets, laid out in the sidecar;
# 3: the sidecar gives the points' bounds (a halo read takes a store wholly inside its grid without a test)
_STORE_FIELDS = ("x", "y", "z", "intensity", "rgb", "return_number", "number_of_returns", "classification")
STORE_SIDECAR = "store.json"
STORE_FILE = "points.bin"
_ALIGN = 64  # bytes: every array of the store file starts on such a boundary


def store_key(tile: Tile, crs: str | None, cell_size: float) -> str:
    """What a tile's store depends on: the file (fingerprint), the CRS, the lattice and the store format."""
    doc = [tile.name, str(tile.path), tile.fingerprint, crs, float(cell_size), BUCKET_CELLS, STORE_FORMAT]
    return hashlib.sha256(repr(doc).encode()).hexdigest()


def store_status(folder: Path, key: str) -> dict | None:
    """The sidecar of a complete store holding ``key`` (``{"ok": bool, "error": str, ...}``), else None."""
    import json

    try:
        doc = json.loads((Path(folder) / STORE_SIDECAR).read_text())
    except (OSError, ValueError):
        return None
    return doc if doc.get("key") == key else None


def _bucket_indices(x: np.ndarray, y: np.ndarray, cell_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Global bucket ``(row, col)`` of points: the lattice cell index (as the feature grids compute it)
    divided by :data:`BUCKET_CELLS`, so a cell's points are never split between buckets."""
    g = Grid(0, 0, 0, 0, cell_size)
    r, c = g.lattice_indices(x, y)
    return np.floor_divide(r, BUCKET_CELLS), np.floor_divide(c, BUCKET_CELLS)


def write_store(tile: Tile, folder: Path, *, crs: str | None, cell_size: float, key: str,
                pool=None) -> dict:
    """Decode ``tile`` once into a point store in ``folder`` (one file, then the sidecar, each atomically).

    The file :data:`STORE_FILE` holds the bucket offsets and every field, each array starting on a
    64-byte boundary; the sidecar gives each array's dtype, shape and byte offset (one memory map per store
    serves every field). Returns the sidecar: ``ok`` and ``count``, or ``ok: False`` and the one-line
    ``error`` of an unreadable file (the store then holds no arrays; a halo read reports it as the tile's
    problem). ``pool``, a :class:`~aerialmap.io.pointcloud.DecodePool`, has one of its helper processes
    decode the file (the same points, the same errors).
    """
    from ..util import atomic_path, write_json_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    try:
        if pool is not None:
            whole = pool.read(tile.path, crs=crs)
            parts = [whole] if len(whole) else []
            del whole
        else:
            parts = [c for c in iter_points(tile.path, crs=crs) if len(c)]
    except PointCloudError as err:
        doc = {"key": key, "ok": False, "error": str(err).splitlines()[0] if str(err) else "unreadable"}
        write_json_atomic(folder / STORE_SIDECAR, doc)
        return doc
    if not parts:
        doc = {"key": key, "ok": False, "error": f"{tile.path} holds no points; remove it from the tiles"}
        write_json_atomic(folder / STORE_SIDECAR, doc)
        return doc
    cloud = parts[0] if len(parts) == 1 else PointCloud.concat(parts)
    del parts
    bounds = [float(cloud.x.min()), float(cloud.y.min()), float(cloud.x.max()), float(cloud.y.max())]
    br, bc = _bucket_indices(cloud.x, cloud.y, cell_size)
    r_top, c0 = int(br.max()), int(bc.min())
    n_r, n_c = r_top - int(br.min()) + 1, int(bc.max()) - c0 + 1
    flat = (r_top - br) * n_c + (bc - c0)
    del br, bc
    # the points by bucket, in file order within each (a stable counting sort: the buckets are few), and
    # each bucket's first point
    from ..features._pca_kernels import counting_sort

    order, start = counting_sort(flat, n_r * n_c)
    del flat
    layout: dict[str, list] = {}
    with atomic_path(folder / STORE_FILE) as tmp, open(tmp, "wb") as f:
        def put(name: str, a: np.ndarray) -> None:
            pad = -f.tell() % _ALIGN
            if pad:
                f.write(b"\0" * pad)
            layout[name] = [a.dtype.str, list(a.shape), f.tell()]
            np.ascontiguousarray(a).tofile(f)

        put("start", start)
        for name in _STORE_FIELDS:
            a = getattr(cloud, name)
            if a is None:
                continue
            put(name, a[order])
            setattr(cloud, name, None)
    doc = {"key": key, "ok": True, "count": int(order.size), "fields": [n for n in layout if n != "start"],
           "layout": layout, "crs": cloud.crs, "bounds": bounds,
           "bucket_row_top": r_top, "bucket_col0": c0, "bucket_rows": n_r, "bucket_cols": n_c}
    write_json_atomic(folder / STORE_SIDECAR, doc)
    return doc


@functools.lru_cache(maxsize=1024)
def _open_store(folder: str, key: str, layout: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A store's bucket offsets and its fields as views of one memory map, opened once per process (a
    worker reads each neighbour's store for several tiles; the key changes whenever the store is
    rewritten). ``layout``: the sidecar's layout as JSON (hashable)."""
    import json

    mm = np.memmap(Path(folder) / STORE_FILE, dtype=np.uint8, mode="r")
    arrays = {}
    for name, (dtype, shape, offset) in json.loads(layout).items():
        dt = np.dtype(dtype)
        n = int(np.prod(shape)) * dt.itemsize
        arrays[name] = mm[offset:offset + n].view(dt).reshape(shape)
    start = np.array(arrays.pop("start"))
    return start, arrays


def _wholly_inside(doc: dict, grid: Grid) -> bool:
    """Every point of the store lies inside ``grid``: the corners of its bounds do. A point's cell is
    ``floor(x / cell)``, ``floor(y / cell)`` (the same float64 division in ``Grid.contains_point`` and
    its compiled pass), monotonic in x and in y, and the grid's cells are a box of those: two opposite
    corners tell."""
    b = doc.get("bounds")
    if not b:
        return False
    return bool(grid.contains_point(np.array([b[0], b[2]]), np.array([b[1], b[3]])).all())


def read_store(folder: Path, doc: dict, grid: Grid, *, fields: tuple[str, ...] | None = None,
               views: bool = False) -> PointCloud:
    """The points of a store inside ``grid`` (its cells, as ``grid.contains_point``), in store order.
    ``views``: a store wholly inside ``grid`` may be returned as read-only views of its memory map (the
    caller copies them)."""
    import json

    # lattice rows of the grid: row0 (north) down to row0 - rows + 1; columns col0 .. col0 + cols - 1
    br_hi, br_lo = (grid.row0 - 1) // BUCKET_CELLS + 1, (grid.row0 - grid.rows) // BUCKET_CELLS - 1
    bc_lo, bc_hi = grid.col0 // BUCKET_CELLS - 1, (grid.col0 + grid.cols - 1) // BUCKET_CELLS + 1
    r_top, c0, n_r, n_c = doc["bucket_row_top"], doc["bucket_col0"], doc["bucket_rows"], doc["bucket_cols"]
    start, maps = _open_store(str(folder), doc["key"], json.dumps(doc["layout"], sort_keys=True))
    c_lo, c_hi = max(bc_lo - c0, 0), min(bc_hi - c0, n_c - 1)
    runs = []
    if c_lo <= c_hi:
        for rr in range(max(r_top - br_hi, 0), min(r_top - br_lo, n_r - 1) + 1):
            a, b = int(start[rr * n_c + c_lo]), int(start[rr * n_c + c_hi + 1])
            if b > a:
                if runs and runs[-1][1] == a:  # consecutive bucket rows: one run
                    runs[-1] = (runs[-1][0], b)
                else:
                    runs.append((a, b))
    names = [f for f in doc["fields"] if fields is None or f in fields or f in ("x", "y", "z")]
    if views and runs and _wholly_inside(doc, grid):  # every point: the store itself, no test, no copy
        n = int(doc["count"])
        return PointCloud(crs=doc.get("crs"), **{f: maps[f][:n] if f in names else None for f in _STORE_FIELDS})
    if runs:  # the points inside the grid, found on the coordinates before any other field is copied
        xs = [maps["x"][i:j] for i, j in runs]
        ys = [maps["y"][i:j] for i, j in runs]
        keep = [grid.contains_point(x, y) for x, y in zip(xs, ys, strict=True)]
    kw = {}
    for n in _STORE_FIELDS:
        if n not in names:
            kw[n] = None
            continue
        a = maps[n]
        if not runs:
            kw[n] = np.zeros((0,) + a.shape[1:], a.dtype)
            continue
        kw[n] = np.concatenate([a[i:j][k] for (i, j), k in zip(runs, keep, strict=True)])
    return PointCloud(crs=doc.get("crs"), **kw)


def read_halo_stores(index: TileIndex, grid: Grid, stores: dict[str, tuple[str, str]], *,
                     fields: tuple[str, ...] | None = None) -> tuple[PointCloud, list[str], dict[str, str]]:
    """:func:`read_halo` from the tiles' point stores: the points inside ``grid`` of every tile touching it.

    ``stores`` maps a tile name to ``(store folder, store key)``; a tile whose store is missing or holds a
    read error is reported in ``problems`` (its points are missing), as :func:`read_halo` does.
    """
    parts: list[PointCloud] = []
    used: list[str] = []
    problems: dict[str, str] = {}
    for t in index.touching(grid.bounds):
        folder, key = stores[t.name]
        doc = store_status(Path(folder), key)
        if doc is None:
            problems[t.name] = f"the point store of tile {t.name} is missing ({folder}); run again"
            continue
        if not doc.get("ok"):
            problems[t.name] = doc.get("error") or "unreadable"
            continue
        got = read_store(Path(folder), doc, grid, fields=fields, views=True)
        if len(got):
            parts.append(got)
            used.append(t.name)
    crs = index.crs
    if not parts:
        return PointCloud(x=np.zeros(0), y=np.zeros(0), z=np.zeros(0), crs=crs), used, problems
    # one copy of every point (a store's views of its memory map included)
    cloud = parts[0] if len(parts) == 1 and isinstance(parts[0].x, np.ndarray) and parts[0].x.flags.writeable \
        else PointCloud.concat(parts)
    return cloud, used, problems
