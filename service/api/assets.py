"""The large static scripts (the viewer's bundle, Swagger UI's and ReDoc's), gzip-compressed once in
memory and sent compressed to clients that accept it: about a quarter of the bytes on a slow link.

Each is registered as a route before its folder's StaticFiles mount, so it answers first.
"""
from __future__ import annotations

import asyncio
import gzip
import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

from fastapi import FastAPI, Request, Response


@dataclass
class Asset:
    load: Callable[[], bytes]
    media_type: str

    @cached_property
    def body(self) -> bytes:
        return self.load()

    @cached_property
    def gzipped(self) -> bytes:
        return gzip.compress(self.body, compresslevel=9, mtime=0)

    @cached_property
    def etag(self) -> str:
        return f'"{hashlib.sha256(self.body).hexdigest()[:32]}"'

    @property
    def ready(self) -> bool:
        return "gzipped" in self.__dict__ and "etag" in self.__dict__

    def prepare(self) -> None:
        """Read, compress and hash (blocking: run it in a thread)."""
        _ = self.gzipped, self.etag

    def response(self, request: Request) -> Response:
        headers = {"ETag": self.etag, "Vary": "Accept-Encoding", "Cache-Control": "no-cache"}
        given = request.headers.get("if-none-match", "")
        if self.etag in (t.strip().removeprefix("W/") for t in given.split(",")):
            return Response(status_code=304, headers=headers)
        if _accepts_gzip(request.headers.get("accept-encoding", "")):
            return Response(self.gzipped, media_type=self.media_type, headers={**headers, "Content-Encoding": "gzip"})
        return Response(self.body, media_type=self.media_type, headers=headers)


def _accepts_gzip(header: str) -> bool:
    for part in header.split(","):
        name, _, q = part.strip().partition(";")
        if name.strip().lower() in ("gzip", "*"):
            return q.strip().replace(" ", "") not in ("q=0", "q=0.0", "q=0.00", "q=0.000")
    return False


def add(app: FastAPI, url: str, asset: Asset) -> None:
    """Serve `asset` at `url` (call before mounting the folder that holds the plain file)."""

    async def serve(request: Request) -> Response:
        if not asset.ready:  # the first request compresses, off the event loop
            await asyncio.to_thread(asset.prepare)
        return asset.response(request)

    app.add_api_route(url, serve, methods=["GET"], include_in_schema=False, name=f"asset:{url}")
