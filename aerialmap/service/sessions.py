"""State of the planning service: the catalog, the worker pool and the D* Lite sessions of moving vehicles."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import AerialmapError
from .catalog import MapCatalog, MapInfo
from .settings import ServiceSettings
from .worker import FieldError, WorkerPool

log = logging.getLogger(__name__)

SESSION_ID_LEN = 16
LOST_SESSIONS_KEPT = 4096  # ids of sessions lost in a worker restart remembered for their 404 message

def map_key(info: MapInfo) -> tuple:
    """What identifies a map file's content to the workers' map caches: path, size, modification time."""
    return (str(info.file.path), info.file.size, info.file.mtime_ns)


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
