"""Real data: the closed loop on UMN Thor flight 75 (2012-10-10), against the onboard EKF.

    python -m validation.thor [--report runs/thor_report] [--alpha 0.01] [--start S --end S]

Reads the flight with :func:`processing.adapters.umn_thor.read_thor`, runs the closed loop
(:func:`processing.diagnostics.run.diagnose_flight`, no truth) with the Thor configuration
``processing/adapters/thor_aircraft.toml``, and prints per iteration the effect found, its
estimate +- uncertainty, score statistic and p-value, the innovation RMS before and after per
stream and what is left unexplained. The onboard 15-state EKF of the same file is a peer:
our smoothed attitude is compared with its phi/theta/psi, our sensor-bias estimates with its
bias outputs.

Candidates: the catalogue less ``second_order_attitude`` and ``cycle_slips`` (they live in
filter 2's carrier-phase residuals; the Thor has no carrier phase), ``wing_flex`` (no probe
accelerometers: the stream it is tested in does not exist), ``housing_lag`` and
``recovery_factor`` (the file has no air temperature; ours is the standard atmosphere, so
there is nothing to calibrate).

The Thor differs from the reference aircraft in ways the configuration carries: 1 Hz GPS and
one antenna (filter 1 aligns on the GPS track with a crab-sized heading uncertainty when the
antennas coincide), a consumer-MEMS IMU (the ``[imu]`` table of ``thor_aircraft.toml`` gives
filter 1 its priors) and a slow probe (``[probe] tas_min_ms``).
"""

from __future__ import annotations

import argparse
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd

from processing.adapters.umn_thor import read_thor
from processing.config import parse_aircraft
from processing.diagnostics.catalogue import catalogue
from processing.diagnostics.run import diagnose_flight

ROOT = Path(__file__).resolve().parents[1]
THOR_FILE = (ROOT.parent / "shared" / "data" / "flights" / "umn_thor_flight75" /
             "thor_flight75_WaypointTracker_150squareWaypointNew_2012_10_10.mat")
THOR_CONFIG = ROOT / "processing" / "adapters" / "thor_aircraft.toml"
#: Effects left out of the candidate list (module docstring says why).
EXCLUDED = ("second_order_attitude", "cycle_slips", "wing_flex", "housing_lag",
            "recovery_factor")
#: Converged: skip this long after alignment when comparing with the onboard EKF (s).
CONVERGENCE_S = 60.0
#: Airborne: indicated airspeed above this (m/s); after the last such sample (landing)
#: heading is unobservable for both estimators and they drift apart.
AIRBORNE_IAS_MS = 12.0


def thor_config(path: Path = THOR_CONFIG):
    """The Thor's AircraftConfig."""
    return parse_aircraft(tomllib.loads(path.read_text()), str(path))


def candidates(config=None) -> list:
    """The catalogue without the effects the Thor's data cannot show (plausible ranges from
    the Thor's configuration)."""
    return [c for c in catalogue(config or thor_config()) if c.name not in EXCLUDED]


# ----------------------------------------------------------------------------- peer EKF
def onboard_ekf(path: Path = THOR_FILE) -> pd.DataFrame:
    """The onboard EKF's attitude (deg) and biases (deg/h, mg) on our GPS time scale."""
    d, epoch = _data_and_epoch(path)
    g = np.asarray
    out = {"gps_time_s": g(d.time, float) + epoch,
           "roll_deg": np.degrees(g(d.phi, float)), "pitch_deg": np.degrees(g(d.theta, float)),
           "heading_deg": np.degrees(g(d.psi, float)) % 360.0}
    for ax, k in zip("xyz", ("p", "q", "r"), strict=True):
        out[f"gyro_bias_{ax}_deg_h"] = np.degrees(g(getattr(d, f"{k}_bias"), float)) * 3600.0
    for ax in "xyz":
        out[f"accel_bias_{ax}_mg"] = g(getattr(d, f"a{ax}_bias"), float) / 9.80665e-3
    return pd.DataFrame(out)


def airborne_end_s(path: Path = THOR_FILE) -> float:
    """GPS time (our scale) of the last sample with IAS above :data:`AIRBORNE_IAS_MS`."""
    d, epoch = _data_and_epoch(path)
    ias = np.asarray(d.ias, float)
    return float(np.asarray(d.time, float)[np.flatnonzero(ias > AIRBORNE_IAS_MS)[-1]]
                 + epoch)


def _data_and_epoch(path: Path):
    """The file's flight_data and the GPS epoch the adapter puts its clock on."""
    from processing.adapters.umn_thor import flight_date, load_mat, thor_epoch_gps_s

    d, info = load_mat(path)
    return d, thor_epoch_gps_s(flight_date(path, info))


def _wrap(deg: np.ndarray) -> np.ndarray:
    return (deg + 180.0) % 360.0 - 180.0


def attitude_vs_ekf(nav: pd.DataFrame, ekf: pd.DataFrame, skip_s: float = CONVERGENCE_S,
                    t_end: float | None = None) -> dict:
    """RMS and mean of (ours - EKF) in roll, pitch, heading (deg) after ``skip_s``."""
    t = nav["gps_time_s"].to_numpy()
    sel = t >= t[0] + skip_s
    if t_end is not None:
        sel &= t <= t_end
    te = ekf["gps_time_s"].to_numpy()
    out = {}
    for k in ("roll_deg", "pitch_deg", "heading_deg"):
        ref = ekf[k].to_numpy()
        if k == "heading_deg":
            ref = np.degrees(np.unwrap(np.radians(ref)))
        d = _wrap(nav[k].to_numpy()[sel] - np.interp(t[sel], te, ref))
        out[k] = {"rms": float(np.sqrt(np.mean(d**2))), "mean": float(np.mean(d)),
                  "samples": int(d.size)}
    return out


def biases_vs_ekf(nav: pd.DataFrame, ekf: pd.DataFrame, config,
                  skip_s: float = CONVERGENCE_S, t_end: float | None = None) -> dict:
    """Our total mean gyro (deg/h) and accelerometer (mg) biases after ``skip_s`` (a known
    bias of the configuration plus the filter's estimate on top of it) and the EKF's."""
    t = nav["gps_time_s"].to_numpy()
    sel = (t >= t[0] + skip_s) & (t <= (np.inf if t_end is None else t_end))
    te = ekf["gps_time_s"].to_numpy()
    esel = (te >= t[sel][0]) & (te <= t[sel][-1])
    known_g = config.known("gyro_bias") or {}
    known_a = config.known("accel_bias") or {}
    out = {}
    for ax in "xyz":
        ours = np.degrees(np.mean(nav[f"gyro_bias_{ax}_rads"].to_numpy()[sel])) * 3600.0
        out[f"gyro_{ax}_deg_h"] = {"ours": float(ours + known_g.get(f"{ax}_dph", 0.0)),
                                   "ekf": float(ekf[f"gyro_bias_{ax}_deg_h"][esel].mean())}
        ours = np.mean(nav[f"accel_bias_{ax}_ms2"].to_numpy()[sel]) / 9.80665e-3
        out[f"accel_{ax}_mg"] = {"ours": float(ours + known_a.get(f"{ax}_mg", 0.0)),
                                 "ekf": float(ekf[f"accel_bias_{ax}_mg"][esel].mean())}
    return out


# ----------------------------------------------------------------------------- report
def _fmt_params(it: dict) -> str:
    unc = it.get("uncertainty", {})
    return ", ".join(f"{k} = {v:.4g} +- {unc.get(k, float('nan')):.2g}"
                     for k, v in it["parameters"].items())


def print_diagnosis(doc: dict) -> None:
    """Iterations, innovation RMS per stream before/after, and what is left."""
    if not doc["iterations"]:
        print("loop: no effect was significant")
    for k, it in enumerate(doc["iterations"], 1):
        print(f"iteration {k}: {it['effect']}: {_fmt_params(it)}; "
              f"score statistic {it['statistic']:.1f}, "
              f"p = {it['p_value']:.2g} (threshold {it['threshold']:.2g}), explains "
              f"{100 * it['explained_fraction']:.1f} %")
        for stream, comps in it["before"]["innovation_rms"].items():
            after = it["after"]["innovation_rms"].get(stream, {})
            cells = ", ".join(f"{c} {v:.4g} -> {after.get(c, float('nan')):.4g}"
                              for c, v in comps.items())
            print(f"    {stream} RMS: {cells}")
    if doc["tested"]:
        print("last iteration's ranking:")
        for row in doc["tested"][-1][:6]:
            print(f"    {row['effect']}: score statistic {row['statistic']:.1f}, "
                  f"p = {row['p_value']:.2g}, "
                  f"explains {100 * row['explained_fraction']:.1f} %, plausible "
                  f"{row['plausible']}")
    for u in doc["unexplained"] or [{"stream": "-", "description": "nothing", "where": "-"}]:
        print(f"unexplained: {u['stream']}: {u['description']} ({u['where']})")


def write_peer_comparison(folder: Path, att: dict, att_all: dict, bias: dict, lag) -> None:
    """``peer_comparison.json`` and a section of report.html: ours against the onboard EKF."""
    import html
    import json

    doc = {"peer": "onboard EKF of the UMN Thor flight computer",
           "attitude_from_convergence_to_landing_deg": att, "attitude_whole_record_deg": att_all,
           "biases": bias, "gps_lag_ms": lag}
    (folder / "peer_comparison.json").write_text(json.dumps(doc, indent=1, default=float))
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{v['rms']:.2f}</td><td>{v['mean']:+.2f}"
                   f"</td></tr>" for k, v in att.items())
    brow = "".join(f"<tr><td>{html.escape(k)}</td><td>{v['ours']:+.1f}</td><td>{v['ekf']:+.1f}"
                   f"</td></tr>" for k, v in bias.items())
    section = (f"<h2>Against the onboard EKF (peer)</h2><p>attitude, ours minus EKF, from "
               f"{CONVERGENCE_S:.0f} s after alignment to landing</p><table border='1' "
               f"cellspacing='0' cellpadding='3'><tr><th>angle</th><th>RMS deg</th>"
               f"<th>mean deg</th></tr>{rows}</table><p>sensor biases (ours from the final "
               f"model's filter states)</p><table border='1' cellspacing='0' cellpadding='3'>"
               f"<tr><th>bias</th><th>ours</th><th>EKF</th></tr>{brow}</table>")
    page = folder / "report.html"
    text = page.read_text()
    page.write_text(text.replace("</body></html>", section + "</body></html>"))


def final_navigation(flight, doc: dict):
    """The chain's state under the loop's final model (known IMU errors applied)."""
    from processing.diagnostics.flight_chain import FlightChain

    cfg = thor_config()
    cfg.model = dict(doc["final_model"] or cfg.model)
    return FlightChain(flight).run(cfg).extra["state"]


def run(report_dir: Path, alpha: float = 0.01, window: tuple | None = None) -> dict:
    """The whole validation (module docstring); returns the figures printed."""
    t0 = time.perf_counter()
    flight = read_thor(THOR_FILE)
    if window is not None:
        flight = slice_flight(flight, *window)
    rep = flight.report
    print(f"{flight.flight_id}: IMU {rep['rows']['imu']} samples, GPS {rep['gps_updates']} "
          f"updates ({rep['gps_mean_rate_hz']:.3f} Hz mean); clock vs GPS_TOW "
          f"{rep['clock'].get('rate_error_ppm', float('nan')):.0f} ppm")
    config = thor_config()
    doc = diagnose_flight(flight, config, None, report_dir / flight.flight_id, alpha,
                          candidates())
    state = final_navigation(flight, doc)
    seconds = time.perf_counter() - t0
    print_diagnosis(doc)
    nav = state.products["navigation"]
    ekf = onboard_ekf()
    t_end = airborne_end_s()
    att = attitude_vs_ekf(nav, ekf, t_end=t_end)
    att_all = attitude_vs_ekf(nav, ekf)
    bias = biases_vs_ekf(nav, ekf, state.config, t_end=t_end)
    navrep = state.report["navigation"]
    print(f"alignment: {navrep['alignment']}")
    print(f"attitude vs EKF from {CONVERGENCE_S:.0f} s after alignment to landing "
          f"(whole record after it in brackets):")
    for k, v in att.items():
        print(f"    {k} ours - EKF: RMS {v['rms']:.2f} ({att_all[k]['rms']:.2f}), "
              f"mean {v['mean']:+.2f} ({att_all[k]['mean']:+.2f}) deg")
    for k, v in bias.items():
        print(f"bias {k}: ours {v['ours']:+.1f}, EKF {v['ekf']:+.1f}")
    lag = navrep.get("smoothed_gps_lag_ms", navrep.get("gps_lag_ms"))
    print(f"GPS lag in the final model: {lag}")
    print(f"chain runs {doc['chain_runs']}, run time {seconds:.0f} s")
    write_peer_comparison(report_dir / flight.flight_id, att, att_all, bias, lag)
    return {"doc": doc, "attitude": att, "attitude_whole": att_all, "biases": bias,
            "gps_lag": lag, "seconds": seconds, "navigation_report": navrep}


def slice_flight(flight, start_s: float, end_s: float):
    """The flight between file times ``start_s`` and ``end_s`` (s since the file start)."""
    from dataclasses import replace

    t0 = flight.report["gps_start_s"] - float(flight.streams["imu"]["logger_time_s"].iloc[0])
    streams = {k: v[(v["gps_time_s"] >= t0 + start_s) & (v["gps_time_s"] <= t0 + end_s)]
               .reset_index(drop=True) for k, v in flight.streams.items()}
    return replace(flight, streams=streams,
                   report={**flight.report, "rows": {k: len(v) for k, v in streams.items()},
                           "slice_s": [start_s, end_s]})


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", type=Path, default=Path("runs/thor_report"))
    ap.add_argument("--alpha", type=float, default=0.01)
    ap.add_argument("--start", type=float, default=None, help="file time (s) to start at")
    ap.add_argument("--end", type=float, default=None, help="file time (s) to end at")
    a = ap.parse_args(argv)
    window = None if a.start is None and a.end is None else (a.start or 0.0, a.end or 1e9)
    run(a.report, a.alpha, window)


if __name__ == "__main__":
    main()
