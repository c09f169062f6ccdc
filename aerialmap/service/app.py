"""The planning service: a FastAPI app over a folder of cost maps (see docs/service.md).

:func:`create_app` builds the app; :func:`run_server` serves it with uvicorn. Planning runs in worker
processes (:mod:`aerialmap.service.worker`), so the event loop, ``/healthz`` included, stays responsive while
routes are computed. Every bad request is answered with a 4xx and a JSON body
``{"error": code, "field": name, "message": text}``; unexpected failures give a 500 with no traceback.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import re
import secrets
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..errors import AerialmapError
from .catalog import MapCatalog, MapInfo
from .geo import observation_cells
from .schemas import (
    ErrorResponse,
    Health,
    MapResponse,
    MapsResponse,
    ObservationRequest,
    PlanRequest,
    RouteFeature,
    SessionRequest,
    SessionResponse,
)
from .settings import ServiceSettings
from .worker import FieldError, WorkerPool, WorkerUnavailable, error_code

log = logging.getLogger(__name__)

PUBLIC_PATHS = ("/healthz",)
PUBLIC_PREFIXES = ("/static/",)
SESSION_ID_LEN = 16
LOST_SESSIONS_KEPT = 4096  # ids of sessions lost in a worker restart remembered for their 404 message
_ERRORS = {code: {"model": ErrorResponse} for code in (400, 401, 404, 413, 422, 429, 503)}


def error_body(code: str, message: str, field: str | None = None) -> dict:
    """The JSON body of every error response."""
    return {"error": code, "field": field, "message": message}


def _err(status: int, code: str, message: str, field: str | None = None, headers: dict | None = None):
    return JSONResponse(error_body(code, message, field), status_code=status, headers=headers)


_UNION_TAG = re.compile(r"^(float|int|str|bool|list|dict|none)$|[\[(']")


def _loc_to_field(loc) -> str:
    """``("body", "waypoints", 1, 0)`` -> ``waypoints[1][0]`` (union-member tags of pydantic dropped)."""
    parts = [p for p in loc if p not in ("body", "query", "path", "header")
             and not (isinstance(p, str) and _UNION_TAG.search(p))]
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "body"


# ====================================================================================== ASGI middleware
class _Guard:
    """Bearer token and request-body size, checked before the app parses anything."""

    def __init__(self, app, *, token: str | None, max_body: int, public_page: bool) -> None:
        self.app = app
        self.token = token.encode() if token else None
        self.max_body = max_body
        self.public_page = public_page

    def _public(self, path: str) -> bool:
        page = path == "/" or path.startswith(PUBLIC_PREFIXES)
        return path in PUBLIC_PATHS or (self.public_page and page)

    async def _reply(self, send, status: int, body: dict, headers: list | None = None) -> None:
        data = json.dumps(body).encode()
        hdrs = [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]
        await send({"type": "http.response.start", "status": status, "headers": hdrs + (headers or [])})
        await send({"type": "http.response.body", "body": data})

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        if self.token is not None and not self._public(scope["path"]):
            auth = headers.get(b"authorization", b"")
            given = auth[7:].strip() if auth[:7].lower() == b"bearer " else b""
            if not (given and hmac.compare_digest(given, self.token)):
                return await self._reply(send, 401, error_body(
                    "unauthorized", "missing or wrong bearer token; send the header 'Authorization: Bearer "
                    "<token>'", "Authorization"), [(b"www-authenticate", b"Bearer")])
        too_big = error_body("body_too_large", f"request body exceeds {self.max_body} bytes; send fewer "
                             "waypoints or a smaller observation", "body")
        length = headers.get(b"content-length")
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                return await self._reply(send, 400, error_body("bad_request", "invalid Content-Length header",
                                                               "Content-Length"))
            if n > self.max_body:
                return await self._reply(send, 413, too_big)
        if scope["method"] in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        # read the body (bounded) before handing it on, so a chunked upload cannot exceed the limit either
        chunks, total = [], 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return None
            total += len(msg.get("body", b""))
            if total > self.max_body:
                return await self._reply(send, 413, too_big)
            chunks.append(msg)
            if not msg.get("more_body", False):
                break
        replay = iter(chunks)

        async def receive_again():
            try:
                return next(replay)
            except StopIteration:
                return await receive()

        return await self.app(scope, receive_again, send)


# ====================================================================================== coordinates
@lru_cache(maxsize=64)
def _transformer(src: str, dst: str):
    from pyproj import CRS, Transformer

    return Transformer.from_crs(CRS.from_user_input(src), CRS.from_user_input(dst), always_xy=True)


@lru_cache(maxsize=64)
def _parse_crs(text: str):
    from pyproj import CRS

    return CRS.from_user_input(text)


def _check_crs(crs: str | None, info: MapInfo) -> str | None:
    """The request CRS, or None when coordinates are in the map CRS."""
    if crs is None:
        return None
    try:
        want = _parse_crs(crs)
    except Exception:  # noqa: BLE001 - any PROJ failure means the string is not a usable CRS
        raise FieldError("crs", f"invalid CRS {crs[:80]!r}; give e.g. EPSG:4326 or omit it to use the map's "
                         f"CRS ({info.crs_name})", "bad_crs") from None
    if want.is_compound or len(want.axis_info) != 2 or not (want.is_geographic or want.is_projected):
        raise FieldError("crs", f"{crs[:80]!r} is a {want.type_name}, not a 2-D horizontal CRS; give a "
                         "geographic 2-D (e.g. EPSG:4326) or projected CRS, or omit it to use the map's "
                         f"CRS ({info.crs_name})", "bad_crs")
    if info.grid.crs is None:
        raise FieldError("crs", f"map '{info.id}' has no CRS, so coordinates in {crs[:80]!r} cannot be "
                         "placed on it; omit 'crs' and give map coordinates", "bad_crs")
    if want == _parse_crs(info.grid.crs):
        return None
    return crs


def to_map(points, crs: str | None, info: MapInfo, field: str) -> np.ndarray:
    """Points of a request (in ``crs``; None = map CRS) in the map CRS, checked finite."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if crs is not None:
        try:
            x, y = _transformer(crs, info.grid.crs).transform(p[:, 0], p[:, 1])
        except Exception:  # noqa: BLE001 - PROJ errors for points outside the CRS's domain
            x = y = np.full(len(p), np.nan)
        p = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1)
    bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
    if bad.size:
        i = int(bad[0])
        name = f"{field}[{i}]" if len(p) > 1 else field
        raise FieldError(name, f"{name} cannot be transformed from {crs} to the map CRS; check the "
                         "coordinates and their order (x/lon first)", "bad_waypoint")
    return p


def _fmt_bounds(crs: str | None, info: MapInfo, geographic: bool = False) -> str:
    """The map's outer bounds as text, in ``crs`` (None = map CRS), rounded like the coordinates (6 decimals
    and lon/lat when ``geographic``)."""
    xmin, ymin, xmax, ymax = info.grid.bounds
    if crs is not None:
        try:
            xmin, ymin, xmax, ymax = _transformer(info.grid.crs, crs).transform_bounds(xmin, ymin, xmax, ymax)
        except Exception:  # noqa: BLE001 - a CRS the bounds cannot be transformed into: give map bounds
            return f"{_fmt_bounds(None, info)} in the map CRS ({info.crs_name})"
    nd = 6 if geographic else 3
    ax, ay = ("lon", "lat") if geographic else ("x", "y")
    return f"{ax} {xmin:.{nd}f}..{xmax:.{nd}f}, {ay} {ymin:.{nd}f}..{ymax:.{nd}f}"


def check_on_map(given, p_map: np.ndarray, crs: str | None, info: MapInfo, names: list[tuple[str, str]],
                 given_crs: str | None = None):
    """Raise ``bad_waypoint`` for the first point off the map (``names``: (field, label) per point).

    ``crs`` is the request CRS as :func:`_check_crs` returns it (None: the map's), ``given_crs`` the string
    the client sent (None: none). The point and the map bounds are reported in the CRS the point was given
    in, and the hint to set a CRS only when none was.
    """
    g = info.grid
    r, c = g.world_to_cell(p_map[:, 0], p_map[:, 1])
    inside = g.contains_cell(r, c)
    if inside.all():
        return
    i = int(np.flatnonzero(~inside)[0])
    fld, label = names[i]
    x, y = (float(v) for v in given[i])
    label_crs = given_crs if given_crs is not None else crs
    geographic = label_crs is not None and bool(_parse_crs(label_crs).is_geographic)
    nd = 6 if geographic else 3
    where = f" in {label_crs[:80]}" if label_crs is not None else ""
    hint = f"in {label_crs[:80]}" if label_crs is not None else "in its CRS (or set the waypoint CRS)"
    bounds = _fmt_bounds(crs, info, geographic)
    raise FieldError(fld, f"{label} ({x:.{nd}f}, {y:.{nd}f}){where} is off the map ({bounds}); give coordinates "
                     f"inside the cost map, {hint}", "bad_waypoint")


def from_map(points: np.ndarray, crs: str | None, info: MapInfo) -> list[list[float]]:
    """Map-CRS points as JSON coordinates in ``crs`` (None = map CRS)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if crs is not None and len(p):
        x, y = _transformer(info.grid.crs, crs).transform(p[:, 0], p[:, 1])
        p = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1)
    return p.tolist()


def _crs_label(crs: str | None, info: MapInfo) -> str | None:
    return info.crs_name if crs is None else crs


def route_feature(result: dict, info: MapInfo, crs: str | None, *, session: str | None = None) -> dict:
    """GeoJSON Feature of a worker's route result."""
    props = {"cost": result["cost"], "length_m": result["length_m"], "planner": result["planner"],
             "map": info.id, "crs": _crs_label(crs, info), "legs": result.get("legs", [])}
    coords = from_map(result["path_xy"], crs, info)
    if len(coords) == 1:  # start == goal: RFC 7946 needs two positions in a LineString
        coords = [coords[0], list(coords[0])]
    if session is not None:
        props.update(session=session, expanded_cells=result.get("expanded_cells"),
                     replans=result.get("replans"))
        props["legs"] = [{"cost": result["cost"], "length_m": result["length_m"]}]
    return {"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords}, "properties": props}


def map_key(info: MapInfo) -> tuple:
    return (str(info.file.path), info.file.size, info.file.mtime_ns)


# ====================================================================================== sessions
@dataclass
class Session:
    id: str
    info: MapInfo
    crs: str | None
    worker: int
    generation: int
    last_used: float = field(default_factory=time.monotonic)
    route: dict | None = None
    changed_cells: int = 0
    crs_given: str | None = None  # the session's crs as the client sent it (None: none)

    def to_json(self, idle_expiry_s: float) -> dict:
        return {"id": self.id, "map": self.info.id, "route": self.route, "idle_expiry_s": idle_expiry_s,
                "changed_cells": self.changed_cells}


class Service:
    """State shared by the routes: settings, catalog, workers, sessions."""

    def __init__(self, maps_dir: str | Path, settings: ServiceSettings) -> None:
        self.settings = settings
        self.catalog = MapCatalog(maps_dir)
        self.pool = WorkerPool(settings.workers, maps_per_worker=settings.maps_per_worker)
        self.sessions: dict[str, Session] = {}
        self.opening: dict[str, int] = {}  # slots reserved by sessions being opened: id -> worker (-1: none yet)
        self.lost: OrderedDict[str, None] = OrderedDict()  # sessions dropped when their worker was replaced
        self._sweeper: asyncio.Task | None = None

    async def start(self) -> None:
        await self.pool.start()
        self._sweeper = asyncio.create_task(self._sweep_loop())

    async def stop(self) -> None:
        if self._sweeper is not None:
            self._sweeper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._sweeper
        await self.pool.close()

    async def call(self, worker: int, msg: dict) -> dict:
        s = self.settings
        try:
            return await self.pool.call(worker, msg, timeout=s.plan_timeout_s, queue_timeout=s.queue_timeout_s)
        except FieldError as err:
            if err.code == "unknown_map":  # the file went away since the last listing: list the folder again
                await asyncio.to_thread(self.catalog.refresh, force=True)
            raise
        finally:
            self.drop_lost()

    def drop_lost(self) -> int:
        """Drop the sessions of replaced workers from the registry (they no longer count against
        ``max_sessions``); their ids are remembered so that their next use says they were lost."""
        gone = [s for s in self.sessions.values() if self.pool.generation(s.worker) != s.generation]
        for s in gone:
            log.info("session %s lost: its planner worker %d was replaced", s.id, s.worker)
            self.sessions.pop(s.id, None)
            self.lost[s.id] = None
        while len(self.lost) > LOST_SESSIONS_KEPT:
            self.lost.popitem(last=False)
        return len(gone)

    def open_slots(self) -> int:
        """Sessions open or being opened."""
        return len(self.sessions) + len(self.opening)

    async def map_info(self, map_id: str) -> MapInfo:
        info = await asyncio.to_thread(self._live_map, map_id)
        if info is None:
            raise FieldError("map", f"unknown map {map_id[:80]!r}; GET /v1/maps lists the maps served",
                             "unknown_map")
        return info

    def _live_map(self, map_id: str) -> MapInfo | None:
        info = self.catalog.get(map_id)
        if info is not None and not info.file.path.exists():  # deleted since the last listing
            self.catalog.refresh(force=True)
            info = self.catalog.get(map_id)
        return info

    def session(self, sid: str) -> Session:
        s = self.sessions.get(sid) if isinstance(sid, str) and len(sid) <= 64 else None
        if s is None and sid in self.lost:
            raise FieldError("id", f"session {sid} was lost when its planner was restarted (a request "
                             "overran the time limit or the planner crashed); open a new session",
                             "unknown_session")
        if s is None:
            raise FieldError("id", f"unknown session {sid[:64]!r} (expired, deleted or never opened); open "
                             "one with POST /v1/sessions", "unknown_session")
        if self.pool.generation(s.worker) != s.generation:
            self.drop_lost()
            return self.session(sid)
        s.last_used = time.monotonic()
        return s

    async def close_session(self, s: Session) -> None:
        self.sessions.pop(s.id, None)
        if self.pool.generation(s.worker) == s.generation:
            with contextlib.suppress(AerialmapError):
                await self.call(s.worker, {"op": "session_close", "sid": s.id})

    async def sweep(self) -> int:
        """Close sessions idle for longer than ``session_idle_s``; returns how many."""
        self.drop_lost()
        now = time.monotonic()
        idle = [s for s in list(self.sessions.values()) if now - s.last_used > self.settings.session_idle_s]
        for s in idle:
            log.info("session %s expired after %.0f s idle", s.id, now - s.last_used)
            await self.close_session(s)
        return len(idle)

    async def _sweep_loop(self) -> None:
        period = max(0.05, min(5.0, self.settings.session_idle_s / 4))
        while True:
            await asyncio.sleep(period)
            try:
                await self.sweep()
            except Exception:  # noqa: BLE001 - the sweeper must survive a failing close
                log.exception("session sweep failed")

    def session_worker(self) -> int:
        counts = {i: 0 for i in range(self.pool.size)}
        for w in [s.worker for s in self.sessions.values()] + list(self.opening.values()):
            if w >= 0:
                counts[w] = counts.get(w, 0) + 1
        return min(counts, key=lambda i: (counts[i], i))


# ====================================================================================== the app
def create_app(maps_dir: str | Path, *, settings: ServiceSettings | None = None) -> FastAPI:
    """The planning service over the cost maps in ``maps_dir``.

    Parameters
    ----------
    maps_dir : path
        Folder of cost GeoTIFFs; only files directly inside it are served.
    settings : ServiceSettings, optional
        Limits, workers, sessions and token (default: :meth:`ServiceSettings.from_env`).

    Returns
    -------
    FastAPI
        Worker processes start with the app's lifespan (uvicorn runs it) and stop with it.
    """
    settings = settings or ServiceSettings.from_env()
    svc = Service(maps_dir, settings)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        await svc.start()
        try:
            yield
        finally:
            await svc.stop()

    app = FastAPI(title="aerialmap planning service", version="1", lifespan=lifespan,
                  description="Routes for ground vehicles over a-priori cost maps from aerial lidar. "
                              "See docs/service.md.")
    app.state.service = svc

    # ---------------------------------------------------------------------------------- errors
    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = exc.errors()
        first = errs[0] if errs else {"loc": ("body",), "msg": "invalid request", "type": ""}
        if first.get("type") == "json_invalid":
            return _err(400, "malformed_json", f"request body is not valid JSON ({first.get('msg', '')}); "
                        "send a JSON object", "body")
        fld = _loc_to_field(first.get("loc", ()))
        if fld == "body" and first.get("type") in ("model_attributes_type", "dict_type", "missing"):
            return _err(422, "invalid", "request body must be a JSON object; send it with the header "
                        "'Content-Type: application/json'", "body")
        more = f" (+{len(errs) - 1} more problems)" if len(errs) > 1 else ""
        return _err(422, "invalid", f"{fld}: {first.get('msg', 'invalid value')}{more}", fld)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return _err(exc.status_code, code, str(exc.detail), None, getattr(exc, "headers", None))

    @app.exception_handler(FieldError)
    async def _field(request: Request, exc: FieldError):
        status = {"unknown_map": 404, "unknown_session": 404, "too_large": 413, "too_many_sessions": 429}
        return _err(status.get(exc.code, 422), exc.code, str(exc), exc.field)

    @app.exception_handler(WorkerUnavailable)
    async def _unavailable(request: Request, exc: WorkerUnavailable):
        return _err(503, exc.code, str(exc), None, {"Retry-After": "5"})

    @app.exception_handler(AerialmapError)
    async def _aerialmap(request: Request, exc: AerialmapError):
        code, fld = error_code(exc)
        if code == "unknown_map":  # never show a server path
            return _err(404, code, "unknown map (its file is gone from the maps folder); GET /v1/maps lists "
                        "the maps served", "map")
        return _err(422, code, str(exc), fld)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        log.error("internal error on %s %s", request.method, request.url.path, exc_info=exc)
        return _err(500, "internal", "internal server error; the server log has the details")

    # ---------------------------------------------------------------------------------- routes
    @app.get("/healthz", response_model=Health, tags=["service"])
    async def healthz() -> dict:
        """Liveness: answers while routes are being computed (planning runs in worker processes)."""
        return {"status": "ok", "workers": svc.pool.size, "busy_workers": svc.pool.busy(),
                "sessions": len(svc.sessions), "restarts": svc.pool.restarts}

    @app.head("/healthz", include_in_schema=False)
    async def healthz_head() -> Response:
        """``HEAD /healthz`` for load balancers and probes: the headers of the GET, no body."""
        return Response(status_code=200, media_type="application/json")

    @app.get("/v1/maps", response_model=MapsResponse, responses=_ERRORS, tags=["maps"])
    async def list_maps() -> dict:
        """Every cost map served: id, CRS, bounds, cell size, vehicle profile."""
        maps = await asyncio.to_thread(svc.catalog.maps)
        return {"maps": [m.to_json() for m in maps]}

    @app.get("/v1/maps/{map_id}", response_model=MapResponse, responses=_ERRORS, tags=["maps"])
    async def get_map(map_id: str) -> dict:
        """One cost map."""
        return (await svc.map_info(map_id)).to_json()

    @app.post("/v1/plan", response_model=RouteFeature, responses=_ERRORS, tags=["planning"])
    async def plan(req: PlanRequest) -> dict:
        """A route through the waypoints, as a GeoJSON Feature (LineString in the request CRS)."""
        if len(req.waypoints) > settings.max_waypoints:
            raise FieldError("waypoints", f"{len(req.waypoints)} waypoints exceed the limit of "
                             f"{settings.max_waypoints} per request; split the route", "too_many_waypoints")
        info = await svc.map_info(req.map)
        crs = _check_crs(req.crs, info)
        pts = to_map(req.waypoints, crs, info, "waypoints")
        check_on_map(req.waypoints, pts, crs, info,
                     [(f"waypoints[{i}]", f"waypoint {i + 1}") for i in range(len(pts))], req.crs)
        result = await svc.call(svc.pool.pick(), {"op": "plan", "map": map_key(info), "waypoints": pts,
                                                  "planner": req.planner})
        return route_feature(result, info, crs)

    @app.post("/v1/sessions", response_model=SessionResponse, status_code=201, responses=_ERRORS,
              tags=["sessions"])
    async def open_session(req: SessionRequest) -> dict:
        """Open a session for a moving vehicle: start, goal -> id and first route (D* Lite)."""
        if svc.open_slots() >= settings.max_sessions:
            await svc.sweep()
        # check and reserve the slot with no await in between, so that concurrent requests cannot all pass
        if svc.open_slots() >= settings.max_sessions:
            raise FieldError("map", f"{svc.open_slots()} sessions are open or being opened, the limit; delete finished "
                             "sessions (DELETE /v1/sessions/{id})", "too_many_sessions")
        sid = secrets.token_urlsafe(12)
        svc.opening[sid] = -1
        try:
            info = await svc.map_info(req.map)
            crs = _check_crs(req.crs, info)
            start = to_map([req.start], crs, info, "start")[0]
            goal = to_map([req.goal], crs, info, "goal")[0]
            check_on_map([req.start, req.goal], np.stack([start, goal]), crs, info,
                         [("start", "start"), ("goal", "goal")], req.crs)
            w = svc.session_worker()
            svc.opening[sid] = w
            result = await svc.call(w, {"op": "session_open", "sid": sid, "map": map_key(info),
                                        "start": start, "goal": goal})
            gen = svc.pool.last_generation[w]  # the worker process that holds the search (read before any await)
            feature = route_feature(result, info, crs, session=sid)
            sess = Session(sid, info, crs, w, gen, route=feature, crs_given=req.crs)
            svc.sessions[sid] = sess
        finally:
            svc.opening.pop(sid, None)
        svc.drop_lost()  # (the worker may have been replaced since it answered)
        if sid not in svc.sessions:
            raise FieldError("id", f"session {sid} was lost when its planner was restarted right after it was "
                             "opened; open a new session", "unknown_session")
        return sess.to_json(settings.session_idle_s)

    @app.get("/v1/sessions/{session_id}", response_model=SessionResponse, responses=_ERRORS,
             tags=["sessions"])
    async def get_session(session_id: str) -> dict:
        """The session's latest route."""
        return svc.session(session_id).to_json(settings.session_idle_s)

    @app.post("/v1/sessions/{session_id}/observations", response_model=SessionResponse, responses=_ERRORS,
              tags=["sessions"])
    async def observe(session_id: str, req: ObservationRequest) -> dict:
        """Report cells or polygons whose cost changed (and the vehicle's position) -> the replanned route.

        D* Lite repairs its previous search instead of planning from scratch.
        """
        s = svc.session(session_id)
        change = observation_cells(req, s.info, s.crs, settings, to_map,
                                   lambda *a: check_on_map(*a, given_crs=s.crs_given))
        msg = {"op": "session_update", "sid": s.id, **change}
        result = await svc.call(s.worker, msg)
        s.route = route_feature(result, s.info, s.crs, session=s.id)
        s.changed_cells = int(len(change["rows"]))
        s.last_used = time.monotonic()
        return s.to_json(settings.session_idle_s)

    @app.delete("/v1/sessions/{session_id}", status_code=204, responses=_ERRORS, tags=["sessions"])
    async def delete_session(session_id: str) -> Response:
        """End a session and free its search."""
        await svc.close_session(svc.session(session_id))
        return Response(status_code=204)

    _add_page(app, svc)

    def custom_openapi():
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description,
                             routes=app.routes)
        if settings.token:
            schema.setdefault("components", {})["securitySchemes"] = {
                "bearer": {"type": "http", "scheme": "bearer"}}
            schema["security"] = [{"bearer": []}]
        app.openapi_schema = schema
        return schema

    app.openapi = custom_openapi
    app.add_middleware(_Guard, token=settings.token, max_body=settings.max_body_bytes, public_page=True)
    return app


def _add_page(app: FastAPI, svc: Service) -> None:
    """The operator page and its PNG layers (see :mod:`aerialmap.service.page`), if available."""
    try:
        from .page import add_page_routes
    except ImportError:
        return
    add_page_routes(app, svc)


def run_server(maps_dir: str | Path, *, host: str = "127.0.0.1", port: int = 8000,
               settings: ServiceSettings | None = None, log_level: str = "info") -> None:
    """Serve :func:`create_app` with uvicorn until interrupted."""
    import uvicorn

    settings = settings or ServiceSettings.from_env()
    if settings.token is None and host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("serving on %s without a token: anyone who can reach it can plan; use --token", host)
    uvicorn.run(create_app(maps_dir, settings=settings), host=host, port=port, log_level=log_level)


__all__ = ["create_app", "run_server", "Service", "error_body"]
