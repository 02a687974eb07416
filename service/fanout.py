"""A dump's job fans out into one child job per flight, each a task of its own on any worker.

The dump's job (the parent) ingests the dump and records its flights, then inserts one
child job per flight, keyed ``<parent id>:<source flight id>`` with insert-on-conflict (a
retried parent finds the children it made and sends only those never sent), and waits:
state ``waiting``, no worker. A child is a job like any other (claim, attempts, heartbeat,
reaper) that runs, publishes and switches in its one flight. When the last child ends the
parent ends: ``succeeded`` when every child succeeded, ``failed`` (``flights_failed``)
otherwise, with all the children's flights and warnings. ``settle`` runs at each child's
end and, for every waiting parent, in each reaper pass, so a worker lost between a child's
end and its parent's is covered.
"""

from __future__ import annotations

import logging
import uuid

from sqlalchemy import func, select
from sqlalchemy.orm import aliased

from service.app_logic import Context, insert_ignore, send_job
from service.catalog.db import session_scope
from service.catalog.models import Flight, Job, utcnow

log = logging.getLogger(__name__)
TERMINAL = ("succeeded", "failed")
#: the parent's share of the overall progress (fetch, ingest, recording the flights)
PARENT_SHARE = 0.05


def child_key(parent_id: str, source_flight_id: str) -> str:
    return f"{parent_id}:{source_flight_id}"


def _child_row(parent: Job, source: str, flight_key: str) -> dict:
    return {"id": uuid.uuid4().hex, "parent_id": parent.id, "flight_id": flight_key,
            "dump_id": parent.dump_id, "kind": "flight", "state": "queued", "stage": "queued",
            "processing_version": parent.processing_version,
            "config_hash": parent.config_hash, "job_key": child_key(parent.id, source),
            "force": parent.force, "aircraft_sha256": parent.aircraft_sha256,
            "config_version": parent.config_version, "flights": [flight_key],
            "progress": 0.0, "attempts": 0, "created_at": utcnow()}


def fan_out(ctx: Context, owned, keys: dict[str, str], stages: dict) -> bool:
    """A child job per flight (``keys``: source flight id -> flight key), the parent waiting.

    ``owned`` is the parent's claim as a condition on ``Job``; False when it no longer holds
    (another attempt took the parent over, and makes or finds the same children).
    """
    with session_scope(ctx.catalog) as s:
        parent = s.scalar(select(Job).where(owned).with_for_update())
        if parent is None:
            return False
        for source, flight_key in sorted(keys.items()):
            insert_ignore(s, Job, _child_row(parent, source, flight_key), ["job_key"])
        unsent = list(s.scalars(select(Job.id).where(
            Job.parent_id == parent.id, Job.state == "queued", Job.enqueued_at.is_(None))))
        parent.state, parent.worker, parent.progress = "waiting", None, PARENT_SHARE
        parent.stage = f"waiting for {len(keys)} flight job(s)"
        parent.flights, parent.stages = sorted(keys.values()), dict(stages)
        parent_id = parent.id
    log.info("flights fanned out", extra={"job_id": parent_id, "children": len(keys)})
    for job_id in unsent:
        send_job(ctx, job_id)
    settle(ctx, parent_id)  # children a retried parent found already finished
    return True


def children(s, parent_id: str) -> list[Job]:
    return list(s.scalars(select(Job).where(Job.parent_id == parent_id)
                          .order_by(Job.flight_id, Job.id)))


def settle(ctx: Context, parent_id: str) -> str | None:
    """End a waiting parent whose children have all ended; its new state, or None."""
    with session_scope(ctx.catalog) as s:
        parent = s.scalar(select(Job).where(Job.id == parent_id, Job.state == "waiting")
                          .with_for_update())
        if parent is None:
            return None
        kids = children(s, parent_id)
        if not kids or any(k.state not in TERMINAL for k in kids):
            return None
        failed = [k for k in kids if k.state == "failed"]
        parent.flights = sorted({f for k in kids for f in (k.flights or [k.flight_id])})
        parent.warnings = [w for k in kids for w in (k.warnings or [])]
        parent.progress, parent.finished_at = 1.0, utcnow()
        parent.stages = merged_stages(parent.stages, kids)
        if failed:
            parent.state, parent.stage, parent.error = "failed", "failed", \
                flights_failed(failed, len(kids))
        else:
            parent.state, parent.stage = "succeeded", "done"
        state = parent.state
    log.info("dump's job ended with its flights", extra={"job_id": parent_id, "state": state,
                                                         "flights": len(kids),
                                                         "failed": len(failed)})
    return state


def flights_failed(failed: list[Job], total: int) -> dict:
    """The parent's error: which flights failed and why (a 5xx when flightmet was at fault)."""
    errors = [k.error or {} for k in failed]
    status = max(int(e.get("status") or 500) for e in errors)
    why = "; ".join(f"{k.flight_id}: {e.get('message', 'failed')}"
                    for k, e in zip(failed, errors, strict=True))
    return {"status": 500 if status >= 500 else 422, "code": "flights_failed",
            "message": f"{len(failed)} of {total} flights failed: {why}",
            "details": {"failed": [{"job_id": k.id, "flight_id": k.flight_id,
                                    "error": e} for k, e in zip(failed, errors, strict=True)]}}


def settle_waiting(ctx: Context) -> list[str]:
    """Settle every waiting parent that can be (the reaper's pass); the ones ended."""
    with session_scope(ctx.catalog) as s:
        waiting = list(s.scalars(select(Job.id).where(Job.state == "waiting")))
    return [p for p in waiting if settle(ctx, p)]


def child_out(k: Job) -> dict:
    """A child job as its parent's resource lists it."""
    return {"job_id": k.id, "flight_id": k.flight_id, "state": k.state,
            "progress": round(float(k.progress), 4), "stage": k.stage,
            "stages": dict(k.stages or {}), "attempts": k.attempts, "worker": k.worker,
            "warnings": list(k.warnings or []),
            "error": k.error, "started_at": k.started_at, "finished_at": k.finished_at}


def merged_stages(own: dict | None, kids: list[Job]) -> dict:
    """The dump's job's stages: its own (ingest), then each stage's least fraction over its
    flights' jobs, or a flight's "failed: <why>" (a diagnosis that failed) naming it."""
    out = dict(own or {})
    names = [n for k in kids for n in (k.stages or {}) if n not in out]
    for name in dict.fromkeys(names):
        values = [(k.flight_id, (k.stages or {}).get(name, 0.0)) for k in kids]
        failed = [f"{v} ({fid})" for fid, v in values if isinstance(v, str)]
        out[name] = failed[0] if failed else min(float(v) for _, v in values)
    return out


def waiting_progress(kids: list[Job]) -> float:
    """A waiting parent's overall fraction: its own share, then the children's mean."""
    if not kids:
        return PARENT_SHARE
    done = [1.0 if k.state in TERMINAL else float(k.progress) for k in kids]
    return PARENT_SHARE + (1.0 - PARENT_SHARE) * sum(done) / len(done)


def flight_state():
    """A flight's state (SQL, correlated to ``Flight``): its own flight's job under its
    dump's latest job, or that job's own state before it fanned out (or when it failed
    reading the dump, or found the results current)."""
    child = aliased(Job)
    latest = (select(Job.id).where(Job.dump_id == Flight.dump_id, Job.parent_id.is_(None))
              .order_by(Job.created_at.desc(), Job.id).limit(1).scalar_subquery())
    own = (select(child.state).where(child.parent_id == latest, child.flight_id == Flight.id)
           .limit(1).scalar_subquery())
    dumps = (select(Job.state).where(Job.dump_id == Flight.dump_id, Job.parent_id.is_(None))
             .order_by(Job.created_at.desc(), Job.id).limit(1).scalar_subquery())
    return func.coalesce(own, dumps)
