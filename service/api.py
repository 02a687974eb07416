"""The HTTP API (spec/interface.md, "HTTP API"): thin routes over ``service.app_logic``.

Each route parses, authorises (bearer token, role reader < uploader < admin) and calls one
application-layer function. Every 4xx/5xx answer has the one schema of ``service.errors``.
Run with ``uvicorn --factory service.api:create_app`` or ``flightmet up``.
"""

from __future__ import annotations

import datetime as dt
import logging
import time
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Histogram,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from pydantic import BaseModel, Field
from sqlalchemy import func, select, text
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from processing.errors import BadInput
from processing.provenance import PROCESSING_VERSION
from service import app_logic, uploads
from service.auth import authorise
from service.catalog.db import session_scope
from service.catalog.models import JOB_STATES, Job, Token
from service.errors import ErrorResponse, InvalidRequest, ServiceError, TooLarge, error_doc
from service.params import parse_time
from service.settings import Settings, get_settings
from service.storage import StorageUnavailable
from service.web import mount as mount_pages

log = logging.getLogger("service.api")

AUTH_ERRORS = (401, 403)


# ------------------------------------------------------------------------------ models

class UploadOut(BaseModel):
    job_id: str
    dump_id: str = Field(description="sha256 of the uploaded bytes")
    duplicate: bool = Field(description="the same bytes were uploaded before")
    new_job: bool = Field(description="a job was started for this upload")
    contents: dict[str, Any] = Field(description="what the upload holds, as classified")


class ChildJobOut(BaseModel):
    job_id: str
    flight_id: str | None
    state: Literal["queued", "running", "succeeded", "failed"]
    progress: float = Field(ge=0.0, le=1.0)
    stage: str | None
    stages: dict[str, Any] = Field(description="each stage's fraction done on this flight")
    attempts: int
    worker: str | None = Field(description="the worker process running (or that ran) it: "
                                           "host:pid:attempt")
    warnings: list[str]
    error: dict[str, Any] | None
    started_at: dt.datetime | None
    finished_at: dt.datetime | None


class JobOut(BaseModel):
    job_id: str
    dump_id: str
    kind: str
    state: Literal["queued", "running", "waiting", "succeeded", "failed"] = Field(
        description="waiting: the dump is ingested and its flights' jobs (children) run")
    parent_id: str | None = Field(None, description="a flight's job: its dump's job")
    flight_id: str | None = Field(None, description="a flight's job: its flight")
    children: list[ChildJobOut] = Field(
        default_factory=list, description="a dump's job: one job per flight, each a task "
                                          "of its own on any worker")
    progress: float = Field(ge=0.0, le=1.0)
    stage: str | None
    stages: dict[str, Any] = Field(
        description="each stage's fraction done (or \"failed: <why>\" for a diagnosis "
                    "that failed while the products are complete)")
    config_version: int | None
    flights: list[str]
    error: dict[str, Any] | None = Field(
        description="on failure: status (4xx: the dump is at fault, 5xx: flightmet), code, "
                    "message and details (what the dump holds)")
    warnings: list[str] = Field(
        default_factory=list,
        description="a succeeded job's flights' degraded stages (with the fallback used) and "
                    "stage warnings, one line each: 'flight: stage: status (reasons)'")
    attempts: int
    processing_version: str
    config_hash: str
    created_at: dt.datetime
    finished_at: dt.datetime | None


class Page(BaseModel):
    total: int = Field(description="items matching the filters, over all pages")
    offset: int
    limit: int
    next_offset: int | None = Field(description="offset of the next page (null: last page)")


class FlightOut(BaseModel):
    flight_id: str = Field(description="catalog key: UTC start, aircraft, dump hash prefix")
    source_flight_id: str = Field(description="the chain's flight id (UTC start second)")
    dump_id: str
    aircraft: str
    date: str
    utc_start: dt.datetime
    utc_end: dt.datetime
    duration_s: float | None
    complete: bool = Field(description="no file of this copy was found cut short")
    lat_deg: float | None
    lon_deg: float | None
    group_id: str = Field(description="copies of one flight (overlapping, same aircraft)")
    primary: bool = Field(description="the copy that stands for its group (complete, "
                                      "longest)")
    copies: list[str] = Field(description="the other copies of this flight")
    state: str
    processing_version: str | None
    config_hash: str | None
    products: list[str]
    documents: list[str]
    current: bool = Field(description="the result is from the current processing version")


class FlightsOut(Page):
    flights: list[FlightOut]


class JobsOut(Page):
    jobs: list[JobOut]


class DumpOut(BaseModel):
    dump_id: str
    filename: str
    size_bytes: int
    state: Literal["accepted", "rejected"]
    rejected: dict[str, Any] | None = Field(description="why the chain could not read it")
    config_version: int
    configs: list[dict[str, Any]] = Field(description="every configuration version")
    flights: list[str]
    created_at: dt.datetime


class DumpsOut(Page):
    dumps: list[DumpOut]


class SoundingListOut(Page):
    soundings: list[dict[str, Any]]


class ConfigOut(BaseModel):
    dump_id: str
    config_version: int
    config_hash: str
    job_id: str


class TokenOut(BaseModel):
    id: int
    role: str
    name: str
    created_at: dt.datetime
    revoked_at: dt.datetime | None


class SoundingsOut(BaseModel):
    soundings: list[dict[str, Any]]
    matched: list[dict[str, Any]]
    unmatched: list[dict[str, Any]] = Field(
        default_factory=list, description="soundings matched to no flight, each with the "
        "reason: no launch time, too long before/after (hours), too far (km)")
    jobs: list[str]


class ReprocessIn(BaseModel):
    flight_ids: list[str] | None = Field(None, description="only these flights' dumps")
    force: bool = Field(False, description="reprocess even results that are current")


class ReprocessOut(BaseModel):
    dumps: list[str]
    jobs: list[str]
    new_jobs: int


class Health(BaseModel):
    status: str
    processing_version: str
    catalog: str


MULTIPART_DOC = {"requestBody": {"required": True, "content": {"multipart/form-data": {
    "schema": {"type": "object", "required": ["file"], "properties": {
        "file": {"type": "string", "format": "binary",
                 "description": "a zip or tar of the drive, or one log file"},
        "aircraft": {"type": "string", "format": "binary",
                     "description": "aircraft.toml (optional; the service default otherwise)"},
    }}}}}}
SOUNDING_DOC = {"requestBody": {"required": True, "content": {"multipart/form-data": {
    "schema": {"type": "object", "required": ["file"], "properties": {
        "file": {"type": "string", "format": "binary",
                 "description": "Wyoming TEXT:LIST or TEXT:CSV, or IGRA v2"}}}}}}}
PRODUCT_CONTENT = {200: {"description": "the rows", "content": {
    "application/json": {"schema": {"type": "object"}},
    "text/csv": {"schema": {"type": "string"}},
    "application/vnd.apache.parquet": {"schema": {"type": "string", "format": "binary"}},
    "application/x-netcdf": {"schema": {"type": "string", "format": "binary"}}}}}


# ------------------------------------------------------------------------------ metrics

class CatalogCollector:
    """Jobs by state, read from the catalog at scrape time."""

    def __init__(self, settings: Settings):
        self.settings = settings

    def collect(self):
        g = GaugeMetricFamily("flightmet_jobs", "jobs in the catalog by state (dumps' and "
                              "flights' jobs)", labels=["state"])
        try:
            with session_scope(self.settings.catalog) as s:
                counts = dict(s.execute(select(Job.state, func.count()).group_by(Job.state))
                              .all())
        except OperationalError:
            counts = {}
        for state in JOB_STATES:
            g.add_metric([state], counts.get(state, 0))
        yield g
        w = GaugeMetricFamily("flightmet_jobs_with_warnings",
                              "succeeded dumps' jobs whose flights have a degraded stage or a "
                              "warning")
        try:
            with session_scope(self.settings.catalog) as s:
                n = sum(1 for ws in s.scalars(select(Job.warnings).where(
                    Job.state == "succeeded", Job.parent_id.is_(None))) if ws)
        except OperationalError:
            n = 0
        w.add_metric([], n)
        yield w


def make_metrics(settings: Settings):
    registry = CollectorRegistry()
    requests = Counter("flightmet_http_requests", "HTTP requests",
                       ["method", "route", "status"], registry=registry)
    latency = Histogram("flightmet_http_request_seconds", "HTTP request latency",
                        ["method", "route"], registry=registry)
    uploaded = Counter("flightmet_upload_bytes", "bytes accepted in uploads", registry=registry)
    registry.register(CatalogCollector(settings))
    return registry, requests, latency, uploaded


# ------------------------------------------------------------------------------ app

def create_app(settings: Settings | None = None, ctx: app_logic.Context | None = None
               ) -> FastAPI:
    """The FastAPI application over ``settings`` (default: the environment)."""
    settings = settings or get_settings()
    settings.use_tmp_dir()
    ctx = ctx or app_logic.Context(settings)
    app = FastAPI(title="flightmet", version=PROCESSING_VERSION,
                  description="Upload AIMMS-20-class thumb-drive dumps; query wind, "
                              "temperature and reports. Errors: one schema "
                              "(ErrorResponse) for every 4xx/5xx.")
    app.state.ctx = ctx
    registry, requests, latency, uploaded = make_metrics(settings)
    app.state.uploaded = uploaded
    _install_handlers(app)

    @app.middleware("http")
    async def _measure(request: Request, call_next):
        t0 = time.perf_counter()
        response = await call_next(request)
        route = getattr(request.scope.get("route"), "path", "unmatched")
        requests.labels(request.method, route, str(response.status_code)).inc()
        latency.labels(request.method, route).observe(time.perf_counter() - t0)
        return response

    @app.get("/healthz", response_model=Health, tags=["ops"], responses=error_doc(503))
    def healthz() -> Health:
        try:
            with session_scope(settings.catalog) as s:
                s.execute(text("SELECT 1"))
        except OperationalError as exc:
            raise _Unavailable(f"the catalog is unreachable ({exc.orig})") from exc
        return Health(status="ok", processing_version=PROCESSING_VERSION, catalog="ok")

    @app.get("/metrics", tags=["ops"], response_class=Response,
             responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}},
                        **error_doc()})
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    app.include_router(_router(ctx), prefix="/api/v1")
    mount_pages(app, ctx)  # the web pages (docs/web.md), outside /api/v1
    return app


class _Unavailable(ServiceError):
    status, code = 503, "unavailable"


def _install_handlers(app: FastAPI) -> None:
    def reply(status: int, code: str, message: str, details=None) -> JSONResponse:
        return JSONResponse({"error": {"status": status, "code": code, "message": message,
                                       "details": details}}, status_code=status)

    @app.exception_handler(ServiceError)
    async def _service(_request, exc: ServiceError):
        return JSONResponse(exc.body(), status_code=exc.status)

    @app.exception_handler(BadInput)
    async def _bad_input(_request, exc: BadInput):
        return reply(422, "bad_input", str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation(_request, exc: RequestValidationError):
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", "")}
                  for e in exc.errors()]
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        where = ".".join(str(x) for x in first["loc"])
        return reply(422, "invalid_request", f"{where}: {first['msg']}", errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return reply(exc.status_code, code, str(exc.detail))

    @app.exception_handler(StorageUnavailable)
    async def _storage(_request, exc: StorageUnavailable):
        return reply(503, "unavailable", f"{exc}; try again shortly")

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        log.exception("unhandled error", extra={"path": request.url.path})
        return reply(500, "internal_error", f"flightmet failed ({type(exc).__name__}); the "
                     "fault is logged")


def _require(needed: str):
    def dep(request: Request) -> Token:
        ctx = request.app.state.ctx
        return authorise(ctx.catalog, request.headers.get("authorization"), needed)
    return dep


Reader = Annotated[Token, Depends(_require("reader"))]
Uploader = Annotated[Token, Depends(_require("uploader"))]
Admin = Annotated[Token, Depends(_require("admin"))]


def _router(ctx: app_logic.Context) -> APIRouter:
    r = APIRouter()

    @r.post("/uploads", status_code=202, response_model=UploadOut, tags=["uploads"],
            openapi_extra=MULTIPART_DOC, responses=error_doc(*AUTH_ERRORS, 413, 415, 422))
    async def upload(token: Uploader, request: Request, reprocess: bool = False):
        """Upload a dump: streamed to disk, checked, kept by content hash, queued."""
        got = await _receive(request, ctx)
        try:
            aircraft = got.fields.get("aircraft")
            out = await run_in_threadpool(
                app_logic.accept_upload, ctx, got.path, got.sha256, got.size, got.filename,
                aircraft.decode("utf-8", "replace") if aircraft else None, reprocess, token.id)
        finally:
            app_logic.discard_upload(got.path)
        request.app.state.uploaded.inc(got.size)
        return out

    @r.get("/jobs", response_model=JobsOut, tags=["jobs"],
           responses=error_doc(*AUTH_ERRORS, 422))
    def jobs(_t: Reader, state: Literal["queued", "running", "waiting", "succeeded",
                                        "failed"] | None = None,
             dump_id: str | None = None, limit: Limit = 100, offset: Offset = 0):
        """Jobs, newest first, one page of them."""
        return app_logic.list_jobs(ctx, state, dump_id, limit, offset)

    @r.get("/jobs/{job_id}", response_model=JobOut, tags=["jobs"],
           responses=error_doc(*AUTH_ERRORS, 404, 422))
    def job(_t: Reader, job_id: str):
        """A job's state, progress and stage; on failure the reason."""
        return app_logic.job_status(ctx, job_id)

    @r.get("/dumps", response_model=DumpsOut, tags=["dumps"],
           responses=error_doc(*AUTH_ERRORS, 422))
    def dumps(_t: Reader, state: Literal["accepted", "rejected"] | None = None,
              limit: Limit = 100, offset: Offset = 0):
        """Every dump accepted, newest first (rejected ones with the reason)."""
        return app_logic.list_dumps(ctx, state, limit, offset)

    @r.get("/dumps/{dump_id}", response_model=DumpOut, tags=["dumps"],
           responses=error_doc(*AUTH_ERRORS, 404, 422))
    def dump(_t: Reader, dump_id: str):
        """A dump, its configuration versions and its flights."""
        return app_logic.dump_info(ctx, dump_id)

    @r.put("/dumps/{dump_id}/config", response_model=ConfigOut, status_code=202,
           tags=["admin"], openapi_extra=TOML_DOC,
           responses=error_doc(*AUTH_ERRORS, 404, 409, 413, 422))
    async def dump_config(token: Admin, dump_id: str, request: Request, reason: str = ""):
        """A new configuration version of a dump (aircraft.toml as the body) and its job."""
        text = await _small_body(request)
        return await run_in_threadpool(app_logic.set_dump_config, ctx, dump_id, text,
                                       token.id, reason)

    @r.get("/flights", response_model=FlightsOut, tags=["flights"],
           responses=error_doc(*AUTH_ERRORS, 422))
    def flights(_t: Reader,
                date_from: Annotated[str | None, Query(description="YYYY-MM-DD")] = None,
                date_to: Annotated[str | None, Query(description="YYYY-MM-DD")] = None,
                aircraft: str | None = None,
                state: Literal["queued", "running", "succeeded", "failed"] | None = None,
                processing_version: str | None = None,
                copies: Annotated[bool, Query(description="every copy of each flight, not "
                                                          "only the primary")] = False,
                limit: Limit = 1000, offset: Offset = 0):
        """Flights with their state, date and processing version, one page of them."""
        return app_logic.list_flights(ctx, date_from, date_to, aircraft, state,
                                      processing_version, limit, offset, copies)

    @r.get("/flights/{flight_id}", response_model=FlightOut, tags=["flights"],
           responses=error_doc(*AUTH_ERRORS, 404, 422))
    def flight(_t: Reader, flight_id: str):
        """One flight (any copy) and its copies."""
        return app_logic.flight_info(ctx, flight_id)

    for product in ("wind", "temperature", "navigation"):
        _product_route(r, ctx, product)
    _any_product_route(r, ctx)
    for doc in ("report", "radiosonde", "diagnosis"):
        _document_route(r, ctx, doc)
    _any_document_route(r, ctx)

    @r.post("/soundings", response_model=SoundingsOut, tags=["soundings"],
            openapi_extra=SOUNDING_DOC, responses=error_doc(*AUTH_ERRORS, 413, 415, 422))
    async def soundings(_t: Uploader, request: Request, reprocess: bool = True):
        """Add a radiosonde file; it is matched to flights by time and place."""
        got = await _receive(request, ctx, limit=64 * 1024**2)
        try:
            return await run_in_threadpool(app_logic.add_sounding, ctx, got.path, got.sha256,
                                           got.filename, reprocess)
        finally:
            app_logic.discard_upload(got.path)

    @r.get("/soundings", response_model=SoundingListOut, tags=["soundings"],
           responses=error_doc(*AUTH_ERRORS, 422))
    def sounding_list(_t: Reader, limit: Limit = 100, offset: Offset = 0):
        """Soundings by launch time, one page of them."""
        return app_logic.list_soundings(ctx, limit, offset)

    @r.post("/reprocess", response_model=ReprocessOut, tags=["admin"],
            responses=error_doc(*AUTH_ERRORS, 404, 422))
    def reprocess(_t: Admin, body: ReprocessIn | None = None):
        """Reprocess the archive (what the nightly job runs), or the named flights."""
        body = body or ReprocessIn()
        return app_logic.reprocess(ctx, body.flight_ids, body.force)

    return r


async def _receive(request: Request, ctx: app_logic.Context, limit: int | None = None):
    try:
        return await uploads.receive(
            request, lambda name: app_logic.upload_path(ctx, name),
            limit or ctx.settings.max_upload_bytes)
    except ClientDisconnect as exc:
        raise InvalidRequest("the client went away before the upload was complete") from exc


Start = Annotated[str | None, Query(
    description="inclusive: GPS seconds or ISO 8601 UTC (2026-04-30T02:00:00Z)")]
End = Annotated[str | None, Query(
    description="exclusive: GPS seconds or ISO 8601 UTC (2026-04-30T02:10:00Z)")]
Limit = Annotated[int, Query(ge=1, le=10000, description="items per page")]
Offset = Annotated[int, Query(ge=0, le=2**31, description="items to skip")]
TOML_DOC = {"requestBody": {"required": True, "content": {
    "text/plain": {"schema": {"type": "string", "description": "aircraft.toml (any "
                                                              "content type is read)"}}}}}
SMALL_BODY_BYTES = 1024 * 1024


async def _small_body(request: Request) -> str:
    """A small text body (an aircraft.toml), read with a size limit."""
    uploads.check_length(request, SMALL_BODY_BYTES)
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > SMALL_BODY_BYTES:
            raise TooLarge(f"the body is over {SMALL_BODY_BYTES} bytes")
    return body.decode("utf-8", "replace")
Vars = Annotated[str | None, Query(description="comma-separated variable names")]
Rate = Annotated[int | None, Query(
    description="20, 5 or 1 Hz, by block averaging (default: the product's own rate)",
    json_schema_extra={"enum": [20, 5, 1]})]
Format = Literal["json", "csv", "parquet", "netcdf"]


def _product_response(ctx, flight_id, product, start, end, vars, rate, fmt) -> Response:
    names = [v.strip() for v in vars.split(",") if v.strip()] if vars else None
    body, media = app_logic.query_product(ctx, flight_id, product, parse_time(start, "start"),
                                          parse_time(end, "end"), names, rate, fmt)
    return Response(body, media_type=media)


def _product_route(r: APIRouter, ctx, product: str) -> None:
    @r.get(f"/flights/{{flight_id}}/{product}", tags=["flights"], response_class=Response,
           responses={**PRODUCT_CONTENT, **error_doc(*AUTH_ERRORS, 404, 422)},
           name=f"flight_{product}", summary=f"{product} of a flight")
    def query(_t: Reader, flight_id: str, start: Start = None, end: End = None,
              vars: Vars = None, rate: Rate = None, format: Format = "json"):
        return _product_response(ctx, flight_id, product, start, end, vars, rate, format)


def _any_product_route(r: APIRouter, ctx) -> None:
    @r.get("/flights/{flight_id}/products/{product}", tags=["flights"],
           response_class=Response, name="flight_product", summary="any product of a flight",
           responses={**PRODUCT_CONTENT, **error_doc(*AUTH_ERRORS, 404, 422)})
    def query(_t: Reader, flight_id: str, product: str, start: Start = None, end: End = None,
              vars: Vars = None, rate: Rate = None, format: Format = "json"):
        return _product_response(ctx, flight_id, product, start, end, vars, rate, format)


def _document_route(r: APIRouter, ctx, name: str) -> None:
    @r.get(f"/flights/{{flight_id}}/{name}", tags=["flights"],
           response_model=dict[str, Any], responses=error_doc(*AUTH_ERRORS, 404, 422),
           name=f"flight_{name}", summary=f"{name}.json of a flight")
    def document(_t: Reader, flight_id: str):
        return app_logic.flight_document(ctx, flight_id, name)


def _any_document_route(r: APIRouter, ctx) -> None:
    @r.get("/flights/{flight_id}/documents/{name}", tags=["flights"],
           response_model=dict[str, Any], responses=error_doc(*AUTH_ERRORS, 404, 422),
           name="flight_document", summary="any JSON document of a flight")
    def document(_t: Reader, flight_id: str, name: str):
        return app_logic.flight_document(ctx, flight_id, name)


__all__ = ["ErrorResponse", "create_app"]
