"""An archive for the page tests and the page benchmark: result folders put in a catalog.

``synthetic_flight`` writes the products of a flight of any length (a standard atmosphere,
a climb, level legs and a descent, wind with a -5/3 spectrum, QC flags on the ground and in
bursts) and runs the chain's own radiosonde and turbulence analyses on them, so a 4-hour
page can be timed without simulating 4 hours. ``publish`` puts a folder in the catalog as a
finished job's result, the way a worker leaves it.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import shutil
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
from sqlalchemy import insert

from processing.provenance import PROCESSING_VERSION, with_time_columns, write_product
from processing.radiosonde import compare_flight
from processing.soundings.model import Sounding
from processing.temperature import QC_BAD
from processing.timescale import gps_to_datetime
from processing.turbulence import analyse_segment
from service.catalog.db import session_scope
from service.catalog.models import Dump, Flight, Job, Result
from service.storage import result_key

ROOT = Path(__file__).resolve().parents[2]
DIAGNOSIS_EXAMPLE = ROOT / "docs" / "reports" / "thor_flight75" / "diagnosis.json"
START_GPS_S = 1461636122.0  # 2026-05-01T02:01:44Z


def gps_to_utc(gps_s: float) -> dt.datetime:
    return gps_to_datetime(gps_s)


def isa(alt_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Temperature (degC) and pressure (hPa) of the standard atmosphere below 11 km."""
    t = 15.0 - 6.5e-3 * alt_m
    p = 1013.25 * (1.0 - 2.25577e-5 * alt_m) ** 5.25588
    return t, p


def kolmogorov_noise(n: int, fs: float, rng, sigma: float) -> np.ndarray:
    """A series whose spectrum falls as f^-5/3 (white noise shaped in the frequency domain)."""
    f = np.fft.rfftfreq(n, 1.0 / fs)
    spec = np.zeros(f.size, complex)
    spec[1:] = (rng.normal(size=f.size - 1) + 1j * rng.normal(size=f.size - 1)) \
        * f[1:] ** (-5.0 / 6.0)
    x = np.fft.irfft(spec, n)
    return sigma * x / x.std()


def altitude_profile(t: np.ndarray) -> np.ndarray:
    """Ground, a climb to 3000 m (3 m/s, faster on short flights), level, descent, ground."""
    span = t[-1] - t[0]
    ground = min(120.0, 0.05 * span)
    rate = max(3.0, 3000.0 / (0.25 * span))
    rel = t - t[0]
    up = np.clip((rel - ground) * rate, 0.0, 3000.0)
    down = np.clip((span - ground - rel) * rate, 0.0, 3000.0)
    return 100.0 + np.minimum(up, down)


def synthetic_flight(folder: Path, hours: float, seed: int = 0,
                     start_gps_s: float = START_GPS_S) -> Path:
    """Products and documents of a flight of ``hours`` in ``folder`` (module docstring)."""
    rng = np.random.default_rng(seed)
    fs = 20.0
    t = start_gps_s + np.arange(int(hours * 3600 * fs)) / fs
    alt = altitude_profile(t)
    on_ground = alt < 101.0
    tas = np.where(on_ground, 10.0, 60.0) + rng.normal(0, 0.3, t.size)
    u = 5.0 + 2.0 * np.sin(2 * np.pi * (t - t[0]) / 1800.0) + kolmogorov_noise(t.size, fs,
                                                                                rng, 0.8)
    v = -3.0 + kolmogorov_noise(t.size, fs, rng, 0.8)
    w = kolmogorov_noise(t.size, fs, rng, 0.5)
    wind_flags = np.where(on_ground, 1, 0).astype(np.uint32)  # bit 0: TAS under the minimum
    burst = rng.integers(0, t.size - 200, size=max(1, int(hours * 6)))
    for b in burst:  # ADP invalid (bit 2) for 5 s, a few times an hour
        wind_flags[b:b + 100] |= 1 << 2
    t_true, p = isa(alt)
    tau_s = 3.0  # the uncorrected sensor lags the air by about this much
    lagged = pd.Series(t_true).ewm(alpha=1.0 / (tau_s * fs)).mean().to_numpy()
    temp_flags = np.where(on_ground, QC_BAD & 4, 0).astype(np.uint32)
    lat = 47.0 + 0.2 * np.sin(2 * np.pi * (t - t[0]) / 3600.0)
    lon = 8.0 + 0.3 * np.cos(2 * np.pi * (t - t[0]) / 3600.0)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"processing_version": PROCESSING_VERSION, "config_hash": "synthetic",
            "dump_hash": f"synthetic-{seed}"}
    frames = {
        "wind": pd.DataFrame({"gps_time_s": t, "u_ms": u, "v_ms": v, "w_ms": w,
                              "tas_ms": tas, "alpha_deg": 2.0, "beta_deg": 0.0, "alt_m": alt,
                              "qc_flags": wind_flags}),
        "temperature": pd.DataFrame({"gps_time_s": t, "static_temperature_c": t_true,
                                     "static_temperature_uncorrected_c": lagged,
                                     "pressure_hpa": p, "rh_pct": 50.0, "alt_m": alt,
                                     "qc_flags": temp_flags}),
        "navigation": pd.DataFrame({"gps_time_s": t, "lat_deg": lat, "lon_deg": lon,
                                    "alt_m": alt, "vn_ms": 0.0, "ve_ms": 0.0, "vd_ms": 0.0,
                                    "roll_deg": 0.0, "pitch_deg": 0.0, "heading_deg": 90.0}),
    }
    for name, df in frames.items():
        write_product(with_time_columns(df), folder / f"{name}.parquet", {**meta,
                                                                          "product": name})
    _documents(folder, frames, t, u, v, w, lat, lon, seed)
    return folder


def _documents(folder: Path, frames: dict, t, u, v, w, lat, lon, seed: int) -> None:
    levels_alt = np.arange(0.0, 12000.0, 100.0)
    st, sp = isa(levels_alt)
    sonde = Sounding(station_id="99999", station_name="synthetic", lat_deg=float(lat.mean()),
                     lon_deg=float(lon.mean()),
                     launch_time=pd.Timestamp(gps_to_utc(float(t[t.size // 2]))),
                     source_format="synthetic",
                     levels=pd.DataFrame({"pressure_hpa": sp, "height_m": levels_alt,
                                          "temperature_c": st + 0.3}))
    radiosonde = compare_flight(frames["temperature"], [sonde], frames["navigation"])
    level = np.flatnonzero(frames["wind"]["alt_m"].to_numpy() >= 2999.0)
    segment = slice(level[0], level[0] + min(level.size, 12000))  # 10 min of a level leg
    turbulence = {"segments": [analyse_segment(t[segment], {"u": u[segment], "v": v[segment],
                                                            "w": w[segment]}, 60.0,
                                               np.radians(90.0))]}
    report = {"flight_id": folder.name, "processing_version": PROCESSING_VERSION,
              "products": list(frames),
              "stages": {"navigation": {"status": "ok", "reasons": [], "checks": {}},
                         "temperature": {"status": "ok", "reasons": [], "checks": {}},
                         "wind": {"status": "degraded", "reasons": ["ADP invalid in bursts"],
                                  "checks": {}},
                         "radiosonde": {"status": "skipped", "reasons": ["no sounding"],
                                        "checks": {}}},
              "status": "degraded", "warnings": ["wind: degraded (ADP invalid in bursts)"]}
    docs = {"report": report, "radiosonde": radiosonde, "turbulence": turbulence,
            "diagnosis": json.loads(DIAGNOSIS_EXAMPLE.read_text())}
    for name, doc in docs.items():
        (folder / f"{name}.json").write_text(json.dumps(doc, default=_plain))


def _plain(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def publish(ctx, folder: Path, flight_id: str, aircraft: str, utc_start: dt.datetime,
            utc_end: dt.datetime, lat_deg: float | None = 47.0, lon_deg: float | None = 8.0
            ) -> Result:
    """A finished job's result: the folder copied to storage and rows in the catalog."""
    dump_id = hashlib.sha256(f"{flight_id}/{aircraft}".encode()).hexdigest()
    job_id = uuid.uuid4().hex
    key = result_key(PROCESSING_VERSION, "synthetic", flight_id, job_id)
    shutil.copytree(folder, Path(ctx.storage.path(key)))
    docs = sorted(p.stem for p in folder.glob("*.json"))
    products = sorted(p.stem for p in folder.glob("*.parquet"))
    with session_scope(ctx.catalog) as s:
        s.add(Dump(id=dump_id, filename=f"{flight_id}.zip", size_bytes=1, storage_key="x"))
        s.add(Job(id=job_id, dump_id=dump_id, kind="upload", state="succeeded", progress=1.0,
                  stage="done", processing_version=PROCESSING_VERSION,
                  config_hash="synthetic", job_key=f"{dump_id}:synthetic",
                  flights=[flight_id]))
        s.flush()
        res = Result(flight_id=flight_id, job_id=job_id, dump_id=dump_id,
                     processing_version=PROCESSING_VERSION, config_hash="synthetic",
                     storage_key=key, products=products, documents=docs)
        s.add(res)
        s.flush()
        s.add(Flight(id=flight_id, dump_id=dump_id, aircraft=aircraft, utc_start=utc_start,
                     utc_end=utc_end, lat_deg=lat_deg, lon_deg=lon_deg, result_id=res.id))
        s.flush()
        s.expunge(res)
    return res


def many_flights(ctx, n: int, template: Result, aircraft=("D-ABCD", "D-EFGH", "N123FM"),
                 own_documents: bool = False) -> None:
    """``n`` catalog flights (one dump and job each) pointing at one result folder.

    With ``own_documents`` each gets a folder of its own with a small report.json (stage
    health varying) and diagnosis.json, so a page of the list reads its rows' files.
    """
    start = dt.datetime(2020, 1, 1, 8, tzinfo=dt.UTC)
    rows_d, rows_j, rows_r, rows_f = [], [], [], []
    for k in range(n):
        fid = f"bulk{k:06d}"
        did = hashlib.sha256(fid.encode()).hexdigest()
        jid = uuid.uuid4().hex
        t0 = start + dt.timedelta(hours=7 * k)
        key = _own_documents(ctx, fid, k) if own_documents else template.storage_key
        rows_d.append({"id": did, "filename": f"{fid}.zip", "size_bytes": 1, "storage_key": "x",
                       "created_at": t0})
        rows_j.append({"id": jid, "dump_id": did, "kind": "upload", "state": "succeeded",
                       "progress": 1.0, "stage": "done", "attempts": 1, "force": 0,
                       "processing_version": PROCESSING_VERSION, "config_hash": "synthetic",
                       "job_key": f"{did}:synthetic", "flights": [fid], "created_at": t0})
        rows_r.append({"id": 10_000_000 + k, "flight_id": fid, "job_id": jid, "dump_id": did,
                       "processing_version": PROCESSING_VERSION, "config_hash": "synthetic",
                       "storage_key": key, "products": template.products,
                       "documents": ["report", "diagnosis"] if own_documents
                       else template.documents, "state": "current", "created_at": t0})
        rows_f.append({"id": fid, "dump_id": did, "aircraft": aircraft[k % len(aircraft)],
                       "utc_start": t0, "utc_end": t0 + dt.timedelta(minutes=30 + k % 200),
                       "lat_deg": 47.0, "lon_deg": 8.0, "result_id": 10_000_000 + k,
                       "updated_at": t0})
    with session_scope(ctx.catalog) as s:
        for model, rows in ((Dump, rows_d), (Job, rows_j), (Result, rows_r), (Flight, rows_f)):
            s.execute(insert(model), rows)


def _own_documents(ctx, fid: str, k: int) -> str:
    key = f"results/bench/{fid}"
    folder = Path(ctx.storage.path(key))
    folder.mkdir(parents=True, exist_ok=True)
    status = ("ok", "ok", "degraded", "failed")[k % 4]
    (folder / "report.json").write_text(json.dumps({
        "flight_id": fid, "stages": {"navigation": {"status": "ok"}, "wind": {"status": status}}}))
    found = [{"effect": "gps_lag"}] if k % 3 == 0 else []
    (folder / "diagnosis.json").write_text(json.dumps({"iterations": found, "unexplained": []}))
    return key
