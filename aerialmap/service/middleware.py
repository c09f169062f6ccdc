"""ASGI middleware of the planning service: bearer token and request-body size, before the app parses."""

from __future__ import annotations

import hmac
import json

from .errors import error_body

PUBLIC_PATHS = ("/healthz",)
PUBLIC_PREFIXES = ("/static/",)

class Guard:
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
