"""Acceptance figures of the wing-flexure filter and the turbulence analysis, with truth.

    .venv/bin/python -m validation.flexure [--seed 7] [--plots DIR] [--nominal]

The 'turbulence_leg' scenario goes the whole way a real flight goes (simulated drive on a
model-mismatch variant, ``--nominal`` for the nominal processes; ingest; the aircraft.toml
the simulator declares, with its survey errors; the navigation stage's own product, no true
navigation states). Printed beside the paper's figures (Foster & Chan 2012, sections 8-9):

* flex vertical velocity removed (RMS of the estimated tip velocity; paper 0.25 m/s) and
  its error against the truth;
* tip displacement RMS and mean (paper 23 cm, -0.008 m), over the airborne samples;
* vertical-wind error against the true wind with and without the flex product;
* spectrum slopes of w with and without the flex terms (paper -1.576 -> -1.614), in the
  0.3-3 Hz fit band and the 0.1-8 Hz wide band that holds the 4 Hz bending mode; the same
  for the true wind; EDR;
* the filter's speed, and the same filter on the raw gyros instead of navigation rates.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from processing.config import load_aircraft
from processing.flexure import estimate_flex
from processing.ingest.flights import ingest
from processing.navigation.stage import navigation_stage
from processing.pipeline import FlightState
from processing.simulation.run import simulate
from processing.turbulence import analyse_segment, turbulence_stage, write_plots
from processing.wind_product import wind_stage
from tests.truthnav import truth_wind_at

PAPER = {"flex_w_removed_ms": 0.25, "tip_rms_m": 0.23, "slope_without": -1.576,
         "slope_with": -1.614}


def _load(seed: int, work: Path, mismatch: bool, wing_flex: float = 1.0):
    s = simulate("turbulence_leg", seed, work, {"wing_flex": wing_flex}, mismatch=mismatch)
    fid = s["flights"][0]["flight_id"]
    flight = ingest(work / "drive").flights[0]
    cfg = load_aircraft(work / "aircraft.toml")
    truth = pd.read_parquet(work / "truth" / fid / "trajectory.parquet")
    return flight, cfg, truth


def _flex_errors(table: pd.DataFrame, truth: pd.DataFrame, gain: float = 1.0) -> dict:
    """The estimate against the truth's bending times the simulated gain (``wing_flex``)."""
    t = table["gps_time_s"].to_numpy()
    tt = truth["gps_time_s"].to_numpy()
    air = np.interp(t, tt, truth["tas_ms"]) > 40.0
    dd_true = gain * np.interp(t, tt, truth["flex_ddot_ms"])
    d_true = gain * np.interp(t, tt, truth["flex_d_m"])
    est = table["ddot_ms"].to_numpy()
    air &= np.isfinite(est)
    if not air.any():
        return {k: float("nan") for k in ("ddot_rms", "ddot_true_rms", "ddot_err_rms", "corr",
                                           "d_rms", "d_true_rms", "d_mean")}
    return {
        "ddot_rms": float(np.sqrt(np.mean(est[air] ** 2))),
        "ddot_true_rms": float(np.sqrt(np.mean(dd_true[air] ** 2))),
        "ddot_err_rms": float(np.sqrt(np.mean((est - dd_true)[air] ** 2))),
        "corr": float(np.corrcoef(est[air], dd_true[air])[0, 1]),
        "d_rms": float(np.sqrt(np.mean(table["d_m"].to_numpy()[air] ** 2))),
        "d_true_rms": float(np.sqrt(np.mean(d_true[air] ** 2))),
        "d_mean": float(np.mean(table["d_m"].to_numpy()[air])),
    }


def _wind_error(flight, cfg, nav, truth, flex) -> np.ndarray:
    state = FlightState(flight, cfg)
    state.products["navigation"] = nav
    if flex is not None:
        state.products["flex"] = flex
    wind_stage(state)
    w = state.products["wind"]
    good = (w["qc_flags"].to_numpy() & 0b111111) == 0
    err = w[["u_ms", "v_ms", "w_ms"]].to_numpy() - truth_wind_at(truth, w["gps_time_s"])
    return np.sqrt(np.mean(err[good] ** 2, axis=0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--plots", type=Path, default=None)
    ap.add_argument("--wing-flex", type=float, default=1.0,
                    help="the simulated wing's bending gain (0 rigid, 1 default, 2 twice)")
    ap.add_argument("--nominal", action="store_true",
                    help="the simulator's nominal processes instead of a mismatch variant")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        flight, cfg, truth = _load(args.seed, Path(tmp), not args.nominal, args.wing_flex)
    nav_state = FlightState(flight, cfg)
    navigation_stage(nav_state)
    nav = nav_state.products["navigation"]
    state = FlightState(flight, cfg)
    state.products["navigation"] = nav
    estimate_flex(state)  # compile once so the timing below is the filter's
    t0 = time.perf_counter()
    res = estimate_flex(state)
    elapsed = time.perf_counter() - t0
    e = _flex_errors(res.table, truth, args.wing_flex)
    n = len(res.table)
    variant = "nominal" if args.nominal else "mismatch"
    print(f"flexure filter on turbulence_leg seed {args.seed} ({variant}, wing_flex "
          f"{args.wing_flex:g}, the navigation "
          f"stage's product): {n} samples at 40 Hz, "
          f"{elapsed:.2f} s with input preparation and two filter passes "
          f"({n / elapsed:.0f} samples/s)")
    print(f"  flex vertical velocity removed RMS  {e['ddot_rms']:.3f} m/s "
          f"(truth {e['ddot_true_rms']:.3f}; paper {PAPER['flex_w_removed_ms']})")
    share = (f"{100 * e['ddot_err_rms'] / e['ddot_true_rms']:.1f} % of the signal"
             if e["ddot_true_rms"] > 0 else "rigid wing: no signal")
    print(f"  tip velocity error RMS              {e['ddot_err_rms']:.4f} m/s "
          f"({share}), correlation {e['corr']:.4f}")
    print(f"  tip displacement RMS                {100 * e['d_rms']:.2f} cm "
          f"(truth {100 * e['d_true_rms']:.2f}; paper {100 * PAPER['tip_rms_m']:.0f}), "
          f"mean {1000 * e['d_mean']:.2f} mm")
    rep = res.report
    print(f"  mode frequency from the d spectrum  {rep['mode_frequency_hz']:.2f} Hz; gamma "
          f"{rep['gamma_rad_per_m']:.3f} rad/m (simulated {-1.5 / 9.1:.3f}); apparent bias "
          f"at 1 g {np.round(rep['apparent_bias_1g_ms2'], 4).tolist()} m/s^2")
    state_imu = FlightState(flight, cfg)
    e_imu = _flex_errors(estimate_flex(state_imu).table, truth, args.wing_flex)
    print(f"  on raw gyro rates (no navigation)   error {e_imu['ddot_err_rms']:.4f} m/s, "
          f"correlation {e_imu['corr']:.4f}")

    rigid = _wind_error(flight, cfg, nav, truth, None)
    with_flex = _wind_error(flight, cfg, nav, truth, res.table)
    print(f"wind error RMS (u, v, w) against truth: rigid {np.round(rigid, 3).tolist()}, "
          f"with flex {np.round(with_flex, 3).tolist()} m/s")

    state.products["flex"] = res.table
    wind_stage(state)
    turbulence_stage(state)
    doc = state.documents["turbulence"]
    wind = state.products["wind"]
    for k, seg in enumerate(doc["segments"]):
        c = seg["components"]
        if "w_no_flex" not in c:
            print(f"segment {k}: no flex terms in the wind (no flex product)")
            continue
        sel = (wind["gps_time_s"] >= seg["start_gps_time_s"]) & \
            (wind["gps_time_s"] <= seg["end_gps_time_s"])
        t = wind["gps_time_s"].to_numpy()[sel]
        true = analyse_segment(t, {"w": truth_wind_at(truth, t)[:, 2]}, seg["tas_ms"],
                               None)["components"]["w"]
        print(f"segment {k}: {seg['duration_s']:.0f} s at {seg['tas_ms']:.1f} m/s")
        for band, key in (("0.3-3 Hz", None), ("0.1-8 Hz", "wide_band")):
            def slope(fit, key=key):
                return (fit[key] if key else fit)["slope"]
            print(f"  w slope {band}: without flex {slope(c['w_no_flex']):.3f}, with flex "
                  f"{slope(c['w']):.3f}, true wind {slope(true):.3f} (paper "
                  f"{PAPER['slope_without']} -> {PAPER['slope_with']}; ideal -1.667)")
        print(f"  EDR w: with flex {c['w']['edr_m23_s']:.4f}, without "
              f"{c['w_no_flex']['edr_m23_s']:.4f}, true wind {true['edr_m23_s']:.4f} "
              f"m^(2/3)/s; along-track {c['along']['edr_m23_s']:.4f}")
    if args.plots:
        for p in write_plots(doc, args.plots):
            print(f"plot: {p}")
    print_wing(args.seed, args.wing_flex, not args.nominal)


def print_wing(seed: int, gain: float, mismatch: bool) -> None:
    """The simulated wing's tip (truth) per scenario: RMS over the record (take-off and
    landing rolls and the parked droop included), from lift-off to touchdown, in the air
    (TAS > 40 m/s), and its bending velocity RMS in the air, beside the paper's figures."""
    from processing.simulation.mismatch import draw_mismatch
    from processing.simulation.scenarios import make_truth

    print(f"simulated wing (truth, wing_flex {gain:g}; paper: tip RMS 23 cm over a flight, "
          f"0.25 m/s of vertical velocity removed):")
    print("| scenario | tip RMS record | lift-off to touchdown | airborne | max airborne | "
          "tip velocity RMS airborne |")
    print("|---|---|---|---|---|---|")
    for name in ("short", "calibration", "turbulence_leg", "sonde_descent"):
        tr = make_truth(name, seed, mismatch=draw_mismatch(seed) if mismatch else None)
        tab = tr.table
        d, dd = gain * tab["flex_d_m"].to_numpy(), gain * tab["flex_ddot_ms"].to_numpy()
        t = tab["gps_time_s"].to_numpy() - tab["gps_time_s"].iloc[0]
        ev = tr.meta["events"]
        air = tab["tas_ms"].to_numpy() > 40.0
        up = (t >= ev.get("liftoff_s", 0.0)) & (t <= ev.get("touchdown_s", t[-1]))

        def rms(x):
            return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")
        print(f"| {name} | {100 * rms(d):.1f} cm | {100 * rms(d[up]):.1f} cm | "
              f"{100 * rms(d[air]):.1f} cm | {100 * np.abs(d[air]).max():.1f} cm | "
              f"{rms(dd[air]):.3f} m/s |")


if __name__ == "__main__":
    main()
