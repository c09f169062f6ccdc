"""``aerialmap serve``: the HTTP planning service over a folder of cost maps (see docs/service.md)."""

from __future__ import annotations

from pathlib import Path

import typer


def serve(
    maps: Path = typer.Option(..., "--maps", help="Folder of cost GeoTIFFs to serve (files directly in it)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Interface to listen on (loopback by default)."),
    port: int = typer.Option(8000, "--port", min=1, max=65535, help="TCP port."),
    token: str | None = typer.Option(None, "--token", help="Bearer token required on every route but "
                                     "/healthz (default: $AERIALMAP_TOKEN; none: open)."),
    workers: int = typer.Option(2, "--workers", min=1, help="Planner worker processes."),
    plan_timeout: float = typer.Option(30.0, "--plan-timeout", help="Planning time limit per request (s)."),
    session_idle: float = typer.Option(900.0, "--session-idle", help="Idle time before expiry (s)."),
    max_waypoints: int = typer.Option(100, "--max-waypoints", help="Most waypoints per request."),
    max_observation_cells: int = typer.Option(250_000, "--max-observation-cells",
                                              help="Most cells one observation may change."),
    max_body: int = typer.Option(1_048_576, "--max-body", help="Largest request body in bytes."),
) -> None:
    """Serve routes over the cost maps in a folder (OpenAPI at /docs, operator page at /)."""
    from ..config import validate
    from ..service import ServiceSettings, run_server
    from ..service.catalog import MapCatalog

    settings = ServiceSettings.from_env(token=token)
    settings = validate(ServiceSettings, {**settings.model_dump(), "workers": workers,
                                          "plan_timeout_s": plan_timeout, "session_idle_s": session_idle,
                                          "max_waypoints": max_waypoints,
                                          "max_observation_cells": max_observation_cells,
                                          "max_body_bytes": max_body}, source="serve options")
    n = len(MapCatalog(maps).maps())
    typer.echo(f"serving {n} cost map(s) from {maps} on http://{host}:{port} "
               f"({'token required' if settings.token else 'no token'}); Ctrl-C stops")
    run_server(maps, host=host, port=port, settings=settings)


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
