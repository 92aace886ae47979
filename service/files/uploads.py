"""Receive a multipart upload by streaming it to a temp file in the data directory.

The body is parsed as it arrives (python-multipart's push parser); only the part named
`file` is written, chunk by chunk, through a worker thread. Past `max_bytes` the upload
stops with UploadTooLarge and the partial file is deleted. The client's filename is never
used as a path: only its extension is kept (to pick the format) and a cleaned-up copy of
its base name (for display).
"""
from __future__ import annotations

import os
import re
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import anyio
from python_multipart.multipart import MultipartParser, parse_options_header

FILE_FIELD = "file"
MAX_PARTS = 8
MULTIPART_OVERHEAD = 64 * 1024
"""Bytes of boundaries, part headers and small fields allowed on top of the file itself."""


class UploadError(Exception):
    """The request is not a usable upload; `status` is the HTTP status to answer."""

    def __init__(self, status: int, title: str, detail: str):
        super().__init__(detail)
        self.status = status
        self.title = title
        self.detail = detail


class UploadTooLarge(UploadError):
    def __init__(self, limit: int):
        super().__init__(413, "Upload too large", f"the upload exceeds the limit of {limit} bytes")


@dataclass(frozen=True)
class ReceivedFile:
    path: Path
    """The temp file under the data directory holding the part's bytes; the caller deletes it."""
    filename: str
    """A display-safe base name of the client's filename (may be empty)."""
    extension: str
    """Lower-case extension from the client's filename without the dot (may be empty)."""
    size: int
    head: bytes
    """The first bytes, for format sniffing."""


def safe_display_name(raw: str) -> str:
    """The base name of a client filename with anything but [A-Za-z0-9._-] replaced; never a path."""
    base = PurePosixPath(raw.replace("\\", "/")).name
    cleaned = re.sub(r"[^A-Za-z0-9._-]", "_", base).lstrip(".")
    return cleaned[:128]


def extension_of(raw: str) -> str:
    """Lower-case extension of a client filename, without the dot ('' when there is none)."""
    base = PurePosixPath(raw.replace("\\", "/")).name
    return PurePosixPath(base).suffix.lower().lstrip(".")[:16]


def temp_tag(owner: str) -> str:
    """The part of an upload's temp file name that says whose it is (an owner is a hex digest, or '')."""
    return owner[:16] if owner else "open"


def pending_bytes(tmp_dir: Path, tag: str, exclude: Path | None = None) -> int:
    """Bytes of the temp files of uploads tagged `tag` (arriving, being parsed, or left by a crash), but
    `exclude`'s."""
    total = 0
    for path in tmp_dir.glob(f"upload-{tag}-*.part"):
        if path == exclude:
            continue
        try:
            total += path.stat().st_size
        except FileNotFoundError:
            pass
    return total


async def receive_file(content_type: str | None, content_length: str | None, body: AsyncIterator[bytes],
                       *, tmp_dir: Path, max_bytes: int, tag: str = "") -> ReceivedFile:
    """Stream the multipart body to a temp file (named after `tag`, see pending_bytes); raises UploadError
    (4xx) for unusable requests."""
    if not content_type:
        raise UploadError(415, "Unsupported media type", "send the file as multipart/form-data, field 'file'")
    ctype, options = parse_options_header(content_type)
    if ctype != b"multipart/form-data":
        raise UploadError(415, "Unsupported media type",
                          f"expected multipart/form-data with a field 'file', got {ctype.decode('latin-1')}")
    boundary = options.get(b"boundary")
    if not boundary:
        raise UploadError(400, "Malformed upload", "the multipart content type has no boundary")
    body_limit = max_bytes + MULTIPART_OVERHEAD
    if content_length is not None:
        try:
            declared = int(content_length)
        except ValueError:
            raise UploadError(400, "Malformed upload", "Content-Length is not a number") from None
        if declared > body_limit:
            raise UploadTooLarge(max_bytes)

    receiver = _PartReceiver(max_bytes)
    parser = MultipartParser(boundary, receiver.callbacks())
    fd, tmp_name = tempfile.mkstemp(prefix=f"upload-{tag}-" if tag else "upload-", suffix=".part", dir=tmp_dir)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        total = 0
        async with await anyio.open_file(tmp, "wb") as out:
            async for chunk in body:
                total += len(chunk)
                if total > body_limit:
                    raise UploadTooLarge(max_bytes)
                try:
                    parser.write(chunk)
                except UploadError:
                    raise
                except ValueError as exc:  # python-multipart's parse errors derive from ValueError
                    raise UploadError(400, "Malformed upload", f"the multipart body is malformed ({exc})") from exc
                for data in receiver.take():
                    await out.write(data)
            try:
                parser.finalize()
            except ValueError as exc:
                raise UploadError(400, "Malformed upload", f"the multipart body is malformed ({exc})") from exc
            for data in receiver.take():
                await out.write(data)
        if not receiver.found:
            raise UploadError(422, "Missing file", f"the multipart body has no field '{FILE_FIELD}'")
        if not receiver.finished:
            raise UploadError(400, "Malformed upload", "the multipart body ended inside the file part")
        if receiver.size == 0:
            raise UploadError(422, "Empty file", "the uploaded file is empty")
        return ReceivedFile(path=tmp, filename=safe_display_name(receiver.filename),
                            extension=extension_of(receiver.filename), size=receiver.size,
                            head=bytes(receiver.head))
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class _PartReceiver:
    """Collects the bytes of the `file` part from the parser's callbacks."""

    HEAD_BYTES = 512

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.parts = 0
        self.found = False
        self.finished = False
        self.filename = ""
        self.size = 0
        self.head = bytearray()
        self._pending: list[bytes] = []
        self._in_file = False
        self._header_field = b""
        self._header_value = b""
        self._headers: dict[bytes, bytes] = {}

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self._part_begin,
            "on_header_field": self._header_field_data,
            "on_header_value": self._header_value_data,
            "on_header_end": self._header_end,
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._part_data,
            "on_part_end": self._part_end,
        }

    def take(self) -> list[bytes]:
        out, self._pending = self._pending, []
        return out

    def _part_begin(self) -> None:
        self.parts += 1
        if self.parts > MAX_PARTS:
            raise UploadError(400, "Malformed upload", f"more than {MAX_PARTS} multipart fields")
        self._headers = {}
        self._in_file = False

    def _header_field_data(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def _header_value_data(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def _header_end(self) -> None:
        self._headers[self._header_field.lower()] = self._header_value
        self._header_field, self._header_value = b"", b""

    def _headers_finished(self) -> None:
        disposition, opts = parse_options_header(self._headers.get(b"content-disposition", b""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        if name == FILE_FIELD:
            if self.found:
                raise UploadError(400, "Malformed upload", f"more than one field '{FILE_FIELD}'")
            self.found = True
            self._in_file = True
            self.filename = opts.get(b"filename", b"").decode("utf-8", "replace")

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        if not self._in_file:
            return
        piece = bytes(data[start:end])
        self.size += len(piece)
        if self.size > self.max_bytes:
            raise UploadTooLarge(self.max_bytes)
        if len(self.head) < self.HEAD_BYTES:
            self.head += piece[: self.HEAD_BYTES - len(self.head)]
        self._pending.append(piece)

    def _part_end(self) -> None:
        if self._in_file:
            self.finished = True
            self._in_file = False
