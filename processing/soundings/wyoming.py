"""University of Wyoming upper-air formats: TEXT:LIST (HTML page or bare table) and TEXT:CSV.

TEXT:LIST is a fixed-width table, 7 characters a column, values right-aligned under their
header names::

       PRES   HGHT   TEMP   DWPT   RELH   MIXR   DRCT   SKNT   THTA   THTE   THTV
        hPa     m      C      C      %    g/kg    deg   knot     K      K      K

Blank fields are missing values, so fields are cut at the header's column positions, never
split on whitespace. The HTML page wraps the table in ``<PRE>`` after an ``<H2>`` title and
follows it with a station block (``Station number: 72357``, ``Observation time: 990504/0000``
as YYMMDD/HHMM, latitude, longitude, elevation [m], then sounding indices). The same page
saved or copied as text has no tags but the same title line (``72357 OUN Norman Observations
at 00Z 04 May 1999``) and station block; both are read with or without HTML, and a bare
table's title line alone gives station and time. Wind speed in knots is converted to m/s.
THTA/THTE/THTV are not read (they follow from the rest).

Missing markers (``******``, ``-9999``, ``-8888``, ``-99.99``; see
:func:`~processing.soundings.model.missing_marker`) in a table column or a station field
become missing values with a note; a latitude or longitude out of range is missing too.

TEXT:CSV has a header row of ``quantity_unit`` names (e.g. ``wind speed_m/s``,
``geopotential height_m``); columns are mapped by quantity and converted by unit.
"""

from __future__ import annotations

import csv
import io
import re
from pathlib import Path

import numpy as np
import pandas as pd

from .model import (
    KNOT_MS,
    Sounding,
    SoundingFormatError,
    dewpoint_from_rh_c,
    equivalent_potential_temperature_k,
    mask_missing_markers,
    missing_marker,
    mixing_ratio_gkg,
    numeric_fields,
    potential_temperature_k,
    read_text_source,
    relative_humidity_pct,
    saturation_vapour_pressure_hpa,
    text_lines,
    virtual_temperature_k,
)

FORMAT_TEXTLIST = "wyoming_textlist"
FORMAT_TEXTLIST_TABLE = "wyoming_textlist_table"
FORMAT_TEXTCSV = "wyoming_textcsv"

# TEXT:LIST column -> (levels column, {unit: factor to the internal unit})
_LIST_COLUMNS: dict[str, tuple[str, dict[str, float]]] = {
    "PRES": ("pressure_hpa", {"hPa": 1.0, "mb": 1.0}),
    "HGHT": ("height_m", {"m": 1.0}),
    "TEMP": ("temperature_c", {"C": 1.0}),
    "DWPT": ("dewpoint_c", {"C": 1.0}),
    "RELH": ("rh_pct", {"%": 1.0}),
    "MIXR": ("mixing_ratio_gkg", {"g/kg": 1.0}),
    "DRCT": ("wind_dir_deg", {"deg": 1.0}),
    "SKNT": ("wind_speed_ms", {"knot": KNOT_MS}),
    "SPED": ("wind_speed_ms", {"m/s": 1.0}),
}
_HEADER_RE = re.compile(r"^\s*PRES\s+HGHT\b")
_DASHES_RE = re.compile(r"^-{20,}\s*$")
_BLOCK_RE = re.compile(r"^\s*([^:<>]+?)\s*:\s*([^<>]*?)\s*$")
_TAG_RE = re.compile(r"<[^>]*>")
_TITLE_RE = re.compile(r"^\s*(?P<prefix>.*?)\s*\bObservations at (?P<hh>\d{2})Z (?P<dd>\d{1,2}) "
                       r"(?P<mon>[A-Z][a-z]{2}) (?P<yyyy>\d{4})")
_STATION_LABELS = ("Station identifier", "Station number", "Observation time",
                   "Station latitude", "Station longitude", "Station elevation")
#: valid range of each station coordinate (a value outside is read as missing)
_RANGES = {"Station latitude": (-90.0, 90.0), "Station longitude": (-180.0, 360.0),
           "Station elevation": (-500.0, 9000.0)}

# TEXT:CSV quantity -> (levels column, {unit: (scale, offset)}); value = raw * scale + offset
_TEMPERATURE_UNITS = {"C": (1.0, 0.0), "degC": (1.0, 0.0), "K": (1.0, -273.15)}
_CSV_COLUMNS: dict[str, tuple[str, dict[str, tuple[float, float]]]] = {
    "pressure": ("pressure_hpa", {"hPa": (1.0, 0.0), "mb": (1.0, 0.0), "Pa": (0.01, 0.0)}),
    "geopotential height": ("height_m", {"m": (1.0, 0.0)}),
    "temperature": ("temperature_c", _TEMPERATURE_UNITS),
    "dew point temperature": ("dewpoint_c", _TEMPERATURE_UNITS),
    "relative humidity": ("rh_pct", {"%": (1.0, 0.0)}),
    "mixing ratio": ("mixing_ratio_gkg", {"g/kg": (1.0, 0.0), "kg/kg": (1000.0, 0.0)}),
    "wind direction": ("wind_dir_deg", {"degree": (1.0, 0.0), "deg": (1.0, 0.0)}),
    "wind speed": (
        "wind_speed_ms",
        {"m/s": (1.0, 0.0), "knot": (KNOT_MS, 0.0), "kt": (KNOT_MS, 0.0)},
    ),
    "latitude": ("lat_deg", {"degree": (1.0, 0.0), "deg": (1.0, 0.0), "": (1.0, 0.0)}),
    "longitude": ("lon_deg", {"degree": (1.0, 0.0), "deg": (1.0, 0.0), "": (1.0, 0.0)}),
}

_MONTHS = ("Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec")


# ---------------------------------------------------------------------------------------------
# TEXT:LIST reader


def looks_like_textlist(text: str) -> bool:
    """True when ``text`` holds a TEXT:LIST table header (``PRES HGHT ...``)."""
    return any(_HEADER_RE.match(line) for line in text_lines(text)[:2000])


def read_wyoming_textlist(source, name: str | None = None) -> list[Sounding]:
    """Read a TEXT:LIST HTML page or bare table (path, bytes or stream): one Sounding per table."""
    text, label = read_text_source(source, name)
    return parse_wyoming_textlist(text, label)


def parse_wyoming_textlist(text: str, name: str) -> list[Sounding]:
    """Parse TEXT:LIST text; ``name`` labels errors. Raises SoundingFormatError."""
    lines = text_lines(text)
    starts = [i for i, line in enumerate(lines) if _HEADER_RE.match(line)]
    if not starts:
        raise SoundingFormatError(name, None, "no TEXT:LIST table header (PRES HGHT ...) found")
    is_html = bool(re.search(r"<PRE>", text, re.IGNORECASE))
    bounds = starts[1:] + [len(lines)]
    return [
        _parse_one_textlist(lines, start, stop, name, is_html)
        for start, stop in zip(starts, bounds, strict=True)
    ]


def _parse_one_textlist(lines, start, stop, name, is_html) -> Sounding:
    """One table starting at header line index ``start``; its station block before ``stop``."""
    spans, columns = _column_spans(lines[start])
    units_at = start + 1
    if units_at >= len(lines):
        raise SoundingFormatError(name, start + 1, "table header without a units line")
    units = [lines[units_at][a:b].strip() for a, b in spans]
    if units_at + 1 >= len(lines) or not _DASHES_RE.match(lines[units_at + 1]):
        raise SoundingFormatError(name, units_at + 2, "expected a dashed line after the units")
    first = units_at + 2
    end = first
    while end < stop and lines[end].strip() and not _ends_table(lines[end]):
        end += 1
    if end == first:
        raise SoundingFormatError(name, first + 1, "table has no data lines")
    notes: list[str] = []
    levels = _table_levels(lines[first:end], first + 1, spans, columns, units, name, units_at,
                           notes)
    station = _station_block(lines, end, stop)
    title = _title_before(lines, start)
    return _textlist_sounding(levels, end - first, station, title, name, is_html, notes)


def _ends_table(line: str) -> bool:
    """A line after the data rows: a tag, the station block (its heading or a field), a title.

    Anything else is read as a data row, so a corrupted row is an error, not an early end.
    """
    text = line.lstrip()
    return (text.startswith("<") or "Station information" in text
            or bool(_BLOCK_RE.match(text) or _TITLE_RE.match(text)))


def _column_spans(header: str) -> tuple[list[tuple[int, int]], list[str]]:
    """Field spans from the header: each field ends where its right-aligned name ends."""
    matches = list(re.finditer(r"\S+", header))
    spans, prev = [], 0
    for m in matches:
        spans.append((prev, m.end()))
        prev = m.end()
    return spans, [m.group() for m in matches]


def _table_levels(rows, first_line, spans, columns, units, name, units_line,
                  notes) -> pd.DataFrame:
    """Cut the data rows at the column spans and convert known columns to internal units.

    Missing markers become blanks first (``notes`` get how many per column).
    """
    width = spans[-1][1]
    for k, row in enumerate(rows):
        if row[width:].strip():
            raise SoundingFormatError(
                name, first_line + k, f"unexpected text {row[width:].strip()!r} after column "
                f"{columns[-1]}"
            )
    fields = pd.DataFrame(
        {col: [row[a:b] for row in rows] for col, (a, b) in zip(columns, spans, strict=True)}
    )
    known = [c for c in columns if c in _LIST_COLUMNS]
    if "PRES" not in known:
        raise SoundingFormatError(name, first_line - 3, "table has no PRES column")
    masked, marker_notes = mask_missing_markers(fields[known])
    notes.extend(marker_notes)
    values = numeric_fields(masked, np.arange(first_line, first_line + len(rows)), name)
    out = {}
    for col in known:
        target, factors = _LIST_COLUMNS[col]
        unit = units[columns.index(col)]
        if unit not in factors:
            raise SoundingFormatError(
                name, units_line + 1, f"column {col}: unit {unit!r} not supported "
                f"(expected {', '.join(factors)})"
            )
        out[target] = values[col].to_numpy() * factors[unit]
    return pd.DataFrame(out)


def _station_block(lines, end, stop) -> dict[str, tuple[str, int]]:
    """``label -> (value, line number)`` from the station block after the table.

    The block starts at its heading (``Station information and sounding indices``, with or
    without HTML tags) or at a first station field, and ends at ``</PRE>`` or at the first
    non-blank line that is not ``label: value``.
    """
    block = {}
    inside = False
    for i in range(end, stop):
        line = lines[i]
        if "Station information" in line:
            inside = True
            continue
        if inside and line.lstrip().upper().startswith("</PRE>"):
            break
        m = _BLOCK_RE.match(_TAG_RE.sub("", line))
        if m and (inside or m.group(1) in _STATION_LABELS):
            inside = True
            block[m.group(1)] = (m.group(2), i + 1)
        elif inside and _TAG_RE.sub("", line).strip():
            break
    return block


def _title_before(lines, start) -> str | None:
    """The title line above the table (``<H2>`` or plain text), within a few lines of it."""
    for line in reversed(lines[max(0, start - 8):start]):
        text = _TAG_RE.sub("", line).strip()
        if _TITLE_RE.match(text):
            return text
        if _BLOCK_RE.match(text):
            break  # the station block of the table before: no title for this one
    return None


def _title_parts(title) -> dict[str, object]:
    """Station number, identifier, name and time from a title line (those it has)."""
    m = _TITLE_RE.match(title or "")
    if not m:
        return {}
    words = m.group("prefix").split()
    out: dict[str, object] = {}
    if words and words[0].isdigit():
        out["number"] = words.pop(0)
    if words and re.fullmatch(r"[A-Z0-9]{3,4}", words[0]):
        out["ident"] = words.pop(0)
    if words:
        out["name"] = " ".join(words)
    try:
        month = _MONTHS.index(m.group("mon")) + 1
        out["time"] = pd.Timestamp(year=int(m.group("yyyy")), month=month,
                                   day=int(m.group("dd")), hour=int(m.group("hh")), tz="UTC")
    except ValueError:
        pass  # a title with an impossible date gives no time; the note says time is None
    return out


def _block_float(block, label, name, notes) -> float | None:
    """A float from the station block; None when absent, a missing marker or out of range.

    Markers and out-of-range values are noted; a malformed value raises.
    """
    if label not in block:
        return None
    value, line = block[label]
    if missing_marker(value):
        notes.append(f"line {line}: {label} {value!r} is the missing marker: read as missing")
        return None
    try:
        number = float(value)
    except ValueError:
        raise SoundingFormatError(name, line, f"{label}: {value!r} is not a number") from None
    lo, hi = _RANGES.get(label, (-np.inf, np.inf))
    if not lo <= number <= hi:
        notes.append(f"line {line}: {label} {value!r} is outside {lo:g}..{hi:g}: read as "
                     "missing")
        return None
    return number


def _block_time(block, name, notes) -> pd.Timestamp | None:
    """Observation time ``YYMMDD/HHMM`` as a UTC Timestamp (years 1950-2049)."""
    if "Observation time" not in block:
        return None
    value, line = block["Observation time"]
    if missing_marker(value) or not value:
        notes.append(f"line {line}: Observation time {value!r} is missing")
        return None
    m = re.fullmatch(r"(\d{2})(\d{2})(\d{2})/(\d{2})(\d{2})", value)
    if not m:
        raise SoundingFormatError(name, line, f"Observation time {value!r} is not YYMMDD/HHMM")
    yy, mo, dd, hh, mi = (int(g) for g in m.groups())
    year = 1900 + yy if yy >= 50 else 2000 + yy
    try:
        return pd.Timestamp(year=year, month=mo, day=dd, hour=hh, minute=mi, tz="UTC")
    except ValueError as exc:
        raise SoundingFormatError(name, line, f"Observation time {value!r}: {exc}") from None


def _station_name(title, ident, number) -> str | None:
    """Station name from ``72357 OUN Norman Observations at ...`` (without number, ident)."""
    if not title:
        return None
    prefix = re.split(r"\s*\bObservations\b", title, maxsplit=1)[0]
    words = [w for w in prefix.split() if w not in {ident, number}]
    return " ".join(words) or None


def _block_text(block, label, notes) -> str | None:
    """A text station field; None when absent, empty or a missing marker (noted)."""
    value, line = block.get(label, (None, None))
    if value and missing_marker(value):
        notes.append(f"line {line}: {label} {value!r} is the missing marker: read as missing")
        return None
    return value or None


def _textlist_sounding(levels, n_rows, block, title, name, is_html, notes) -> Sounding:
    """Assemble the Sounding of one table with its (possibly absent) station block and title."""
    parts = _title_parts(title)
    ident = _block_text(block, "Station identifier", notes) or parts.get("ident")
    number = _block_text(block, "Station number", notes) or parts.get("number")
    when = _block_time(block, name, notes)
    indices = {}
    for label, (value, _) in block.items():
        if label.startswith("Station") or label == "Observation time":
            continue
        try:
            indices[label] = None if missing_marker(value) else float(value)
        except ValueError:
            indices[label] = value
    if not block:
        got = [w for w, k in (("station", "number"), ("identifier", "ident"), ("time", "time"))
               if k in parts]
        notes.append("no station information in the source: position and elevation are None"
                     + (f"; {', '.join(got)} from the title line" if got else
                        ", and no title line gives station or time"))
    if when is None and "time" in parts:
        when = parts["time"]
        if block:
            notes.append("observation time from the title line (the station block has none)")
    if when is not None:
        notes.append("launch_time is the nominal observation time (TEXT:LIST has no release time)")
    else:
        notes.append("no observation time in the source: launch_time is None")
    metadata = {"station_identifier": ident, "station_number": number, "title": title}
    if indices:
        metadata["indices"] = indices
    return Sounding(
        station_id=number or ident,
        station_name=_station_name(title, ident, number),
        lat_deg=_block_float(block, "Station latitude", name, notes),
        lon_deg=_block_float(block, "Station longitude", name, notes),
        elevation_m=_block_float(block, "Station elevation", name, notes),
        launch_time=when,
        nominal_time=when,
        source_format=FORMAT_TEXTLIST if is_html else FORMAT_TEXTLIST_TABLE,
        source_name=name,
        levels=levels,
        source_level_count=n_rows,
        metadata={k: v for k, v in metadata.items() if v is not None},
        notes=notes,
    )


# ---------------------------------------------------------------------------------------------
# TEXT:CSV reader


def looks_like_textcsv(text: str) -> bool:
    """True when the first line is a TEXT:CSV header with a ``pressure_<unit>`` column."""
    first = text_lines(text.lstrip())[0] if text.strip() else ""
    names = [c.strip() for c in first.split(",")]
    return len(names) >= 3 and any(n.startswith("pressure_") for n in names)


def read_wyoming_textcsv(source, name: str | None = None) -> list[Sounding]:
    """Read a TEXT:CSV file (path, bytes or stream): one Sounding per launch time."""
    text, label = read_text_source(source, name)
    return parse_wyoming_textcsv(text, label)


def _csv_header(names: list[str], name: str):
    """Map CSV column names to (levels/station column, scale, offset); list ignored names."""
    mapping, ignored = {}, []
    for col in names:
        quantity, sep, unit = col.strip().rpartition("_")
        quantity, unit = (quantity, unit) if sep else (col.strip(), "")
        quantity = quantity.strip().lower()
        if quantity == "time":
            mapping[col] = ("time", 1.0, 0.0)
        elif quantity in _CSV_COLUMNS:
            target, units = _CSV_COLUMNS[quantity]
            if unit not in units:
                raise SoundingFormatError(
                    name, 1, f"column {col!r}: unit {unit!r} not supported "
                    f"(expected {', '.join(u for u in units if u)})"
                )
            mapping[col] = (target, *units[unit])
        else:
            ignored.append(col)
    if not any(t == "pressure_hpa" for t, _, _ in mapping.values()):
        raise SoundingFormatError(name, 1, "TEXT:CSV header has no pressure column")
    return mapping, ignored


def parse_wyoming_textcsv(text: str, name: str) -> list[Sounding]:
    """Parse TEXT:CSV text; ``name`` labels errors. Raises SoundingFormatError."""
    lines = text_lines(text)
    if not lines or not lines[0].strip():
        raise SoundingFormatError(name, 1, "empty TEXT:CSV file (no header line)")
    header = next(csv.reader([lines[0]]))
    mapping, ignored = _csv_header(header, name)
    rows, numbers = [], []
    for i, record in enumerate(csv.reader(io.StringIO("\n".join(lines[1:]))), start=2):
        if not record or not "".join(record).strip():
            continue
        if len(record) != len(header):
            raise SoundingFormatError(
                name, i, f"{len(record)} fields, the header has {len(header)}"
            )
        rows.append(record)
        numbers.append(i)
    if not rows:
        raise SoundingFormatError(name, 2, "TEXT:CSV file has no data rows")
    fields = pd.DataFrame(rows, columns=header)
    numeric = [c for c, (t, _, _) in mapping.items() if t != "time"]
    masked, notes = _csv_markers(fields[numeric], mapping)
    values = numeric_fields(masked, numbers, name)
    table = pd.DataFrame(
        {mapping[c][0]: values[c] * mapping[c][1] + mapping[c][2] for c in numeric}
    )
    table["time"] = _csv_times(fields, mapping, numbers, name)
    table["line"] = numbers
    return [
        _csv_sounding(group, name, ignored, notes)
        for _, group in table.groupby((table["time"] != table["time"].shift()).cumsum(), sort=False)
    ]


def _csv_markers(fields: pd.DataFrame, mapping) -> tuple[pd.DataFrame, list[str]]:
    """Missing markers blanked; a longitude of -99.99 only where the latitude is missing too.

    -99.99 is Wyoming's unknown position, but also a real longitude (99.99 W), so it is taken
    as a marker only when the latitude beside it is one (a latitude cannot be -99.99).
    """
    lon = [c for c in fields.columns if mapping[c][0] == "lon_deg"]
    lat = [c for c in fields.columns if mapping[c][0] == "lat_deg"]
    masked, notes = mask_missing_markers(fields, keep=tuple(lon))
    if lon:
        lat_missing = (masked[lat[0]].str.strip() == "") if lat else True
        raw = fields[lon[0]]
        marks = raw.map(missing_marker)
        ambiguous = marks.map(lambda m: m is not None and set(m) != {"*"} and float(m) == -99.99)
        hit = marks.notna() & (~ambiguous | lat_missing)
        if hit.any():
            masked.loc[hit, lon[0]] = ""
            notes.append(f"column {lon[0]}: {int(hit.sum())} field(s) hold the missing marker "
                         f"{', '.join(sorted(set(raw[hit].str.strip())))}: read as missing")
    return masked, notes


def _csv_times(fields, mapping, numbers, name) -> pd.Series:
    """The launch time of each row (UTC), NaT when the file has no time column."""
    col = next((c for c, (t, _, _) in mapping.items() if t == "time"), None)
    if col is None:
        return pd.Series(pd.NaT, index=fields.index, dtype="datetime64[ns, UTC]")
    raw = fields[col].str.strip()
    times = pd.to_datetime(raw, format="%Y-%m-%d %H:%M:%S", errors="coerce", utc=True)
    bad = times.isna().to_numpy()
    if bad.any():
        k = int(np.argmax(bad))
        raise SoundingFormatError(
            name, numbers[k], f"time {raw.iat[k]!r} is not YYYY-MM-DD HH:MM:SS"
        )
    return times


def _csv_position(group: pd.DataFrame, notes: list[str]) -> tuple[float | None, float | None]:
    """Launch position: the first row's, None where missing or out of range (noted)."""
    out = []
    for col, (lo, hi) in (("lat_deg", (-90.0, 90.0)), ("lon_deg", (-180.0, 360.0))):
        value = group[col].iloc[0] if col in group else np.nan
        if not np.isfinite(value):
            out.append(None)
            if col in group:
                notes.append(f"{col} is missing in the source: None")
        elif not lo <= value <= hi:
            notes.append(f"{col} {value:g} is outside {lo:g}..{hi:g}: read as missing")
            out.append(None)
        else:
            out.append(float(value))
    return out[0], out[1]


def _csv_sounding(group: pd.DataFrame, name: str, ignored: list[str],
                  marker_notes: list[str]) -> Sounding:
    """One Sounding from the CSV rows sharing a launch time."""
    first = group.iloc[0]
    when = first["time"]
    notes = ["TEXT:CSV gives no station identifier, name or elevation", *marker_notes]
    if ignored:
        notes.append("ignored column(s): " + ", ".join(ignored))
    lat, lon = _csv_position(group, notes)
    if pd.isna(when):
        notes.append("no time column in the source: launch_time is None")
    return Sounding(
        station_id=None,
        lat_deg=lat,
        lon_deg=lon,
        launch_time=None if pd.isna(when) else when,
        source_format=FORMAT_TEXTCSV,
        source_name=name,
        levels=group.drop(columns=["time", "line", "lat_deg", "lon_deg"], errors="ignore"),
        source_level_count=len(group),
        notes=notes,
    )


# ---------------------------------------------------------------------------------------------
# TEXT:LIST writer

_RULE = "-" * 77
_HEADER = "   PRES   HGHT   TEMP   DWPT   RELH   MIXR   DRCT   SKNT   THTA   THTE   THTV"
_UNITS = "    hPa     m      C      C      %    g/kg    deg   knot     K      K      K "


def _column_text(values, fmt: str, name: str) -> list[str]:
    """Right-aligned 7-character fields; blank for NaN; raises when a value does not fit."""
    out = []
    for v in np.asarray(values, dtype=float):
        if np.isnan(v):
            out.append(" " * 7)
            continue
        text = format(v, fmt)
        if len(text) > 7:
            raise ValueError(f"{name} value {v!r} does not fit the 7-character TEXT:LIST field")
        out.append(text.rjust(7))
    return out


def _table_columns(s: Sounding) -> list[tuple[str, np.ndarray, str]]:
    """The eleven TEXT:LIST columns: given values, with derivable moisture and thetas filled."""
    lv = s.levels
    p, t = lv["pressure_hpa"].to_numpy(), lv["temperature_c"].to_numpy()
    td = lv["dewpoint_c"].to_numpy()
    td = np.where(np.isnan(td), dewpoint_from_rh_c(t, lv["rh_pct"]), td)
    rh = lv["rh_pct"].to_numpy()
    rh = np.where(np.isnan(rh), relative_humidity_pct(t, td), rh)
    w = lv["mixing_ratio_gkg"].to_numpy()
    w = np.where(np.isnan(w), mixing_ratio_gkg(saturation_vapour_pressure_hpa(td), p), w)
    theta = potential_temperature_k(t, p)
    theta_v = theta * virtual_temperature_k(t, w) / (t + 273.15)
    theta_v = np.where(np.isnan(w), theta, theta_v)
    direction = np.mod(np.round(lv["wind_dir_deg"].to_numpy()), 360.0)
    return [
        ("PRES", p, ".1f"),
        ("HGHT", np.round(lv["height_m"].to_numpy()), ".0f"),
        ("TEMP", t, ".1f"),
        ("DWPT", td, ".1f"),
        ("RELH", np.round(rh), ".0f"),
        ("MIXR", w, ".2f"),
        ("DRCT", direction, ".0f"),
        ("SKNT", np.round(lv["wind_speed_ms"].to_numpy() / KNOT_MS), ".0f"),
        ("THTA", theta, ".1f"),
        ("THTE", equivalent_potential_temperature_k(t, td, p, w), ".1f"),
        ("THTV", theta_v, ".1f"),
    ]


def format_wyoming_table(sounding: Sounding) -> list[str]:
    """The bare TEXT:LIST table lines (rules, header, units, one line per level)."""
    columns = [_column_text(values, fmt, name) for name, values, fmt in _table_columns(sounding)]
    rows = ["".join(fields) for fields in zip(*columns, strict=True)]
    return [_RULE, _HEADER, _UNITS, _RULE, *rows]


def _title(s: Sounding, ident: str | None, number: str | None, when) -> str:
    """``<H2>`` text: ``72357 OUN Norman Observations at 00Z 04 May 1999``."""
    words = [w for w in (number, ident, s.station_name) if w]
    title = " ".join([*words, "Observations"])
    if when is not None:
        stamp = f"{when.hour:02d}Z {when.day:02d} {_MONTHS[when.month - 1]} {when.year}"
        title += f" at {stamp}"
    return title


def _station_lines(s: Sounding, ident, number, when) -> list[str]:
    """Station block lines, labels right-aligned to 43 characters as Wyoming prints them."""
    items = [
        ("Station identifier", ident),
        ("Station number", number),
        ("Observation time", None if when is None else when.strftime("%y%m%d/%H%M")),
        ("Station latitude", None if s.lat_deg is None else f"{s.lat_deg:.2f}"),
        ("Station longitude", None if s.lon_deg is None else f"{s.lon_deg:.2f}"),
        ("Station elevation", None if s.elevation_m is None else f"{s.elevation_m:.1f}"),
    ]
    return [f"{label:>43}: {value}" for label, value in items if value is not None]


def format_wyoming_textlist(sounding: Sounding, html: bool = True) -> str:
    """The TEXT:LIST text of ``sounding``: the HTML page (default) or the bare table.

    Wind speed is written in knots, heights, RH and direction as integers. Dew point, RH and
    mixing ratio are filled where derivable from the other moisture values; THTA, THTE
    (Bolton 1980) and THTV are computed. Sounding indices are not written. The page names the
    station by number when ``station_id`` is all digits (identifier from
    ``metadata['station_identifier']``), otherwise by identifier; the observation time is
    ``nominal_time`` when known, else ``launch_time``.
    """
    table = format_wyoming_table(sounding)
    if not html:
        return "\n".join(table) + "\n"
    sid = sounding.station_id
    number = sid if sid and sid.isdigit() else None
    ident = sounding.metadata.get("station_identifier") or (None if number else sid)
    when = sounding.nominal_time if sounding.nominal_time is not None else sounding.launch_time
    page = [
        "<HTML>",
        "<TITLE>flightmet - Radiosonde Data (University of Wyoming TEXT:LIST layout)</TITLE>",
        '<BODY BGCOLOR="white">',
        f"<H2>{_title(sounding, ident, number, when)}</H2>",
        "<PRE>",
        *table,
        "</PRE><H3>Station information and sounding indices</H3><PRE>",
        *_station_lines(sounding, ident, number, when),
        "</PRE>",
        "</BODY>",
        "</HTML>",
    ]
    return "\n".join(page) + "\n"


def write_wyoming_textlist(sounding: Sounding, path_or_stream, html: bool = True) -> None:
    """Write ``sounding`` in the TEXT:LIST layout to a path or a text/binary stream.

    See :func:`format_wyoming_textlist`; :func:`read_wyoming_textlist` reads it back to
    within the format's rounding (0.1 hPa, 1 m, 0.1 C, 1 %, 0.01 g/kg, 1 deg, 1 knot,
    0.01 deg of latitude/longitude, 0.1 m of elevation).
    """
    text = format_wyoming_textlist(sounding, html=html)
    if hasattr(path_or_stream, "write"):
        try:
            path_or_stream.write(text)
        except TypeError:
            path_or_stream.write(text.encode("ascii", errors="replace"))
        return
    Path(path_or_stream).write_text(text, encoding="utf-8", newline="\n")
