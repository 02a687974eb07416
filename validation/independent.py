"""The chain on the independent flights (``../shared/data/independent``) against their truth.

Each flight is processed as a user would (its ``aircraft.toml``, its sounding), then the
products are compared with ``truth.parquet`` at the products' own time stamps. Truth is at
20 Hz and carries the 4 Hz bending mode, so it is interpolated with a cubic spline (linear
interpolation alone attenuates a 4 Hz signal by 12 % between samples).

Printed per flight: the carrier-phase sign found, horizontal wind error RMS level (|roll| <
10 deg) and in orbits (|roll| >= 30 deg), vertical wind error RMS and bias, heading error
RMS, static temperature error RMS level (|vd| < 1 m/s) and in climbs (|vd| >= 2 m/s), each
stage's status, and the time offset between the products' stamps and the truth that best
aligns the navigation (a diagnostic of the clock map, not applied to the figures).

Run: ``python -m validation.independent [--data DIR] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import glob
import json
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.interpolate import make_interp_spline

from processing.pipeline import process
from processing.soundings import read_sounding

TARGETS = {"h_level": 0.15, "h_orbit": 0.30, "w": 0.10, "heading": 0.05, "t_level": 0.05,
           "t_climb": 0.10}
GOOD_WIND = 0b1_0011_1111  # bits 0-5 and 8 (the QC bits that make a sample unusable)
GOOD_TEMP = 1 | 2 | 4 | 8 | 16 | 32


def _spline(truth: pd.DataFrame, col: str, t: np.ndarray, unwrap_deg: bool = False):
    y = truth[col].to_numpy(float)
    if unwrap_deg:
        y = np.degrees(np.unwrap(np.radians(y)))
    return make_interp_spline(truth["gps_time_s"].to_numpy(), y, k=3)(t)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.nanmean(x**2))) if x.size else float("nan")


def clock_offset_s(nav: pd.DataFrame, truth: pd.DataFrame, airborne) -> float:
    """The shift of the truth's time that best matches the navigation velocity (s)."""
    t = nav["gps_time_s"].to_numpy()
    best = (np.inf, 0.0)
    for sh in np.arange(-0.08, 0.0801, 0.0025):
        e = np.concatenate([nav[c].to_numpy() - _spline(truth, tc, t - sh)
                            for c, tc in (("vn_ms", "vn_mps"), ("ve_ms", "ve_mps"))])
        m = np.concatenate([airborne, airborne])
        best = min(best, (_rms(e[m] - np.mean(e[m])), float(sh)))
    return best[1]


def evaluate(folder: Path, truth: pd.DataFrame) -> dict:
    """The figures of one processed flight folder against its truth."""
    tt = truth["gps_time_s"].to_numpy()
    rep = json.loads((folder / "report.json").read_text())
    w = pd.read_parquet(folder / "wind.parquet")
    t = w["gps_time_s"].to_numpy()
    good = (w["qc_flags"].to_numpy() & GOOD_WIND) == 0
    roll = np.abs(np.interp(t, tt, truth["roll_deg"]))
    err = {c: w[f"{c}_ms"].to_numpy() - _spline(truth, tc, t)
           for c, tc in (("u", "wind_u_mps"), ("v", "wind_v_mps"), ("w", "wind_w_mps"))}
    horiz = np.hypot(err["u"], err["v"]) / np.sqrt(2.0)  # per-component RMS
    lev, orb = good & (roll < 10), good & (roll >= 30)
    temp = pd.read_parquet(folder / "temperature.parquet")
    t2 = temp["gps_time_s"].to_numpy()
    g2 = (temp["qc_flags"].to_numpy() & GOOD_TEMP) == 0
    vd = np.abs(np.interp(t2, tt, truth["vd_mps"]))
    et = temp["static_temperature_c"].to_numpy() - _spline(truth, "sat_degC", t2)
    nav = pd.read_parquet(folder / "navigation.parquet")
    t3 = nav["gps_time_s"].to_numpy()
    air = np.interp(t3, tt, truth["airborne"].astype(float)) > 0.5
    eh = (nav["heading_deg"].to_numpy() - _spline(truth, "heading_deg", t3, True) + 180) % 360
    f2 = rep.get("stages", {}).get("filter2", {}).get("checks", {})
    return {
        "phase_sign": f2.get("phase_sign", {}).get("used"),
        "h_level": _rms(horiz[lev]), "h_orbit": _rms(horiz[orb]) if orb.any() else None,
        "w": _rms(err["w"][good]), "w_bias": float(np.nanmean(err["w"][good])),
        "heading": _rms(eh[air] - 180),
        "t_level": _rms(et[g2 & (vd < 1)]), "t_climb": _rms(et[g2 & (vd >= 2)]),
        "stages": {k: v["status"] for k, v in rep.get("stages", {}).items()},
        "clock_offset_ms": 1000 * clock_offset_s(nav, truth, air),
    }


def run(data: Path, out: Path) -> list[tuple[str, dict]]:
    rows = []
    for flight in sorted(p for p in data.iterdir() if (p / "truth.parquet").exists()):
        soundings = [s for f in glob.glob(str(flight / "sounding*")) for s in read_sounding(f)]
        outputs = process([flight / "drive"], out / flight.name,
                          aircraft=flight / "aircraft.toml", soundings=soundings)
        truth = pd.read_parquet(flight / "truth.parquet")
        rows.extend((flight.name, evaluate(o.folder, truth)) for o in outputs)
    return rows


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path,
                    default=Path(__file__).resolve().parents[2] / "shared/data/independent")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = run(args.data, args.out or Path(tmp))
    cols = ["phase_sign", "h_level", "h_orbit", "w", "w_bias", "heading", "t_level",
            "t_climb", "clock_offset_ms"]
    print("targets: " + ", ".join(f"{k} <= {v}" for k, v in TARGETS.items()))
    print("| flight | " + " | ".join(cols) + " | stages |")
    print("|" + "---|" * (len(cols) + 2))
    for name, r in rows:
        stages = ", ".join(f"{k} {v}" for k, v in r["stages"].items() if v != "ok") or "all ok"
        print(f"| {name} | " + " | ".join(_fmt(r[c]) for c in cols) + f" | {stages} |")


if __name__ == "__main__":
    main()
