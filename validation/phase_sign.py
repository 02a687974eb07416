"""Carrier-phase sign and heading on the independent flights (and the project's simulator).

    python -m validation.phase_sign [--flights indep101 indep102] [--contradict] [--simulated]

For each flight of ``../shared/data/independent`` (written by a generator other than
``processing/simulation``; indep101 reports the RINEX sign, indep102 the accumulated-Doppler
sign) runs the navigation stage alone (filter 1, filter 2, filter 1 with the fixes, the RTS
smoother; navigation does not depend on the wing-flex stage) with the flight's own
``aircraft.toml`` and prints one row: the sign declared, detected and used, its evidence
(changes counted, fraction agreeing, slope of the observed against the predicted change,
correlation), filter 2's fix fraction and health, and the heading error RMS against
``truth.parquet`` (airborne samples) of filter 2's fixes and of the navigation product.

``--contradict`` adds a row per flight with the opposite sign declared (the data's sign must
still be used, with a warning); ``--simulated`` adds the simulator's ``short`` flight written
with either sign.  Target (issue 10): heading error <= 0.05 deg with either sign.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from processing import frames
from processing.config import load_aircraft
from processing.ingest.flights import ingest
from processing.navigation.stage import navigation_stage
from processing.pipeline import FlightState

ROOT = Path(__file__).resolve().parents[1]
INDEPENDENT = ROOT.parent / "shared" / "data" / "independent"
TARGET_HEADING_DEG = 0.05


def heading_rms_deg(t: np.ndarray, heading_rad: np.ndarray, truth: pd.DataFrame) -> float:
    """RMS (deg) of heading minus the true heading, airborne samples with a value."""
    tt = truth["gps_time_s"].to_numpy(float)
    ref = np.interp(t, tt, np.unwrap(np.deg2rad(truth["heading_deg"].to_numpy(float))))
    air = np.interp(t, tt, truth["airborne"].to_numpy(float)) > 0.5
    e = np.rad2deg(frames.wrap_pi(heading_rad - ref))[air & np.isfinite(heading_rad)]
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def run_flight(drive: Path, cfg, truth: pd.DataFrame, label: str) -> dict:
    """The navigation stage on one drive; the row of the table."""
    t0 = time.perf_counter()
    state = FlightState(ingest([drive]).flights[0], cfg)
    navigation_stage(state)
    nav = state.products["navigation"]
    fix = state.products["attitude_fix"]
    rep = state.report["navigation"]["filter2_report"]
    sign, ev = rep["phase_sign"], rep["phase_sign"]["evidence"]
    health = state.report["stages"]["filter2"]
    return {
        "flight": label, "declared": sign["declared"], "detected": sign["detected"],
        "used": sign["used"], "pairs": ev["pairs"],
        "agree": max(ev["fraction_rinex"], 1.0 - ev["fraction_rinex"]),
        "slope": ev["slope"], "corr": ev["correlation"],
        "fixes": rep["valid_fraction"], "f2_health": health["status"],
        "heading_fix_deg": heading_rms_deg(fix["gps_time_s"].to_numpy(float),
                                           fix["heading_rad"].to_numpy(float), truth),
        "heading_nav_deg": heading_rms_deg(nav["gps_time_s"].to_numpy(float),
                                           np.deg2rad(nav["heading_deg"].to_numpy(float)),
                                           truth),
        "seconds": time.perf_counter() - t0,
        "reasons": "; ".join(health["reasons"]),
    }


def independent_rows(names: list[str], contradict: bool) -> list[dict]:
    rows = []
    for name in names:
        folder = INDEPENDENT / name
        cfg = load_aircraft(folder / "aircraft.toml")
        truth = pd.read_parquet(folder / "truth.parquet")
        rows.append(run_flight(folder / "drive", cfg, truth, name))
        if contradict:
            wrong = -rows[-1]["detected"]
            rows.append(run_flight(folder / "drive", dataclasses.replace(cfg, phase_sign=wrong),
                                   truth, f"{name} declared {wrong:+d}"))
    return rows


def simulated_rows(seed: int) -> list[dict]:
    """The simulator's short flight with either sign (same draws otherwise)."""
    from processing.simulation.run import simulate

    rows = []
    for sign in (1, -1):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp)
            simulate("short", seed, out, phase_sign=sign)
            truth = pd.concat([pd.read_parquet(p) for p in
                               sorted((out / "truth").glob("*/trajectory.parquet"))])
            truth = truth.assign(heading_deg=np.rad2deg(truth["heading_rad"]),
                                 airborne=truth["tas_ms"] > 30.0)
            rows.append(run_flight(out / "drive", load_aircraft(out / "aircraft.toml"), truth,
                                   f"simulated short {sign:+d}"))
    return rows


def print_table(rows: list[dict]) -> None:
    cols = ("flight", "declared", "detected", "used", "pairs", "agree", "slope", "corr",
            "fixes", "f2_health", "heading_fix_deg", "heading_nav_deg", "seconds")
    table = pd.DataFrame(rows)
    with pd.option_context("display.width", 200, "display.max_columns", 20,
                           "display.float_format", "{:.4f}".format):
        print(table[list(cols)].to_string(index=False))
    for r in rows:
        if r["reasons"]:
            print(f"{r['flight']}: filter 2 {r['f2_health']}: {r['reasons']}")
    worst = max(r["heading_nav_deg"] for r in rows)
    print(f"worst navigation heading error RMS {worst:.4f} deg (target <= "
          f"{TARGET_HEADING_DEG} deg): {'met' if worst <= TARGET_HEADING_DEG else 'NOT met'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--flights", nargs="*", default=["indep101", "indep102"])
    ap.add_argument("--contradict", action="store_true",
                    help="also declare the opposite sign of the detected one")
    ap.add_argument("--simulated", action="store_true",
                    help="also the simulator's short flight with either sign")
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    rows = independent_rows(args.flights, args.contradict)
    if args.simulated:
        rows += simulated_rows(args.seed)
    print_table(rows)


if __name__ == "__main__":
    main()
