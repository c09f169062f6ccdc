"""The costmap job: read a class raster (and the rasters beside it), price it for a vehicle, write the cost.

``aerialmap costmap`` is a thin wrapper over :func:`costmap_tool`. The pricing itself is the pure stage
:func:`aerialmap.cost.cost_and_geometry`; this module only finds, reads and checks the inputs
(:mod:`aerialmap.io.raster`) and writes the cost product (:func:`aerialmap.io.raster.write_cost_map`) and
its PNG preview.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..cost import VehicleProfile, cost_and_geometry, load_vehicle
from ..errors import InputError, OutputExistsError, OutputPathError, require_file
from ..features.terrain import TerrainLayer

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class CostmapResult:
    """What :func:`costmap_tool` wrote and a summary of the map."""

    cost_tif: Path
    preview_png: Path | None
    vehicle: str
    impassable_fraction: float
    nodata_fraction: float
    mean_cost: float
    inputs: dict = field(default_factory=dict)  # role (probabilities, dtm, geometry) -> file used
    geometry_fraction: float = 0.0  # share of cells the geometry layer alone makes impassable (no inflation)
    windows: int = 0  # windows priced (0: the whole raster at once)
    stored_cells: int | None = None  # windowed: cells of the stored tiles (the fractions are shares of them)


def _same_grid(a, b, what: str, path) -> None:
    same = (a.shape == b.shape and (a.col0, a.row0) == (b.col0, b.row0)
            and abs(a.cell_size - b.cell_size) <= 1e-9 * a.cell_size)
    if not same:
        raise InputError(f"{what} {path} is not on the class raster's grid (shape {b.shape} vs {a.shape}); "
                         f"resample it onto the class raster's grid")


def preview_path(out_tif: str | Path) -> Path:
    """Where the PNG preview of a cost GeoTIFF goes: beside it, same stem, ``.png``."""
    return Path(out_tif).with_suffix(".png")


# the rasters beside a class raster, each by the names it may have, the first found taken: a batch's
# geometry mosaic is a VRT over its tiles (aerialmap.batch.mosaic.VRT_ONLY)
SIBLINGS = {"probabilities": ("probabilities.tif",), "dtm": ("dtm.tif",),
            "geometry": ("geometry.tif", "geometry.vrt")}


def sibling_inputs(classes_tif: str | Path, *, probabilities: bool = True, dtm: bool = True,
                   geometry: bool = True) -> dict[str, Path]:
    """The rasters ``aerialmap classify`` (or ``aerialmap run``) writes beside a class raster that exist
    (role -> path)."""
    d = Path(classes_tif).parent
    want = {"probabilities": probabilities, "dtm": dtm, "geometry": geometry}
    found = {}
    for k, names in SIBLINGS.items():
        path = next((d / n for n in names if (d / n).is_file()), None)
        if want[k] and path is not None:
            found[k] = path
    return found


def costmap_tool(classes_tif: str | Path, out_tif: str | Path, *,
                 vehicle: str | Path | VehicleProfile = "ugv",
                 probabilities_tif: str | Path | None = None, dtm_tif: str | Path | None = None,
                 geometry_tif: str | Path | None = None, siblings: bool = True,
                 use_probabilities: bool = True, use_geometry: bool = True,
                 overwrite: bool = False, preview: bool = True, windowed: bool | None = None) -> CostmapResult:
    """Read a class raster, price it for a vehicle, write the cost GeoTIFF (and a PNG preview beside it).

    Parameters
    ----------
    classes_tif : path
        Class raster written by aerialmap (uint8, class names in its metadata).
    out_tif : path
        Cost GeoTIFF to write (float32, see :func:`aerialmap.io.raster.write_cost_map`).
    vehicle : str, path or VehicleProfile
        Profile name (``configs/vehicles``), a YAML file, or a profile.
    probabilities_tif : path, optional
        Multi-band probability raster (one band per class) on the same grid, for expected cost.
    dtm_tif : path, optional
        Ground elevation raster on the same grid, for the slope limit (when no geometry layer is used).
    geometry_tif : path, optional
        Geometry raster (``geometry.tif`` of ``aerialmap classify``) on the same grid: cells it says the
        vehicle cannot enter are impassable whatever their class.
    siblings : bool
        Use ``probabilities.tif``, ``dtm.tif`` and ``geometry.tif`` found beside the class raster for the
        inputs not given (:func:`sibling_inputs`).
    use_probabilities, use_geometry : bool
        False: use no probabilities (price the most probable class) / no geometry layer, given or found.
    overwrite : bool
        Replace existing outputs; without it an existing ``out_tif`` or preview is an error.
    preview : bool
        Also write ``<out>.png``.
    windowed : bool, optional
        Price the class raster window by window over its stored tiles and write a sparse cost raster
        (:func:`window_plan`). Unset (the default): when the class raster is a sparse tiled GeoTIFF
        (``aerialmap classify`` by work units) or the whole raster would not fit the memory; false: always
        the whole raster.

    Raises
    ------
    OutputExistsError
        An output exists and ``overwrite`` is false.
    """
    from ..io.raster import read_class_raster, read_probability_raster, read_raster, write_cost_map

    profile = vehicle if isinstance(vehicle, VehicleProfile) else load_vehicle(vehicle)
    out = Path(out_tif)
    png = preview_path(out) if preview else None
    for p in (out, png):
        if p is not None and p.is_dir():
            raise OutputPathError(f"{p} is a folder; give the name of the cost GeoTIFF to write (e.g. "
                                  f"{p / 'cost.tif'})")
        if p is not None and p.exists() and not overwrite:
            raise OutputExistsError(f"{p} exists; pass --overwrite to replace it or choose another --out")
    require_file(classes_tif, "class raster")
    found = sibling_inputs(classes_tif, probabilities=use_probabilities, geometry=use_geometry) if siblings else {}
    probabilities_tif = (probabilities_tif or found.get("probabilities")) if use_probabilities else None
    geometry_tif = (geometry_tif or found.get("geometry")) if use_geometry else None
    dtm_tif = dtm_tif or found.get("dtm")
    inputs = {k: Path(v) for k, v in (("probabilities", probabilities_tif), ("dtm", dtm_tif),
                                      ("geometry", geometry_tif)) if v is not None}
    plan = window_plan(classes_tif, inputs, windowed=windowed)
    if plan is not None:
        return _costmap_by_windows(classes_tif, out, png, profile, inputs, plan)
    classes, grid, names, _meta = read_class_raster(classes_tif)

    probabilities = None
    if probabilities_tif is not None:
        prob, pgrid, pnames = read_probability_raster(require_file(probabilities_tif, "probability raster"))
        _same_grid(grid, pgrid, "probability raster", probabilities_tif)
        if pnames and list(pnames) != list(names):
            raise InputError(f"probability raster {probabilities_tif} has classes {pnames}, the class raster "
                             f"has {names}; give the probabilities written with this class raster")
        if prob.shape[-1] != len(names):
            raise InputError(f"probability raster {probabilities_tif} has {prob.shape[-1]} bands, expected "
                             f"one per class ({len(names)})")
        probabilities = prob
    dtm = None
    if dtm_tif is not None:
        z, zgrid, zmeta = read_raster(require_file(dtm_tif, "DTM raster"))
        _same_grid(grid, zgrid, "DTM raster", dtm_tif)
        dtm = z.astype(np.float64)
        if zmeta["nodata"] is not None:
            dtm[z == zmeta["nodata"]] = np.nan

    layer = None
    if geometry_tif is not None:
        from ..io.raster import read_geometry_raster

        bands, ggrid, gnames, edges, _t = read_geometry_raster(require_file(geometry_tif, "geometry raster"))
        _same_grid(grid, ggrid, "geometry raster", geometry_tif)
        layer = TerrainLayer(grid, bands, gnames, edges)
    if layer is not None or profile.max_slope_deg is None:
        inputs.pop("dtm", None)  # not used: the geometry layer's slope band serves the slope limit
    cost, geo = cost_and_geometry(classes, names, profile, cell_size=grid.cell_size,
                                  probabilities=probabilities, dtm=dtm, geometry=layer)
    write_cost_map(out, cost, grid, vehicle=profile, class_names=names, classes_file=classes_tif,
                   tags={f"{k}_file": v.name for k, v in inputs.items()})
    if png is not None:
        from ..io.preview import cost_preview

        cost_preview(png, cost, title=f"cost ({profile.name})")
    finite = np.isfinite(cost)
    res = CostmapResult(cost_tif=out, preview_png=png, vehicle=profile.name,
                        impassable_fraction=float(np.isposinf(cost).mean()) if cost.size else 0.0,
                        nodata_fraction=float(np.isnan(cost).mean()) if cost.size else 0.0,
                        mean_cost=float(cost[finite].mean()) if finite.any() else float("nan"),
                        inputs=inputs,
                        geometry_fraction=float(geo.mean()) if geo is not None and cost.size else 0.0)
    log.info("cost map %s for %s: %.1f%% impassable, %.1f%% no data", out, profile.name,
             100 * res.impassable_fraction, 100 * res.nodata_fraction)
    return res


# ---------------------------------------------------------------------------------------------- by windows
#: estimated bytes per cell of pricing a whole class raster at once: the classes and the float64 cost with
#: its temporaries, plus per probability band and per geometry band (reads, float64 copies, rule masks)
COSTMAP_BYTES_PER_CELL = 64
COSTMAP_BYTES_PER_PROBABILITY = 24
COSTMAP_BYTES_PER_GEOMETRY_BAND = 16
WINDOW_BLOCKS = 8  # stored blocks side by side in one window (one block row)


@dataclass(frozen=True)
class WindowPlan:
    """The windows of a windowed costmap: the class raster's grid, its block shape and stored blocks."""

    grid: object
    block: tuple[int, int]
    stored: np.ndarray  # (block rows, block cols) bool
    reason: str

    def cores(self) -> list[tuple[slice, slice]]:
        """Core windows: runs of up to WINDOW_BLOCKS stored blocks along each block row, clipped to the grid."""
        by, bx = self.block
        rows, cols = self.grid.shape
        out = []
        for i in range(self.stored.shape[0]):
            js = np.flatnonzero(self.stored[i])
            if not js.size:
                continue
            runs = np.split(js, np.flatnonzero(np.diff(js) > 1) + 1)
            for run in runs:
                for k in range(0, len(run), WINDOW_BLOCKS):
                    part = run[k:k + WINDOW_BLOCKS]
                    out.append((slice(i * by, min((i + 1) * by, rows)),
                                slice(int(part[0]) * bx, min((int(part[-1]) + 1) * bx, cols))))
        return out


def _whole_bytes(grid, inputs: dict[str, Path], n_classes: int, n_geometry: int) -> int:
    per = COSTMAP_BYTES_PER_CELL
    if "probabilities" in inputs:
        per += COSTMAP_BYTES_PER_PROBABILITY * n_classes
    if "geometry" in inputs:
        per += COSTMAP_BYTES_PER_GEOMETRY_BAND * n_geometry
    if "dtm" in inputs:
        per += 12
    return grid.rows * grid.cols * per


def window_plan(classes_tif, inputs: dict[str, Path], *, windowed: bool | None = None) -> WindowPlan | None:
    """Whether to price a class raster window by window, and its windows (``None``: the whole raster).

    By windows when ``windowed`` is true, or, unset, when the class raster is a tiled GeoTIFF that does not
    store all its tiles (the sparse rasters of ``aerialmap classify`` by work units: the blocks are found from
    the TIFF's block offsets, without reading a cell) or when pricing it whole would need more memory than is
    available (:data:`COSTMAP_BYTES_PER_CELL`, :func:`aerialmap.util.available_memory`).
    """
    from ..io.raster import SPARSE_BLOCK, open_raster_windows, stored_blocks
    from ..util import available_memory

    if windowed is False:
        return None
    with open_raster_windows(classes_tif) as r:
        grid, names = r.grid, (r.tags.get("classes") or "").split(",")
    n_geo = 0
    if "geometry" in inputs and inputs["geometry"].is_file():
        with open_raster_windows(inputs["geometry"]) as g:
            n_geo = g.count
    blocks = stored_blocks(classes_tif)
    if blocks is None:
        block, stored = (SPARSE_BLOCK, SPARSE_BLOCK), None
    else:
        block, stored = blocks
    sparse = stored is not None and not stored.all()
    need = _whole_bytes(grid, inputs, len(names), n_geo)
    large = need > available_memory()
    if not (windowed or sparse or large):
        return None
    if stored is None:
        stored = np.ones((-(-grid.rows // block[0]), -(-grid.cols // block[1])), dtype=bool)
    reason = "sparse tiled class raster" if sparse else ("too large to price whole" if large else "asked")
    return WindowPlan(grid, block, stored, reason)


def _sub(grid, rows: slice, cols: slice):
    from ..grid import Grid

    return Grid(grid.col0 + cols.start, grid.row0 - rows.start, rows.stop - rows.start, cols.stop - cols.start,
                grid.cell_size, grid.crs)


def _costmap_by_windows(classes_tif, out: Path, png: Path | None, profile: VehicleProfile,
                        inputs: dict[str, Path], plan: WindowPlan) -> CostmapResult:
    """:func:`costmap_tool` window by window: each core window of stored class blocks is priced from its
    inputs padded by :func:`aerialmap.cost.cost_reach_cells` (so its cost is the whole raster's) and written
    into a sparse cost raster (:func:`aerialmap.io.raster.open_sparse_cost_map`); tiles not stored in the
    class raster are not stored in the cost raster either (they read as no data)."""
    from contextlib import ExitStack

    from ..cost import cost_reach_cells
    from ..io.raster import geometry_header, open_raster_windows, open_sparse_cost_map, windowed_io

    grid = plan.grid
    with ExitStack() as stack:
        stack.enter_context(windowed_io())
        rc = stack.enter_context(open_raster_windows(classes_tif))
        names = rc.tags.get("classes")
        if not names:
            raise InputError(f"{classes_tif} has no 'classes' metadata; is it a class raster written by "
                             f"aerialmap?")
        names = names.split(",")
        rp = rd = rg = None
        if "probabilities" in inputs:
            rp = stack.enter_context(open_raster_windows(require_file(inputs["probabilities"],
                                                                      "probability raster")))
            _same_grid(grid, rp.grid, "probability raster", rp.path)
            pt = rp.tags.get("classes")
            pnames = pt.split(",") if pt else [d or f"class_{i}" for i, d in enumerate(rp.descriptions)]
            if pnames and list(pnames) != list(names):
                raise InputError(f"probability raster {rp.path} has classes {pnames}, the class raster has "
                                 f"{names}; give the probabilities written with this class raster")
            if rp.count != len(names):
                raise InputError(f"probability raster {rp.path} has {rp.count} bands, expected one per class "
                                 f"({len(names)})")
        gnames = edges = None
        if "geometry" in inputs:
            rg = stack.enter_context(open_raster_windows(require_file(inputs["geometry"], "geometry raster")))
            _same_grid(grid, rg.grid, "geometry raster", rg.path)
            gnames, edges = geometry_header(rg.path, rg.tags, rg.count)
        if "dtm" in inputs:
            if rg is None and profile.max_slope_deg is not None:
                rd = stack.enter_context(open_raster_windows(require_file(inputs["dtm"], "DTM raster")))
                _same_grid(grid, rd.grid, "DTM raster", rd.path)
            else:
                inputs.pop("dtm")  # not used: the geometry layer's slope band serves the slope limit
        pad = cost_reach_cells(profile, cell_size=grid.cell_size, geometry=rg is not None, dtm=rd is not None)
        step = max(1, -(-max(grid.shape) // 640))  # the preview's thinning (io.preview.thinned, 640 px)
        thin = np.full((-(-grid.rows // step), -(-grid.cols // step)), np.nan) if png is not None else None
        n = n_inf = n_nan = n_geo = 0
        total = 0.0
        w = stack.enter_context(open_sparse_cost_map(out, grid, vehicle=profile, class_names=names,
                                                     classes_file=classes_tif,
                                                     tags={f"{k}_file": v.name for k, v in inputs.items()}))
        cores = plan.cores()
        for rs, cs in cores:
            prs = slice(max(0, rs.start - pad), min(grid.rows, rs.stop + pad))
            pcs = slice(max(0, cs.start - pad), min(grid.cols, cs.stop + pad))
            raw = rc.read(prs, pcs)[0]
            cls = raw.astype(np.int16)
            if rc.nodata is not None:
                cls[raw == rc.nodata] = -1
            prob = dtm = layer = None
            if rp is not None:
                p = rp.read(prs, pcs).astype(np.float64)
                if rp.nodata is not None and not np.isnan(rp.nodata):
                    p[p == rp.nodata] = np.nan
                prob = np.moveaxis(p, 0, -1)
            if rd is not None:
                z = rd.read(prs, pcs)[0]
                dtm = z.astype(np.float64)
                if rd.nodata is not None:
                    dtm[z == rd.nodata] = np.nan
            if rg is not None:
                b = rg.read(prs, pcs).astype(np.float32, copy=False)
                layer = TerrainLayer(_sub(grid, prs, pcs), np.ascontiguousarray(np.moveaxis(b, 0, -1)),
                                     gnames, edges)
            cost, geo = cost_and_geometry(cls, names, profile, cell_size=grid.cell_size, probabilities=prob,
                                          dtm=dtm, geometry=layer)
            lr = slice(rs.start - prs.start, rs.stop - prs.start)
            lc = slice(cs.start - pcs.start, cs.stop - pcs.start)
            core = cost[lr, lc]
            w.write(core, rs, cs)
            n += core.size
            n_inf += int(np.isposinf(core).sum())
            n_nan += int(np.isnan(core).sum())
            fin = core[np.isfinite(core)]
            total += float(fin.sum())
            if geo is not None:
                n_geo += int(geo[lr, lc].sum())
            if thin is not None:
                first_r, first_c = -(-rs.start // step) * step, -(-cs.start // step) * step
                if first_r < rs.stop and first_c < cs.stop:
                    thin[first_r // step:-(-rs.stop // step), first_c // step:-(-cs.stop // step)] = \
                        core[first_r - rs.start::step, first_c - cs.start::step]
    if png is not None:
        from ..io.preview import cost_preview

        cost_preview(png, thin, title=f"cost ({profile.name})")
    n_fin = n - n_inf - n_nan
    res = CostmapResult(cost_tif=out, preview_png=png, vehicle=profile.name,
                        impassable_fraction=n_inf / n if n else 0.0, nodata_fraction=n_nan / n if n else 0.0,
                        mean_cost=total / n_fin if n_fin else float("nan"), inputs=inputs,
                        geometry_fraction=n_geo / n if n and rg is not None else 0.0, windows=len(cores),
                        stored_cells=n)
    log.info("cost map %s for %s by %d windows (%s, %s stored cells of %s): %.1f%% impassable, %.1f%% no data",
             out, profile.name, len(cores), plan.reason, f"{n:,}", f"{grid.size:,}",
             100 * res.impassable_fraction, 100 * res.nodata_fraction)
    return res
