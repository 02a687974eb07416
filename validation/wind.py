"""Wind error against truth on the calibration flight, per manoeuvre and bank class.

    python -m validation.wind [--seed 3] [--scenario calibration] [--nominal]

Runs the whole chain (``processing.pipeline.process``) on a simulated drive with every effect
present and declared as a user would (the aircraft.toml the simulator writes: positions and
calibrations with their survey errors), on a model-mismatch variant (noise processes,
turbulence and a mesoscale vertical motion drawn per seed; ``--nominal`` for the nominal
processes), and prints the 20 Hz wind error RMS in level flight, in the orbits per
bank class (15/30/45 deg) and in the vertical, next to the CPM's real-time wind (the
"before"), with the issue's targets.

The declared flow-angle offsets carry calibration errors of tenths of a degree (0.1 deg of
sideslip is 0.16 m/s of cross-track wind at 90 m/s), which is what a calibration flight is
flown to remove: the second table (``--no-calibrate`` to skip it) is the same flight after
``flightmet diagnose`` with the probe's alpha and beta offsets left to the closed loop
(``[model]`` without them), its estimates added to the declared a0/b0, processed again.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from processing.pipeline import process
from processing.simulation.run import simulate
from validation.calibration_flight import loop_calibration, write_toml

TARGETS = {"level": 0.15, "orbit_45": 0.30, "vertical": 0.10}


def _rms(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def errors(t, u, v, w, truth, bank, phase):
    tt = truth["gps_time_s"].to_numpy()
    eu = u - np.interp(t, tt, truth["wind_e_ms"])
    ev = v - np.interp(t, tt, truth["wind_n_ms"])
    ew = w + np.interp(t, tt, truth["wind_d_ms"])
    b = np.interp(t, tt, bank)
    ph = np.rint(np.interp(t, tt, phase))
    rows = {}
    level = (ph == 3) & (b == 0)
    rows["level"] = (_rms(np.hypot(eu, ev)[level]), _rms(ew[level]))
    for cls in (15, 30, 45):
        sel = np.abs(b) == cls
        rows[f"orbit_{cls}"] = (_rms(np.hypot(eu, ev)[sel]), _rms(ew[sel]))
    air = ph >= 2
    rows["all airborne"] = (_rms(np.hypot(eu, ev)[air]), _rms(ew[air]))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--scenario", default="calibration")
    ap.add_argument("--nominal", action="store_true",
                    help="the simulator's nominal processes instead of a mismatch variant")
    ap.add_argument("--no-calibrate", action="store_true",
                    help="skip the table after the loop's flow-angle calibration")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="flightmet-wind-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        s = simulate(args.scenario, args.seed, tmp, mismatch=not args.nominal)
        fid = s["flights"][0]["flight_id"]
        out = process(tmp / "drive", tmp / "out", aircraft=tmp / "aircraft.toml")[0]
        dt = time.perf_counter() - t0
        truth = pd.read_parquet(tmp / "truth" / fid / "trajectory.parquet")
        bank = pd.read_parquet(tmp / "truth" / fid / "bank_class.parquet")
        bank_c = np.interp(truth["gps_time_s"], bank["gps_time_s"], bank["bank_class_deg"])
        ours = _wind_errors(out.folder / "wind.parquet", truth, bank_c)
        calibrated, found = None, None
        if not args.no_calibrate:
            found, data = loop_calibration(tmp, tmp / "aircraft.toml",
                                           ["probe_alpha_offset", "probe_beta_offset"])
            toml = write_toml(data, tmp / "aircraft_calibrated.toml")
            out2 = process(tmp / "drive", tmp / "out_calibrated", aircraft=toml)[0]
            calibrated = _wind_errors(out2.folder / "wind.parquet", truth, bank_c)
        from processing.ingest.flights import ingest

        cpm = ingest(tmp / "drive").flights[0].streams["cpm"]
        before = errors(cpm["gps_time_s"].to_numpy(), cpm["u_ms"].to_numpy(),
                        cpm["v_ms"].to_numpy(), cpm["w_ms"].to_numpy(), truth, bank_c,
                        truth["phase"].to_numpy())
    variant = "nominal" if args.nominal else "mismatch"
    print(f"{args.scenario} seed {args.seed} ({variant}): simulate + process in {dt:.0f} s")
    print("| part | CPM horizontal | flightmet horizontal | CPM vertical | flightmet vertical "
          "| target |")
    print("|---|---|---|---|---|---|")
    for k in ours:
        target = TARGETS.get(k, "")
        tv = f"h <= {target}" if target else ""
        if k == "level":
            tv += f", w <= {TARGETS['vertical']}"
        print(f"| {k} | {before[k][0]:.3f} | {ours[k][0]:.3f} | {before[k][1]:.3f} | "
              f"{ours[k][1]:.3f} | {tv} |")
    if calibrated is not None:
        found = {k: round(v["deg"], 3) for k, v in found.items()}
        print(f"\nafter flightmet diagnose with the flow-angle offsets left to the loop "
              f"(found, deg: {found or 'nothing'}):")
        print("| part | flightmet horizontal | flightmet vertical |")
        print("|---|---|---|")
        for k, (h, v) in calibrated.items():
            print(f"| {k} | {h:.3f} | {v:.3f} |")


def _wind_errors(path: Path, truth: pd.DataFrame, bank_c: np.ndarray) -> dict:
    """``errors`` of a wind product's good samples."""
    wind = pd.read_parquet(path)
    w = wind[(wind["qc_flags"].to_numpy() & 0b111111) == 0]
    return errors(w["gps_time_s"].to_numpy(), w["u_ms"].to_numpy(), w["v_ms"].to_numpy(),
                  w["w_ms"].to_numpy(), truth, bank_c, truth["phase"].to_numpy())


if __name__ == "__main__":
    main()
