"""The one error schema of every 4xx/5xx answer, and the errors the application layer raises.

``{"error": {"status": 404, "code": "not_found", "message": "...", "details": {...}}}``
"""

from __future__ import annotations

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
                                             message=self.message,
                                             details=self.details)).model_dump()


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
