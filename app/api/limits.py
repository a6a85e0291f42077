"""Request-body size caps (before the multipart parser spools anything) and relocalization back-pressure."""

from __future__ import annotations

import asyncio
import json
import re
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

from app.api.errors import ApiError

MULTIPART_OVERHEAD = 1 << 20  # form fields, boundaries, JSON parts
DEFAULT_BODY_LIMIT = 1 << 20

_RELOCALIZE = re.compile(r"^/v1/maps/[^/]+/relocalize/?$")
_MAPS = re.compile(r"^/v1/maps/?$")
ADAPTATION_PATH = re.compile(r"^/v1/maps/[^/]+/adaptation/?$")


class BodySizeLimit:
    """413 when a body exceeds ``limit_for(path)`` bytes, from Content-Length or while streaming."""

    def __init__(self, app, limit_for: Callable[[str], int]) -> None:
        self.app, self.limit_for = app, limit_for

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope["path"])
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await _send_413(send, int(declared), limit)
            return
        state = {"received": 0, "exceeded": False, "started": False}

        async def limited_receive():
            message = await receive()
            if message["type"] == "http.request":
                state["received"] += len(message.get("body", b""))
                if state["received"] > limit:
                    state["exceeded"] = True
                    return {"type": "http.disconnect"}  # stop the parser; the answer is replaced below
            return message

        async def guarded_send(message):
            if state["exceeded"]:
                if message["type"] == "http.response.start" and not state["started"]:
                    state["started"] = True
                    await _send_413(send, state["received"], limit)
                return
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except Exception:
            if not state["exceeded"]:
                raise
            if not state["started"]:
                state["started"] = True
                await _send_413(send, state["received"], limit)


async def _send_413(send, size: int, limit: int) -> None:
    body = json.dumps(
        {
            "code": "payload_too_large",
            "message": f"request body: {size} bytes exceeds the limit of {limit} bytes",
        }
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


def route_body_limits(
    max_image_bytes: int,
    max_cloud_bytes: int,
    max_trajectory_bytes: int,
    max_adaptation_bytes: int = DEFAULT_BODY_LIMIT,
) -> Callable[[str], int]:
    def limit_for(path: str) -> int:
        if _RELOCALIZE.match(path):
            return max_image_bytes + MULTIPART_OVERHEAD
        if ADAPTATION_PATH.match(path):
            return max_adaptation_bytes + MULTIPART_OVERHEAD
        if _MAPS.match(path):
            return max_cloud_bytes + max_trajectory_bytes + MULTIPART_OVERHEAD
        return DEFAULT_BODY_LIMIT

    return limit_for


class UploadSlots:
    """At most ``max_uploads`` map and adaptation uploads read at once; one more gets 503 + Retry-After
    before its body is read (slow uploads must not hold every connection)."""

    def __init__(self, app, max_uploads: int, retry_after_s: int) -> None:
        self.app, self.max_uploads, self.retry_after_s = app, max_uploads, retry_after_s
        self.active = 0  # on the event loop: no lock needed

    async def __call__(self, scope, receive, send) -> None:
        path = scope.get("path", "")
        if (
            scope["type"] != "http"
            or scope.get("method") != "POST"
            or not (_MAPS.match(path) or ADAPTATION_PATH.match(path))
        ):
            await self.app(scope, receive, send)
            return
        if self.active >= self.max_uploads:
            body = json.dumps(
                {
                    "code": "overloaded",
                    "message": f"{self.active} uploads in progress (limit {self.max_uploads}); retry later",
                }
            ).encode()
            await send(
                {
                    "type": "http.response.start",
                    "status": 503,
                    "headers": [
                        (b"content-type", b"application/json"),
                        (b"content-length", str(len(body)).encode()),
                        (b"retry-after", str(self.retry_after_s).encode()),
                        (b"connection", b"close"),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": body})
            return
        self.active += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.active -= 1


class Overloaded(ApiError):
    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(503, "overloaded", message, {"Retry-After": str(retry_after_s)})


class RelocalizationGate:
    """``max_running`` relocalizations at once, ``max_queued`` waiting up to ``queue_timeout_s``; beyond: 503.

    Lives on the event loop (one thread), so the counters need no lock."""

    def __init__(self, max_running: int, max_queued: int, queue_timeout_s: float, retry_after_s: int) -> None:
        self.max_running, self.max_queued = max_running, max_queued
        self.queue_timeout_s, self.retry_after_s = queue_timeout_s, retry_after_s
        self._slots = asyncio.Semaphore(max_running)
        self.running = 0
        self.waiting = 0

    @asynccontextmanager
    async def slot(self) -> AsyncIterator[None]:
        if self.running + self.waiting >= self.max_running + self.max_queued:
            raise Overloaded(
                f"{self.running} relocalizations running and {self.waiting} queued (limits "
                f"{self.max_running} + {self.max_queued}); retry later",
                self.retry_after_s,
            )
        self.waiting += 1
        try:
            await asyncio.wait_for(self._slots.acquire(), timeout=self.queue_timeout_s)
        except TimeoutError:
            raise Overloaded(
                f"no relocalization slot became free within {self.queue_timeout_s:g} s; retry later",
                self.retry_after_s,
            ) from None
        finally:
            self.waiting -= 1
        self.running += 1
        try:
            yield
        finally:
            self.running -= 1
            self._slots.release()
