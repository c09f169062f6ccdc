"""HTTP planning service over a folder of cost maps (FastAPI + uvicorn); see docs/service.md."""

from .app import create_app, run_server
from .settings import ServiceSettings

__all__ = ["create_app", "run_server", "ServiceSettings"]
