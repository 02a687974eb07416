"""``flightmet simulate``: a scenario to a drive, truth tables and the declared configuration.

``DIR/drive/`` gets the DIO's files (adding to what is there, so a drive with several
flights on different days is made by simulating into the same DIR again),
``DIR/truth/FLIGHT_ID/*.parquet`` the truth of each flight written, ``DIR/aircraft.toml`` the
configuration a user would declare (``--undeclared`` leaves an effect out of it), and
``DIR/soundings/`` a radiosonde drawn from the same atmosphere in Wyoming TEXT:LIST form.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, is_dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import tomli_w

from processing.errors import BadInput
from processing.ingest.flights import gps_to_utc_datetime
from processing.simulation.bus_writer import BusOptions, write_drive_flight, write_strays
from processing.simulation.effects import EFFECTS, SensorConfig, declared_aircraft
from processing.simulation.mismatch import draw_mismatch
from processing.simulation.scenarios import make_truth
from processing.simulation.sensors import simulate_sensors
from processing.timescale import gps_to_unix

log = logging.getLogger(__name__)


class SimulationError(BadInput):
    """A simulate request that cannot be carried out (unknown scenario, effect ...)."""


def parse_effects(items: list[str] | None) -> dict[str, float]:
    """``NAME=VALUE`` strings to a dict, checking names against the effect catalogue."""
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if name not in EFFECTS:
            raise SimulationError(f"unknown effect {name!r}; known: {', '.join(sorted(EFFECTS))}")
        try:
            out[name] = float(value) if sep else float(EFFECTS[name][0] or 1.0)
        except ValueError as exc:
            raise SimulationError(f"effect {name}: value {value!r} is not a number") from exc
    return out


def _jsonable(obj):
    if is_dataclass(obj):
        return {k: _jsonable(v) for k, v in asdict(obj).items()}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def _sounding(truth, out: Path, flight_id: str) -> Path | None:
    """A radiosonde from the flight's atmosphere, launched near the airfield."""
    from processing.soundings.model import Sounding
    from processing.soundings.wyoming import write_wyoming_textlist

    profile = truth.atmosphere.sounding_profile()
    _, _, elev = truth.meta["origin"]
    # Launched near the middle of the flight's area, as an operational sonde site would be
    # for a flight planned around it.
    airborne = truth.table["phase"].to_numpy() >= 2
    lat0 = float(np.degrees(truth.table["lat_rad"].to_numpy()[airborne].mean()))
    lon0 = float(np.degrees(truth.table["lon_rad"].to_numpy()[airborne].mean()))
    t0 = truth.table["gps_time_s"].iloc[0]
    launch_unix = np.round(float(gps_to_unix(t0)) / 43200.0) * 43200.0
    launch = pd.Timestamp(launch_unix, unit="s", tz="UTC")
    sounding = Sounding(
        station_id="45004", station_name="FLIGHTMET SIMULATED SONDE",
        lat_deg=lat0 + 0.05, lon_deg=lon0 + 0.05, elevation_m=elev, launch_time=launch,
        nominal_time=launch, source_format="simulated", source_name=flight_id,
        levels=profile[["pressure_hpa", "height_m", "temperature_c", "dewpoint_c", "rh_pct",
                        "wind_dir_deg", "wind_speed_ms"]].copy(),
    )
    path = out / "soundings" / f"{flight_id}_TEXTLIST.html"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_wyoming_textlist(sounding, path)
    return path


def simulate(scenario: str, seed: int, out_dir: str | Path, effects: dict | None = None,
             undeclared: list[str] | None = None, bus: BusOptions | None = None,
             start_gps_time_s: float | None = None, mismatch: bool = False,
             phase_sign: int = -1) -> dict:
    """Simulate one flight into ``out_dir`` (see module docstring); returns a summary.

    ``mismatch``: the processes the filters model and the declared configuration are drawn
    per seed so that they differ from the filters' models and from the truth
    (``processing.simulation.mismatch``); the draw goes into the truth's ``meta.json``.
    ``phase_sign``: the GPS boards' carrier-phase sign (``SensorConfig.phase_sign``).
    """
    out = Path(out_dir)
    effects = dict(effects or {})
    undeclared = set(undeclared or [])
    unknown = undeclared - set(EFFECTS)
    if unknown:
        raise SimulationError(f"unknown effect(s) in --undeclared: {', '.join(sorted(unknown))}")
    drawn = draw_mismatch(seed) if mismatch else None
    try:
        truth = make_truth(scenario, seed, start_gps_time_s=start_gps_time_s, mismatch=drawn)
    except KeyError as exc:
        raise SimulationError(f"unknown scenario {scenario!r}") from exc
    cfg = replace(SensorConfig.from_effects(effects, seed, mismatch=drawn),
                  phase_sign=phase_sign)
    streams = simulate_sensors(truth, cfg)
    options = bus or BusOptions(seed=seed, logger_drift_ppm=cfg.logger_drift_ppm)
    drive = out / "drive"
    written = write_drive_flight(drive, streams.messages, streams.txt, options)
    write_strays(drive)
    flights = []
    for w in written:
        first_epoch = min(float(streams.messages[m]["bus_time_s"].iloc[0]) for m in
                          ("GPS1_TIME", "GPS2_TIME"))
        ep = np.concatenate([
            _epochs(streams.messages[f"GPS{b}_TIME"]) for b in (1, 2)])
        ep_logged = ep[(ep[:, 1] >= w.files[0].gps_start_s) & (ep[:, 1] <= w.window_gps_s[1])]
        start = float(ep_logged[:, 0].min()) if ep_logged.size else first_epoch
        flight_id = gps_to_utc_datetime(start).strftime("%Y%m%dT%H%M%SZ")
        tdir = out / "truth" / flight_id
        tdir.mkdir(parents=True, exist_ok=True)
        sel = ((truth.table["gps_time_s"] >= w.window_gps_s[0] - 5.0)
               & (truth.table["gps_time_s"] <= w.window_gps_s[1] + 5.0))
        truth.table[sel].to_parquet(tdir / "trajectory.parquet", index=False)
        for name, table in streams.truth_extra.items():
            table.to_parquet(tdir / f"{name}.parquet", index=False)
        meta = {
            "scenario": scenario, "seed": seed, "flight_id": flight_id,
            "effects": effects, "undeclared": sorted(undeclared),
            "mismatch": drawn.as_dict() if drawn else None,
            "sensor_config": _jsonable(cfg),
            "logger_clock": _jsonable(w.clock), "dropped_frames": w.dropped_frames,
            "files": [f.base for f in w.files],
            "truth_meta": _jsonable({k: v for k, v in truth.meta.items()
                                     if k != "bank_class_deg"}),
        }
        (tdir / "meta.json").write_text(json.dumps(meta, indent=2))
        pd.DataFrame({"gps_time_s": truth.table["gps_time_s"][sel],
                      "bank_class_deg": np.asarray(truth.meta["bank_class_deg"])[sel]}
                     ).to_parquet(tdir / "bank_class.parquet", index=False)
        sounding = _sounding(truth, out, flight_id)
        flights.append({"flight_id": flight_id, "files": [f.base for f in w.files],
                        "frames": sum(f.frames for f in w.files),
                        "sounding": str(sounding) if sounding else None})
    aircraft = declared_aircraft(cfg, undeclared)
    (out / "aircraft.toml").write_text(tomli_w.dumps(aircraft))
    return {"scenario": scenario, "seed": seed, "drive": str(drive), "flights": flights,
            "mismatch": drawn is not None}


def _epochs(time_msg: pd.DataFrame) -> np.ndarray:
    """(epoch GPS time, bus time) pairs of a GPS_TIME stream."""
    ep = time_msg["week"].to_numpy() * 604800.0 + time_msg["tow_ms"].to_numpy() / 1000.0
    return np.column_stack([ep, time_msg["bus_time_s"].to_numpy()])
