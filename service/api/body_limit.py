"""Request bodies: a size cap for bodies other than uploads, an idle timeout for every body, and a cap on
uploads in flight.

A body other than an upload is read here, whole, before the app sees it (FastAPI reads JSON bodies whole
anyway): a declared Content-Length past the cap gets 413 before anything is read, a chunked body 413 once
it passes the cap; the app gets the body in one piece. Uploads stream under their own limit (uploads.py).

Any body (an upload's included) that goes BODY_TIMEOUT_S without a byte arriving is answered 408 and its
connection closed; the upload's temp file goes with it. At most MAX_CONCURRENT_UPLOADS uploads are
received and parsed at once (beyond: 503), and MAX_CONCURRENT_UPLOADS_PER_KEY per API key (beyond: 429),
both with Retry-After. A request the server cancels as it stops (its grace for open connections over)
is answered 503 when no answer had begun.
"""
from __future__ import annotations

import asyncio
from collections import Counter

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from ..settings import hash_api_key
from .problems import problem_response

UPLOAD_PATH = "/v1/geometries"
UPLOAD_RETRY_AFTER_S = 5
"""Retry-After of an upload refused because too many are in flight."""


class BodyTimeout(Exception):
    """No byte of the request body arrived within the idle timeout."""


def _caller_key(scope: Scope) -> str:
    """Whose request this claims to be (the hash of its API key, checked later by the app; '' for none)."""
    headers = dict(scope["headers"])
    key = headers.get(b"x-api-key")
    if key is None:
        auth = headers.get(b"authorization", b"")
        if auth[:7].lower() == b"bearer ":
            key = auth[7:].strip()
    return hash_api_key(key.decode("latin-1")) if key else ""


async def _disconnected() -> Message:
    return {"type": "http.disconnect"}


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_bytes: int, *, body_timeout_s: float = 0.0, max_uploads: int = 0,
                 max_uploads_per_key: int = 0):
        self.app = app
        self.max_bytes = max_bytes
        self.body_timeout_s = body_timeout_s
        self.max_uploads = max_uploads
        self.max_uploads_per_key = max_uploads_per_key
        self._uploads = 0
        self._uploads_by_key: Counter[str] = Counter()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self._http(scope, receive, tracking_send)
        except asyncio.CancelledError:  # the server is stopping and its grace for open requests is over
            if started:
                raise
            response = problem_response(503, "the service is stopping; retry shortly", title="Stopping",
                                        headers={"Retry-After": str(UPLOAD_RETRY_AFTER_S), "Connection": "close"})
            await response(scope, _disconnected, send)

    async def _http(self, scope: Scope, receive: Receive, send: Send) -> None:
        receive = self._timed(receive)
        if scope["path"].rstrip("/") == UPLOAD_PATH:
            if scope["method"] == "POST":
                await self._upload(scope, receive, send)
            else:
                await self._guarded(scope, receive, send)
            return
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await self._too_large(scope, receive, send)
            return
        chunks: list[bytes] = []
        seen = 0
        try:
            while True:
                message = await receive()
                if message["type"] != "http.request":  # the client left before its body was complete
                    return
                body = message.get("body", b"")
                seen += len(body)
                if seen > self.max_bytes:
                    await self._too_large(scope, receive, send)
                    return
                chunks.append(body)
                if not message.get("more_body", False):
                    break
        except BodyTimeout:
            await self._timed_out(scope, send)
            return
        replayed = False

        async def whole_body() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()  # after the body: the disconnect, when it comes

        await self.app(scope, whole_body, send)

    def _timed(self, receive: Receive) -> Receive:
        """`receive`, raising BodyTimeout when the body's next bytes take longer than the idle timeout (once
        the body is complete, waiting for the disconnect is not timed)."""
        if self.body_timeout_s <= 0:
            return receive
        done = False

        async def timed() -> Message:
            nonlocal done
            if done:
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), self.body_timeout_s)
            except asyncio.TimeoutError:
                raise BodyTimeout() from None
            if message["type"] != "http.request" or not message.get("more_body", False):
                done = True
            return message

        return timed

    async def _upload(self, scope: Scope, receive: Receive, send: Send) -> None:
        key = _caller_key(scope)
        retry = {"Retry-After": str(UPLOAD_RETRY_AFTER_S), "Connection": "close"}
        if self.max_uploads and self._uploads >= self.max_uploads:
            await problem_response(503, f"{self._uploads} uploads are in progress, the most this server takes at "
                                        "once; retry later", title="Too many uploads", headers=retry)(
                scope, receive, send)
            return
        if self.max_uploads_per_key and self._uploads_by_key[key] >= self.max_uploads_per_key:
            await problem_response(429, f"this API key has {self._uploads_by_key[key]} uploads in progress, the "
                                        "most it may have at once; retry later", title="Too many uploads",
                                   headers=retry)(scope, receive, send)
            return
        self._uploads += 1
        self._uploads_by_key[key] += 1
        try:
            await self._guarded(scope, receive, send)
        finally:
            self._uploads -= 1
            self._uploads_by_key[key] -= 1
            if self._uploads_by_key[key] <= 0:
                del self._uploads_by_key[key]

    async def _guarded(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Run the app; a body that stalls while the app reads it is answered 408 (unless an answer began)."""
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except BodyTimeout:
            if not started:
                await self._timed_out(scope, send)

    async def _timed_out(self, scope: Scope, send: Send) -> None:
        response = problem_response(408, f"no byte of the request body arrived for {self.body_timeout_s:g} s",
                                    title="Request timeout", headers={"Connection": "close"})
        await response(scope, _disconnected, send)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = problem_response(413, f"the request body exceeds the limit of {self.max_bytes} bytes",
                                    title="Request too large", headers={"Connection": "close"})
        await response(scope, receive, send)
