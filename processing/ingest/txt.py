"""The DIO's 5 Hz ASCII table (``MMDDhhmm.TXT``): the CPM's in-flight solution.

One header line of column names, one line of units, then whitespace-separated rows::

    TIME LAT LON ALT TEMP RH PSTAT TAS U V W ROLL PITCH HDG VN VE VD
    s lat-deg lon-deg m degC % hPa m/s m/s m/s m/s deg deg deg m/s m/s m/s

TIME is GPS seconds of the day. A row cut short by a power loss is dropped and counted.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd

from processing.errors import BadInput

TXT_COLUMNS = ["TIME", "LAT", "LON", "ALT", "TEMP", "RH", "PSTAT", "TAS", "U", "V", "W",
               "ROLL", "PITCH", "HDG", "VN", "VE", "VD"]
TXT_UNITS = ["s", "lat-deg", "lon-deg", "m", "degC", "%", "hPa", "m/s", "m/s", "m/s", "m/s",
             "deg", "deg", "deg", "m/s", "m/s", "m/s"]
#: Column names of ``txt.parquet`` (interface names with units).
TXT_PRODUCT_NAMES = {
    "TIME": "time_of_day_s", "LAT": "lat_deg", "LON": "lon_deg", "ALT": "alt_m",
    "TEMP": "temperature_c", "RH": "rh_pct", "PSTAT": "static_hpa", "TAS": "tas_ms",
    "U": "u_ms", "V": "v_ms", "W": "w_ms", "ROLL": "roll_deg", "PITCH": "pitch_deg",
    "HDG": "heading_deg", "VN": "vn_ms", "VE": "ve_ms", "VD": "vd_ms",
}
_FORMATS = ["%.2f", "%.7f", "%.7f", "%.1f", "%.2f", "%.1f", "%.2f", "%.2f", "%.2f", "%.2f",
            "%.2f", "%.2f", "%.2f", "%.2f", "%.2f", "%.2f", "%.2f"]


class TxtFormatError(BadInput):
    """The file is not a DIO real-time table."""


def write_txt(path: str | Path, table: pd.DataFrame) -> None:
    """Write the 5 Hz table with its two header lines."""
    lines = [" ".join(TXT_COLUMNS), " ".join(TXT_UNITS)]
    buf = io.StringIO()
    np.savetxt(buf, table[TXT_COLUMNS].to_numpy(dtype=float), fmt=_FORMATS, delimiter=" ")
    Path(path).write_text("\n".join(lines) + "\n" + buf.getvalue())


def read_txt(path: str | Path, data: bytes | None = None) -> tuple[pd.DataFrame, dict]:
    """Rows of a TXT table (columns per TXT_PRODUCT_NAMES) and a note of what was dropped."""
    name = str(path)
    raw = Path(path).read_bytes() if data is None else data
    if not raw:
        return pd.DataFrame(columns=list(TXT_PRODUCT_NAMES.values())), {"empty_file": True}
    lines = raw[:1024].decode("ascii", errors="replace").splitlines()
    header = lines[0].split()
    if header != TXT_COLUMNS:
        raise TxtFormatError(
            f"{name}: line 1 is not the DIO table header (expected {' '.join(TXT_COLUMNS)!r})")
    skip = 2 if len(lines) > 1 and lines[1].split()[:1] == ["s"] else 1
    try:
        values = pd.read_csv(io.BytesIO(raw), sep=r"\s+", header=None, skiprows=skip,
                             names=TXT_COLUMNS, dtype=float, engine="c",
                             on_bad_lines="skip").to_numpy()
    except ValueError as exc:
        raise TxtFormatError(f"{name}: a row holds a value that is not a number ({exc})") from exc
    # A row cut short by a power loss has missing trailing fields.
    incomplete = np.isnan(values).any(axis=1)
    bad = list(np.flatnonzero(incomplete) + skip + 1)
    values = values[~incomplete]
    table = pd.DataFrame(values, columns=[TXT_PRODUCT_NAMES[c] for c in TXT_COLUMNS])
    notes = {"rows": len(table)}
    if bad:
        notes["rows_dropped_incomplete"] = len(bad)
        notes["first_bad_line"] = bad[0]
    return table, notes
