"""ASGI middleware: request body limits (before the body is read whole) and request metrics."""

from __future__ import annotations

import time
from collections.abc import Callable

from fastapi import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import error_response
from service.metrics import Metrics


class BodyLimit:
    """Refuse a body over its route's limit: at once from Content-Length, and while streaming
    when there is none (chunked), so no request is ever read whole past the limit."""

    def __init__(self, app: ASGIApp, limit_for: Callable[[str, str], int]):
        self.app, self.limit_for = app, limit_for

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.limit_for(scope["method"], scope["path"])
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None:
            try:
                too_big = int(length) > limit
            except ValueError:
                too_big = False
            if too_big:
                # The one error body, rendered as every other error is; the connection is
                # closed since the unread body is still on it.
                response = error_response(413, "payload_too_large", f"request body over the {limit} byte limit",
                                          headers={"Connection": "close"})
                return await response(scope, receive, send)
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    # fastapi.HTTPException: FastAPI's body reader re-raises it as it is.
                    raise HTTPException(413, f"request body over the {limit} byte limit")
            return message

        await self.app(scope, limited, send)


class RequestMetrics:
    """Count requests by route template (not raw path: ids would explode the label set),
    method and status, and time them."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started, status = time.perf_counter(), 500

        async def observed(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, observed)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(route=template, method=scope["method"], status=str(status)).inc()
            self.metrics.latency.labels(route=template).observe(time.perf_counter() - started)
