"""Receiving a multipart upload straight to disk, hashing it and enforcing the size limit.

The limit is checked against ``Content-Length`` before any of the body is read (413 at
once), and again while the body streams in (a chunked or lying client), so no upload larger
than the limit is ever held in memory or on disk.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect, Request

from service.errors import InvalidRequest, TooLarge, Unsupported
from service.storage import HashingWriter, UploadTooLarge, safe_filename

#: Room for the multipart framing and small fields beyond the file's own limit.
FRAMING_BYTES = 1024 * 1024
SMALL_FIELD_BYTES = 1024 * 1024


@dataclass
class Received:
    """The file part on disk and the small text fields."""

    path: Path | None = None
    filename: str = ""
    size: int = 0
    sha256: str = ""
    fields: dict[str, bytes] = field(default_factory=dict)


class _Collector:
    """MultipartParser callbacks: the ``file`` part to disk, small parts to memory."""

    def __init__(self, make_path, limit: int, file_field: str):
        self.make_path, self.limit, self.file_field = make_path, limit, file_field
        self.out = Received()
        self._header_field = b""
        self._header_value = b""
        self._headers: dict[bytes, bytes] = {}
        self._name = ""
        self._writer: HashingWriter | None = None
        self._buffer: bytearray | None = None

    def callbacks(self) -> dict:
        return {"on_part_begin": self.part_begin, "on_header_field": self.header_field,
                "on_header_value": self.header_value, "on_header_end": self.header_end,
                "on_headers_finished": self.headers_finished, "on_part_data": self.part_data,
                "on_part_end": self.part_end}

    def part_begin(self) -> None:
        self._headers, self._name, self._buffer = {}, "", None

    def header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def header_end(self) -> None:
        self._headers[self._header_field.lower()] = self._header_value
        self._header_field, self._header_value = b"", b""

    def headers_finished(self) -> None:
        _, opts = parse_options_header(self._headers.get(b"content-disposition", b""))
        self._name = opts.get(b"name", b"").decode("utf-8", "replace")
        if self._name == self.file_field and self._writer is None:
            filename = opts.get(b"filename", b"").decode("utf-8", "replace")
            self.out.filename = safe_filename(filename)
            self.out.path = self.make_path(self.out.filename)
            self._writer = HashingWriter(self.out.path, self.limit)
        else:
            self._buffer = bytearray()

    def part_data(self, data: bytes, start: int, end: int) -> None:
        if self._name == self.file_field and self._buffer is None:
            self._writer.write(data[start:end])
            return
        self._buffer += data[start:end]
        if len(self._buffer) > SMALL_FIELD_BYTES:
            raise InvalidRequest(f"multipart field {self._name!r} is over "
                                 f"{SMALL_FIELD_BYTES} bytes")

    def part_end(self) -> None:
        if self._buffer is not None:
            self.out.fields.setdefault(self._name, bytes(self._buffer))
            self._buffer = None
        elif self._writer is not None and not self.out.sha256:
            self._writer.close()
            self.out.size, self.out.sha256 = self._writer.size, self._writer.hexdigest

    def discard(self) -> None:
        """Remove whatever of the file was written, and its private folder."""
        if self._writer is not None:
            self._writer.discard()
            shutil.rmtree(self.out.path.parent, ignore_errors=True)


def check_length(request: Request, limit: int) -> None:
    """413 from the declared length alone, before the body is read."""
    declared = request.headers.get("content-length")
    if declared is None:
        return
    try:
        n = int(declared)
    except ValueError as exc:
        raise InvalidRequest(f"Content-Length {declared!r} is not a number") from exc
    if n > limit + FRAMING_BYTES:
        raise TooLarge(f"the upload is {n} bytes; the limit is {limit} bytes",
                       details={"limit_bytes": limit, "declared_bytes": n})


def boundary_of(request: Request) -> bytes:
    ctype, opts = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data" or not opts.get(b"boundary"):
        raise Unsupported("send the upload as multipart/form-data with a 'file' field")
    return opts[b"boundary"]


async def receive(request: Request, make_path, limit: int, file_field: str = "file",
                  ) -> Received:
    """Stream a multipart body to disk (see module docstring); cleans up on any error."""
    check_length(request, limit)
    collector = _Collector(make_path, limit, file_field)
    parser = MultipartParser(boundary_of(request), collector.callbacks())
    total = 0
    try:
        async for chunk in request.stream():
            total += len(chunk)
            if total > limit + FRAMING_BYTES:
                raise UploadTooLarge(limit)
            # Writing (and the fsync at the end of the file part) runs off the event loop.
            await run_in_threadpool(parser.write, chunk)
        await run_in_threadpool(parser.finalize)
    except UploadTooLarge as exc:
        await run_in_threadpool(collector.discard)
        raise TooLarge(f"the upload went past the limit of {limit} bytes while it was "
                       "received", details={"limit_bytes": limit}) from exc
    except MultipartParseError as exc:
        collector.discard()
        raise InvalidRequest(f"not a valid multipart/form-data body ({exc})") from exc
    except (ClientDisconnect, InvalidRequest):
        collector.discard()
        raise
    if collector.out.path is None or not collector.out.sha256:
        collector.discard()
        raise InvalidRequest(f"the multipart field {file_field!r} (the file) is missing or "
                             "incomplete")
    return collector.out
