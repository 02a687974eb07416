"""Acceptance figures of the temperature chain, from simulated flights with truth.

    .venv/bin/python -m validation.temperature [--seed-calibration 0] [--seed-sonde 1]
                                               [--nominal]

Each scenario goes the whole way a real flight goes: ``flightmet simulate`` writes a drive
(BLF + TXT, logger clock, quantised signals) on a model-mismatch variant (noise processes,
turbulence and the declared constants drawn per seed; ``--nominal`` for the nominal ones),
ingest decodes it, the temperature stage and the radiosonde stage run with the
aircraft.toml the simulator declares (thermistor constant, recovery factor and housing
parameters as a user knows them, with their calibration errors, or no housing parameters),
and the results are compared with the truth tables; the descent flight is also processed
with the installation's values from the calibration flight (the recovery factor from the
closed loop, lambda_e and alpha refitted there with it: the housing fit holds the heating
efficiency at the recovery factor in use), as a user carries a calibration over to the next
flights (``--no-calibrate`` skips it). Printed:

* static temperature error RMS against the truth, level flight and climbs/descents,
  corrected and uncorrected ('calibration' and 'sonde_descent');
* lambda_e and alpha recovered from 'calibration' (configuration without them, both
  solvers) against the true 0.0155 1/s and 0.369;
* 'sonde_descent' against the sounding drawn from the same atmosphere: mean bias and RMS
  about the mean before and after the lag correction, with the paper's figures beside them.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd

from processing.config import load_aircraft
from processing.ingest.flights import ingest
from processing.pipeline import FlightState
from processing.radiosonde import radiosonde_stage
from processing.simulation.run import simulate
from processing.soundings import read_sounding
from processing.temperature.product import QC_BAD, QC_FILTER_EDGE, QC_SETTLING, TemperatureOptions
from processing.temperature.product import temperature_stage as run_temperature
from validation.calibration_flight import loop_calibration, write_toml

TRUE_LAMBDA_E, TRUE_ALPHA = 0.0155, 0.369
PAPER = {"before": (-0.34, 0.53), "after": (-0.02, 0.43)}
#: The simulated flights roam up to ~100 km from the sonde site in a horizontally uniform
#: atmosphere, so the match distance is widened (the time window stays the default 3 h).
MATCH_KM = 300.0


def _flight(scenario: str, seed: int, work: Path, estimate: bool, mismatch: bool):
    """(FlightState after the temperature stage, truth folder) of one simulated flight."""
    out = work / f"{scenario}_{seed}"
    summary = simulate(scenario, seed, out, mismatch=mismatch)
    [flight] = ingest([out / "drive"]).flights
    cfg = load_aircraft(out / "aircraft.toml")
    if estimate:
        cfg.temperature = dataclasses.replace(cfg.temperature, lambda_e=None,
                                              alpha_housing=None)
    soundings = [s for f in summary["flights"] if f["sounding"]
                 for s in read_sounding(f["sounding"])]
    state = FlightState(flight, cfg, soundings)
    return state, out / "truth" / summary["flights"][0]["flight_id"]


def _errors(state: FlightState, truth_dir: Path) -> dict:
    """RMS (degC) of corrected and uncorrected static temperature minus truth, by phase."""
    prod = state.products["temperature"]
    adp_truth = pd.read_parquet(truth_dir / "adp.parquet")
    traj = pd.read_parquet(truth_dir / "trajectory.parquet")
    t = prod["gps_time_s"].to_numpy()
    true_c = np.interp(t, adp_truth["sample_gps_time_s"], adp_truth["static_temperature_k"])
    true_c = true_c - 273.15
    rate = np.interp(t, traj["gps_time_s"], -traj["vd_ms"])
    ok = (prod["qc_flags"].to_numpy() & (QC_BAD | QC_SETTLING | QC_FILTER_EDGE)) == 0
    out = {}
    for phase, sel in (("level", np.abs(rate) < 0.5), ("climb/descent", np.abs(rate) > 2.0)):
        m = ok & sel
        out[phase] = {
            "n": int(m.sum()),
            **{name: float(np.sqrt(np.mean((prod[col].to_numpy()[m] - true_c[m]) ** 2)))
               for name, col in (("corrected", "static_temperature_c"),
                                 ("uncorrected", "static_temperature_uncorrected_c"))}}
    return out


def _print_errors(title: str, errors: dict) -> None:
    print(f"  static temperature error RMS vs truth, {title}:")
    for phase, e in errors.items():
        print(f"    {phase:14s} n={e['n']:6d}  corrected {e['corrected']:.3f} degC   "
              f"uncorrected {e['uncorrected']:.3f} degC")


def calibration(seed: int, work: Path, mismatch: bool) -> dict:
    print(f"'calibration' seed {seed}: lambda_e, alpha estimated (true {TRUE_LAMBDA_E} 1/s, "
          f"{TRUE_ALPHA})")
    state, truth_dir = _flight("calibration", seed, work, estimate=True, mismatch=mismatch)
    for method in ("newton", "robust"):
        t0 = time.perf_counter()
        run_temperature(state, TemperatureOptions(method=method))
        rep = state.report["temperature"]
        est = rep["estimate"]
        print(f"  {method:6s}: lambda_e {rep['lambda_e']:.5f} +- {rep['sigma_lambda_e']:.5f} 1/s "
              f"({100 * (rep['lambda_e'] / TRUE_LAMBDA_E - 1):+.1f} %), alpha {rep['alpha']:.4f}"
              f" +- {rep['sigma_alpha']:.4f} ({100 * (rep['alpha'] / TRUE_ALPHA - 1):+.1f} %), "
              f"eta {est['eta']:.3f}, cost {est['cost']:.3f} degC^2, residual RMS "
              f"{est['rms_residual']:.4f} degC, {len(est['segments'])} segment(s), "
              f"{time.perf_counter() - t0:.1f} s")
    _print_errors("calibration flight (estimated parameters)", _errors(state, truth_dir))
    noise = rep["noise"]
    print(f"  inverse: band 0-{rep['band']['minus_3db_hz']:.2f} Hz (-3 dB, cut-off "
          f"{rep['band']['cutoff_hz']} Hz), white-noise gain {noise['gain']:.2f}: "
          + ", ".join(f"{k} {noise['input_rms_c'][k]:.4f} -> {v:.4f}"
                      for k, v in noise["output_rms_c"].items()) + " degC")
    return {"lambda_e": rep["lambda_e"], "alpha_housing": rep["alpha"],
            "folder": work / f"calibration_{seed}", "state": state}


def recovery_from_the_loop(cal: dict) -> float:
    """The recovery factor the closed loop gives on the calibration flight (housing
    parameters estimated there too, not declared): the declared value plus its estimate."""
    folder = cal["folder"]
    data = tomllib.loads((folder / "aircraft.toml").read_text())
    declared = data["temperature"]["recovery"]
    for key in ("lambda_e", "alpha_housing"):
        data["temperature"].pop(key, None)
    toml = write_toml(data, folder / "aircraft_housing_estimated.toml")
    found, tables = loop_calibration(folder, toml, ["recovery_factor"])
    recovery = tables["temperature"]["recovery"]
    print(f"  closed loop on the calibration flight, recovery factor left to it (nominal 0.70 "
          f"in use; declared {declared:.4f}), found {found or 'nothing'}, so {recovery:.4f} "
          "(true 0.70)")
    return recovery


def installation_from_the_loop(cal: dict) -> dict:
    """The calibration flight's housing constants fitted with the recovery factor the loop
    leaves (the fit holds the heating efficiency at the recovery in use, so the two belong
    together), and that recovery factor."""
    recovery = recovery_from_the_loop(cal)
    state = cal["state"]
    cfg = dataclasses.replace(state.config, temperature=dataclasses.replace(
        state.config.temperature, recovery=recovery, lambda_e=None, alpha_housing=None),
        model={**state.config.model, "recovery_factor": True})
    refit = FlightState(state.flight, cfg, state.soundings)
    run_temperature(refit)
    rep = refit.report["temperature"]
    print(f"  housing constants refitted with it: lambda_e {rep['lambda_e']:.5f} 1/s, alpha "
          f"{rep['alpha']:.4f}")
    return {"lambda_e": rep["lambda_e"], "alpha_housing": rep["alpha"], "recovery": recovery}


def sonde(seed: int, work: Path, mismatch: bool, installation: dict | None = None) -> None:
    """The descent flight as declared and, with ``installation``, with the calibration
    flight's housing parameters and recovery factor instead of the declared ones."""
    state, truth_dir = _flight("sonde_descent", seed, work, estimate=False, mismatch=mismatch)
    t = state.config.temperature
    print(f"'sonde_descent' seed {seed}: declared lambda_e {t.lambda_e:.5f} 1/s, alpha "
          f"{t.alpha_housing:.4f}, recovery {t.recovery:.4f} (true {TRUE_LAMBDA_E}, "
          f"{TRUE_ALPHA}, 0.70)")
    run_temperature(state)
    _print_errors("sonde_descent", _errors(state, truth_dir))
    if installation is not None:
        calibrated = FlightState(state.flight, dataclasses.replace(
            state.config, temperature=dataclasses.replace(t, **installation)),
            state.soundings)
        run_temperature(calibrated)
        _print_errors("sonde_descent with the calibration flight's lambda_e "
                      f"{installation['lambda_e']:.5f}, alpha "
                      f"{installation['alpha_housing']:.4f}, recovery "
                      f"{installation['recovery']:.4f}", _errors(calibrated, truth_dir))
    radiosonde_stage(state, max_distance_km=MATCH_KM)
    doc = state.documents.get("radiosonde")
    if doc is None:
        print("  no profile matched the sounding:", state.report["radiosonde"])
        return
    print("  radiosonde comparison (aircraft minus sounding, pressure coordinate):")
    for prof in doc["profiles"]:
        b, a = prof["before"], prof["after"]
        print(f"    {prof['kind']:8s} {prof['alt_top_m']:5.0f}-{prof['alt_bottom_m']:4.0f} m "
              f"at {prof['vertical_rate_ms']:+.1f} m/s, sonde {prof['distance_km']:.0f} km, "
              f"{prof['time_offset_h']:+.2f} h:  mean bias {b['mean_bias_c']:+.2f} -> "
              f"{a['mean_bias_c']:+.2f} degC, RMS about mean {b['rms_about_mean_c']:.2f} -> "
              f"{a['rms_about_mean_c']:.2f} degC")
    print(f"    paper (Feb. 25, 2010 descent): mean bias {PAPER['before'][0]:+.2f} -> "
          f"{PAPER['after'][0]:+.2f} degC, RMS about mean {PAPER['before'][1]:.2f} -> "
          f"{PAPER['after'][1]:.2f} degC")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed-calibration", type=int, default=0)
    ap.add_argument("--seed-sonde", type=int, default=1)
    ap.add_argument("--nominal", action="store_true",
                    help="the simulator's nominal processes instead of a mismatch variant")
    ap.add_argument("--no-calibrate", action="store_true",
                    help="skip the descent flight with the calibration flight's values")
    args = ap.parse_args(argv)
    print("variant:", "nominal" if args.nominal else "mismatch")
    with tempfile.TemporaryDirectory(prefix="flightmet-temperature-") as tmp:
        cal = calibration(args.seed_calibration, Path(tmp), not args.nominal)
        installation = None
        if not args.no_calibrate:
            installation = installation_from_the_loop(cal)
        sonde(args.seed_sonde, Path(tmp), not args.nominal, installation)


if __name__ == "__main__":
    main()
