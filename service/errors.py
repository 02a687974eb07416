"""The one error schema of every 4xx/5xx answer, and the errors the application layer raises.

``{"error": {"status": 404, "code": "not_found", "message": "...", "details": {...}}}``
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field


class ErrorBody(BaseModel):
    status: int = Field(description="the HTTP status, repeated")
    code: str = Field(description="a stable machine-readable name of the error")
    message: str = Field(description="what was wrong, for a person")
    details: dict[str, Any] | list[Any] | None = Field(
        None, description="structured context, e.g. the ingest report of a bad dump")


class ErrorResponse(BaseModel):
    """Every 4xx/5xx answer of the API."""

    error: ErrorBody


class ServiceError(Exception):
    """An error the application layer reports to a caller (HTTP or command line)."""

    status = 400
    code = "bad_request"

    def __init__(self, message: str, details: Any = None):
        super().__init__(message)
        self.message = message
        self.details = details

    def body(self) -> dict:
        return ErrorResponse(error=ErrorBody(status=self.status, code=self.code,
                                             message=scrub_paths(self.message),
                                             details=scrub_paths(self.details))).model_dump()


class Unauthorized(ServiceError):
    status, code = 401, "unauthorized"


class Forbidden(ServiceError):
    status, code = 403, "forbidden"


class NotFound(ServiceError):
    status, code = 404, "not_found"


class TooLarge(ServiceError):
    status, code = 413, "too_large"


class BadUpload(ServiceError):
    status, code = 422, "bad_input"


class Unsupported(ServiceError):
    status, code = 415, "unsupported_media_type"


def error_doc(*statuses: int) -> dict:
    """OpenAPI ``responses`` entries for the given statuses, all in the one error schema."""
    names = {400: "bad request", 401: "no or unknown token", 403: "role too weak",
             404: "no such resource", 413: "too large", 415: "unsupported media type",
             422: "invalid input", 500: "internal error", 503: "unavailable"}
    return {s: {"model": ErrorResponse, "description": names.get(s, "error")}
            for s in sorted({400, *statuses, 500})}


class InvalidRequest(ServiceError):
    status, code = 422, "invalid_request"


class Conflict(ServiceError):
    status, code = 409, "conflict"


#: First components of absolute paths on a server (FHS, and where this process runs); an
#: absolute path under any other (an API path such as /api/v1/...) is left alone.
_ROOTS = {"tmp", "var", "home", "root", "srv", "opt", "usr", "etc", "mnt", "media", "data",
          "run", "proc", "dev", "private", "Users", "work",
          *(Path(p).parts[1] for p in (os.getcwd(), tempfile.gettempdir(), sys.prefix)
            if len(Path(p).parts) > 1)}
_PART = r"[^\s'\"`:;,()<>\[\]{}/]+"
_ABS_PATH = re.compile(rf"(?<![\w.:/])/(?:{'|'.join(map(re.escape, sorted(_ROOTS)))})"
                       rf"(?:/{_PART})*/({_PART})?")


def scrub_paths(value: Any) -> Any:
    """``value`` with every absolute path cut to its last component (no server paths leak).

    Strings, and the strings inside lists and dicts, are rewritten; other values pass.
    """
    if isinstance(value, str):
        return _ABS_PATH.sub(lambda m: m.group(1) or ".", value)
    if isinstance(value, dict):
        return {k: scrub_paths(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [scrub_paths(v) for v in value]
    return value
