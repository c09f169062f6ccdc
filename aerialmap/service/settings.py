"""Settings of the planning service: limits, workers, sessions, authentication (validated, immutable)."""

from __future__ import annotations

import os

from pydantic import Field

from ..config import StrictModel

TOKEN_ENV = "AERIALMAP_TOKEN"


class ServiceSettings(StrictModel):
    """Limits and resources of :func:`aerialmap.service.create_app`.

    Parameters
    ----------
    token : str, optional
        Bearer token required on every route except ``/healthz`` and the static operator page; None: open.
    workers : int
        Planner worker processes (planning never runs in the server process, so it never blocks the event
        loop; a plan that overruns its time limit is stopped by ending its worker).
    max_body_bytes : int
        Largest request body accepted (413 above).
    max_waypoints : int
        Most waypoints in one ``/v1/plan`` request.
    max_observation_cells : int
        Most cells one observation may change (cells plus the cells the polygons cover).
    max_polygon_vertices : int
        Most vertices over all polygons of one observation.
    plan_timeout_s : float
        Planning time limit of one request; past it the worker is stopped and restarted and the request
        answered 503.
    queue_timeout_s : float
        How long a request waits for a free worker before a 503.
    session_idle_s : float
        Sessions unused for this long are deleted.
    max_sessions : int
        Most live sessions (each holds a D* Lite search of ~44 bytes per map cell in a worker).
    maps_per_worker : int
        Cost maps each worker keeps in memory (least recently used are dropped).
    preview_max_px : int
        Largest side of a PNG rendering served for the operator page.
    """

    token: str | None = Field(default=None, min_length=1)
    workers: int = Field(default=2, ge=1, le=64)
    max_body_bytes: int = Field(default=1_048_576, ge=1024)
    max_waypoints: int = Field(default=100, ge=2)
    max_observation_cells: int = Field(default=250_000, ge=1)
    max_polygon_vertices: int = Field(default=10_000, ge=3)
    plan_timeout_s: float = Field(default=30.0, gt=0)
    queue_timeout_s: float = Field(default=60.0, gt=0)
    session_idle_s: float = Field(default=900.0, gt=0)
    max_sessions: int = Field(default=16, ge=1)
    maps_per_worker: int = Field(default=4, ge=1)
    preview_max_px: int = Field(default=2048, ge=64, le=8192)

    @classmethod
    def from_env(cls, **overrides) -> ServiceSettings:
        """Settings with the token taken from ``$AERIALMAP_TOKEN`` unless given in ``overrides``."""
        data = dict(overrides)
        if data.get("token") is None and os.environ.get(TOKEN_ENV):
            data["token"] = os.environ[TOKEN_ENV]
        return cls(**{k: v for k, v in data.items() if v is not None})
