"""Query parameters that need more than a type: times as GPS seconds or ISO 8601 UTC.

Every value that cannot be used is an ``InvalidRequest`` (422 in the error schema) naming
the parameter, never a 500: non-finite numbers, numbers outside the GPS era, dates that do
not parse.
"""

from __future__ import annotations

import datetime as dt
import math

from processing.frames import utc_unix_to_gps_seconds
from service.errors import InvalidRequest

#: GPS seconds accepted in queries: the GPS epoch (1980-01-06) to about 2106.
GPS_MIN_S, GPS_MAX_S = 0.0, 4.0e9


def parse_time(text: str | None, name: str) -> float | None:
    """GPS seconds from ``text``: a number of GPS seconds or an ISO 8601 time (UTC when it
    carries no offset), e.g. ``1461981600`` or ``2026-04-30T02:00:00Z``."""
    if text is None or text == "":
        return None
    try:
        value = float(text)
    except ValueError:
        value = _iso_to_gps(text, name)
    if not math.isfinite(value) or not GPS_MIN_S <= value <= GPS_MAX_S:
        raise InvalidRequest(f"{name} must be GPS seconds between {GPS_MIN_S:.0f} and "
                             f"{GPS_MAX_S:.0f} or an ISO 8601 UTC time, not {text!r}")
    return value


def _iso_to_gps(text: str, name: str) -> float:
    try:
        t = dt.datetime.fromisoformat(text.strip())
    except ValueError as exc:
        raise InvalidRequest(f"{name}: {text!r} is neither GPS seconds nor an ISO 8601 time "
                             "(e.g. 2026-04-30T02:00:00Z)") from exc
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.UTC)
    return float(utc_unix_to_gps_seconds(t.timestamp()))
