"""Ablation of filter 1's extensions on a simulated calibration flight (the paper's section 7).

    python -m validation.navigation [--seed 3] [--scenario calibration] [--filter2] [--nominal]

Simulates the flight with every effect at its default on a model-mismatch variant (the lag
process, GPS error colours, IMU noise levels and the declared positions drawn per seed,
``processing.simulation.mismatch``; ``--nominal`` for the simulator's nominal processes),
processes it with the aircraft.toml the simulator declares (what a user knows: positions
and calibrations with their survey errors, no sensor biases, no filter states), and prints
one row per processing variant, each adding to the one above (paper: north/east velocity
residual 0.051/0.046 -> 0.021/0.022 m/s):

* CPM real-time: the in-flight solution of the TXT table (the "before");
* filter 1 basic: gyro bias and cross-axis (Eq. 14) only, the fixed 100 ms GPS lag of the old
  code, the plain average of the two antenna velocities;
* + accelerometer bias and cross-axis (Eqs. 25-27);
* + GPS lag as a state (Eq. 28);
* + lever-arm velocity of both antennas (Eqs. 29-33, the ``dual`` form);
* + smoothing (RTS);
* + filter-2 attitude fixes (with ``--filter2``).

Columns: velocity residual RMS per axis (m/s; for the filter rows the innovations, GPS
velocity at the IMU minus the IMU prediction, as in Figs. 5-7; for the CPM row and the
smoothed rows the post-fit residual of the mean antenna velocity against the product, with
that row's lag and lever-arm model); errors against the truth (after the first 60 s):
heading RMS (deg), pitch and roll RMS (deg), horizontal and vertical velocity RMS (m/s).
A second table compares the three ways of using the two antennas with everything else on,
a third the filter's consistency (innovations normalised by their predicted std, NIS per
degree of freedom), the GPS lag estimate against the truth and the position states' effect.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from processing import frames
from processing.config import load_aircraft
from processing.ingest.flights import ingest
from processing.navigation import filter1, smoother
from processing.navigation.inputs import build_inputs
from processing.pipeline import FlightState
from processing.simulation.run import simulate


def truth_errors(tab: pd.DataFrame, truth: pd.DataFrame, skip_s: float = 60.0) -> dict:
    """RMS errors of a navigation table against the truth trajectory."""
    t = tab["gps_time_s"].to_numpy()
    late = t > t[0] + skip_s
    tt = truth["gps_time_s"].to_numpy()
    out = {}
    for c in ("roll", "pitch", "heading"):
        ref = np.interp(t, tt, np.unwrap(truth[f"{c}_rad"].to_numpy()))
        e = frames.wrap_pi(np.deg2rad(tab[f"{c}_deg"].to_numpy()) - ref)[late]
        out[f"{c}_deg"] = float(np.rad2deg(np.sqrt(np.mean(e**2))))
    dv = np.column_stack([tab[f"v{a}_ms"].to_numpy() - np.interp(t, tt, truth[f"v{a}_ms"])
                          for a in "ned"])[late]
    out["vh_ms"] = float(np.sqrt(np.mean(dv[:, 0] ** 2 + dv[:, 1] ** 2)))
    out["vd_ms"] = float(np.sqrt(np.mean(dv[:, 2] ** 2)))
    return out


def post_fit_residual(tab: pd.DataFrame, inputs, lag_s, lever_arm: bool,
                      skip_s: float = 60.0) -> dict:
    """RMS (m/s) of the mean antenna velocity minus the product's velocity at the epoch less
    the lag, plus (if ``lever_arm``) C_nb (w_nb x r_mid) from the product (Eqs. 28-33)."""
    gps = inputs.gps
    both = np.all(gps.fix >= 3, axis=0) & np.all(np.isfinite(gps.vel_ned), axis=(0, 2))
    t = tab["gps_time_s"].to_numpy()
    sel = both & (gps.t_s > t[0] + skip_s) & (gps.t_s < t[-1])
    te = gps.t_s[sel]
    lag = np.interp(te, t, tab["gps_lag_s"].to_numpy()) if isinstance(lag_s, str) else \
        np.full(te.size, float(lag_s))
    tau = te - lag
    z = gps.vel_ned[:, sel].mean(axis=0)
    pred = np.column_stack([np.interp(tau, t, tab[f"v{a}_ms"]) for a in "ned"])
    if lever_arm:
        ang = [np.interp(tau, t, np.unwrap(np.deg2rad(tab[f"{c}_deg"])))
               for c in ("roll", "pitch", "heading")]
        c = frames.euler_to_dcm(*ang)
        w = np.column_stack([np.interp(tau, t, tab[c_]) for c_ in ("p_rads", "q_rads",
                                                                    "r_rads")])
        pred += frames.mat_vec(c, np.cross(w, inputs.antenna_m.mean(axis=0)))
    r = z - pred
    return {f"res_{a}_ms": float(np.sqrt(np.mean(r[:, i] ** 2))) for i, a in enumerate("ned")}


def innovation_rms(innov: pd.DataFrame, skip_s: float = 60.0) -> dict:
    sel = innov["used"] & (innov["gps_time_s"] > innov["gps_time_s"].iloc[0] + skip_s)
    return {f"res_{a}_ms": float(np.sqrt(np.mean(innov.loc[sel, f"innovation_{a}_ms"] ** 2)))
            for a in "ned"}


def cpm_table(flight) -> pd.DataFrame:
    """The in-flight (CPM) solution of the TXT table, in navigation-table columns."""
    txt = flight.streams["txt"].sort_values("gps_time_s")
    out = txt[["gps_time_s", "vn_ms", "ve_ms", "vd_ms", "roll_deg", "pitch_deg",
               "heading_deg"]].copy()
    return out.reset_index(drop=True)


VARIANTS = (
    ("filter 1 basic (old)", dict(accel_bias=False, accel_cross_axis=False, gps_lag=False,
                                  fixed_gps_lag_s=0.1, antenna_lever_arm=False)),
    ("+ accel bias/cross-axis", dict(gps_lag=False, fixed_gps_lag_s=0.1,
                                     antenna_lever_arm=False)),
    ("+ GPS lag state", dict(antenna_lever_arm=False)),
    ("+ lever-arm velocity", dict()),
)


def ablation(flight, inputs, cfg, truth, with_filter2: bool) -> list[dict]:
    rows = []
    cpm = cpm_table(flight)
    rows.append({"variant": "CPM real-time (before)",
                 **post_fit_residual(cpm, inputs, 0.1, False),
                 **truth_errors(cpm, truth)})
    last = None
    for name, kw in VARIANTS:
        res = filter1.run_filter1(inputs, cfg, None, filter1.Filter1Options.from_config(cfg,
                                                                                      **kw))
        rows.append({"variant": name, **innovation_rms(res.innovations),
                     **truth_errors(res.table, truth)})
        last = res
    sm = smoother.smooth(last)
    rows.append({"variant": "+ smoothing (RTS)",
                 **post_fit_residual(sm.table, inputs, "gps_lag_s", True),
                 **truth_errors(sm.table, truth)})
    if with_filter2:
        from processing.navigation.stage import run_navigation

        st = FlightState(flight, cfg)
        fwd, sm2, notes = run_navigation(st)
        rows.append({"variant": "+ filter-2 fixes, forward", **innovation_rms(fwd.innovations),
                     **truth_errors(fwd.table, truth)})
        rows.append({"variant": "+ filter-2 fixes, smoothed",
                     **post_fit_residual(sm2.table, inputs, "gps_lag_s", True),
                     **truth_errors(sm2.table, truth), "note": notes.get("filter2")})
    return rows


def mode_comparison(inputs, cfg, truth) -> list[dict]:
    rows = []
    for mode in ("average", "rigid", "dual"):
        kw = {"antenna_lever_arm": mode != "average", "meas_mode": mode}
        res = filter1.run_filter1(inputs, cfg, None, filter1.Filter1Options.from_config(cfg,
                                                                                      **kw))
        sm = smoother.smooth(res)
        ef, es = truth_errors(res.table, truth), truth_errors(sm.table, truth)
        rows.append({"antennas": mode, "fwd_vh_ms": ef["vh_ms"], "fwd_vd_ms": ef["vd_ms"],
                     "fwd_heading_deg": ef["heading_deg"], "sm_vh_ms": es["vh_ms"],
                     "sm_vd_ms": es["vd_ms"], "sm_heading_deg": es["heading_deg"],
                     **innovation_rms(res.innovations)})
    return rows


def consistency(inputs, cfg, truth, lag: pd.DataFrame) -> list[dict]:
    """Per variant of the position states: normalised innovation std per axis, NIS per
    degree of freedom, gate rejections, lag estimate against the truth, height error."""
    rows = []
    for name, kw in (("position states on", {}), ("position states off",
                                                   {"position": False})):
        res = filter1.run_filter1(inputs, cfg, None, filter1.Filter1Options.from_config(cfg,
                                                                                      **kw))
        inn = res.innovations[res.innovations["used"]]
        t = res.epochs["gps_time_s"].to_numpy()
        late = t > t[0] + 60.0
        true_lag = np.interp(t, lag["epoch_gps_time_s"], lag["lag_s"])
        dlag = (res.epochs["gps_lag_s"].to_numpy() - true_lag)[late] * 1e3
        tt = truth["gps_time_s"].to_numpy()
        tn = res.table["gps_time_s"].to_numpy()
        dh = (res.table["alt_m"].to_numpy() - np.interp(tn, tt, truth["height_m"]))[
            tn > tn[0] + 60.0]
        row = {"variant": name}
        for ax in "ned":
            row[f"z_std_{ax}"] = float(np.std(inn[f"innovation_{ax}_ms"]
                                              / inn[f"predicted_std_{ax}_ms"]))
        row.update({"nis_per_dof": float(np.mean(inn["nis"] / inn["nis_dof"])),
                    "rejected_pct": 100.0 * res.report["epochs_rejected_gate"]
                    / max(res.report["epochs"], 1),
                    "lag_true_mean_ms": float(np.mean(true_lag[late]) * 1e3),
                    "lag_est_mean_ms": res.report["gps_lag_ms"]["mean"],
                    "lag_err_rms_ms": float(np.sqrt(np.mean(dlag**2))),
                    "height_err_rms_m": float(np.sqrt(np.mean(dh**2))),
                    "vd_ms": truth_errors(res.table, truth)["vd_ms"]})
        rows.append(row)
    return rows


def _print(rows: list[dict], title: str) -> None:
    df = pd.DataFrame(rows)
    print(f"\n{title}")
    with pd.option_context("display.width", 200, "display.max_columns", 30,
                           "display.float_format", lambda v: f"{v:.4f}"):
        print(df.to_string(index=False))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="calibration")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--filter2", action="store_true", help="add the filter-2 rows")
    ap.add_argument("--out", type=Path, help="keep the simulated drive here")
    ap.add_argument("--nominal", action="store_true",
                    help="the simulator's nominal processes instead of a mismatch variant")
    args = ap.parse_args(argv)
    variant = "nominal" if args.nominal else "mismatch"
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        if not (out / "drive").exists():
            simulate(args.scenario, args.seed, out, mismatch=not args.nominal)
        cfg = load_aircraft(out / "aircraft.toml")
        flight = ingest([out / "drive"]).flights[0]
        inputs = build_inputs(flight.streams, cfg)
        tdir = next((out / "truth").iterdir())
        truth = pd.read_parquet(tdir / "trajectory.parquet")
        rows = ablation(flight, inputs, cfg, truth, args.filter2)
        _print(rows, f"Filter 1 ablation, {args.scenario} seed {args.seed}, {variant} "
                     "(residual RMS m/s; errors vs truth after 60 s)")
        _print(mode_comparison(inputs, dataclasses.replace(cfg), truth),
               "Two antennas: average (old) vs rigid-body solve (Eqs. 29-33) vs both as "
               "measurements (dual)")
        lag = pd.read_parquet(tdir / "gps_lag.parquet")
        _print(consistency(inputs, cfg, truth, lag),
               "Consistency (after 60 s): normalised innovation std per axis, NIS per degree "
               "of freedom, lag estimate vs truth (ms), height error (m)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
