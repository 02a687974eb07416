"""A flight's identity in the catalog, and copies of one flight held by several dumps.

The chain names a flight by its UTC start second (``20260430T020000Z``), which is unique
within a dump but not across dumps: two aircraft, or a complete and a truncated copy of one
flight, can start in the same second. The catalog key adds the aircraft and the dump
(``20260430T020000Z.reference-j4100.3f2a9c1b7d04``), so no dump can take over another's
flight. The key is formed when a dump's flight is first recorded and never changes.

Flights of the same aircraft whose times overlap are copies of one flight (a re-upload of
the drive, an earlier dump cut short by a power loss): they share a ``group_id``, and the
group's primary is the complete copy with the longest duration (then the earliest
recorded). Every copy keeps its own results and stays reachable and reprocessed.
"""

from __future__ import annotations

import re

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.catalog.models import Flight

DUMP_ID_CHARS = 12


def slug(text: str) -> str:
    """Lower-case letters, digits and dashes (at most 40) of an aircraft name."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:40] or "aircraft"


def flight_key(aircraft: str, source_flight_id: str, dump_id: str) -> str:
    """The catalog key of a dump's flight: start second, aircraft and dump hash prefix."""
    return f"{source_flight_id}.{slug(aircraft)}.{dump_id[:DUMP_ID_CHARS]}"


def overlapping(s: Session, row: Flight) -> list[Flight]:
    """Flights of other dumps of the same aircraft whose time span overlaps ``row``'s."""
    return list(s.scalars(select(Flight).where(
        Flight.aircraft == row.aircraft, Flight.dump_id != row.dump_id,
        Flight.utc_start < row.utc_end, Flight.utc_end > row.utc_start)))


def _rank(fl: Flight) -> tuple:
    """Sort key of the copy that stands for a group: complete, longest, then first seen."""
    return (-int(fl.complete), -(fl.duration_s or 0.0), fl.id)


def link_copies(s: Session, row: Flight) -> list[str]:
    """Put ``row`` in the group of the flights it overlaps and choose the group's primary.

    Groups that ``row`` bridges are merged. Returns the ids of the other copies.
    """
    others = overlapping(s, row)
    groups = {row.group_id, *(o.group_id for o in others)}
    members = list(s.scalars(select(Flight).where(Flight.group_id.in_(groups))))
    members = {m.id: m for m in [*members, row]}.values()
    group_id = min(m.group_id for m in members)
    best = min(members, key=_rank)
    for m in members:
        m.group_id, m.is_primary = group_id, int(m is best)
    return sorted(m.id for m in members if m is not row)


def copies_of(s: Session, group_ids: set[str]) -> dict[str, list[str]]:
    """The ids of every copy in each group."""
    out: dict[str, list[str]] = {g: [] for g in group_ids}
    if group_ids:
        for fid, gid in s.execute(select(Flight.id, Flight.group_id)
                                  .where(Flight.group_id.in_(group_ids)).order_by(Flight.id)):
            out[gid].append(fid)
    return out
