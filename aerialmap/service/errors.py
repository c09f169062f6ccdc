"""The JSON error bodies of the planning service: ``{"error": code, "field": name, "message": text}``."""

from __future__ import annotations

import re

from fastapi.responses import JSONResponse

from .schemas import ErrorResponse

# the error responses every route may give, for the OpenAPI schema
ERROR_RESPONSES = {code: {"model": ErrorResponse} for code in (400, 401, 404, 413, 422, 429, 503)}


def error_body(code: str, message: str, field: str | None = None) -> dict:
    """The JSON body of every error response."""
    return {"error": code, "field": field, "message": message}


def json_error(status: int, code: str, message: str, field: str | None = None, headers: dict | None = None):
    return JSONResponse(error_body(code, message, field), status_code=status, headers=headers)


_UNION_TAG = re.compile(r"^(float|int|str|bool|list|dict|none)$|[\[(']")


def loc_to_field(loc) -> str:
    """``("body", "waypoints", 1, 0)`` -> ``waypoints[1][0]`` (union-member tags of pydantic dropped)."""
    parts = [p for p in loc if p not in ("body", "query", "path", "header")
             and not (isinstance(p, str) and _UNION_TAG.search(p))]
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "body"
