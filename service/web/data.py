"""What the pages show, read from the catalog and the result folders.

The flight list is one paged query (sorted and filtered in SQL, counted once) plus, for the
rows of the page only, their latest jobs, sounding matches and summaries of their result
documents. Result folders never change once the catalog points at them, so a summary is
read once per result and kept (``SummaryCache``).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass

from sqlalchemy import func, select

from service.catalog.db import session_scope
from service.catalog.models import Flight, Job, Result, SoundingMatch
from service.fanout import flight_state

log = logging.getLogger(__name__)

HEALTH_ORDER = ("ok", "degraded", "failed")
HEALTH_WORDS = {"ok": "ok", "success": "ok", "succeeded": "ok", "passed": "ok", "good": "ok",
                "degraded": "degraded", "warning": "degraded", "warn": "degraded",
                "partial": "degraded", "skipped": "skipped", "skip": "skipped",
                "failed": "failed", "fail": "failed", "error": "failed"}
SORTS = ("date", "aircraft", "duration")
PAGE_SIZES = (25, 50, 100, 200)


# ------------------------------------------------------------------------------ summaries

def _status_word(entry) -> str | None:
    if isinstance(entry, str):
        return HEALTH_WORDS.get(entry.lower())
    if isinstance(entry, dict):
        for key in ("status", "health", "state", "result"):
            if isinstance(entry.get(key), str):
                return HEALTH_WORDS.get(entry[key].lower())
    return None


def stage_health(report: dict | None) -> dict:
    """Overall ok / degraded / failed, each stage's status and reasons, from ``report``.

    The chain writes ``report["stages"]`` (processing.stage_health): stage -> ``{"status",
    "reasons", "checks"}``, and ``report["status"]``, the worst stage's. Read defensively:
    a status may also be a bare word, the summary a list of objects with ``name``; skipped
    stages do not count (as in the chain); a stage whose status cannot be read makes an
    otherwise ok flight degraded; no summary at all (older chains) is ``unknown``.
    """
    report = report if isinstance(report, dict) else {}
    stages = report.get("stages")
    items: list[tuple[str, object]] = []
    if isinstance(stages, dict):
        items = list(stages.items())
    elif isinstance(stages, list):
        items = [(str(e.get("name") or e.get("stage") or k), e) if isinstance(e, dict)
                 else (str(k), e) for k, e in enumerate(stages)]
    if not items:
        return {"overall": "unknown", "stages": {}, "reasons": {}}
    per = {name: _status_word(e) or "unknown" for name, e in items}
    reasons = {name: [str(r) for r in e.get("reasons") or []] for name, e in items
               if isinstance(e, dict) and isinstance(e.get("reasons"), list)}
    known = [w for w in per.values() if w in HEALTH_ORDER]
    overall = max(known, key=HEALTH_ORDER.index) if known else "ok"
    if "unknown" in per.values() and overall == "ok":
        overall = "degraded"  # a stage that reports nothing readable is not ok
    stated = HEALTH_WORDS.get(str(report.get("status", "")).lower())
    if stated in HEALTH_ORDER and HEALTH_ORDER.index(stated) > HEALTH_ORDER.index(overall):
        overall = stated  # the chain's own verdict, when it is the worse one
    return {"overall": overall, "stages": per, "reasons": reasons}


def stage_warnings(report: dict | None, health: dict) -> list[str]:
    """The report's warnings, or one line per stage that is not ok."""
    given = (report or {}).get("warnings") if isinstance(report, dict) else None
    if isinstance(given, list) and all(isinstance(w, str) for w in given):
        return given
    return [f"{name}: {word}" + (f" ({'; '.join(health['reasons'][name])})"
                                 if health["reasons"].get(name) else "")
            for name, word in health["stages"].items() if word in ("degraded", "failed")]


def loop_finding(diagnosis: dict | None) -> str:
    """The closed loop's finding in a word: the effects found, unexplained, clean."""
    if diagnosis is None:
        return "not run"
    found = [it.get("effect") for it in diagnosis.get("iterations") or []
             if isinstance(it, dict) and it.get("effect")]
    if found:
        return "found " + ", ".join(found)
    if diagnosis.get("unexplained"):
        return "unexplained"
    return "clean"


def read_document(storage, res: Result, name: str, listed_only: bool = True) -> dict | None:
    """A JSON document of a result folder, or None when absent or unreadable (logged)."""
    if listed_only and name not in res.documents:
        return None
    key = f"{res.storage_key}/{name}.json"
    try:
        doc = json.loads(storage.read_bytes(key))
    except (OSError, ValueError) as exc:
        log.warning("result document unreadable", extra={"key": key, "error": str(exc)})
        return None
    return doc if isinstance(doc, dict) else None


@dataclass
class Summary:
    health: dict
    finding: str
    skipped: dict
    warnings: list[str]


class SummaryCache:
    """Summaries of result folders by result id (immutable folders, bounded memory)."""

    def __init__(self, storage, size: int = 20_000):
        self.storage = storage
        self.size = size
        self._d: OrderedDict[int, Summary] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, res: Result) -> Summary:
        with self._lock:
            if res.id in self._d:
                self._d.move_to_end(res.id)
                return self._d[res.id]
        summary = self._read(res)
        with self._lock:
            self._d[res.id] = summary
            while len(self._d) > self.size:
                self._d.popitem(last=False)
        return summary

    def _read(self, res: Result) -> Summary:
        report = read_document(self.storage, res, "report", listed_only=False)
        diagnosis = read_document(self.storage, res, "diagnosis")
        health = stage_health(report)
        skipped = (report or {}).get("skipped")
        return Summary(health, loop_finding(diagnosis),
                       skipped if isinstance(skipped, dict) else {},
                       stage_warnings(report, health))


# ------------------------------------------------------------------------------ flights

def _duration_expr(catalog_url: str):
    if catalog_url.startswith("sqlite"):
        return func.julianday(Flight.utc_end) - func.julianday(Flight.utc_start)
    return func.extract("epoch", Flight.utc_end - Flight.utc_start)


def _day_start(d: dt.date) -> dt.datetime:
    return dt.datetime.combine(d, dt.time(), dt.UTC)


def flight_page(catalog_url: str, cache: SummaryCache, *, date_from: dt.date | None,
                date_to: dt.date | None, aircraft: str | None, sort: str, descending: bool,
                page: int, per_page: int) -> dict:
    """One page of the flight table and the total count of rows that pass the filters."""
    where = []
    if date_from:
        where.append(Flight.utc_start >= _day_start(date_from))
    if date_to:
        where.append(Flight.utc_start < _day_start(date_to + dt.timedelta(days=1)))
    if aircraft:
        where.append(Flight.aircraft == aircraft)
    key = {"date": Flight.utc_start, "aircraft": Flight.aircraft,
           "duration": _duration_expr(catalog_url)}[sort]
    order = [key.desc() if descending else key.asc(), Flight.id]
    with session_scope(catalog_url) as s:
        total = s.scalar(select(func.count()).select_from(Flight).where(*where))
        rows = s.execute(select(Flight, Result, flight_state())
                         .outerjoin(Result, Flight.result_id == Result.id)
                         .where(*where).order_by(*order)
                         .offset((page - 1) * per_page).limit(per_page)).all()
        matches = best_matches(s, [fl.id for fl, _, _ in rows])
        aircraft_names = list(s.scalars(select(Flight.aircraft).distinct()
                                        .order_by(Flight.aircraft).limit(500)))
    out = [_flight_row(fl, res, state, matches.get(fl.id), cache) for fl, res, state in rows]
    return {"rows": out, "total": total, "aircraft": aircraft_names}


def _flight_row(fl: Flight, res: Result | None, state: str | None, m: SoundingMatch | None,
                cache: SummaryCache) -> dict:
    summary = cache.get(res) if res is not None else None
    return {"flight_id": fl.id, "aircraft": fl.aircraft, "utc_start": fl.utc_start,
            "date": fl.utc_start.date().isoformat(),
            "duration_s": (fl.utc_end - fl.utc_start).total_seconds(),
            "products": list(res.products) if res else [],
            "state": state or "queued",
            "health": summary.health["overall"] if summary else "unknown",
            "finding": summary.finding if summary else "not run",
            "sounding": m, "has_radiosonde": bool(res and "radiosonde" in res.documents)}


def best_matches(s, flight_ids: list[str]) -> dict[str, SoundingMatch]:
    """The sounding closest in time to each flight."""
    best: dict[str, SoundingMatch] = {}
    if flight_ids:
        for m in s.scalars(select(SoundingMatch).where(SoundingMatch.flight_id.in_(flight_ids))
                           .order_by(SoundingMatch.hours_apart.desc())):
            best[m.flight_id] = m
    return best


# ------------------------------------------------------------------------------ jobs

def job_page(catalog_url: str, page: int, per_page: int, cache: SummaryCache | None = None
             ) -> dict:
    """Newest jobs first, with the total; finished jobs with their results' warnings."""
    with session_scope(catalog_url) as s:
        top = select(Job).where(Job.parent_id.is_(None))  # a dump's job stands for its flights'
        total = s.scalar(select(func.count()).select_from(top.subquery()))
        jobs = list(s.scalars(top.order_by(Job.created_at.desc(), Job.id)
                              .offset((page - 1) * per_page).limit(per_page)))
        done = [j.id for j in jobs if j.state == "succeeded"]
        # A flight's result belongs to its flight's job: the page shows it on the dump's.
        owner = {j: j for j in done}
        if done:
            owner.update(s.execute(select(Job.id, Job.parent_id)
                                   .where(Job.parent_id.in_(done))).tuples().all())
        results = list(s.scalars(select(Result).where(Result.job_id.in_(list(owner))))) \
            if done and cache is not None else []
    warned: dict[str, list[str]] = {}
    for res in results:
        warned.setdefault(owner[res.job_id], []).extend(
            f"{res.flight_id} {w}" for w in cache.get(res).warnings)
    return {"rows": [job_view(j, warned.get(j.id, [])) for j in jobs], "total": total}


def job_view(j: Job, warnings: list[str] = ()) -> dict:
    """A job as the page shows it: the error and warnings as sentences."""
    err = j.error if isinstance(j.error, dict) else None
    message = (err or {}).get("message") or (str(j.error) if j.error else None)
    if j.state != "failed" and message:
        warnings = [message, *warnings]
    return {"job_id": j.id, "dump_id": j.dump_id, "kind": j.kind, "state": j.state,
            "stage": j.stage, "progress": round(float(j.progress or 0.0), 4),
            "flights": list(j.flights or []), "attempts": j.attempts,
            "error": message if j.state == "failed" else None,
            "warning": "; ".join(warnings) or None,
            "created_at": j.created_at.strftime("%Y-%m-%d %H:%M:%S UTC"),
            "finished_at": j.finished_at.strftime("%Y-%m-%d %H:%M:%S UTC")
            if j.finished_at else None}
