"""The pages and the small JSON feeds their scripts read (outside /api/v1).

Pages are rendered on the server with Jinja2; a page's script only fetches what changes
after it loaded (a zoomed window of a series, the jobs' progress). Every route authorises
through ``Sessions.user`` (bearer header or session cookie, the same tokens and roles as the
API); forms that change something check the session's CSRF value.
"""

from __future__ import annotations

import datetime as dt
import functools
import logging
import math
import re
from pathlib import Path
from typing import Annotated
from urllib.parse import urlencode

import numpy as np
from fastapi import APIRouter, Form, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates
from sqlalchemy import select
from starlette.requests import ClientDisconnect

from processing.frames import utc_unix_to_gps_seconds
from processing.temperature import QC_BAD
from service import app_logic, queries, uploads
from service.catalog.db import session_scope
from service.catalog.models import Flight, Result, SoundingMatch
from service.errors import InvalidRequest, NotFound, ServiceError
from service.web import data, figures, series
from service.web.session import COOKIE, CSRF_HEADER, LOGIN_COOKIE, LoginRequired, Sessions

log = logging.getLogger("service.web")
HERE = Path(__file__).parent
#: Samples whose flags make them unfit for use: the wind stage's good-sample test (bits 0-5,
#: processing.wind_product.QC_BITS) and the temperature product's QC_BAD.
BAD_FLAGS = {"wind": 0b111111, "temperature": QC_BAD}
SERIES_VARS = {"wind": ("u_ms", "v_ms", "w_ms", "tas_ms", "alt_m"),
               "temperature": ("static_temperature_c", "static_temperature_uncorrected_c",
                               "alt_m")}
#: Pages load scripts, styles and images from this site only and are never framed.
PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; "
                               "frame-ancestors 'none'; form-action 'self'; base-uri 'none'",
    "X-Content-Type-Options": "nosniff", "Referrer-Policy": "same-origin",
}
#: Messages the sign-in page shows, by the code in its query (no text is reflected).
LOGIN_ERRORS = {"token": "That token is unknown or revoked."}
FIGURE_NAME = re.compile(r"^(plots/)?[A-Za-z0-9_.-]+\.png$")


class Web:
    """What the pages share: the application context, sessions, templates, caches."""

    def __init__(self, ctx: app_logic.Context):
        self.ctx = ctx
        self.sessions = Sessions(ctx.settings)
        self.templates = Jinja2Templates(directory=HERE / "templates")
        self.templates.env.globals["duration"] = duration_text
        self.summaries = data.SummaryCache(ctx.storage)

    def render(self, request: Request, name: str, status: int = 200, **context) -> HTMLResponse:
        return self.templates.TemplateResponse(request, name, context, status_code=status,
                                               headers=PAGE_HEADERS)

    def error_page(self, request: Request, exc: ServiceError, user=None) -> HTMLResponse:
        titles = {403: "Not allowed", 404: "Not found", 422: "Not understood"}
        return self.render(request, "error.html", status=exc.status, user=user,
                           status_code=exc.status, title=titles.get(exc.status, "Error"),
                           message=exc.message)


def duration_text(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _page(web: Web):
    """Page routes render a ServiceError as an HTML page (LoginRequired goes to /login)."""
    def wrap(fn):
        @functools.wraps(fn)
        def inner(request: Request, *args, **kwargs):
            try:
                return fn(request, *args, **kwargs)
            except LoginRequired:
                raise
            except ServiceError as exc:
                return web.error_page(request, exc)
        return inner
    return wrap


def safe_next(path: str | None) -> str:
    """A local path to go to after signing in (never another site)."""
    if not path or not path.startswith("/") or path.startswith("//") or "\\" in path:
        return "/"
    return path


def parse_time(text: str | None, name: str) -> float | None:
    """GPS seconds from a number (GPS seconds) or an ISO 8601 UTC time."""
    if text is None or not str(text).strip():
        return None
    text = str(text).strip()
    try:
        value = float(text)
    except ValueError:
        try:
            when = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
        except ValueError as exc:
            raise InvalidRequest(f"{name} must be GPS seconds or an ISO 8601 UTC time, not "
                                 f"{text!r}") from exc
        if when.tzinfo is None:
            when = when.replace(tzinfo=dt.UTC)
        value = float(utc_unix_to_gps_seconds(when.timestamp()))
    if not math.isfinite(value):
        raise InvalidRequest(f"{name} must be finite, not {text!r}")
    return value


def _date(text: str | None, name: str) -> dt.date | None:
    if not text:
        return None
    try:
        return dt.date.fromisoformat(text)
    except ValueError as exc:
        raise InvalidRequest(f"{name} must be a date YYYY-MM-DD, not {text!r}") from exc


def router(web: Web) -> APIRouter:
    r = APIRouter(include_in_schema=False)
    html = _page(web)
    _auth_routes(r, web)
    _flight_list_route(r, web, html)
    _flight_routes(r, web, html)
    _job_routes(r, web, html)
    return r


# ------------------------------------------------------------------------------ sign in

def _auth_routes(r: APIRouter, web: Web) -> None:
    cookie_args = {"httponly": True, "samesite": "strict", "path": "/"}

    @r.get("/login", response_class=HTMLResponse)
    def login_form(request: Request, next: str = "/", error: str | None = None):
        nonce, signed = web.sessions.login_nonce()
        resp = web.render(request, "login.html", user=None, csrf=nonce, next=safe_next(next),
                          error=LOGIN_ERRORS.get(error or ""),
                          hours=round(web.sessions.max_age_s / 3600, 1))
        resp.set_cookie(LOGIN_COOKIE, signed, max_age=3600, **cookie_args)
        return resp

    @r.post("/login")
    def login(request: Request, token: Annotated[str, Form()] = "",
              csrf: Annotated[str, Form()] = "", next: Annotated[str, Form()] = "/"):
        web.sessions.check_login_nonce(request.cookies.get(LOGIN_COOKIE), csrf)
        try:
            value, user = web.sessions.sign_in(token)
        except ServiceError as exc:
            log.info("sign-in refused", extra={"reason": exc.message})
            return RedirectResponse("/login?" + urlencode(
                {"next": safe_next(next), "error": "token"}), 303)
        log.info("signed in", extra={"token_id": user.token_id, "role": user.role})
        resp = RedirectResponse(safe_next(next), 303)
        resp.set_cookie(COOKIE, value, max_age=web.sessions.max_age_s,
                        secure=request.url.scheme == "https", **cookie_args)
        resp.delete_cookie(LOGIN_COOKIE, path="/")
        return resp

    @r.post("/logout")
    def logout(request: Request, csrf: Annotated[str, Form()] = ""):
        user = web.sessions.user(request)
        web.sessions.check_csrf(user, csrf)
        resp = RedirectResponse("/login", 303)
        resp.delete_cookie(COOKIE, path="/")
        return resp


# ------------------------------------------------------------------------------ flights

def _flight_list_route(r: APIRouter, web: Web, html) -> None:
    @r.get("/", response_class=HTMLResponse)
    @html
    def flights(request: Request, date_from: str | None = None, date_to: str | None = None,
                aircraft: str | None = None, sort: str = "date", order: str = "desc",
                page: Annotated[int, Query(ge=1, le=10**6)] = 1,
                per_page: int = 50):
        user = web.sessions.user(request)
        if sort not in data.SORTS:
            raise InvalidRequest(f"sort must be one of {', '.join(data.SORTS)}")
        if order not in ("asc", "desc"):
            raise InvalidRequest("order must be asc or desc")
        if per_page not in data.PAGE_SIZES:
            raise InvalidRequest(f"per_page must be one of {data.PAGE_SIZES}")
        q = {"date_from": date_from or None, "date_to": date_to or None,
             "aircraft": aircraft or None, "sort": sort, "order": order, "page": page,
             "per_page": per_page}
        got = data.flight_page(web.ctx.catalog, web.summaries,
                               date_from=_date(q["date_from"], "date_from"),
                               date_to=_date(q["date_to"], "date_to"), aircraft=q["aircraft"],
                               sort=sort, descending=order == "desc", page=page,
                               per_page=per_page)
        pages = max(1, math.ceil(got["total"] / per_page))

        def query_url(**change) -> str:
            merged = {k: v for k, v in {**q, **change}.items() if v is not None}
            return "/?" + urlencode(merged)

        def aria_sort(key: str) -> str:
            if key != sort:
                return "none"
            return "descending" if order == "desc" else "ascending"

        first = (page - 1) * per_page + 1
        return web.render(request, "flights.html", user=user, section="flights", q=q,
                          rows=got["rows"], total=got["total"], pages=pages,
                          aircraft=got["aircraft"], page_sizes=data.PAGE_SIZES,
                          first=first, last=first + len(got["rows"]) - 1,
                          query_url=query_url, aria_sort=aria_sort)


def _flight(web: Web, flight_id: str) -> tuple[Flight, Result | None, list[SoundingMatch]]:
    with session_scope(web.ctx.catalog) as s:
        fl = s.get(Flight, flight_id)
        if fl is None:
            raise NotFound(f"no flight {flight_id!r}")
        res = s.get(Result, fl.result_id) if fl.result_id is not None else None
        matches = list(s.scalars(select(SoundingMatch)
                                 .where(SoundingMatch.flight_id == flight_id)
                                 .order_by(SoundingMatch.hours_apart)))
    return fl, res, matches


def _figure_names(web: Web, res: Result) -> list[str]:
    st = web.ctx.storage
    top = [n for n in st.list(res.storage_key) if n.endswith(".png")]
    plots = [f"plots/{n}" for n in st.list(f"{res.storage_key}/plots") if n.endswith(".png")]
    return top + plots


def _track(web: Web, flight_id: str, res: Result) -> str | None:
    if "navigation" not in res.products:
        return None
    table, _ = queries.read_window(web.ctx.storage, f"{res.storage_key}/navigation.parquet",
                                   "navigation", None, None, ["lat_deg", "lon_deg", "alt_m"])
    cols = {c: table.column(c).to_numpy(zero_copy_only=False).astype(float)
            for c in ("lat_deg", "lon_deg", "alt_m")}
    if not np.isfinite(cols["lat_deg"]).any():
        return None
    return figures.track_svg(cols["lat_deg"], cols["lon_deg"], cols["alt_m"])


def _flight_routes(r: APIRouter, web: Web, html) -> None:
    @r.get("/flights/{flight_id}", response_class=HTMLResponse)
    @html
    def flight(request: Request, flight_id: str):
        user = web.sessions.user(request)
        fl, res, matches = _flight(web, flight_id)
        ctx = {"user": user, "section": "flights", "fl": fl, "res": res, "matches": matches,
               "duration_s": (fl.utc_end - fl.utc_start).total_seconds()}
        if res is not None:
            summary = web.summaries.get(res)
            doc = {name: data.read_document(web.ctx.storage, res, name)
                   for name in ("diagnosis", "radiosonde", "turbulence")}
            ctx.update(
                health=summary.health, skipped=summary.skipped, finding=summary.finding,
                warnings=summary.warnings,
                track=_track(web, flight_id, res),
                radiosonde=doc["radiosonde"],
                profiles=figures.radiosonde_figures(doc["radiosonde"] or {}),
                spectra=figures.spectrum_figures(doc["turbulence"] or {}),
                diagnosis=doc["diagnosis"], figures=_figure_names(web, res),
                formats=[f for f in queries.FORMATS if f != "json"],
                charts=[p for p in SERIES_VARS if p in res.products])
        return web.render(request, "flight.html", **ctx)

    @r.get("/flights/{flight_id}/series/{product}")
    def flight_series(request: Request, flight_id: str, product: str,
                      start: str | None = None, end: str | None = None,
                      px: Annotated[int, Query(ge=series.MIN_PX, le=series.MAX_PX)] = 1000):
        web.sessions.user(request)
        if product not in SERIES_VARS:
            raise NotFound(f"no plotted series {product!r}; series: {', '.join(SERIES_VARS)}")
        t0, t1 = parse_time(start, "start"), parse_time(end, "end")
        if t0 is not None and t1 is not None and t1 <= t0:
            raise InvalidRequest("end must be after start")
        res = app_logic.current_result(web.ctx, flight_id)
        if product not in res.products:
            raise NotFound(f"flight {flight_id} has no {product} product")
        names = [*SERIES_VARS[product], "qc_flags"]
        table, _ = queries.read_window(web.ctx.storage, f"{res.storage_key}/{product}.parquet",
                                       product, t0, t1, names)
        t = table.column("gps_time_s").to_numpy(zero_copy_only=False).astype(float)
        values = {n: table.column(n).to_numpy(zero_copy_only=False).astype(float)
                  for n in SERIES_VARS[product]}
        flags = table.column("qc_flags").fill_null(0).to_numpy(zero_copy_only=False)
        flags = flags.astype(np.uint64) & BAD_FLAGS[product]
        out = series.window(t, values, flags, t0, t1, px)
        return JSONResponse(out)

    @r.get("/flights/{flight_id}/download")
    def download(request: Request, flight_id: str, product: str = "wind",
                 format: str = "csv", start: str | None = None, end: str | None = None):
        web.sessions.user(request)
        t0, t1 = parse_time(start, "start"), parse_time(end, "end")
        body, media = app_logic.query_product(web.ctx, flight_id, product, t0, t1, None, None,
                                              format)
        ext = {"parquet": "parquet", "csv": "csv", "netcdf": "nc"}.get(format, format)
        span = "" if t0 is None and t1 is None else \
            f"_{'' if t0 is None else int(t0)}-{'' if t1 is None else int(t1)}"
        name = f"{flight_id}_{product}{span}.{ext}"
        return Response(body, media_type=media,
                        headers={"Content-Disposition": f'attachment; filename="{name}"'})

    @r.get("/flights/{flight_id}/figures/{name:path}")
    def figure(request: Request, flight_id: str, name: str):
        web.sessions.user(request)
        if not FIGURE_NAME.match(name) or ".." in name:
            raise NotFound(f"no figure {name!r}")
        res = app_logic.current_result(web.ctx, flight_id)
        key = f"{res.storage_key}/{name}"
        if not web.ctx.storage.exists(key):
            raise NotFound(f"flight {flight_id} has no figure {name!r}")
        return Response(web.ctx.storage.read_bytes(key), media_type="image/png",
                        headers={"Cache-Control": "private, max-age=3600"})


# ------------------------------------------------------------------------------ jobs

def _job_routes(r: APIRouter, web: Web, html) -> None:
    @r.get("/jobs", response_class=HTMLResponse)
    @html
    def jobs(request: Request, page: Annotated[int, Query(ge=1, le=10**6)] = 1,
             per_page: Annotated[int, Query(ge=1, le=200)] = 50,
             new_jobs: Annotated[int | None, Query(ge=0)] = None,
             dumps: Annotated[int | None, Query(ge=0)] = None):
        user = web.sessions.user(request)
        notice = None
        if dumps is not None:
            notice = (f"{new_jobs or 0} new job(s) for {dumps} dump(s)" if dumps else
                      "nothing to reprocess: every result is current")
        got = data.job_page(web.ctx.catalog, page, per_page, web.summaries)
        return web.render(request, "jobs.html", user=user, section="jobs", rows=got["rows"],
                          total=got["total"], page=page, per_page=per_page,
                          pages=max(1, math.ceil(got["total"] / per_page)), notice=notice)

    @r.get("/jobs/live")
    def jobs_live(request: Request, page: Annotated[int, Query(ge=1, le=10**6)] = 1,
                  per_page: Annotated[int, Query(ge=1, le=200)] = 50):
        web.sessions.user(request)
        return JSONResponse(data.job_page(web.ctx.catalog, page, per_page, web.summaries))

    @r.post("/jobs/upload", status_code=202)
    async def upload(request: Request):
        user = web.sessions.user(request, "uploader")
        web.sessions.check_csrf(user, request.headers.get(CSRF_HEADER))
        try:
            got = await uploads.receive(request, lambda n: app_logic.upload_path(web.ctx, n),
                                        web.ctx.settings.max_upload_bytes)
        except ClientDisconnect as exc:
            raise InvalidRequest("the upload was cut off before it was complete") from exc
        try:
            aircraft = got.fields.get("aircraft")
            out = await run_in_threadpool(
                app_logic.accept_upload, web.ctx, got.path, got.sha256, got.size,
                got.filename, aircraft.decode("utf-8", "replace") if aircraft else None,
                False, user.token_id)
        finally:
            app_logic.discard_upload(got.path)
        log.info("uploaded from the jobs page", extra={"job_id": out["job_id"],
                                                       "token_id": user.token_id})
        return JSONResponse(out, status_code=202)

    @r.post("/jobs/reprocess")
    @html
    def reprocess(request: Request, csrf: Annotated[str, Form()] = "",
                  flight_ids: Annotated[str, Form()] = "", force: Annotated[str, Form()] = ""):
        user = web.sessions.user(request, "admin")
        web.sessions.check_csrf(user, csrf)
        ids = flight_ids.split() or None
        out = app_logic.reprocess(web.ctx, ids, bool(force))
        log.info("reprocessing from the pages", extra={"token_id": user.token_id,
                                                       "dumps": len(out["dumps"]),
                                                       "new_jobs": out["new_jobs"]})
        return RedirectResponse("/jobs?" + urlencode({"new_jobs": out["new_jobs"],
                                                      "dumps": len(out["dumps"])}), 303)
