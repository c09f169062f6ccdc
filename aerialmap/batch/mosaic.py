"""Mosaics of per-tile rasters: a GDAL VRT over the tiles and one cloud-optimised GeoTIFF made from it.

Every tile raster of a job is on the same global lattice (:mod:`aerialmap.grid`), so the VRT is a plain
placement of each tile at its offset; tiles that share a boundary cell hold the same value there (each was
computed with a halo), and sources are ``ComplexSource`` with their nodata, so a tile's empty cells never
hide a neighbour's values. The COG is written by GDAL from the VRT block by block (memory stays bounded
by GDAL's block cache, not by the survey size) under a temporary name, then renamed.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import rasterio
import rasterio.shutil

from ..errors import InputError
from ..grid import Grid
from ..io.raster import cog_options
from ..util import atomic_path, write_text_atomic

log = logging.getLogger(__name__)

_GDAL_TYPES = {"uint8": "Byte", "int8": "Int8", "uint16": "UInt16", "int16": "Int16", "uint32": "UInt32",
               "int32": "Int32", "float32": "Float32", "float64": "Float64"}
PER_TILE_TAGS = ("source", "tile", "model")


def _fmt(v: float) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return repr(float(v))


def _source_meta(path: Path) -> dict:
    with rasterio.open(path) as src:
        try:
            cmap = src.colormap(1)
        except ValueError:
            cmap = None
        return {"grid": Grid.from_transform(src.transform, (src.height, src.width),
                                            src.crs.to_wkt() if src.crs else None),
                "dtype": src.dtypes[0], "count": src.count, "nodata": src.nodata, "tags": src.tags(),
                "colormap": cmap, "descriptions": list(src.descriptions)}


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
    metas = [_source_meta(Path(s)) for s in sources]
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
        for s, m in zip(sources, metas, strict=True):
            g = m["grid"]
            rs, cs = g.window_in(union)
            rel = os.path.relpath(Path(s).resolve(), rel_base)
            lines.append("    <ComplexSource>")
            lines.append(f'      <SourceFilename relativeToVRT="1">{escape(rel)}</SourceFilename>')
            lines.append(f"      <SourceBand>{band}</SourceBand>")
            lines.append(f'      <SrcRect xOff="0" yOff="0" xSize="{g.cols}" ySize="{g.rows}"/>')
            lines.append(f'      <DstRect xOff="{cs.start}" yOff="{rs.start}" xSize="{g.cols}" '
                         f'ySize="{g.rows}"/>')
            if m["nodata"] is not None:
                lines.append(f"      <NODATA>{_fmt(m['nodata'])}</NODATA>")
            lines.append("    </ComplexSource>")
        lines.append("  </VRTRasterBand>")
    lines.append("</VRTDataset>")
    return write_text_atomic(out, "\n".join(lines) + "\n")


def vrt_to_cog(vrt: str | Path, out_tif: str | Path, *, resampling: str = "nearest") -> Path:
    """One cloud-optimised GeoTIFF from a VRT mosaic, atomically (:func:`aerialmap.io.raster.cog_options`)."""
    out = Path(out_tif)
    with rasterio.open(vrt) as src:
        dtype = src.dtypes[0]
    with atomic_path(out) as tmp:
        rasterio.shutil.copy(str(vrt), str(tmp), driver="COG", OVERVIEW_RESAMPLING=resampling.upper(),
                             **cog_options(dtype))
    return out


def mosaic(sources: list[str | Path], out_dir: str | Path, name: str, *, resampling: str = "nearest"
           ) -> tuple[Path, Path]:
    """``<out_dir>/<name>.vrt`` and ``<out_dir>/<name>.tif`` (COG) over the per-tile rasters."""
    out = Path(out_dir)
    vrt = build_vrt(sources, out / f"{name}.vrt")
    tif = vrt_to_cog(vrt, out / f"{name}.tif", resampling=resampling)
    log.info("mosaic %s of %d tiles", tif, len(sources))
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
