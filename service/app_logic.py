"""The application layer: one function per thing a user can ask, shared by routes and CLI.

Routes parse and authorise, then call one of these; ``flightmet token create``,
``flightmet reprocess`` and ``flightmet up`` call the same functions.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import math
import shutil
import tomllib
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from processing.config import AircraftConfig, load_aircraft, parse_aircraft, reference_aircraft
from processing.errors import BadInput
from processing.ingest.drive import ArchiveLimits, open_input
from processing.provenance import PROCESSING_VERSION
from service import queries
from service.catalog.db import session_scope
from service.catalog.models import (
    JOB_STATES,
    AircraftConfigRow,
    Dump,
    DumpConfig,
    Flight,
    Job,
    Result,
    SoundingMatch,
    SoundingRow,
    utcnow,
)
from service.errors import BadUpload, Conflict, InvalidRequest, NotFound
from service.identity import copies_of
from service.settings import Settings
from service.storage import Storage, dump_key, sounding_key

log = logging.getLogger(__name__)
ARCHIVE_SUFFIXES = (".zip", ".tar", ".tgz", ".tar.gz", ".tar.bz2", ".tar.xz")


@dataclass
class Context:
    """Settings, storage and the way to send a job, for one process."""

    settings: Settings
    send: Callable[[str], None] | None = None
    _configs: dict = field(default_factory=dict)

    @property
    def catalog(self) -> str:
        return self.settings.catalog

    @cached_property
    def storage(self) -> Storage:
        return Storage(self.settings.storage)

    def enqueue(self, job_id: str) -> None:
        if self.send is not None:
            self.send(job_id)
            return
        from service.queue import enqueue

        enqueue(self.settings, job_id)

    @property
    def limits(self) -> ArchiveLimits:
        s = self.settings
        return ArchiveLimits(max_members=s.archive_max_members,
                             max_total_bytes=s.archive_max_total_bytes,
                             max_ratio=s.archive_max_ratio)


# ------------------------------------------------------------------------------ configuration

def default_config(ctx: Context) -> AircraftConfig:
    """The aircraft configuration of dumps uploaded without one."""
    path = ctx.settings.aircraft_file
    return load_aircraft(path) if path else reference_aircraft()


def parse_aircraft_text(text: str, source: str = "aircraft.toml") -> AircraftConfig:
    """An uploaded aircraft.toml, checked as ``parse_aircraft`` does and for the service:
    no DBC path outside the project's own, [imu] options of the right names and kinds."""
    try:
        cfg = parse_aircraft(tomllib.loads(text), source)
    except tomllib.TOMLDecodeError as exc:
        raise BadUpload(f"{source}: not valid TOML ({exc})") from exc
    if cfg.dbc is not None and (Path(cfg.dbc).is_absolute() or ".." in Path(cfg.dbc).parts):
        raise BadUpload(f"{source}: [bus].dbc must name a DBC shipped with flightmet, not "
                        "a path")
    _check_imu_options(cfg, source)
    return cfg


def _check_imu_options(cfg: AircraftConfig, source: str) -> None:
    """Each [imu] option known to filter 1 and of the kind of its default."""
    from dataclasses import fields

    from processing.navigation.filter1 import Filter1Options

    defaults = {f.name: f.default for f in fields(Filter1Options)}
    for key, value in cfg.imu.items():
        if key not in defaults:
            raise BadUpload(f"{source}: [imu] has no option {key!r}")
        want = type(defaults[key])
        if want in (int, float):
            ok = isinstance(value, int | float if want is float else int) and \
                not isinstance(value, bool)
        else:
            ok = isinstance(value, want)
        if not ok or (want is float and value < 0):
            raise BadUpload(f"{source}: [imu].{key} must be a {want.__name__}"
                            f"{' >= 0' if want is float else ''}, not {value!r}")


def dump_config(ctx: Context, dump: Dump) -> AircraftConfig:
    """The configuration a dump is processed with now (its current version, or the default)."""
    return config_for(ctx, dump.aircraft_sha256)


def config_for(ctx: Context, aircraft_sha256: str | None) -> AircraftConfig:
    """A stored aircraft configuration by its sha256 (None: the service default)."""
    if aircraft_sha256 is None:
        return default_config(ctx)
    if aircraft_sha256 not in ctx._configs:
        with session_scope(ctx.catalog) as s:
            row = s.get(AircraftConfigRow, aircraft_sha256)
            ctx._configs[aircraft_sha256] = parse_aircraft_text(row.text, row.name)
    return ctx._configs[aircraft_sha256]


def store_aircraft(ctx: Context, text: str) -> tuple[str, AircraftConfig]:
    """Validate and keep an uploaded aircraft.toml; its sha256 and the configuration."""
    cfg = parse_aircraft_text(text)
    sha = hashlib.sha256(text.encode()).hexdigest()
    try:
        with session_scope(ctx.catalog) as s:
            if s.get(AircraftConfigRow, sha) is None:
                s.add(AircraftConfigRow(sha256=sha, name=cfg.name, text=text))
    except IntegrityError:
        log.info("aircraft configuration stored concurrently", extra={"sha256": sha})
    return sha, cfg


def set_dump_config(ctx: Context, dump_id: str, text: str, token_id: int | None,
                    reason: str = "") -> dict:
    """An admin's new configuration version of a dump, and the job that applies it.

    The dump's current results stay what readers see until the new job has switched in
    its own; the earlier versions stay listed in ``dump_configs``.
    """
    sha, cfg = store_aircraft(ctx, text)
    new_hash = cfg.config_hash()
    with session_scope(ctx.catalog) as s:
        dump = get_or_404(s, Dump, dump_id, "dump")
        if dump_config(ctx, dump).config_hash() == new_hash:
            raise Conflict(f"dump {dump_id} already has this configuration (version "
                           f"{dump.config_version}, config hash {new_hash[:16]})")
        version = dump.config_version + 1
        s.add(DumpConfig(dump_id=dump_id, version=version, aircraft_sha256=sha,
                         config_hash=new_hash, created_by=token_id, reason=reason[:500]))
        dump.aircraft_sha256, dump.config_version = sha, version
    job_id, _ = ensure_job(ctx, dump_id, "config")
    log.info("configuration version added", extra={"dump_id": dump_id, "version": version,
                                                   "job_id": job_id})
    return {"dump_id": dump_id, "config_version": version, "config_hash": new_hash,
            "job_id": job_id}


# ------------------------------------------------------------------------------ jobs

def job_key(dump_id: str, config_hash: str) -> str:
    return f"{dump_id}:{PROCESSING_VERSION}:{config_hash}"


def ensure_job(ctx: Context, dump_id: str, kind: str, force: bool = False,
               renew: bool = False) -> tuple[str, bool]:
    """The job for a dump's (hash, version, configuration): an existing one, or a new one.

    Without ``force`` the job of the same key is given back; with ``renew`` only while it
    is still queued or running (a finished one is followed by a re-run keyed on it). The
    key is unique in the catalog and inserted with "on conflict do nothing", so concurrent
    requests for the same key get the same job.
    """
    with session_scope(ctx.catalog) as s:
        dump = s.get(Dump, dump_id)
    cfg_hash = dump_config(ctx, dump).config_hash()
    key = job_key(dump_id, cfg_hash)
    new_id = uuid.uuid4().hex
    with session_scope(ctx.catalog) as s:
        existing = s.scalar(select(Job).where(Job.job_key == key))
        if force:
            key = f"{key}:forced:{new_id}"
        elif existing is not None and renew and existing.state in ("succeeded", "failed"):
            key = f"{key}:after:{existing.id}"
        elif existing is not None:
            return existing.id, False
        created = insert_ignore(s, Job, {
            "id": new_id, "dump_id": dump_id, "kind": kind, "state": "queued",
            "processing_version": PROCESSING_VERSION, "config_hash": cfg_hash,
            "job_key": key, "force": int(force), "stage": "queued",
            "aircraft_sha256": dump.aircraft_sha256, "config_version": dump.config_version,
            "progress": 0.0, "attempts": 0, "created_at": utcnow()}, ["job_key"])
        if not created:
            return s.scalar(select(Job.id).where(Job.job_key == key)), False
    send_job(ctx, new_id)
    return new_id, True


def insert_ignore(s, model, values: dict, conflict: list[str]) -> bool:
    """INSERT ... ON CONFLICT DO NOTHING (SQLite and PostgreSQL); whether a row went in."""
    if s.get_bind().dialect.name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        from sqlalchemy.dialects.sqlite import insert
    # RETURNING, not rowcount: psycopg reports -1 rows for this statement through the ORM
    # session, which read as "not inserted" and left every new job unsent on PostgreSQL.
    stmt = (insert(model).values(**values).on_conflict_do_nothing(index_elements=conflict)
            .returning(*model.__table__.primary_key.columns))
    return s.execute(stmt).first() is not None


def send_job(ctx: Context, job_id: str) -> None:
    """Send a job to the broker; when the broker is down the reaper sends it later."""
    try:
        ctx.enqueue(job_id)
    except OSError as exc:
        log.warning("broker unreachable, job left for the reaper",
                    extra={"job_id": job_id, "error": str(exc)})
        return
    with session_scope(ctx.catalog) as s:
        job = s.get(Job, job_id)
        job.enqueued_at = utcnow()


def _job_out(s, job: Job) -> dict:
    """A job as the API shows it; a dump's job with its flights' jobs (``children``)."""
    from service import fanout

    kids = fanout.children(s, job.id) if job.parent_id is None else []
    waiting = job.state == "waiting"
    progress = fanout.waiting_progress(kids) if waiting else job.progress
    stages = fanout.merged_stages(job.stages, kids) if waiting else job.stages
    return {"job_id": job.id, "dump_id": job.dump_id, "kind": job.kind, "state": job.state,
            "parent_id": job.parent_id, "flight_id": job.flight_id,
            "children": [fanout.child_out(k) for k in kids],
            "progress": round(float(progress), 4), "stage": job.stage,
            "stages": dict(stages or {}), "config_version": job.config_version,
            "flights": list(job.flights or []), "error": job.error,
            "warnings": list(job.warnings or []),
            "attempts": job.attempts, "processing_version": job.processing_version,
            "config_hash": job.config_hash, "created_at": job.created_at,
            "finished_at": job.finished_at}


def job_status(ctx: Context, job_id: str) -> dict:
    """What a user sees of a job."""
    with session_scope(ctx.catalog) as s:
        return _job_out(s, get_or_404(s, Job, job_id, "job"))


def _paged(s, q, order, offset: int, limit: int) -> tuple[int, list]:
    total = s.scalar(select(func.count()).select_from(q.subquery()))
    return total, list(s.scalars(q.order_by(*order).offset(offset).limit(limit)))


def list_jobs(ctx: Context, state: str | None = None, dump_id: str | None = None,
              limit: int = 100, offset: int = 0) -> dict:
    """Dumps' jobs, newest first, filtered by state and dump; one page (each with its
    flights' jobs)."""
    q = select(Job).where(Job.parent_id.is_(None))
    if state:
        q = q.where(Job.state == state)
    if dump_id:
        q = q.where(Job.dump_id == dump_id)
    with session_scope(ctx.catalog) as s:
        total, jobs = _paged(s, q, (Job.created_at.desc(), Job.id), offset, limit)
        out = [_job_out(s, j) for j in jobs]
    return {"jobs": out, **page(total, offset, out, limit)}


def _dump_out(s, dump: Dump) -> dict:
    configs = s.scalars(select(DumpConfig).where(DumpConfig.dump_id == dump.id)
                        .order_by(DumpConfig.version))
    flights = s.scalars(select(Flight.id).where(Flight.dump_id == dump.id)
                        .order_by(Flight.utc_start))
    return {"dump_id": dump.id, "filename": dump.filename, "size_bytes": dump.size_bytes,
            "state": dump.state, "rejected": dump.rejected,
            "config_version": dump.config_version,
            "configs": [{"version": c.version, "config_hash": c.config_hash,
                         "aircraft_sha256": c.aircraft_sha256, "reason": c.reason,
                         "created_at": c.created_at} for c in configs],
            "flights": list(flights), "created_at": dump.created_at}


def list_dumps(ctx: Context, state: str | None = None, limit: int = 100,
               offset: int = 0) -> dict:
    """Dumps, newest first; one page."""
    q = select(Dump)
    if state:
        q = q.where(Dump.state == state)
    with session_scope(ctx.catalog) as s:
        total, dumps = _paged(s, q, (Dump.created_at.desc(), Dump.id), offset, limit)
        out = [_dump_out(s, d) for d in dumps]
    return {"dumps": out, **page(total, offset, out, limit)}


def get_or_404(s, model, key: str, what: str):
    """A catalog row by primary key, or NotFound naming it."""
    row = s.get(model, key)
    if row is None:
        raise NotFound(f"no {what} {key!r}")
    return row


def dump_info(ctx: Context, dump_id: str) -> dict:
    with session_scope(ctx.catalog) as s:
        return _dump_out(s, get_or_404(s, Dump, dump_id, "dump"))


def list_soundings(ctx: Context, limit: int = 100, offset: int = 0) -> dict:
    """Soundings by launch time; one page."""
    with session_scope(ctx.catalog) as s:
        total, rows = _paged(s, select(SoundingRow),
                             (SoundingRow.launch_time, SoundingRow.id), offset, limit)
        out = [_sounding_out(r) for r in rows]
    return {"soundings": out, **page(total, offset, out, limit)}


# ------------------------------------------------------------------------------ uploads

def validate_dump(ctx: Context, path: Path) -> dict:
    """Check an upload as a drive before it is kept: archive safety, and a raw log in it."""
    contents = open_input(path, ctx.limits)
    try:
        listing = {"raw": [f.relative for f in contents.raw],
                   "tables": sorted(f.relative for f in contents.tables.values()),
                   "ignored": [{"name": f.relative, "reason": f.note} for f in contents.ignored]}
    finally:
        contents.close()
    unopened = [f for f in listing["ignored"] if f["name"] == path.name]
    if unopened and path.name.lower().endswith(ARCHIVE_SUFFIXES) and path.stat().st_size:
        raise BadUpload(f"{path.name}: not a readable zip or tar archive (truncated or "
                        "corrupt?)", details=listing)
    if not listing["raw"]:
        raise BadUpload(f"{path.name}: no raw CAN log in the upload (expected MMDDhhmm.BLF or "
                        "another python-can log)", details=listing)
    return listing


def accept_upload(ctx: Context, tmp: Path, sha256: str, size: int, filename: str,
                  aircraft_text: str | None, reprocess: bool, token_id: int | None) -> dict:
    """Keep a received dump (validated, content-addressed) and give it a job.

    A dump already known keeps its configuration: an upload of it with another
    aircraft.toml is refused (409); an admin adds a configuration version instead
    (``set_dump_config``).
    """
    try:
        listing = validate_dump(ctx, tmp)
    except BadInput as exc:
        raise BadUpload(str(exc), details=getattr(exc, "details", None)) from exc
    aircraft = store_aircraft(ctx, aircraft_text) if aircraft_text else None
    key = dump_key(sha256, filename)
    with session_scope(ctx.catalog) as s:
        dump = s.get(Dump, sha256)
    if dump is not None:
        tmp.unlink(missing_ok=True)
        _check_same_config(ctx, dump, aircraft)
        created = False
    else:
        ctx.storage.put_file(tmp, key)
        created = _record_dump(ctx, sha256, filename, size, key, aircraft, token_id)
        if not created:
            with session_scope(ctx.catalog) as s:
                _check_same_config(ctx, s.get(Dump, sha256), aircraft)
    job_id, new_job = ensure_job(ctx, sha256, "upload", force=reprocess)
    log.info("upload accepted", extra={"dump_id": sha256, "job_id": job_id, "bytes": size,
                                       "duplicate": not created, "new_job": new_job})
    return {"job_id": job_id, "dump_id": sha256, "duplicate": not created,
            "new_job": new_job, "contents": listing}


def _check_same_config(ctx: Context, dump: Dump, aircraft) -> None:
    """409 when a re-upload brings a configuration other than the dump's current one."""
    if aircraft is None:
        return
    current = dump_config(ctx, dump).config_hash()
    if aircraft[1].config_hash() != current:
        raise Conflict(
            f"dump {dump.id} is already in the archive with configuration version "
            f"{dump.config_version} (config hash {current[:16]}); a configuration is changed "
            f"by an admin with PUT /api/v1/dumps/{dump.id}/config, which keeps the current "
            "results readable until the new ones are complete",
            details={"dump_id": dump.id, "config_version": dump.config_version})


def _record_dump(ctx: Context, sha256: str, filename: str, size: int, key: str,
                 aircraft, token_id: int | None) -> bool:
    """The dump's row and its configuration version 1; False when another request won."""
    sha = aircraft[0] if aircraft else None
    cfg_hash = aircraft[1].config_hash() if aircraft else default_config(ctx).config_hash()
    with session_scope(ctx.catalog) as s:
        created = insert_ignore(s, Dump, {
            "id": sha256, "filename": filename, "size_bytes": size, "storage_key": key,
            "aircraft_sha256": sha, "uploaded_by": token_id, "created_at": utcnow(),
            "config_version": 1, "state": "accepted"}, ["id"])
        if created:
            s.add(DumpConfig(dump_id=sha256, version=1, aircraft_sha256=sha,
                             config_hash=cfg_hash, created_by=token_id, reason="upload"))
    if not created:
        log.info("dump recorded concurrently", extra={"dump_id": sha256})
    return created


def upload_path(ctx: Context, filename: str) -> Path:
    """A fresh local path for an upload being received."""
    return ctx.settings.work_dir / "uploads" / uuid.uuid4().hex / filename


def discard_upload(path: Path) -> None:
    shutil.rmtree(path.parent, ignore_errors=True)


# ------------------------------------------------------------------------------ flights

def _flight_out(fl: Flight, res: Result | None, state: str | None, copies: list[str]) -> dict:
    return {"flight_id": fl.id, "source_flight_id": fl.source_flight_id,
            "dump_id": fl.dump_id, "aircraft": fl.aircraft,
            "date": fl.utc_start.date().isoformat(), "utc_start": fl.utc_start,
            "utc_end": fl.utc_end, "duration_s": fl.duration_s, "complete": bool(fl.complete),
            "lat_deg": fl.lat_deg, "lon_deg": fl.lon_deg,
            "group_id": fl.group_id, "primary": bool(fl.is_primary),
            "copies": [c for c in copies if c != fl.id],
            "state": state or "queued",
            "processing_version": res.processing_version if res else None,
            "config_hash": res.config_hash if res else None,
            "products": list(res.products) if res else [],
            "documents": list(res.documents) if res else [],
            "current": bool(res and res.processing_version == PROCESSING_VERSION)}


def _parse_date(text: str | None, name: str) -> dt.date | None:
    if text is None:
        return None
    try:
        return dt.date.fromisoformat(text)
    except ValueError as exc:
        raise InvalidRequest(f"{name} must be a date YYYY-MM-DD, not {text!r}") from exc


def page(total: int, offset: int, items: list, limit: int) -> dict:
    """The paging fields every listing carries."""
    nxt = offset + len(items)
    return {"total": total, "offset": offset, "limit": limit,
            "next_offset": nxt if nxt < total else None}


def list_flights(ctx: Context, date_from: str | None = None, date_to: str | None = None,
                 aircraft: str | None = None, state: str | None = None,
                 processing_version: str | None = None, limit: int = 1000, offset: int = 0,
                 copies: bool = False) -> dict:
    """Flights (one per group, or every copy with ``copies``), filtered, one page of them."""
    d0, d1 = _parse_date(date_from, "date_from"), _parse_date(date_to, "date_to")
    if state is not None and state not in JOB_STATES:
        raise InvalidRequest(f"state must be one of {', '.join(JOB_STATES)}")
    q = select(Flight, Result).outerjoin(Result, Flight.result_id == Result.id)
    if d0:
        q = q.where(Flight.utc_start >= dt.datetime.combine(d0, dt.time(), dt.UTC))
    if d1:
        q = q.where(Flight.utc_start < dt.datetime.combine(d1 + dt.timedelta(days=1),
                                                           dt.time(), dt.UTC))
    if aircraft:
        q = q.where(Flight.aircraft == aircraft)
    if processing_version:
        q = q.where(Result.processing_version == processing_version)
    if not copies:
        q = q.where(Flight.is_primary == 1)
    from service.fanout import flight_state

    state_of = flight_state()
    if state is not None:
        q = q.where(state_of == state)
    q = q.add_columns(state_of.label("state"))
    with session_scope(ctx.catalog) as s:
        total = s.scalar(select(func.count()).select_from(q.subquery()))
        rows = s.execute(q.order_by(Flight.utc_start, Flight.id).offset(offset).limit(limit)
                         ).all()
        groups = copies_of(s, {fl.group_id for fl, _, _ in rows})
    out = [_flight_out(fl, res, st, groups.get(fl.group_id, [])) for fl, res, st in rows]
    return {"flights": out, **page(total, offset, out, limit)}


def flight_info(ctx: Context, flight_id: str) -> dict:
    """One flight (any copy) with its copies."""
    with session_scope(ctx.catalog) as s:
        fl = get_or_404(s, Flight, flight_id, "flight")
        res = s.get(Result, fl.result_id) if fl.result_id is not None else None
        from service.fanout import flight_state

        state = s.scalar(select(flight_state()).where(Flight.id == fl.id))
        return _flight_out(fl, res, state, copies_of(s, {fl.group_id})[fl.group_id])


def current_result(ctx: Context, flight_id: str) -> Result:
    with session_scope(ctx.catalog) as s:
        fl = s.get(Flight, flight_id)
        if fl is None:
            raise NotFound(f"no flight {flight_id!r}")
        res = s.get(Result, fl.result_id) if fl.result_id is not None else None
    if res is None:
        raise NotFound(f"flight {flight_id} has no result yet (its job has not finished)")
    return res


def query_product(ctx: Context, flight_id: str, product: str, start: float | None = None,
                  end: float | None = None, variables: list[str] | None = None,
                  rate: float | None = None, fmt: str = "json") -> tuple[bytes, str]:
    """A product of a flight's current result, windowed, resampled and encoded."""
    if fmt not in queries.FORMATS:
        raise InvalidRequest(f"format must be one of {', '.join(queries.FORMATS)}")
    if rate is not None and rate not in queries.RATES_HZ:
        raise InvalidRequest(f"rate must be one of {queries.RATES_HZ} Hz")
    if start is not None and end is not None and end <= start:
        raise InvalidRequest("end must be after start")
    res = current_result(ctx, flight_id)
    if product not in res.products:
        raise NotFound(f"flight {flight_id} has no {product} product: processing version "
                       f"{res.processing_version} does not produce it yet (products: "
                       f"{', '.join(res.products) or 'none'})")
    table, meta = queries.read_window(ctx.storage, f"{res.storage_key}/{product}.parquet",
                                      product, start, end, variables)
    df = queries.resample(table, rate)
    query = {"flight_id": flight_id, "product": product, "start": start, "end": end,
             "vars": variables, "rate_hz": rate}
    return queries.encode(df, fmt, meta, query), queries.MEDIA[fmt]


def flight_document(ctx: Context, flight_id: str, name: str) -> dict:
    """A JSON document of a flight's current result (report, radiosonde, diagnosis)."""
    res = current_result(ctx, flight_id)
    if name not in res.documents:
        why = {"radiosonde": "no sounding matched this flight, or the chain does not yet "
                             "compare with radiosondes",
               "diagnosis": "the diagnosis was not run for this result (settings.diagnose "
                            "off when it was processed)"}
        reason = why.get(name, "not produced")
        if name == "radiosonde" and "report" in res.documents:
            reason = _radiosonde_why(ctx, res) or reason
        raise NotFound(f"flight {flight_id} has no {name}.json in processing version "
                       f"{res.processing_version}: {reason}")
    return json.loads(ctx.storage.read_bytes(f"{res.storage_key}/{name}.json"))


def _radiosonde_why(ctx: Context, res) -> str | None:
    """Why the chain compared no profile with a sounding, from the result's report.json."""
    rep = json.loads(ctx.storage.read_bytes(f"{res.storage_key}/report.json")).get("radiosonde")
    if not isinstance(rep, dict):
        return None
    if "skipped" in rep:
        return f"the comparison was skipped: {rep['skipped']}"
    return "; ".join(rep.get("notes") or []) or None


# ------------------------------------------------------------------------------ soundings

def haversine_km(lat1, lon1, lat2, lon2) -> float:
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 6371.0 * 2 * math.asin(math.sqrt(min(1.0, a)))


def match(ctx: Context, snd: SoundingRow, fl: Flight) -> SoundingMatch | None:
    """A match when the sounding is near the flight in time and, when both are known, place."""
    return match_why(ctx, snd, fl)[0]


def match_why(ctx: Context, snd: SoundingRow, fl: Flight) -> tuple[SoundingMatch | None, str]:
    """(the match or None, why not: no launch time, too long before/after, too far)."""
    if snd.launch_time is None:
        return None, "no launch time"
    launch = snd.launch_time if snd.launch_time.tzinfo else snd.launch_time.replace(
        tzinfo=dt.UTC)
    start = fl.utc_start if fl.utc_start.tzinfo else fl.utc_start.replace(tzinfo=dt.UTC)
    end = fl.utc_end if fl.utc_end.tzinfo else fl.utc_end.replace(tzinfo=dt.UTC)
    mid = start + (end - start) / 2
    signed = (mid - launch).total_seconds() / 3600.0
    hours = abs(signed)
    limit_h = ctx.settings.sounding_match_hours
    if hours > limit_h:
        side = "before" if signed > 0 else "after"
        return None, (f"too long {side}: launched {hours:.2f} h {side} flight {fl.id} "
                      f"(limit {limit_h:g} h)")
    dist = None
    if None not in (snd.lat_deg, snd.lon_deg, fl.lat_deg, fl.lon_deg):
        dist = haversine_km(snd.lat_deg, snd.lon_deg, fl.lat_deg, fl.lon_deg)
        if dist > ctx.settings.sounding_match_km:
            return None, (f"too far: {dist:.1f} km from flight {fl.id} (limit "
                          f"{ctx.settings.sounding_match_km:g} km)")
    return SoundingMatch(sounding_id=snd.id, flight_id=fl.id, distance_km=dist,
                         hours_apart=round(hours, 3)), ""


def add_sounding(ctx: Context, tmp: Path, sha256: str, filename: str,
                 reprocess: bool = True) -> dict:
    """Read a sounding file (real formats), keep it, match it to flights, reprocess those."""
    from processing.soundings import read_sounding

    try:
        soundings = read_sounding(tmp.read_bytes(), filename)
    except BadInput as exc:
        raise BadUpload(str(exc)) from exc
    key = sounding_key(sha256, filename)
    if not ctx.storage.exists(key):
        ctx.storage.put_file(tmp, key)
    rows = [_sounding_row(sha256, key, i, snd) for i, snd in enumerate(soundings)]
    matched, dumps = [], set()
    with session_scope(ctx.catalog) as s:
        for row in rows:
            if s.get(SoundingRow, row.id) is None:
                s.add(row)
        s.flush()
        why: dict[str, list[tuple[float, str]]] = {row.id: [] for row in rows}
        for fl in s.scalars(select(Flight)):
            for row in rows:
                m, reason = match_why(ctx, row, fl)
                if m is None:
                    why[row.id].append((_hours_from(row, fl), reason))
                if m is not None and s.get(SoundingMatch, (row.id, fl.id)) is None:
                    s.add(m)
                if m is not None:
                    matched.append({"sounding_id": row.id, "flight_id": fl.id,
                                    "distance_km": m.distance_km, "hours_apart": m.hours_apart})
                    dumps.add(fl.dump_id)
    jobs = [ensure_job(ctx, d, "sounding", force=True)[0] for d in sorted(dumps)] \
        if reprocess else []
    hit = {m["sounding_id"] for m in matched}
    unmatched = [{"sounding_id": r.id, "reason": min(why[r.id])[1] if why[r.id] else
                  "no flight in the catalog to match"} for r in rows if r.id not in hit]
    return {"soundings": [_sounding_out(r) for r in rows], "matched": matched,
            "unmatched": unmatched, "jobs": jobs}


def _hours_from(snd: SoundingRow, fl: Flight) -> float:
    """Hours between a launch and a flight's start (the nearest flight explains a miss)."""
    if snd.launch_time is None:
        return math.inf
    launch = snd.launch_time.replace(tzinfo=None)
    return abs((fl.utc_start.replace(tzinfo=None) - launch).total_seconds()) / 3600.0


def _sounding_row(sha: str, key: str, i: int, snd) -> SoundingRow:
    launch = snd.launch_time or snd.nominal_time
    return SoundingRow(id=f"{sha[:16]}-{i}", file_sha256=sha, storage_key=key, index_in_file=i,
                       station_id=snd.station_id, station_name=snd.station_name,
                       lat_deg=snd.lat_deg, lon_deg=snd.lon_deg,
                       launch_time=launch.to_pydatetime() if launch is not None else None,
                       source_format=snd.source_format, levels=len(snd.levels))


def _sounding_out(r: SoundingRow) -> dict:
    return {"sounding_id": r.id, "station_id": r.station_id, "station_name": r.station_name,
            "lat_deg": r.lat_deg, "lon_deg": r.lon_deg, "launch_time": r.launch_time,
            "source_format": r.source_format, "levels": r.levels}


# ------------------------------------------------------------------------------ reprocessing

def stale_dumps(ctx: Context) -> list[str]:
    """Dumps needing a run: no flights recorded yet, or a flight whose result predates the
    current version or configuration; a rejected dump only under a new processing version.

    Every dump ever accepted is considered, so no dump drops out of nightly reprocessing.
    """
    with session_scope(ctx.catalog) as s:
        dumps = list(s.scalars(select(Dump)))
        rows = s.execute(select(Flight.dump_id, Result)
                         .outerjoin(Result, Flight.result_id == Result.id)).all()
    results: dict[str, list] = {}
    for dump_id, res in rows:
        results.setdefault(dump_id, []).append(res)
    stale = []
    for dump in dumps:
        if dump.state == "rejected":
            if (dump.rejected or {}).get("processing_version") != PROCESSING_VERSION:
                stale.append(dump.id)
            continue
        cfg_hash = dump_config(ctx, dump).config_hash()
        got = results.get(dump.id, [])
        if not got or any(r is None or r.processing_version != PROCESSING_VERSION
                          or r.config_hash != cfg_hash for r in got):
            stale.append(dump.id)
    return sorted(stale)


def reprocess(ctx: Context, flight_ids: list[str] | None = None, force: bool = False,
              kind: str = "reprocess") -> dict:
    """A job per dump needing it: the stale ones, or the named flights' (``force`` always)."""
    if flight_ids:
        with session_scope(ctx.catalog) as s:
            flights = [s.get(Flight, f) for f in flight_ids]
        missing = [f for f, fl in zip(flight_ids, flights, strict=True) if fl is None]
        if missing:
            raise NotFound(f"no flight(s) {', '.join(missing)}")
        dumps = sorted({fl.dump_id for fl in flights})
        if not force:
            stale = set(stale_dumps(ctx))
            dumps = [d for d in dumps if d in stale]
    else:
        dumps = stale_dumps(ctx) if not force else _all_accepted_dumps(ctx)
    jobs = [ensure_job(ctx, d, kind, force=force, renew=True) for d in dumps]
    return {"dumps": dumps, "jobs": [j for j, _ in jobs],
            "new_jobs": sum(1 for _, new in jobs if new)}


def _all_accepted_dumps(ctx: Context) -> list[str]:
    """Every accepted dump (with or without flights recorded)."""
    with session_scope(ctx.catalog) as s:
        return sorted(s.scalars(select(Dump.id).where(Dump.state == "accepted")))
