"""Mosaics of per-tile rasters: a GDAL VRT over the tiles and one cloud-optimised GeoTIFF made from it (the
geometry layer: the VRT only, :data:`VRT_ONLY`).

Every tile raster of a job is on the same global lattice (:mod:`aerialmap.grid`), so the VRT is a plain
placement of each tile at its offset; tiles that share a boundary cell hold the same value there (each was
computed with a halo), and sources are ``ComplexSource`` with their nodata, so a tile's empty cells never
hide a neighbour's values. The COG is written by GDAL from the VRT block by block (memory stays bounded
by GDAL's block cache, not by the survey size) under a temporary name, then renamed.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING
from xml.sax.saxutils import escape, quoteattr

import rasterio
import rasterio.shutil

from ..errors import InputError
from ..grid import Grid
from ..io.raster import cog_options
from ..util import atomic_path, write_json_atomic, write_text_atomic
from .report import TileRecord

if TYPE_CHECKING:
    from .tilework import TileTask

log = logging.getLogger(__name__)

_GDAL_TYPES = {"uint8": "Byte", "int8": "Int8", "uint16": "UInt16", "int16": "Int16", "uint32": "UInt32",
               "int32": "Int32", "float32": "Float32", "float64": "Float64"}
PER_TILE_TAGS = ("source", "tile", "model")


def _fmt(v: float) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return repr(float(v))


def _source_meta(path: Path, full: bool = True) -> dict:
    """A tile raster's grid, dtype, band count and nodata; with ``full`` also its CRS (as WKT, in the grid),
    tags, colour map and band descriptions, which the VRT takes from its first source only (exporting each
    source's CRS as WKT cost a third of a 120-tile VRT's time)."""
    with rasterio.open(path) as src:
        meta = {"grid": Grid.from_transform(src.transform, (src.height, src.width),
                                            src.crs.to_wkt() if full and src.crs else None),
                "dtype": src.dtypes[0], "count": src.count, "nodata": src.nodata}
        if full:
            try:
                cmap = src.colormap(1)
            except ValueError:
                cmap = None
            meta.update(tags=src.tags(), colormap=cmap, descriptions=list(src.descriptions))
        return meta


def build_vrt(sources: list[str | Path], out_vrt: str | Path) -> Path:
    """Write a VRT mosaic of rasters on one lattice (same CRS, cell size, dtype and band count).

    Parameters
    ----------
    sources : list of path
        Per-tile rasters; later ones are drawn over earlier ones where both have data.
    out_vrt : path
        The VRT to write (atomically); sources are referenced relative to it.

    Returns
    -------
    Path of the VRT.
    """
    if not sources:
        raise InputError("no tile rasters to mosaic; every tile failed (see the run report)")
    out = Path(out_vrt)
    metas = [_source_meta(Path(s), full=i == 0) for i, s in enumerate(sources)]
    first = metas[0]
    for s, m in zip(sources, metas, strict=True):
        if m["dtype"] != first["dtype"] or m["count"] != first["count"]:
            raise InputError(f"{s} has {m['count']} band(s) of {m['dtype']}, the first tile "
                             f"{first['count']} of {first['dtype']}; tile rasters of a mosaic must match")
        if abs(m["grid"].cell_size - first["grid"].cell_size) > 1e-9:
            raise InputError(f"{s} has cells of {m['grid'].cell_size} m, the first tile "
                             f"{first['grid'].cell_size} m; tile rasters of a mosaic must match")
    union = metas[0]["grid"]
    for m in metas[1:]:
        union = union.union(m["grid"])
    dtype = _GDAL_TYPES.get(first["dtype"])
    if dtype is None:
        raise InputError(f"cannot mosaic rasters of type {first['dtype']}")
    lines = [f'<VRTDataset rasterXSize="{union.cols}" rasterYSize="{union.rows}">']
    if first["grid"].crs:
        lines.append(f'  <SRS dataAxisToSRSAxisMapping="1,2">{escape(first["grid"].crs)}</SRS>')
    t = union.transform
    gt = ", ".join(_fmt(v) for v in (t.c, t.a, 0.0, t.f, 0.0, t.e))
    lines.append(f"  <GeoTransform>{gt}</GeoTransform>")
    tags = {k: v for k, v in first["tags"].items() if k not in PER_TILE_TAGS}
    if tags:
        lines.append("  <Metadata>")
        lines += [f"    <MDI key={quoteattr(k)}>{escape(v)}</MDI>" for k, v in tags.items()]
        lines.append("  </Metadata>")
    rel_base = out.resolve().parent
    # each source's path and place once (not once per band: 17 bands of 120 tiles resolved 2040 paths)
    placed = []
    for s, m in zip(sources, metas, strict=True):
        g = m["grid"]
        rs, cs = g.window_in(union)
        placed.append((escape(os.path.relpath(Path(s).resolve(), rel_base)), g, rs, cs, m["nodata"]))
    for band in range(1, first["count"] + 1):
        lines.append(f'  <VRTRasterBand dataType="{dtype}" band="{band}">')
        if first["nodata"] is not None:
            lines.append(f"    <NoDataValue>{_fmt(first['nodata'])}</NoDataValue>")
        desc = first["descriptions"][band - 1] if band - 1 < len(first["descriptions"]) else None
        if desc:
            lines.append(f"    <Description>{escape(desc)}</Description>")
        if band == 1 and first["colormap"]:
            lines.append("    <ColorInterp>Palette</ColorInterp>")
            lines.append("    <ColorTable>")
            cmap = first["colormap"]
            for i in range(max(cmap) + 1):
                r, g, b, a = cmap.get(i, (0, 0, 0, 0))
                lines.append(f'      <Entry c1="{r}" c2="{g}" c3="{b}" c4="{a}"/>')
            lines.append("    </ColorTable>")
        for rel, g, rs, cs, nodata in placed:
            lines.append("    <ComplexSource>")
            lines.append(f'      <SourceFilename relativeToVRT="1">{rel}</SourceFilename>')
            lines.append(f"      <SourceBand>{band}</SourceBand>")
            lines.append(f'      <SrcRect xOff="0" yOff="0" xSize="{g.cols}" ySize="{g.rows}"/>')
            lines.append(f'      <DstRect xOff="{cs.start}" yOff="{rs.start}" xSize="{g.cols}" '
                         f'ySize="{g.rows}"/>')
            if nodata is not None:
                lines.append(f"      <NODATA>{_fmt(nodata)}</NODATA>")
            lines.append("    </ComplexSource>")
        lines.append("  </VRTRasterBand>")
    lines.append("</VRTDataset>")
    return write_text_atomic(out, "\n".join(lines) + "\n")


CHUNK = 1024  # rows and columns of the mosaic composed at a time (memory: one chunk of every band)


def _chunks(height: int, width: int):
    """``(row, col, rows, cols)`` of the mosaic's chunks in the order they are written (row-major, on the
    256-cell blocks, so each write fills whole blocks)."""
    for r in range(0, height, CHUNK):
        for c in range(0, width, CHUNK):
            yield r, c, min(CHUNK, height - r), min(CHUNK, width - c)


def _overlaps(place, r: int, c: int, h: int, w: int) -> bool:
    xoff, yoff, xs, ys = place
    return max(r, yoff) < min(r + h, yoff + ys) and max(c, xoff) < min(c + w, xoff + xs)


def _compose(dst, sources, r: int, c: int, h: int, w: int, nodata, dtype, count: int) -> None:
    """One chunk of the mosaic from its sources, drawn in their order (later sources over earlier ones
    where they have data, as the VRT's ``ComplexSource`` entries); all bands of a source window read at
    once (the VRT would read every source once per band)."""
    import numpy as np
    from rasterio.windows import Window

    buf = np.full((count, h, w), nodata if nodata is not None else 0, dtype=dtype)
    isnan = isinstance(nodata, float) and math.isnan(nodata)
    for path, (xoff, yoff, xs, ys) in sources:
        r0, r1 = max(r, yoff), min(r + h, yoff + ys)
        c0, c1 = max(c, xoff), min(c + w, xoff + xs)
        if r0 >= r1 or c0 >= c1:
            continue
        with rasterio.open(path) as t:
            if (t.height, t.width) != (ys, xs):
                raise InputError(f"{path} has {t.height} x {t.width} cells, its mosaic entry {ys} x {xs}")
            part = t.read(window=Window(c0 - xoff, r0 - yoff, c1 - c0, r1 - r0))
        view = buf[:, r0 - r:r1 - r, c0 - c:c1 - c]
        if nodata is None:
            view[...] = part
        else:
            has = ~np.isnan(part) if isnan else part != nodata
            view[has] = part[has]
    dst.write(buf, window=Window(c, r, w, h))


def _copy_strips(src, dst) -> None:
    """The VRT's mosaic into ``dst`` chunk by chunk (:func:`_chunks`), read from its sources directly."""
    import numpy as np

    sources = _vrt_sources(src)
    dtype = np.dtype(src.dtypes[0])
    for r, c, h, w in _chunks(src.height, src.width):
        _compose(dst, [s for s in sources if _overlaps(s[1], r, c, h, w)], r, c, h, w, src.nodata, dtype,
                 src.count)


def _vrt_sources(src) -> list[tuple[str, tuple[int, int, int, int]]]:
    """``(path, (x offset, y offset, width, height))`` of the sources of band 1 of a VRT made by
    :func:`build_vrt`, in its order."""
    import xml.etree.ElementTree as ET

    root = ET.parse(src.name).getroot()
    base = Path(src.name).parent
    out = []
    for cs in root.find("VRTRasterBand").findall("ComplexSource"):
        fn = cs.find("SourceFilename")
        path = base / fn.text if fn.get("relativeToVRT") == "1" else Path(fn.text)
        d = cs.find("DstRect")
        out.append((str(path), tuple(int(float(d.get(k))) for k in ("xOff", "yOff", "xSize", "ySize"))))
    return out


def _profile(src, **opts) -> dict:
    return dict(width=src.width, height=src.height, count=src.count, dtype=src.dtypes[0], crs=src.crs,
                transform=src.transform, nodata=src.nodata, tiled=True, blockxsize=256, blockysize=256, **opts)


def _copy_style(src, dst) -> None:
    dst.update_tags(**src.tags())
    for i, d in enumerate(src.descriptions):
        if d:
            dst.set_band_description(i + 1, d)
    try:
        dst.write_colormap(1, src.colormap(1))
    except ValueError:
        pass


def vrt_to_cog(vrt: str | Path, out_tif: str | Path, *, resampling: str = "nearest") -> Path:
    """One cloud-optimised GeoTIFF from a VRT mosaic, atomically (:func:`aerialmap.io.raster.cog_options`).

    Staged as the tile rasters are (``aerialmap.io.raster.write_raster``): the VRT is read strip by strip
    into an uncompressed tiled GeoTIFF beside the output, which gets its overviews, then one copy
    compresses it into the cloud-optimised layout. The COG driver reading the VRT itself compresses its
    overviews into a temporary file and decompresses them again, and reads every source once per band:
    several times slower (measured: 65 s against 4 s for the 17-band geometry mosaic of 1 M points).
    Memory: one chunk of ``CHUNK`` x ``CHUNK`` cells of every band and GDAL's block cache.
    """
    import tempfile

    from rasterio.enums import Resampling

    from ..io.raster import overview_factors

    out = Path(out_tif)
    out.parent.mkdir(parents=True, exist_ok=True)
    # named as atomic_path names its files, so a killed run's stage is removed by the next run
    fd, name = tempfile.mkstemp(prefix=f".{out.stem}_stage.", suffix=".part.tif", dir=out.parent)
    os.close(fd)
    stage = Path(name)
    try:
        with rasterio.open(vrt) as src:
            with rasterio.open(stage, "w", driver="GTiff", BIGTIFF="IF_SAFER", **_profile(src)) as dst:
                _copy_strips(src, dst)
                _copy_style(src, dst)
                factors = overview_factors((src.height, src.width), 256)
                if factors:
                    dst.build_overviews(factors, Resampling[resampling])
            with atomic_path(out) as tmp:
                rasterio.shutil.copy(str(stage), str(tmp), driver="COG", overviews="FORCE_USE_EXISTING",
                                     **cog_options(src.dtypes[0]))
    finally:
        stage.unlink(missing_ok=True)
    return out


def mosaic(sources: list[str | Path], out_dir: str | Path, name: str, *, resampling: str = "nearest",
           cog: bool = True) -> tuple[Path, Path | None]:
    """``<out_dir>/<name>.vrt`` over the per-tile rasters and, with ``cog``, ``<out_dir>/<name>.tif``, a COG
    made from it (``cog=False``: the VRT only, and no TIFF: an older one is removed)."""
    out = Path(out_dir)
    vrt = build_vrt(sources, out / f"{name}.vrt")
    tif = None
    if cog:
        tif = vrt_to_cog(vrt, out / f"{name}.tif", resampling=resampling)
    else:
        (out / f"{name}.tif").unlink(missing_ok=True)  # an older format's copy would now be stale
    log.info("mosaic %s of %d tiles", tif or vrt, len(sources))
    return vrt, tif


def mosaic_preview(classes_tif: str | Path, out_png: str | Path, class_names: list[str],
                   class_colors: list[str], *, title: str = "classes", side: int = 640) -> Path:
    """The PNG preview of a class mosaic, as ``aerialmap classify`` draws one for a single tile.

    The mosaic is read decimated (nearest, from its overviews) to about ``side`` cells on its longest
    side, so memory stays small whatever the survey size.
    """
    import numpy as np
    from rasterio.enums import Resampling

    from ..io.preview import class_preview
    from ..io.raster import CLASS_NODATA

    with rasterio.open(classes_tif) as src:
        step = max(1, -(-max(src.height, src.width) // side))
        shape = (-(-src.height // step), -(-src.width // step))
        data = src.read(1, out_shape=shape, resampling=Resampling.nearest)
    classes = data.astype(np.int16)
    classes[data == CLASS_NODATA] = -1
    return class_preview(out_png, classes, class_names, class_colors, title=title, side=side)


# ---------------------------------------------------------------------------------------------- a run's mosaics
# how mosaics are written (creation options, tags); in the mosaic sidecar, so older mosaics are rebuilt
MOSAIC_FORMAT = 4  # 4: staged COGs; the geometry mosaic a VRT only (VRT_ONLY)

# mosaics made as a VRT over the tiles only, without a GeoTIFF copy: the geometry layer (17 float bands, an
# analysis layer read by costmap and GDAL, not a picture) was 90 % of a run's bytes, and copying it cost
# 1.5-2 CPU s per 5 M points (its tiles decompressed, compressed again), the largest part of what a run over
# tiles paid beyond classify of the merged file (docs/batch.md, issue 19)
VRT_ONLY = ("geometry",)


def mosaic_kinds(*, cost: bool, probabilities: bool, dtm: bool, geometry: bool = False) -> dict[str, str]:
    """The mosaics of a batch and their overview resampling: classes, then cost, probabilities, DTM,
    geometry."""
    kinds = {"classes": "nearest"}
    if cost:
        kinds["cost"] = "nearest"
    if probabilities:
        kinds["probabilities"] = "average"
    if dtm:
        kinds["dtm"] = "average"
    if geometry:
        kinds["geometry"] = "average"
    return kinds


def _tiles_lost(previous: dict | None, done: list[TileTask], failed: set[str]) -> list[str]:
    """Tiles of the previous mosaic that failed this time (a rebuilt mosaic would have holes there)."""
    if not isinstance(previous, dict) or "tiles" not in previous:  # none, or an older sidecar's entry
        return []
    now = {t.tile.name for t in done}
    return sorted(n for n, _k in previous.get("tiles", []) if n not in now and n in failed)


def build_mosaics(tasks: list[TileTask], records: list[TileRecord], out_dir: Path, kinds: dict[str, str],
                  kept: list[str] | None = None, *, force: bool = False) -> dict[str, str]:
    """VRT + COG per output kind over the finished tiles (a VRT only for :data:`VRT_ONLY`); skipped when
    its sidecar shows nothing changed (``force``: made again all the same, as ``--force`` recomputes
    everything). Returns the report's outputs: ``<kind>_vrt`` and ``<kind>_mosaic`` (the COG).

    A mosaic that holds a tile which failed in this run is kept as it is (a rebuilt one would have a hole
    there): one line per such mosaic is appended to ``kept``.
    """
    kept = [] if kept is None else kept
    failed = {r.name for r in records if r.status in ("error", "bad")}
    good = {r.name for r in records if r.status in ("ok", "skipped")}
    done = [t for t in tasks if t.tile.name in good]
    side = out_dir / ".mosaic.json"
    try:
        previous = json.loads(side.read_text())
    except (OSError, ValueError):
        previous = {}
    state = dict(previous)
    outputs: dict[str, str] = {}
    todo: list[tuple[str, list[Path], str, dict]] = []
    for kind, resampling in kinds.items():
        srcs = [t.outputs()[kind] for t in done if kind in t.outputs()]
        srcs = [p for p in srcs if p.is_file()]
        if not srcs:
            continue
        key = {"format": MOSAIC_FORMAT, "tiles": [[t.tile.name, t.key] for t in done]}
        vrt, tif = out_dir / f"{kind}.vrt", out_dir / f"{kind}.tif"
        names = {f"{kind}_vrt": str(vrt)} if kind in VRT_ONLY else {f"{kind}_vrt": str(vrt),
                                                                     f"{kind}_mosaic": str(tif)}
        whole = vrt.is_file() and (kind in VRT_ONLY or tif.is_file())
        lost = _tiles_lost(previous.get(kind), done, failed)
        if lost and whole:
            # never replace a mosaic with one that has holes where tiles failed this time
            kept.append(f"{kind} mosaic kept as it was: rebuilt now it would lose tile(s) "
                        f"{', '.join(lost[:5])}, which failed; fix them and run again")
            outputs.update(names)
            continue
        if force or previous.get(kind) != key or not whole:
            todo.append((kind, srcs, resampling, key))
        outputs.update(names)
    # the kinds are made side by side (GDAL compresses without the GIL); each is recorded when done
    from concurrent.futures import ThreadPoolExecutor

    def make(kind: str, srcs: list[Path], resampling: str) -> None:
        mosaic(srcs, out_dir, kind, resampling=resampling, cog=kind not in VRT_ONLY)

    with ThreadPoolExecutor(max_workers=max(1, min(len(todo), os.cpu_count() or 1))) as pool:
        futures = [(kind, key, pool.submit(make, kind, srcs, resampling)) for kind, srcs, resampling, key in todo]
        for kind, key, fut in futures:
            fut.result()
            state[kind] = key
            write_json_atomic(side, state)
    return outputs

