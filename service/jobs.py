"""Running a job, finding lost ones, and the nightly reprocessing: the workers' application layer.

A dump's job ingests the dump, records its flights and fans out into one job per flight
(``service.fanout``), each a task of its own, so a multi-flight dump uses every worker; it
waits, and ends when its last flight's job does.
A job is claimed in the catalog with a conditional update (queued, or running with a stale
heartbeat), so a message delivered twice runs once. While it runs a thread beats the
heartbeat; the reaper re-queues a job whose heartbeat stopped (its worker died) up to
``max_attempts``. Results are published to a folder of their own and switched in with one
catalog transaction that also checks the job is still this attempt's: nothing partial or
duplicated becomes visible. Bad input fails the job with its reason; transient faults are
raised as ``Transient`` for the task to retry with backoff.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import os
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from sqlalchemy import or_, select, update
from sqlalchemy.exc import IntegrityError, OperationalError

from processing.diagnostics.run import diagnose_outputs
from processing.errors import BadInput
from processing.ingest.drive import open_input
from processing.ingest.flights import DECODER_VERSION, Flight, IngestResult, ingest
from processing.pipeline import process
from processing.provenance import PROCESSING_VERSION, file_sha256
from service import fanout
from service.app_logic import Context, config_for, match, send_job
from service.catalog.db import session_scope
from service.catalog.models import Dump, Job, NightlyRun, Result, SoundingMatch, SoundingRow, utcnow
from service.catalog.models import Flight as FlightRow
from service.errors import scrub_paths
from service.identity import flight_key, link_copies
from service.storage import ingest_cache_key, result_key

log = logging.getLogger(__name__)


class Transient(Exception):
    """A fault worth retrying (storage, database or broker briefly unavailable)."""


class LostClaim(Exception):
    """This attempt no longer owns the job (the reaper gave it to another)."""


TRANSIENT = (OSError, OperationalError, Transient)
#: seconds a queued job may go unmarked as sent before the reaper sends it
UNSENT_GRACE_S = 10.0


@dataclass
class Claim:
    job_id: str
    owner: str
    attempt: int
    parent_id: str | None = None  # a flight's job: the dump's job waiting for it


def owner_name(ctx: Context) -> str:
    return f"{ctx.settings.node}:{os.getpid()}"


def owner_dead(ctx: Context, owner: str | None) -> bool:
    """Whether ``owner`` (``host:pid:aN``) was a process of this host that no longer runs.

    A job whose worker process died (SIGKILL, out of memory) is claimable at once by a
    process on the same host (Celery redelivers a lost child's task there), without
    waiting for its heartbeat to go stale; owners on other hosts are left to staleness.
    """
    host, _, rest = (owner or "").partition(":")
    pid = rest.split(":", 1)[0]
    if host != ctx.settings.node or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


# ------------------------------------------------------------------------------ claiming

def claim(ctx: Context, job_id: str) -> Claim | None:
    """Take a job for this process, or None when it is done, failed or someone else's."""
    now = utcnow()
    stale = now - dt.timedelta(seconds=ctx.settings.stale_after_s)
    with session_scope(ctx.catalog) as s:
        job = s.get(Job, job_id)
        if job is None:
            log.warning("message for an unknown job", extra={"job_id": job_id})
            return None
        attempt = job.attempts + 1
        owner = f"{owner_name(ctx)}:a{attempt}"
        lost = (Job.state == "running") & (Job.heartbeat_at < stale)
        if job.state == "running" and owner_dead(ctx, job.worker):
            lost = (Job.state == "running") & (Job.worker == job.worker)
        rows = s.execute(update(Job).where(
            Job.id == job_id, Job.attempts == attempt - 1, or_(Job.state == "queued", lost),
        ).values(state="running", attempts=Job.attempts + 1, worker=owner, started_at=now,
                 heartbeat_at=now, stage="starting", progress=0.0)).rowcount
    if rows != 1:
        log.info("job not claimed (done, failed or running elsewhere)", extra={"job_id": job_id})
        return None
    c = Claim(job_id, owner, attempt, job.parent_id)
    if c.attempt > ctx.settings.max_attempts:
        fail(ctx, c, "too_many_attempts", 500,
             f"gave up after {ctx.settings.max_attempts} attempts (each worker died or timed "
             "out running it)")
        settle_parent(ctx, c)
        return None
    return c


def _owned(c: Claim):
    return (Job.id == c.job_id) & (Job.worker == c.owner) & (Job.state == "running")


def set_progress(ctx: Context, c: Claim, fraction: float, stage: str,
                 stages: dict | None = None) -> None:
    """The job's overall fraction and stage (and, when given, each stage's fraction)."""
    values = {"progress": min(max(float(fraction), 0.0), 1.0), "stage": stage[:100],
              "heartbeat_at": utcnow()}
    if stages is not None:
        values["stages"] = dict(stages)
    with session_scope(ctx.catalog) as s:
        n = s.execute(update(Job).where(_owned(c)).values(**values)).rowcount
    if n != 1:
        raise LostClaim(c.job_id)


def fail(ctx: Context, c: Claim, code: str, status: int, message: str,
         details=None) -> None:
    """Record a failed job with an error in the API's error schema."""
    error = {"status": status, "code": code, "message": scrub_paths(message),
             "details": scrub_paths(details)}
    with session_scope(ctx.catalog) as s:
        s.execute(update(Job).where(_owned(c)).values(
            state="failed", error=error, finished_at=utcnow(), stage="failed"))
    log.warning("job failed", extra={"job_id": c.job_id, "code": code, "reason": message})


def release(ctx: Context, c: Claim, reason: str) -> None:
    """Give a job back to the queue (before a retry)."""
    with session_scope(ctx.catalog) as s:
        s.execute(update(Job).where(_owned(c)).values(
            state="queued", worker=None, stage=f"retrying: {reason}"[:100]))


class Heartbeat(threading.Thread):
    """Beats a claimed job's heartbeat until stopped."""

    def __init__(self, ctx: Context, c: Claim):
        super().__init__(daemon=True, name=f"heartbeat-{c.job_id}")
        self.ctx, self.claim, self.stop = ctx, c, threading.Event()
        self.lost = False

    def run(self) -> None:
        while not self.stop.wait(self.ctx.settings.heartbeat_s):
            try:
                with session_scope(self.ctx.catalog) as s:
                    n = s.execute(update(Job).where(_owned(self.claim))
                                  .values(heartbeat_at=utcnow())).rowcount
            except OperationalError as exc:
                log.warning("heartbeat not written", extra={"job_id": self.claim.job_id,
                                                            "error": str(exc)})
                continue
            if n != 1:
                self.lost = True
                return


# ------------------------------------------------------------------------------ ingest cache

def decode_key(cfg) -> str:
    """What decoding depends on besides the dump: decoder version, DBC bytes, GPS latency."""
    from processing.bus.codec import load_bus

    bus = load_bus(cfg.dbc)
    blob = f"{DECODER_VERSION}|{file_sha256(Path(bus.path))}|{cfg.gps_min_latency_ms}"
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, (Path, pd.Timestamp)):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def save_ingest(ctx: Context, result: IngestResult, key: str, scratch: Path) -> None:
    """Decoded streams as Parquet per flight plus the whole report, under ``key``."""
    d = scratch / "ingest-cache"
    for fl in result.flights:
        fdir = d / fl.flight_id
        fdir.mkdir(parents=True, exist_ok=True)
        for name, table in fl.streams.items():
            table.to_parquet(fdir / f"{name}.parquet", index=False)
        (fdir / "flight.json").write_text(json.dumps(fl.report, default=_jsonable))
    (d / "ingest_result.json").write_text(json.dumps(result.report, default=_jsonable))
    ctx.storage.publish_dir(d, key)


def load_ingest(ctx: Context, key: str, scratch: Path, only: str | None = None,
                ) -> IngestResult | None:
    """The cached IngestResult under ``key`` (with ``only``: of that one flight), or None
    when there is none."""
    if not ctx.storage.exists(f"{key}/ingest_result.json"):
        return None
    report = json.loads(ctx.storage.read_bytes(f"{key}/ingest_result.json"))
    wanted = [fr["flight_id"] for fr in report["flights"] if only in (None, fr["flight_id"])]
    flights = []
    for fid in wanted:
        fdir = ctx.storage.fetch(f"{key}/{fid}", scratch / "ingest-cache-in" / fid)
        streams = {p.stem: pd.read_parquet(p) for p in sorted(fdir.glob("*.parquet"))}
        flights.append(Flight(fid, [], streams,
                              json.loads((fdir / "flight.json").read_text())))
    return IngestResult(flights, report)


def ingest_with_cache(ctx: Context, dump_path: Path, dump_id: str, cfg, scratch: Path,
                      only: str | None = None) -> IngestResult:
    """The dump's decoded streams (with ``only``: that flight's), from the cache or decoded
    and cached."""
    key = ingest_cache_key(dump_id, decode_key(cfg))
    cached = load_ingest(ctx, key, scratch, only)
    if cached is not None:
        log.info("decoded streams from the cache", extra={"dump_id": dump_id, "key": key})
        return cached
    result = ingest(dump_path, bus_path=cfg.dbc, min_latency_s=cfg.gps_min_latency_ms / 1000.0)
    save_ingest(ctx, result, key, scratch)
    if only is not None:
        result = IngestResult([f for f in result.flights if f.flight_id == only],
                              result.report)
    return result


def drive_listing(path: Path) -> dict | None:
    """What an input holds (for the report of a dump that could not be read)."""
    try:
        contents = open_input(path)
    except BadInput:
        return None
    try:
        return {"raw": [f.relative for f in contents.raw],
                "tables": sorted(f.relative for f in contents.tables.values()),
                "ignored": [{"name": f.relative, "reason": f.note} for f in contents.ignored]}
    finally:
        contents.close()


# ------------------------------------------------------------------------------ running

def record_flights(ctx: Context, dump: Dump, cfg, result: IngestResult) -> dict[str, str]:
    """Catalog rows for the dump's flights, linked to overlapping copies; source id -> key.

    A flight already recorded for this dump keeps its key (see ``service.identity``).
    """
    keys = {}
    truncated = _truncated_flights(result)
    with session_scope(ctx.catalog) as s:
        for fl in result.flights:
            r = fl.report
            row = s.scalar(select(FlightRow).where(FlightRow.dump_id == dump.id,
                                                   FlightRow.source_flight_id == fl.flight_id))
            if row is None:
                key = flight_key(cfg.name, fl.flight_id, dump.id)
                row = FlightRow(id=key, dump_id=dump.id, source_flight_id=fl.flight_id,
                                aircraft=cfg.name, group_id=key, is_primary=1)
                s.add(row)
            row.utc_start = dt.datetime.fromisoformat(r["utc_start"])
            row.utc_end = dt.datetime.fromisoformat(r["utc_end"])
            row.duration_s = float(r.get("duration_s") or 0.0)
            row.complete = int(fl.flight_id not in truncated)
            g = fl.streams.get("gps1")
            if g is not None and len(g):
                row.lat_deg = float(np.nanmedian(g["lat_deg"]))
                row.lon_deg = float(np.nanmedian(g["lon_deg"]))
            s.flush()
            copies = link_copies(s, row)
            if copies:
                log.info("flight overlaps other copies", extra={"flight_id": row.id,
                                                                "copies": copies})
            keys[fl.flight_id] = row.id
    return keys


def _truncated_flights(result: IngestResult) -> set[str]:
    """Source ids of flights with a file the reader found cut short."""
    return {f.get("flight_id") for f in result.report.get("files", [])
            if (f.get("reader_notes") or {}).get("truncated_bytes")}


def soundings_for(ctx: Context, flight_ids) -> list:
    """Soundings near these flights (matched now against every stored sounding)."""
    from processing.soundings import read_sounding

    found = {}
    with session_scope(ctx.catalog) as s:
        flights = [s.get(FlightRow, f) for f in flight_ids]
        for snd in s.scalars(select(SoundingRow)):
            for fl in flights:
                m = match(ctx, snd, fl)
                if m is None:
                    continue
                if s.get(SoundingMatch, (snd.id, fl.id)) is None:
                    s.add(m)
                found[snd.id] = snd
    out = []
    for snd in found.values():
        parsed = read_sounding(ctx.storage.read_bytes(snd.storage_key),
                               snd.storage_key.rsplit("/", 1)[-1])
        out.append(parsed[snd.index_in_file])
    return out


def already_current(ctx: Context, job: Job) -> list[str] | None:
    """The dump's flights when all already have results of this version and configuration."""
    with session_scope(ctx.catalog) as s:
        rows = s.execute(select(FlightRow, Result).outerjoin(
            Result, FlightRow.result_id == Result.id).where(FlightRow.dump_id == job.dump_id)
        ).all()
    if not rows:
        return None
    for _fl, res in rows:
        if res is None or res.processing_version != job.processing_version or \
                res.config_hash != job.config_hash:
            return None
    return sorted(fl.id for fl, _ in rows)


@dataclass
class Published:
    flight_id: str
    key: str
    products: list[str]
    documents: list[str]
    warnings: list[str] = field(default_factory=list)  # the chain's, "stage: ..." lines


def publish(ctx: Context, c: Claim, job: Job, outputs, keys: dict[str, str]
            ) -> list[Published]:
    """Put every flight's folder in storage under this attempt's own key.

    ``keys`` maps the chain's flight ids to catalog keys.
    """
    done = []
    for out in outputs:
        fid = keys[out.flight_id]
        key = result_key(PROCESSING_VERSION, job.config_hash, fid, f"{job.id}-a{c.attempt}")
        docs = sorted(p.stem for p in out.folder.glob("*.json"))
        ctx.storage.publish_dir(out.folder, key)
        done.append(Published(fid, key, list(out.products), docs,
                              list(out.report.get("warnings", []))))
    return done


def switch(ctx: Context, c: Claim, job: Job, published: list[Published],
           stages: dict | None = None, finish: bool = True) -> None:
    """One transaction: result rows, flights pointed at them, the job succeeded (or, with
    ``finish`` off, still running: its diagnosis follows)."""
    now = utcnow()
    with session_scope(ctx.catalog) as s:
        owned = s.scalar(select(Job).where(_owned(c)).with_for_update())
        if owned is None:
            raise LostClaim(c.job_id)
        for out in published:
            res = Result(flight_id=out.flight_id, job_id=job.id, dump_id=job.dump_id,
                         processing_version=PROCESSING_VERSION, config_hash=job.config_hash,
                         storage_key=out.key, products=out.products, documents=out.documents)
            s.add(res)
            s.flush()
            fl = s.get(FlightRow, out.flight_id)
            if fl.result_id is not None:
                old = s.get(Result, fl.result_id)
                old.state, old.superseded_at = "previous", now
            fl.result_id = res.id
        owned.flights = [o.flight_id for o in published]
        owned.warnings = [f"{o.flight_id}: {w}" for o in published for w in o.warnings]
        if stages is not None:
            owned.stages = {**stages, "publishing": 1.0}
        if finish:
            owned.state, owned.progress, owned.stage = "succeeded", 1.0, "done"
            owned.finished_at = now


def attach_diagnosis(ctx: Context, c: Claim, job: Job, published: list[Published],
                     folders: dict[str, Path], stages: Stages) -> None:
    """Each flight's folder again, now with its diagnosis, under a key of its own; one
    transaction points the results at them and ends the job; the first folders go."""
    moved = []
    for pub in published:
        key = f"{pub.key}-d"
        docs = sorted(p.stem for p in folders[pub.flight_id].glob("*.json"))
        ctx.storage.publish_dir(folders[pub.flight_id], key)
        moved.append((pub, key, docs))
    with session_scope(ctx.catalog) as s:
        owned = s.scalar(select(Job).where(_owned(c)).with_for_update())
        if owned is None:
            raise LostClaim(c.job_id)
        for pub, key, docs in moved:
            res = s.scalar(select(Result).where(Result.job_id == job.id,
                                                Result.flight_id == pub.flight_id))
            res.storage_key, res.documents = key, docs
        owned.state, owned.progress, owned.stage = "succeeded", 1.0, "done"
        owned.finished_at, owned.stages = utcnow(), {**stages.done, "publishing": 1.0}
    for pub in published:
        ctx.storage.remove(pub.key)


def finish(ctx: Context, c: Claim, stages: Stages) -> None:
    """The job succeeded with what is already switched in."""
    with session_scope(ctx.catalog) as s:
        s.execute(update(Job).where(_owned(c)).values(
            state="succeeded", progress=1.0, stage="done", finished_at=utcnow(),
            stages={**stages.done, "publishing": 1.0}))


def remove_leftovers(ctx: Context, c: Claim, job: Job, flight_ids: list[str]) -> None:
    """Folders that earlier, dead attempts of this job left under its flights."""
    mine = (f"{job.id}-a{c.attempt}", f"{job.id}-a{c.attempt}-d")
    for fid in flight_ids:
        parent = result_key(PROCESSING_VERSION, job.config_hash, fid, "x").rsplit("/", 1)[0]
        for name in ctx.storage.list(parent):
            if name.startswith(job.id) and name not in mine:
                ctx.storage.remove(f"{parent}/{name}")


def execute(ctx: Context, c: Claim) -> None:
    """The body of a claimed job: a dump's (ingest, record, fan out) or a flight's."""
    with session_scope(ctx.catalog) as s:
        job = s.get(Job, c.job_id)
        dump = s.get(Dump, job.dump_id)
    if job.parent_id is not None:
        execute_flight(ctx, c, job, dump)
        return
    if not job.force and (done := already_current(ctx, job)):
        _already_current(ctx, c, done)
        return
    cfg, scratch, stages = config_for(ctx, job.aircraft_sha256), _scratch(ctx, job, c), \
        Stages(ctx, c)
    try:
        local = _fetch_dump(ctx, dump, scratch, stages)
        try:
            ingested = ingest_with_cache(ctx, local, dump.id, cfg, scratch)
        except BadInput as exc:
            reject(ctx, c, dump, str(exc), {"contents": drive_listing(local)})
            return
        stages.update(0.04, "ingest", 1.0, force=True)
        keys = record_flights(ctx, dump, cfg, ingested)
        if dump.state == "rejected":  # this version reads it
            _accept_again(ctx, dump)
        if not keys:
            finish(ctx, c, stages)
        elif not fanout.fan_out(ctx, _owned(c), keys, stages.done):
            raise LostClaim(c.job_id)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _already_current(ctx: Context, c: Claim, flights: list[str]) -> None:
    with session_scope(ctx.catalog) as s:
        s.execute(update(Job).where(_owned(c)).values(
            state="succeeded", progress=1.0, stage="already current", flights=flights,
            finished_at=utcnow()))


def _fetch_dump(ctx: Context, dump: Dump, scratch: Path, stages: Stages) -> Path:
    local = ctx.storage.fetch(dump.storage_key, scratch / "dump" / dump.filename)
    stages.update(0.01, "ingest", 0.0)
    return local


def _scratch(ctx: Context, job: Job, c: Claim) -> Path:
    """This attempt's empty scratch folder (earlier attempts' removed)."""
    scratch = ctx.settings.work_dir / "jobs" / f"{job.id}-a{c.attempt}"
    for old in scratch.parent.glob(f"{job.id}-a*"):
        shutil.rmtree(old, ignore_errors=True)
    scratch.mkdir(parents=True)
    return scratch


def flight_current(ctx: Context, job: Job) -> bool:
    """Whether a flight's job's flight already has a result of its version and config."""
    with session_scope(ctx.catalog) as s:
        fl = s.get(FlightRow, job.flight_id)
        res = s.get(Result, fl.result_id) if fl.result_id is not None else None
    return res is not None and res.processing_version == job.processing_version and \
        res.config_hash == job.config_hash


def execute_flight(ctx: Context, c: Claim, job: Job, dump: Dump) -> None:
    """One flight of a dump: its decoded streams from the cache, the chain, publish,
    switch, then the diagnosis; the dump's job ends when its last flight does."""
    if not job.force and flight_current(ctx, job):
        _already_current(ctx, c, [job.flight_id])
        return
    with session_scope(ctx.catalog) as s:
        source = s.get(FlightRow, job.flight_id).source_flight_id
    cfg, scratch, stages = config_for(ctx, job.aircraft_sha256), _scratch(ctx, job, c), \
        Stages(ctx, c)
    try:
        local = _fetch_dump(ctx, dump, scratch, stages)
        ingested = ingest_with_cache(ctx, local, dump.id, cfg, scratch, only=source)
        if not ingested.flights:
            raise BadInput(f"{dump.filename}: flight {source} is no longer found in the dump "
                           "(decoder changed since its dump's job recorded it?)")
        stages.update(0.04, "ingest", 1.0)
        keys = {source: job.flight_id}
        soundings = soundings_for(ctx, keys.values())
        outputs = process([local], scratch / "out", aircraft=cfg, soundings=soundings,
                          progress=stages.callback(0.05, 0.90), ingested=ingested)
        # Products are switched in first: readers see them while the diagnosis runs.
        stages.update(0.9, "publishing", 0.0, force=True)
        copies = _copies(outputs, scratch / "diagnosis") if ctx.settings.diagnose else []
        published = publish(ctx, c, job, outputs, keys)
        switch(ctx, c, job, published, stages.done, finish=not ctx.settings.diagnose)
        remove_leftovers(ctx, c, job, [p.flight_id for p in published])
        if ctx.settings.diagnose:
            stages.update(0.92, "diagnosis", 0.0, force=True)
            if diagnose_or_record(ctx, c, stages, ingested, copies, cfg, soundings):
                folders = {keys[o.flight_id]: o.folder for o in copies}
                attach_diagnosis(ctx, c, job, published, folders, stages)
            else:
                finish(ctx, c, stages)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def settle_parent(ctx: Context, c: Claim) -> None:
    """A flight's job has ended: end its dump's job when it was the last (else a reaper
    pass does, should the catalog be unreachable now)."""
    if c.parent_id is None:
        return
    try:
        fanout.settle(ctx, c.parent_id)
    except OperationalError as exc:
        log.warning("dump's job not settled now; the reaper will",
                    extra={"job_id": c.parent_id, "error": str(exc)})


DIAGNOSIS_FAULTS = (BadInput, ArithmeticError, ValueError, np.linalg.LinAlgError,
                    RuntimeError, KeyError, IndexError)


def _copies(outputs, into: Path) -> list:
    """The output folders copied (publishing moves them; the diagnosis writes into them)."""
    import dataclasses

    out = []
    for o in outputs:
        target = into / o.flight_id
        shutil.copytree(o.folder, target)
        out.append(dataclasses.replace(o, folder=target))
    return out


def diagnose_or_record(ctx: Context, c: Claim, stages: Stages, ingested, outputs, cfg,
                       soundings: list | None = None) -> bool:
    """Run the closed loop; a failure of it marks the diagnosis failed, not the products.

    Returns whether the diagnosis was written."""
    try:
        diagnose_outputs(ingested, outputs, cfg, alpha=ctx.settings.diagnosis_alpha,
                         soundings=soundings, workers=ctx.settings.diagnosis_workers)
    except DIAGNOSIS_FAULTS as exc:
        why = scrub_paths(f"{type(exc).__name__}: {exc}")
        log.warning("diagnosis failed; products kept", extra={"job_id": c.job_id,
                                                              "error": why})
        stages.failed["diagnosis"] = why
        return False
    stages.update(0.98, "diagnosis", 1.0, force=True)
    return True


class Stages:
    """A job's progress: the overall fraction, the running stage, each stage's fraction.

    Written to the catalog at every change of stage and at most twice a second otherwise.
    """

    def __init__(self, ctx: Context, c: Claim):
        self.ctx, self.claim = ctx, c
        self.fractions: dict[str, float] = {}
        self.failed: dict[str, str] = {}
        self._last = {"t": 0.0, "stage": None}

    def update(self, overall: float, stage: str, fraction: float, force: bool = False) -> None:
        for name in self.fractions:
            if name != stage:
                self.fractions[name] = 1.0
        self.fractions[stage] = round(float(fraction), 3)
        now = time.monotonic()
        if force or stage != self._last["stage"] or now - self._last["t"] > 0.5:
            set_progress(self.ctx, self.claim, overall, stage, self.done)
            self._last.update(t=now, stage=stage)

    @property
    def done(self) -> dict:
        """Each stage's fraction, or "failed: <why>" for a stage that failed."""
        return {**self.fractions, **{k: f"failed: {v}" for k, v in self.failed.items()}}

    def callback(self, lo: float, hi: float):
        """The pipeline's progress callback, mapped onto ``lo..hi`` of the job.

        The pipeline reports the fraction of one flight's chain (``(k + f) / n`` for stage
        ``k`` of ``n``, ``f`` that stage's own fraction), so ``f`` is the remainder.
        """
        names = _stage_names()
        pause = self.ctx.settings.job_pause_s

        def cb(fraction: float, stage: str) -> None:
            within = 1.0 if stage not in names else (fraction * len(names)) % 1.0
            self.update(lo + (hi - lo) * fraction, stage, within)
            if pause:
                time.sleep(pause)

        return cb


def _stage_names() -> list[str]:
    from processing.pipeline import default_stages

    return [n for n, _ in default_stages()]


def reject(ctx: Context, c: Claim, dump: Dump, reason: str, details: dict) -> None:
    """Fail the job (the dump is at fault) and move the dump out of the store, flagged.

    A rejected dump stays in the catalog with the reason and is tried again only under a
    new processing version.
    """
    fail(ctx, c, "bad_input", 422, reason, details)
    target = dump.storage_key
    if target.startswith("dumps/"):
        target = "rejected/" + target.split("/", 1)[1]
        _move_folder(ctx, dump.storage_key, target)
    with session_scope(ctx.catalog) as s:
        row = s.get(Dump, dump.id)
        row.state, row.storage_key = "rejected", target
        row.rejected = {"reason": scrub_paths(reason), "job_id": c.job_id,
                        "processing_version": PROCESSING_VERSION,
                        "at": utcnow().isoformat()}
    log.warning("dump rejected", extra={"dump_id": dump.id, "reason": scrub_paths(reason)})


def _move_folder(ctx: Context, key: str, target: str) -> None:
    """Move the folder holding ``key`` (a dump's ``<prefix>/<sha256>/``) to ``target``'s."""
    ctx.storage.move(key.rsplit("/", 1)[0], target.rsplit("/", 1)[0])


def _accept_again(ctx: Context, dump: Dump) -> None:
    """A rejected dump that a newer version could read goes back into the store."""
    target = "dumps/" + dump.storage_key.split("/", 1)[1]
    _move_folder(ctx, dump.storage_key, target)
    with session_scope(ctx.catalog) as s:
        row = s.get(Dump, dump.id)
        row.state, row.storage_key, row.rejected = "accepted", target, None


def run_job(ctx: Context, job_id: str) -> str:
    """Claim and run a job; returns its final state. Transient faults raise ``Transient``."""
    from celery.exceptions import SoftTimeLimitExceeded

    try:
        c = claim(ctx, job_id)
    except OperationalError as exc:  # the catalog is restarting: the task retries
        raise Transient(f"catalog unavailable while claiming: {type(exc).__name__}") from exc
    if c is None:
        return "skipped"
    beat = Heartbeat(ctx, c)
    beat.start()
    log.info("job started", extra={"job_id": job_id, "attempt": c.attempt, "owner": c.owner})
    try:
        execute(ctx, c)
    except LostClaim:
        log.warning("job taken over by another attempt", extra={"job_id": job_id})
        return "lost"
    except SoftTimeLimitExceeded:
        fail(ctx, c, "time_limit", 500, f"the job ran past its time limit of "
             f"{ctx.settings.job_soft_time_limit_s} s")
        return "failed"
    except BadInput as exc:
        fail(ctx, c, "bad_input", 422, str(exc))
        return "failed"
    except TRANSIENT as exc:
        if c.attempt >= ctx.settings.max_attempts:
            fail(ctx, c, "transient_fault", 503, f"gave up after {c.attempt} attempts: {exc}")
            return "failed"
        release(ctx, c, str(exc))
        raise Transient(str(exc)) from exc
    except Exception as exc:
        fail(ctx, c, "internal_error", 500, f"flightmet failed processing this dump "
             f"({type(exc).__name__}: {exc}); this is a fault of flightmet, not of the dump")
        raise
    finally:
        beat.stop.set()
        settle_parent(ctx, c)
    log.info("job finished", extra={"job_id": job_id, "attempt": c.attempt})
    return "done"


# ------------------------------------------------------------------------------ reaper

def broker_queue_length(ctx: Context) -> int | None:
    """Messages waiting in the broker's queue (None when the broker cannot say)."""
    from service.queue import make_celery

    app = make_celery(ctx.settings)
    try:
        with app.connection_for_write() as conn:
            return conn.default_channel.queue_declare(ctx.settings.queue, passive=True
                                                      ).message_count
    except Exception as exc:  # noqa: BLE001 - any broker fault means "unknown"
        if "NOT_FOUND" in str(exc) or type(exc).__name__ == "NotFound":
            # No such queue (a broker restarted without persistence): nothing waits in it.
            return 0
        log.info("broker queue length unknown", extra={"error": str(exc)})
        return None


def reap(ctx: Context) -> dict:
    """Re-queue jobs whose worker died, re-send jobs whose message the broker lost, end
    dumps' jobs whose flights' jobs have all ended.

    Every change is conditional on the job being as it was read (running, same owner and
    attempt), so reapers on several hosts at once re-queue a job once.
    """
    now = utcnow()
    stale = now - dt.timedelta(seconds=ctx.settings.stale_after_s)
    requeue, failed = [], []
    with session_scope(ctx.catalog) as s:
        running = list(s.scalars(select(Job).where(Job.state == "running")))
    for job in running:
        if job.heartbeat_at >= stale and not owner_dead(ctx, job.worker):
            continue
        if job.attempts >= ctx.settings.max_attempts:
            values = {"state": "failed", "finished_at": now, "stage": "failed",
                      "error": {"status": 500, "code": "worker_lost", "details": None,
                                "message": f"the worker running it died {job.attempts} "
                                           "times"}}
        else:
            values = {"state": "queued", "worker": None,
                      "stage": "re-queued: its worker died or stopped beating"}
        with session_scope(ctx.catalog) as s:
            n = s.execute(update(Job).where(
                Job.id == job.id, Job.state == "running", Job.worker == job.worker,
                Job.attempts == job.attempts).values(**values)).rowcount
        if n == 1:
            (failed if values["state"] == "failed" else requeue).append(job.id)
    lost = _lost_queued(ctx, now)
    for job_id in requeue + lost:
        send_job(ctx, job_id)
    settled = fanout.settle_waiting(ctx)
    if requeue or failed or lost or settled:
        log.warning("reaper", extra={"requeued": requeue, "failed": failed, "resent": lost,
                                     "settled": settled})
    return {"requeued": requeue, "failed": failed, "resent": lost, "settled": settled}


def _lost_queued(ctx: Context, now: dt.datetime) -> list[str]:
    """Queued jobs never sent, or sent long ago while the broker's queue is empty."""
    old = now - dt.timedelta(seconds=ctx.settings.requeue_queued_after_s)
    # A job is inserted, then sent, then marked sent: give the sender time to mark it.
    made = now - dt.timedelta(seconds=UNSENT_GRACE_S)
    with session_scope(ctx.catalog) as s:
        unsent = list(s.scalars(select(Job.id).where(Job.state == "queued",
                                                     Job.enqueued_at.is_(None),
                                                     Job.created_at < made)))
        waiting = list(s.scalars(select(Job.id).where(Job.state == "queued",
                                                      Job.enqueued_at < old)))
    if waiting and broker_queue_length(ctx) == 0:
        unsent += waiting
    return unsent


# ------------------------------------------------------------------------------ nightly

def due_night(ctx: Context, now: dt.datetime) -> str:
    """The date of the latest nightly run time at or before ``now``."""
    at = now.replace(hour=ctx.settings.nightly_hour_utc, minute=0, second=0, microsecond=0)
    if at > now:
        at -= dt.timedelta(days=1)
    return at.date().isoformat()


def nightly(ctx: Context, now: dt.datetime | None = None, trigger: str = "beat") -> dict:
    """Reprocess the stale archive once per night; a missed night runs at the next check.

    The night's row in ``nightly_runs`` is the lock: a second beat process (or a second check
    the same night) fails to insert it and does nothing.
    """
    now = now or utcnow()
    night = due_night(ctx, now)
    try:
        with session_scope(ctx.catalog) as s:
            s.add(NightlyRun(night=night, trigger=trigger, started_at=now))
    except IntegrityError:
        return {"night": night, "ran": False}
    from service.app_logic import reprocess

    out = reprocess(ctx, kind="nightly")
    removed = remove_old_results(ctx, now)
    with session_scope(ctx.catalog) as s:
        row = s.get(NightlyRun, night)
        row.jobs, row.removed_results = len(out["jobs"]), removed
    log.info("nightly reprocessing", extra={"night": night, "jobs": len(out["jobs"]),
                                            "removed_results": removed})
    return {"night": night, "ran": True, **out, "removed_results": removed}


def remove_old_results(ctx: Context, now: dt.datetime) -> int:
    """Delete results superseded longer ago than ``keep_previous_days``."""
    cutoff = now - dt.timedelta(days=ctx.settings.keep_previous_days)
    with session_scope(ctx.catalog) as s:
        old = list(s.scalars(select(Result).where(Result.state == "previous",
                                                  Result.superseded_at < cutoff)))
        for res in old:
            ctx.storage.remove(res.storage_key)
            res.state = "deleted"
    return len(old)
