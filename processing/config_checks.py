"""Value checks of an aircraft configuration's TOML tables, before they are used.

``parse_aircraft`` checks the shape it reads (three numbers for a position, a number for a
constant); this module checks what the values may be: every number finite, tables where
tables belong, and each constant within the range a real installation can have (generous
bounds: they catch a typo or a unit slip, not an unusual aircraft). Each error names the
file, the table and the key.
"""

from __future__ import annotations

import datetime as dt
import math
from numbers import Real

#: Tables of an aircraft.toml; any of them may be left out.
TABLES = ("aircraft", "positions", "probe", "temperature", "model", "clock", "bus", "imu",
          "wing", "gps", "plausibility")

#: (table, key) -> (low, high), inclusive, in the key's own unit.
RANGES = {
    ("positions", "gps1"): (-100.0, 100.0),  # m from the IMU, each axis
    ("positions", "gps2"): (-100.0, 100.0),
    ("positions", "probe"): (-100.0, 100.0),
    ("probe", "a0_deg"): (-45.0, 45.0),
    ("probe", "b0_deg"): (-45.0, 45.0),
    ("probe", "a1_deg"): (0.1, 100.0),
    ("probe", "b1_deg"): (0.1, 100.0),
    ("probe", "accel_roll_deg"): (-180.0, 180.0),
    ("probe", "tas_min_ms"): (0.0, 300.0),
    ("temperature", "recovery"): (0.0, 1.0),
    ("temperature", "lambda_s"): (1e-3, 1e3),  # 1/s
    ("temperature", "lambda_e"): (1e-4, 1e3),  # 1/s
    ("temperature", "alpha_housing"): (0.0, 1e3),
    ("clock", "gps_min_latency_ms"): (0.0, 1000.0),
    ("wing", "semi_span_m"): (0.5, 40.0),
    ("wing", "dihedral_deg"): (-20.0, 20.0),
}


def _error(message: str):
    from processing.config import ConfigError

    return ConfigError(message)


def _is_number(v) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool)


def _finite_everywhere(value, where: str, source: str) -> None:
    """Every number anywhere in ``value`` is finite (TOML allows nan and inf)."""
    if isinstance(value, dict):
        for k, v in value.items():
            _finite_everywhere(v, f"{where}.{k}" if where else str(k), source)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _finite_everywhere(v, f"{where}[{i}]", source)
    elif _is_number(value) and not math.isfinite(value):
        raise _error(f"{source}: {where} = {value!r} is not a finite number")
    elif isinstance(value, (dt.date, dt.time)):
        raise _error(f"{source}: {where} = {value.isoformat()} is a TOML date or time; no "
                     "configuration value is one")


def _check_range(table: str, key: str, value, source: str) -> None:
    lo, hi = RANGES[(table, key)]
    items = value if isinstance(value, list) else [value]
    if table == "positions" and (len(items) != 3 or not all(map(_is_number, items))):
        raise _error(f"{source}: [positions].{key} must be three numbers [x, y, z] in metres, "
                     f"not {value!r}")
    for v in items:
        if not _is_number(v):
            raise _error(f"{source}: [{table}].{key} must be a number, not {v!r}")
        if not lo <= v <= hi:
            raise _error(f"{source}: [{table}].{key} = {v!r} is outside [{lo:g}, {hi:g}]")


def check_tables(data: dict, source: str = "<dict>") -> None:
    """Raise ``ConfigError`` naming the first value of ``data`` that cannot be right."""
    for name in TABLES:
        if name in data and not isinstance(data[name], dict):
            raise _error(f"{source}: [{name}] must be a table, not {data[name]!r}")
    _finite_everywhere(data, "", source)
    for (table, key) in RANGES:
        value = data.get(table, {}).get(key)
        if value is not None:
            _check_range(table, key, value, source)
    name = data.get("aircraft", {}).get("name")
    if name is not None and (not isinstance(name, str) or not 0 < len(name) <= 200):
        raise _error(f"{source}: [aircraft].name must be text of 1 to 200 characters")
    dbc = data.get("bus", {}).get("dbc")
    if dbc is not None and not isinstance(dbc, str):
        raise _error(f"{source}: [bus].dbc must be a file name, not {dbc!r}")
