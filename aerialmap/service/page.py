"""The operator page (``GET /``) and the PNG renderings of the maps it shows.

The page is static (``aerialmap/service/static``: HTML, plain JavaScript and a canvas, nothing fetched from
the internet) and talks to the API like any client. Renderings are read from the cloud-optimised GeoTIFFs'
internal overviews at the requested size, so a 4000 x 4000 map is a ~1000-pixel image read, not a full one.
"""

from __future__ import annotations

import asyncio
import io
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Literal

import numpy as np
from fastapi import FastAPI, Query
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

from .catalog import MapFile, MapInfo
from .errors import ERROR_RESPONSES
from .sessions import Service
from .worker import FieldError

STATIC = Path(__file__).resolve().parent / "static"

# a perceptually ordered ramp (viridis, 9 stops) for cost per metre, cheap to expensive
_RAMP = np.array([[68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141], [39, 173, 129],
                  [92, 200, 99], [170, 220, 50], [253, 231, 37]], dtype=np.float64)
IMPASSABLE_RGBA = (0, 0, 0, 255)


def ramp_colors() -> list[str]:
    return ["#{:02x}{:02x}{:02x}".format(*map(int, c)) for c in _RAMP]


def _lut(n: int = 256) -> np.ndarray:
    t = np.linspace(0, len(_RAMP) - 1, n)
    i = np.minimum(t.astype(int), len(_RAMP) - 2)
    f = (t - i)[:, None]
    return np.round(_RAMP[i] * (1 - f) + _RAMP[i + 1] * f).astype(np.uint8)


_COST_LUT = _lut()


def _out_shape(rows: int, cols: int, max_px: int, overviews: list[int] | None = None) -> tuple[int, int]:
    """Output size at most ``max_px`` on the longer side; an internal overview's own size when one is at
    least three quarters of ``max_px`` (read as stored, no resampling)."""
    k = max(rows, cols) / max_px
    if k <= 1:
        return rows, cols
    for f in sorted(overviews or [], reverse=True):
        if f >= k and max(rows, cols) / f >= 0.75 * max_px:
            return -(-rows // f), -(-cols // f)
    return max(1, round(rows / k)), max(1, round(cols / k))


def render_cost(path: Path, max_px: int) -> tuple[bytes, dict]:
    """PNG (RGBA) of a cost map at most ``max_px`` on its longer side and its colour scale."""
    import rasterio
    from rasterio.enums import Resampling

    from ..io.raster import COST_IMPASSABLE_ON_DISK

    with rasterio.open(path) as src:
        shape = _out_shape(src.height, src.width, max_px, src.overviews(1))
        data = src.read(1, out_shape=shape, resampling=Resampling.nearest)
        nodata = src.nodata
        imp = float(src.tags().get("impassable_value", COST_IMPASSABLE_ON_DISK))
    impassable = data == imp
    missing = (data == nodata) if nodata is not None else np.zeros(data.shape, bool)
    missing |= ~np.isfinite(data)
    valid = ~impassable & ~missing
    vmin, vmax = (float(data[valid].min()), float(data[valid].max())) if valid.any() else (0.0, 1.0)
    span = vmax - vmin if vmax > vmin else 1.0
    idx = np.zeros(data.shape, dtype=np.intp)
    idx[valid] = np.clip((data[valid] - vmin) / span * 255, 0, 255).astype(np.intp)
    rgba = np.zeros(data.shape + (4,), dtype=np.uint8)
    rgba[..., :3] = _COST_LUT[idx]
    rgba[..., 3] = 255
    rgba[impassable] = IMPASSABLE_RGBA
    rgba[missing] = 0
    return _png(rgba), {"vmin": vmin, "vmax": vmax, "width": shape[1], "height": shape[0]}


def render_classes(path: Path, max_px: int) -> tuple[bytes, dict]:
    """PNG (RGBA) of a class raster in its colour table; unknown cells transparent."""
    import rasterio
    from rasterio.enums import Resampling

    with rasterio.open(path) as src:
        shape = _out_shape(src.height, src.width, max_px, src.overviews(1))
        data = src.read(1, out_shape=shape, resampling=Resampling.nearest)
        try:
            cmap = src.colormap(1)
        except ValueError:
            cmap = {}
        nodata = src.nodata
    lut = np.zeros((256, 4), dtype=np.uint8)
    for k, c in cmap.items():
        lut[k] = c
    if nodata is not None:
        lut[int(nodata)] = 0
    return _png(lut[data]), {"width": shape[1], "height": shape[0]}


def _png(rgba: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgba, mode="RGBA").save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


class _RenderCache:
    """Last renderings by (file version, layer, size); a changed file is a new key."""

    def __init__(self, size: int = 32) -> None:
        self._items: OrderedDict[tuple, tuple[bytes, dict]] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()

    def get(self, file: MapFile, layer: str, max_px: int) -> tuple[bytes, dict]:
        key = (file, layer, max_px)
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        out = (render_cost if layer == "cost" else render_classes)(file.path, max_px)
        with self._lock:
            self._items[key] = out
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return out


class ClassEntry(BaseModel):
    name: str
    color: str


class CostScale(BaseModel):
    vmin: float
    vmax: float
    colors: list[str]
    impassable: str
    units: str


class Legend(BaseModel):
    map: str
    classes: list[ClassEntry]
    cost: CostScale


def add_page_routes(app: FastAPI, svc: Service) -> None:
    """``GET /`` (the page), ``/static/*`` (its assets) and the rendering routes under ``/v1/maps/{id}``."""
    cache = _RenderCache()
    max_allowed = svc.settings.preview_max_px

    async def rendering(info: MapInfo, f: MapFile, layer: str, max_px: int) -> tuple[bytes, dict]:
        """``cache.get``, a file deleted since the catalog listed it being an unknown map (404)."""
        from rasterio.errors import RasterioIOError

        try:
            return await asyncio.to_thread(cache.get, f, layer, max_px)
        except (RasterioIOError, FileNotFoundError):
            if f.path.exists():
                raise
            await asyncio.to_thread(svc.catalog.refresh, force=True)
            raise FieldError("map", f"unknown map {info.id!r} (its file is gone from the maps folder); "
                             "GET /v1/maps lists the maps served", "unknown_map") from None

    def layer_file(info: MapInfo, layer: str) -> MapFile:
        if layer == "cost":
            return info.file
        if info.classes is None:
            raise FieldError("layer", f"map '{info.id}' has no class raster beside it; use layer=cost",
                             "no_classes")
        return info.classes

    @app.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/v1/maps/{map_id}/render.png", responses={**ERROR_RESPONSES, 200: {"content": {"image/png": {}}}},
             response_class=Response, tags=["maps"])
    async def render(map_id: str, layer: Literal["cost", "classes"] = "cost",
                     max_px: int = Query(1024, ge=16, le=8192)) -> Response:
        """The map as a PNG at most ``max_px`` on its longer side (cost: colour ramp, black impassable,
        transparent no data; classes: the class colours, transparent unknown)."""
        if max_px > max_allowed:
            raise FieldError("max_px", f"max_px {max_px} exceeds this server's limit of {max_allowed}",
                             "invalid")
        info = await svc.map_info(map_id)
        f = layer_file(info, layer)
        png, meta = await rendering(info, f, layer, max_px)
        return Response(png, media_type="image/png", headers={
            "Cache-Control": "no-cache", "X-Image-Width": str(meta["width"]),
            "X-Image-Height": str(meta["height"])})

    @app.get("/v1/maps/{map_id}/legend", response_model=Legend, responses=ERROR_RESPONSES, tags=["maps"])
    async def legend(map_id: str, max_px: int = Query(1024, ge=16, le=8192)) -> dict:
        """Class names and colours, and the cost colour scale of the rendering of the same size."""
        info = await svc.map_info(map_id)
        _, meta = await rendering(info, info.file, "cost", min(max_px, max_allowed))
        colors = svc.catalog.class_colors(info)
        return {"map": info.id,
                "classes": [{"name": n, "color": c} for n, c in zip(info.class_names, colors, strict=False)],
                "cost": {"vmin": meta["vmin"], "vmax": meta["vmax"], "colors": ramp_colors(),
                         "impassable": "#000000", "units": "cost per metre"}}
