"""The closed loop over the effect catalogue and seeds, and its false-alarm rate.

    python -m validation.closed_loop [--seeds 5] [--effects gps_lag,...] [--clean 50]
                                     [--clean-start 400] [--pairs 1] [--scenario calibration]
                                     [--json rows.json] [--summarise rows.json ...]
                                     [--lag-wind 12]
                                     [--independent ../shared/data/independent/indep101 ...]
                                     [--model wing_flex=false]

For each effect: simulate a flight carrying it (every other effect present and declared),
leave it out of aircraft.toml, run the loop, and print whether it was named first, its
estimate against the truth, and the true errors before and after. Then the false-alarm
rate on clean flights whose configuration leaves out effects that are absent from the data.
Every case flies the 27-minute ``calibration`` scenario (legs, sideslips, orbits at three
banks, speed changes: the manoeuvres that separate the effects); ``--scenario short`` flies
the 5-minute flight instead (it lacks the sideslip pairs that make a beta offset visible,
the calibration legs of the housing lag and the speed changes of the recovery factor).
``--pairs`` leaves two effects out of one flight.

After the per-seed rows, one line per effect and magnitude: detection rate (named in any
iteration) with its exact (Clopper-Pearson) 95 % interval, the rate of being named first,
the estimate's error (mean and RMS over the seeds that estimated it), the mean true wind
and temperature errors before -> after, and how often those after the loop are within 10 %
of the errors with the effect declared at its true value (the same flight run once more;
plus 5 mm/s and 2 mK of noise floor; ``--no-declared-true`` skips that run); then the
false-alarm rate with its interval.

Simulated flights are model-mismatch variants (``processing.simulation.mismatch``: noise
processes, turbulence, mesoscale vertical motion and declaration errors drawn per seed; the
estimate's truth is the simulated effect, so a declaration error of the same quantity shows
in the estimate error); ``--nominal`` flies the simulator's nominal processes.

``--independent FOLDER`` runs the loop on flights another generator wrote (a folder with
``drive/``, ``aircraft.toml``, ``truth.parquet``): as declared (nothing should be added),
and with one declared value made wrong and its effect left out of ``[model]`` (the loop
should find the error we made). ``--model NAME=true|false`` overrides an effect switch in
every configuration (``wing_flex=false`` while the flexure stage diverges on such flights).
"""

from __future__ import annotations

import argparse
import copy
import json
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import tomli_w
from scipy.stats import binomtest

from processing import frames
from processing.config import load_aircraft
from processing.diagnostics.run import diagnose, diagnose_flight
from processing.ingest.flights import ingest
from processing.simulation.run import simulate

#: effect -> (scenario, magnitudes to try, how to read the true parameter)
CASES = {
    "gps_lag": ("calibration", [70.0, 110.0], "ms"),
    "antenna_lever_arm": ("calibration", [0.4, -0.3], "dx_m"),
    "probe_lever_arm": ("calibration", [0.5, -0.3], "dx_m"),
    "probe_alpha_offset": ("calibration", [0.5, -0.4], "deg"),
    "probe_beta_offset": ("calibration", [0.4, -0.5], "deg"),
    "adp_time_offset": ("calibration", [40.0, 20.0], "ms"),
    "accel_bias": ("calibration", [8.0, 5.0], None),
    "gyro_bias": ("calibration", [200.0, 100.0], None),
    "accel_cross_axis": ("calibration", [4.0, 3.0], None),
    "gyro_cross_axis": ("calibration", [4.0, 2.0], None),
    "wing_flex": ("calibration", [1.0, 0.5], None),
    "cycle_slips": ("calibration", [4.0, 2.0], None),
    "second_order_attitude": ("calibration", [1.0], None),
    "housing_lag": ("calibration", [0.0155, 0.03], None),
    "recovery_factor": ("calibration", [0.78, 0.62], "delta"),
}
ERRORS = ("wind_horizontal_rms_ms", "wind_vertical_rms_ms", "temperature_rms_c",
          "heading_rms_deg", "velocity_horizontal_rms_ms")


def true_parameter(effect: str, value: float, truth_dir: Path):
    """The truth of the loop's parameter for the effects with a scalar one."""
    if effect == "gps_lag":
        lag = pd.read_parquet(truth_dir / "gps_lag.parquet")["lag_s"].to_numpy()
        return float(lag.mean() * 1e3)
    if effect == "recovery_factor":
        return value - 0.70
    return value


def _truth_vector(effect: str, truth_dir: Path) -> np.ndarray | None:
    """True values of an effect the model carries as filter states, in the report's units.

    Accelerometer biases in mg, gyro biases in deg/h as their mean after the first minute
    (they drift; the smoother's report gives its track's mean over the same span),
    cross-axis angles in mrad in the order dpsi1 dtheta1 dpsi2 dphi2 dtheta3 dphi3, the
    housing's lambda_e in 1/s.
    """
    par = pd.read_parquet(truth_dir / "parameters.parquet").set_index("name")["value"]
    if effect == "accel_bias":
        return np.array([par[f"accel_bias_{a}"] for a in "xyz"]) / 9.80665e-3
    if effect == "gyro_bias":
        err = pd.read_parquet(truth_dir / "imu_errors.parquet")
        t = err["gps_time_s"].to_numpy()
        late = t > t[0] + 60.0
        return np.degrees(np.array([err[f"gyro_bias_{a}_rads"].to_numpy()[late].mean()
                                    for a in "xyz"])) * 3600
    if effect == "housing_lag":
        return np.array([par["lambda_e"]])
    if effect in ("accel_cross_axis", "gyro_cross_axis"):
        return 1e3 * cross_axis_in_filter_frame(effect, par, truth_dir.parent.parent
                                                / "aircraft.toml")
    return None


def cross_axis_in_filter_frame(effect: str, par: pd.Series, aircraft: Path) -> np.ndarray:
    """A triad's true cross-axis angles (rad) in the frame filter 1 estimates them in
    (``frames.imu_reference_rotation``: the declared antenna baseline and the accelerometers'
    pitch), from the simulator's truth and the declared configuration the loop ran with.
    In the simulator's body frame instead, the mismatch variants' centimetres of antenna
    declaration error and the triads' random rotation about y read as millimetres of
    cross-axis error: calibration flight, seed 100, 4 mrad on both triads, all twelve
    estimates off by -0.7 to -2.6 mrad with a std of 0.1-0.6."""
    return frames.cross_axis_in_rotated_frame(_cross_axis_angles(par, effect),
                                              filter_frame_rotation(par, aircraft))


def _cross_axis_angles(par: pd.Series, name: str) -> np.ndarray:
    """A triad's true cross-axis angles (rad) from the truth's parameters."""
    return frames.cross_axis_angles([[par[f"{name}_{i}{j}"] for j in range(3)]
                                     for i in range(3)])


def filter_frame_rotation(par: pd.Series, aircraft: Path) -> np.ndarray:
    """The rotation (rad) from the simulator's body frame to the frame filter 1 estimates
    the IMU in (``frames.imu_reference_rotation``): the declared antenna baseline against
    the true one, and the accelerometer triad's rotation about it (its pitch)."""
    true_base = np.array([par[f"gps2_pos_{a}"] - par[f"gps1_pos_{a}"] for a in "xyz"])
    declared = load_aircraft(aircraft) if aircraft.exists() else None
    decl_base = np.asarray(declared.gps2_m) - np.asarray(declared.gps1_m) if declared \
        else true_base
    return frames.imu_reference_rotation(true_base, decl_base,
                                         _cross_axis_angles(par, "accel_cross_axis"))


def state_std_rms(iteration: dict | None) -> float | None:
    """RMS over components of the filter's own std of the sensor error it now carries."""
    std = (iteration or {}).get("in_model_uncertainty")
    if not isinstance(std, list) or not std:
        return None
    return float(np.sqrt(np.mean(np.square(np.asarray(std, float)))))


def state_estimate_error(effect: str, iteration: dict | None, truth_dir: Path):
    """RMS over components of the model's own estimate minus the truth, and the truth RMS."""
    if iteration is None or iteration.get("effect") != effect:
        return None, None
    truth = _truth_vector(effect, truth_dir)
    est = iteration.get("in_model_estimate")
    if truth is None or est is None:
        return None, None
    if isinstance(est, dict):  # the housing's lambda_e fitted on the calibration legs
        est = [est.get("lambda_e", np.nan)]
    err = np.asarray(est, float) - truth
    return float(np.sqrt(np.mean(err**2))), float(np.sqrt(np.mean(truth**2)))


#: also run every case with its effect declared at the true value (--no-declared-true: only
#: where the loop adds nothing), the comparator of the issue's "within 10 %"
DECLARED_TRUE = True
#: the loop's true errors after it count as reaching the declared-at-truth ones within this
WITHIN = 0.10
#: absolute slack (m/s, m/s, degC) below which an excess is the errors' own noise
WITHIN_FLOOR = (0.005, 0.005, 0.002)


def within_declared(row: dict) -> bool | None:
    """The true wind h, w and temperature errors after the loop within ``WITHIN`` (plus the
    noise floor) of those with the effect declared at its true value; None without them."""
    ref = row.get("declared_true") or {}
    after = row.get("after_loop") or {}
    if not all(ref.get(m) is not None and after.get(m) is not None for m in ERRORS[:3]):
        return None
    return all(after[m] <= (1.0 + WITHIN) * ref[m] + floor
               for m, floor in zip(ERRORS[:3], WITHIN_FLOOR, strict=True))


#: effect switches forced in every configuration (--model)
MODEL_OVERRIDE: dict = {}
#: simulate model-mismatch variants (processing.simulation.mismatch; --nominal: off)
MISMATCH = {"mismatch": True}


def override_model(toml_path: Path) -> None:
    """Apply ``MODEL_OVERRIDE`` to an aircraft.toml in place."""
    if not MODEL_OVERRIDE:
        return
    data = tomllib.loads(toml_path.read_text())
    data.setdefault("model", {}).update(MODEL_OVERRIDE)
    toml_path.write_text(tomli_w.dumps(data))


def run_case(effect: str, value: float, seed: int, scenario: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="flightmet-loop-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        s = simulate(scenario, seed, tmp, {effect: value}, [effect], **MISMATCH)
        override_model(tmp / "aircraft.toml")
        fid = s["flights"][0]["flight_id"]
        doc = diagnose(tmp / "drive", tmp / "report", aircraft=tmp / "aircraft.toml")[0]
        truth = true_parameter(effect, value, tmp / "truth" / fid)
        its = doc["iterations"]
        first = its[0] if its else None
        state_err, state_truth = state_estimate_error(effect, first, tmp / "truth" / fid)
        # what the loop should reach: the effect declared at its true value
        by_hand = added_by_hand(effect, value, tmp) if DECLARED_TRUE or not its else {}
        dt = time.perf_counter() - t0
    key = CASES[effect][2]
    est = first["parameters"].get(key) if first and key else None
    before = doc["initial"].get("true_error", {})
    after = its[-1]["after"].get("true_error", {}) if its else {}
    if not its:
        after = by_hand
    return {"effect": effect, "value": value, "seed": seed, "scenario": scenario,
            # what the loop left: the starting model's errors when it added nothing
            "after_loop": after if its else before,
            "declared_true": by_hand,
            "found": [it["effect"] for it in its],
            "first_ok": bool(first and first["effect"] == effect),
            "estimate": est, "truth": truth if key else None,
            "state_error_rms": state_err, "state_truth_rms": state_truth,
            "state_std_rms": state_std_rms(first),
            "disagreement": [it.get("disagreement") for it in its if it.get("disagreement")],
            "state_confounding": first.get("state_confounding") if first else None,
            "before": before, "after": after, "seconds": dt}


#: Two undeclared effects at once: (effect, value) pairs and the scenario they fly.
PAIRS = [
    (("gps_lag", 90.0), ("antenna_lever_arm", 0.4), "calibration"),
    (("adp_time_offset", 30.0), ("probe_lever_arm", 0.4), "short"),
    (("gps_lag", 80.0), ("probe_alpha_offset", 0.5), "calibration"),
    (("housing_lag", 0.0155), ("recovery_factor", 0.78), "calibration"),
    (("probe_beta_offset", 0.4), ("adp_time_offset", 30.0), "short"),
]


def run_pair(pair, seed: int) -> dict:
    """Both effects of a pair left out of one flight: the order found, the estimates, the
    confounding the first iteration reports, and the true errors before and after."""
    (e1, v1), (e2, v2), scenario = pair
    with tempfile.TemporaryDirectory(prefix="flightmet-pair-") as tmp:
        tmp = Path(tmp)
        s = simulate(scenario, seed, tmp, {e1: v1, e2: v2}, [e1, e2], **MISMATCH)
        override_model(tmp / "aircraft.toml")
        fid = s["flights"][0]["flight_id"]
        doc = diagnose(tmp / "drive", tmp / "report", aircraft=tmp / "aircraft.toml")[0]
        truths = {e: true_parameter(e, v, tmp / "truth" / fid) for e, v in ((e1, v1), (e2, v2))}
    its = doc["iterations"]
    found = {}
    final = doc.get("final_estimates", {})
    for it in its:
        key = CASES.get(it["effect"], (None, None, None))[2]
        value = final.get(it["effect"], it["parameters"]) if it.get("score_estimate") is None \
            else it["parameters"]
        found[it["effect"]] = value.get(key) if key else None
    conf = [c for it in its[:1] for c in it.get("confounding", [])]
    return {"pair": f"{e1} {v1:g} + {e2} {v2:g}", "scenario": scenario, "seed": seed,
            "found": [it["effect"] for it in its], "estimates": found, "truths": truths,
            "confounded": [(c["effect"], round(c["correlation"], 2),
                            [m["manoeuvre"] for m in c["separating_manoeuvres"][:2]])
                           for c in conf],
            "before": its[0]["before"].get("true_error", {}) if its else {},
            "after": its[-1]["after"].get("true_error", {}) if its else {}}


def print_pairs(seeds: int) -> list[dict]:
    """The table of two-effect flights."""
    print("\n| effects left out | scenario | seed | found (in order) | both? | estimates "
          "(truth) | iteration 1: canonical correlation with the next candidates, and where they "
          "separate best | wind h | wind w | temperature |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for pair in PAIRS:
        for seed in range(200, 200 + seeds):
            r = run_pair(pair, seed)
            rows.append(r)
            both = {pair[0][0], pair[1][0]} <= set(r["found"])
            est = ", ".join(f"{e} {_fmt(v)} ({_fmt(r['truths'].get(e))})"
                            for e, v in r["estimates"].items())
            b, a = r["before"], r["after"]
            print(f"| {r['pair']} | {r['scenario']} | {seed} | {', '.join(r['found']) or 'none'}"
                  f" | {'yes' if both else 'NO'} | {est} | {r['confounded'] or '-'} | "
                  + " | ".join(f"{_fmt(b.get(m))} -> {_fmt(a.get(m))}" for m in ERRORS[:3])
                  + " |", flush=True)
    both = sum({p[0][0], p[1][0]} <= set(r["found"]) for p, r in
               zip([p for p in PAIRS for _ in range(seeds)], rows, strict=True))
    first_two = sum({p[0][0], p[1][0]} == set(r["found"][:2]) for p, r in
                    zip([p for p in PAIRS for _ in range(seeds)], rows, strict=True))
    print(f"\nboth effects found: {rate_ci(both, len(rows))}; both as the first two "
          f"added: {rate_ci(first_two, len(rows))} ({len(PAIRS)} pairs x {seeds} seed(s), "
          f"seeds 200-{199 + seeds}; exact 95 % intervals)", flush=True)
    return rows


def added_by_hand(effect: str, value: float, folder: Path) -> dict:
    """True errors with the effect added at its true value: what there was to find, and
    what the loop's own errors are compared with (a sensor error carried as states is
    switched on, the filter estimating it; the housing lag gets its true constants).

    For a case the loop does not name: if adding the effect by hand does not lower the
    true errors either, the model's lack of it costs nothing on this flight.
    """
    from processing.diagnostics.catalogue import catalogue
    from processing.diagnostics.flight_chain import FlightChain
    from processing.diagnostics.run import find_truth

    cfg = load_aircraft(folder / "aircraft.toml")
    flight = ingest(folder / "drive", bus_path=cfg.dbc,
                    min_latency_s=cfg.gps_min_latency_ms / 1e3).flights[0]
    cand = next(c for c in catalogue() if c.name == effect)
    key = CASES[effect][2]
    estimate = {key: true_parameter(effect, value, folder / "truth" / flight.flight_id)} \
        if key else {}
    chain = FlightChain(flight, find_truth(folder / "drive", flight.flight_id, None))
    declared = cand.add(cfg, estimate)
    if effect == "housing_lag":  # its true constants, not the stage's fit of them
        par = pd.read_parquet(folder / "truth" / flight.flight_id / "parameters.parquet")
        par = par.set_index("name")["value"]
        declared.temperature.lambda_e = float(par["lambda_e"])
        declared.temperature.alpha_housing = float(par["alpha_housing"])
    return chain.run(declared).true_error or {}


CLEAN_OFF = {"probe_alpha_offset": 0.0, "probe_beta_offset": 0.0, "adp_time_offset": 0.0,
             "probe_lever_arm": 0.0, "gps_lag": 0.0}
CLEAN_LEFT_OUT = ["probe_alpha_offset", "probe_beta_offset", "probe_lever_arm",
                  "adp_time_offset"]


#: effect -> how the true correction of a clean flight's declaration follows from the
#: mismatch draw (declared minus true) and the navigation frame's pitch against the
#: airframe (deg): the loop's estimate should be its negative. The wind's w = V (theta -
#: alpha) takes theta in filter 1's frame, whose pitch is the accelerometer triad's
#: (``frames.imu_reference_rotation``), so A0 is right for the wind only against that frame,
#: as an in-flight calibration against the INS would make it.
DECLARATION_TRUTH = {
    "probe_alpha_offset": lambda m, pitch: -m["a0_error_deg"] + pitch,
    "probe_beta_offset": lambda m, pitch: -m["b0_error_deg"],
    "probe_lever_arm": lambda m, pitch: -m["probe_error_m"][0],
    "adp_time_offset": lambda m, pitch: 0.0,
    "gps_lag": lambda m, pitch: 0.0,
}


def navigation_frame_pitch_deg(truth_dir: Path, aircraft: Path) -> float:
    """The pitch (deg) of the frame filter 1 estimates the IMU in against the simulator's
    body frame: the accelerometer triad's rotation about the antenna baseline
    (``frames.imu_reference_rotation``, from the truth's cross-axis matrix)."""
    par = pd.read_parquet(truth_dir / "parameters.parquet").set_index("name")["value"]
    if not all(f"accel_cross_axis_{i}{j}" in par.index for i in range(3) for j in range(3)):
        return 0.0
    return float(np.degrees(filter_frame_rotation(par, aircraft)[1]))


def clean_addition(it: dict, draw: dict | None, negligible: dict,
                   frame_pitch_deg: float = 0.0) -> dict:
    """One effect a clean flight's loop added: its estimate, the true correction of the
    declaration (the mismatch draw's error, with the navigation frame's pitch for A0; zero
    for what the data lack) and whether that truth exceeds the effect's negligible size,
    which makes the addition a declaration error found rather than a false alarm."""
    key = CASES.get(it["effect"], (None, None, None))[2]
    est = it["parameters"].get(key) if key else None
    truth = DECLARATION_TRUTH[it["effect"]](draw, frame_pitch_deg) if draw and \
        it["effect"] in DECLARATION_TRUTH else None
    size = negligible.get(it["effect"], {}).get(key) if key else None
    real = truth is not None and size is not None and abs(truth) > size
    return {"effect": it["effect"], "estimate": est, "truth": truth, "negligible": size,
            "real": real}


def clean_alarms(seeds: list[int], scenario: str = "short") -> tuple[int, int, int]:
    """Iterations added on flights whose left-out effects are absent from the data.

    Left out: the flow-angle offsets, the probe lever-arm error and the ADP time offset (at
    zero: the nominal values declared are right); the GPS lag is zero in the data (so
    absent from ``[model]`` and a candidate too). The declarations carry the mismatch draw's
    errors (A0 and B0 N(0, 0.05 deg), the probe's position N(0, 2 cm)): an addition whose
    true correction exceeds the effect's negligible size is a declaration error found, and
    is counted apart from the false alarms. Returns (flights that added anything, flights
    that added an effect not beyond its negligible size in truth, flights).
    """
    from processing.config import reference_aircraft
    from processing.diagnostics.catalogue import catalogue
    negligible = {c.name: c.negligible for c in catalogue(reference_aircraft())}
    alarms = false_alarms = 0
    for seed in seeds:
        with tempfile.TemporaryDirectory(prefix="flightmet-clean-") as tmp:
            tmp = Path(tmp)
            s = simulate(scenario, seed, tmp, CLEAN_OFF, CLEAN_LEFT_OUT, **MISMATCH)
            override_model(tmp / "aircraft.toml")
            doc = diagnose(tmp / "drive", tmp / "report", aircraft=tmp / "aircraft.toml")[0]
            fid = s["flights"][0]["flight_id"]
            draw = json.loads((tmp / "truth" / fid / "meta.json").read_text()).get("mismatch")
            pitch = navigation_frame_pitch_deg(tmp / "truth" / fid, tmp / "aircraft.toml")
        added = [clean_addition(it, draw, negligible, pitch) for it in doc["iterations"]]
        alarms += bool(added)
        false_alarms += any(not a["real"] for a in added)
        tested = sorted(doc["tested"][0] if doc["tested"] else [], key=lambda r: r["p_value"])
        smallest = ", ".join(f"{t['effect']} {t['p_value']:.2g}" for t in tested[:3])
        lag = next((t for t in tested if t["effect"] == "gps_lag"), None)
        lag_txt = (f"; gps_lag {lag['parameters']['ms']:+.2f} +- "
                   f"{lag['uncertainty']['ms']:.2f} ms, p {lag['p_value']:.2g}") if lag else ""
        small = "".join(f"; {n['effect']} significant but within its negligible size "
                        f"{n['negligible']} (beyond it: p {n['beyond_negligible_p']:.2g})"
                        for n in doc.get("negligible", []))
        lag_txt += small + ("; nothing tested: " + ", ".join(sorted(
            {d["stream"] for d in doc.get("degraded", [])})) + " degraded"
            if not tested else "")
        what = "; ".join(
            f"{a['effect']} {_fmt(a['estimate'])} (true correction {_fmt(a['truth'])}, "
            f"{'beyond' if a['real'] else 'within'} its negligible size {a['negligible']})"
            for a in added)
        if added:
            before = doc["initial"].get("true_error", {})
            after = doc["iterations"][-1]["after"].get("true_error", {})
            what += "; true error " + ", ".join(
                f"{k} {_fmt(before.get(k))} -> {_fmt(after.get(k))}"
                for k in ERRORS[:3])
        unexplained = ", ".join(u["stream"] for u in doc.get("unexplained", [])) or "-"
        print(f"  clean seed {seed}: added [{what}]; smallest p: {smallest}{lag_txt}; "
              f"unexplained: {unexplained}; navigation frame pitch {pitch:+.3f} deg",
              flush=True)
    return alarms, false_alarms, len(seeds)


def lag_wind_change(seeds: list[int], lags_ms=(1.0, 2.0, 5.0)) -> list[dict]:
    """What a GPS lag does to the wind: RMS change of the horizontal (vector) and vertical
    wind per ms of a known lag applied in filter 1, on clean short flights.

    The negligible size of ``gps_lag`` in the catalogue rests on this: a lag smaller than
    it changes the wind by less than 0.01 m/s.
    """
    from processing.diagnostics.catalogue import catalogue
    from processing.diagnostics.flight_chain import FlightChain
    from processing.diagnostics.run import find_truth

    print("\n| seed | lag ms | horizontal wind change mm/s per ms | vertical | "
          "lag giving 0.01 m/s (ms, worse component) |")
    print("|---|---|---|---|---|")
    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory(prefix="flightmet-lagwind-") as tmp:
            tmp = Path(tmp)
            simulate("short", seed, tmp, CLEAN_OFF, CLEAN_LEFT_OUT, **MISMATCH)
            cfg = load_aircraft(tmp / "aircraft.toml")
            flight = ingest(tmp / "drive", bus_path=cfg.dbc,
                            min_latency_s=cfg.gps_min_latency_ms / 1e3).flights[0]
            chain = FlightChain(flight, find_truth(tmp / "drive", flight.flight_id, None))
            cand = next(c for c in catalogue(cfg) if c.name == "gps_lag")
            w0 = chain.run(cfg).extra["state"].products["wind"]
            good = (w0["qc_flags"].to_numpy() & 0b111111) == 0
            for lag in lags_ms:
                w1 = chain.run(cand.nudge(cfg, {"ms": lag})).extra["state"].products["wind"]
                d = {c: (w1[c].to_numpy() - w0[c].to_numpy())[good] for c in
                     ("u_ms", "v_ms", "w_ms")}
                h = float(np.sqrt(np.nanmean(d["u_ms"] ** 2 + d["v_ms"] ** 2))) / lag
                v = float(np.sqrt(np.nanmean(d["w_ms"] ** 2))) / lag
                rows.append({"seed": seed, "lag_ms": lag, "h_per_ms": h, "w_per_ms": v})
                print(f"| {seed} | {lag:g} | {1e3 * h:.2f} | {1e3 * v:.2f} | "
                      f"{0.01 / max(h, v):.1f} |", flush=True)
    for lag in lags_ms:
        per = [max(r["h_per_ms"], r["w_per_ms"]) for r in rows if r["lag_ms"] == lag]
        print(f"known lag {lag:g} ms: wind change per ms (worse component) median "
              f"{1e3 * np.median(per):.2f} mm/s, largest {1e3 * max(per):.2f} mm/s; the lag "
              f"that changes the wind by 0.01 m/s: {0.01 / np.median(per):.1f} ms (median "
              f"flight), {0.01 / max(per):.1f} ms (steepest)", flush=True)
    return rows


def rate_ci(k: int, n: int, method: str = "exact") -> str:
    """``k/n = rate [low, high]`` with the 95 % interval (exact: Clopper-Pearson)."""
    if n == 0:
        return "-"
    ci = binomtest(k, n).proportion_ci(0.95, method=method)
    return f"{k}/{n} = {k / n:.2f} [{ci.low:.2f}, {ci.high:.2f}]"


def print_summary(rows: list[dict]) -> None:
    """One line per effect and magnitude (see the module docstring)."""
    print("\n| effect | magnitude | scenario | detected (95 % interval) | found first | "
          "estimate error mean | RMS | wind h before -> after the loop | wind w | temperature |"
          " after within 10 % of declared at truth | declared at truth: h, w, T |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    groups: dict = {}
    for r in rows:
        if "effect" in r:
            groups.setdefault((r["effect"], r["value"]), []).append(r)
    for (effect, value), rs in groups.items():
        n = len(rs)
        det = sum(effect in r["found"] for r in rs)
        first = sum(r["first_ok"] for r in rs)
        err = [r["estimate"] - r["truth"] for r in rs
               if r["estimate"] is not None and r["truth"] is not None]
        err += [r["state_error_rms"] for r in rs if r.get("state_error_rms") is not None]
        mean_err = f"{np.mean(err):+.3f}" if err else "-"
        rms_err = f"{np.sqrt(np.mean(np.square(err))):.3f}" if err else "-"

        def mean_of(side, m, rs=rs):
            v = [r.get(side, r["before"] if not r["found"] else r["after"]).get(m)
                 for r in rs]
            v = [x for x in v if x is not None]
            return _fmt(float(np.mean(v))) if v else "-"

        te = " | ".join(f"{mean_of('before', m)} -> {mean_of('after_loop', m)}"
                        for m in ERRORS[:3])
        scen = ", ".join(sorted({r.get("scenario", "?") for r in rs}))
        ok = [within_declared(r) for r in rs]
        ok = [x for x in ok if x is not None]
        reach = rate_ci(sum(ok), len(ok)) if ok else "-"
        ref = ", ".join(mean_of("declared_true", m) for m in ERRORS[:3]) if ok else "-"
        print(f"| {effect} | {value:g} | {scen} | {rate_ci(det, n)} | {rate_ci(first, n)} | "
              f"{mean_err} "
              f"| {rms_err} | {te} | {reach} | {ref} |", flush=True)


#: independent-flight cases: name -> (effect left out, how the declared value is made wrong,
#: the parameter the loop should find, its true value)
INDEPENDENT = {
    "as declared": (None, None, None, None),
    "alpha offset +0.5 deg": ("probe_alpha_offset",
                              lambda d: d["probe"].update(a0_deg=d["probe"]["a0_deg"] + 0.5),
                              "deg", -0.5),
    "beta offset -0.4 deg": ("probe_beta_offset",
                             lambda d: d["probe"].update(b0_deg=d["probe"]["b0_deg"] - 0.4),
                             "deg", 0.4),
    "probe 0.4 m aft": ("probe_lever_arm",
                        lambda d: d["positions"]["probe"].__setitem__(
                            0, d["positions"]["probe"][0] - 0.4), "dx_m", 0.4),
    "housing lag not known": ("housing_lag", lambda d: [d["temperature"].pop(k, None) for k in
                                                        ("lambda_e", "alpha_housing")],
                              None, None),
    "antennas 0.4 m aft": ("antenna_lever_arm",
                           lambda d: [d["positions"][g].__setitem__(0, d["positions"][g][0] - 0.4)
                                      for g in ("gps1", "gps2")], "dx_m", 0.4),
    "ADP frames 40 ms late": ("adp_time_offset", lambda d: None, "ms", 40.0),
    # no truth: the generator's lag is not in its truth file; filter 1's own estimate, with
    # the lag modelled, is in the as-declared run's navigation report
    "GPS lag not modelled": ("gps_lag", lambda d: None, "ms", None),
    # No recovery case: with the recovery factor left out of [model] the chain uses the
    # nominal 0.70 whatever is declared, and these flights' heating is 0.70, so there is
    # nothing to find (the simulator's variants change the data's instead).
}


def _stamped_late(flight, streams: tuple[str, ...], delay_s: float):
    """The flight with the samples of ``streams`` stamped ``delay_s`` after they were taken,
    as a probe whose frames leave that late would be stamped (a copy)."""
    flight = copy.copy(flight)
    flight.streams = dict(flight.streams)
    for name in streams:
        if name in flight.streams:
            df = flight.streams[name].copy()
            for col in ("gps_time_s", "logger_time_s"):
                if col in df:
                    df[col] = df[col] + delay_s
            flight.streams[name] = df
    return flight


#: cases whose data, not declaration, are changed: the ingested flight is edited
FLIGHT_EDITS = {"ADP frames 40 ms late": lambda f: _stamped_late(f, ("adp", "adp_accel"), 0.040)}


def independent_truth(folder: Path) -> pd.DataFrame:
    """The independent generator's truth in the simulator's truth names."""
    t = pd.read_parquet(folder / "truth.parquet")
    return pd.DataFrame({
        "gps_time_s": t["gps_time_s"], "wind_e_ms": t["wind_u_mps"],
        "wind_n_ms": t["wind_v_mps"], "wind_d_ms": -t["wind_w_mps"],
        "static_temperature_k": t["sat_degC"] + 273.15,
        "heading_rad": np.radians(t["heading_deg"]), "vn_ms": t["vn_mps"],
        "ve_ms": t["ve_mps"]})


def run_independent(folder: Path, case: str) -> dict:
    """The loop on an independent flight with one declared value made wrong (or none)."""
    effect, spoil, key, truth = INDEPENDENT[case]
    data = tomllib.loads((folder / "aircraft.toml").read_text())
    data["model"].update(MODEL_OVERRIDE)
    if effect is not None:
        spoil(data)
        data["model"].pop(effect, None)
    with tempfile.TemporaryDirectory(prefix="flightmet-indep-") as tmp:
        tmp = Path(tmp)
        (tmp / "aircraft.toml").write_text(tomli_w.dumps(data))
        t0 = time.perf_counter()
        cfg = load_aircraft(tmp / "aircraft.toml")
        flight = ingest(folder / "drive", bus_path=cfg.dbc,
                        min_latency_s=cfg.gps_min_latency_ms / 1e3).flights[0]
        if case in FLIGHT_EDITS:
            flight = FLIGHT_EDITS[case](flight)
        doc = diagnose_flight(flight, cfg, independent_truth(folder), tmp / "report")
        dt = time.perf_counter() - t0
    its = doc["iterations"]
    final = doc.get("final_estimates", {})
    est = (final.get(effect) or {}).get(key) if key else None
    return {"flight": folder.name, "case": case, "found": [it["effect"] for it in its],
            "first_ok": bool(its) and its[0]["effect"] == effect,
            "estimate": est, "truth": truth, "before": doc["initial"].get("true_error", {}),
            "after": its[-1]["after"].get("true_error", {}) if its else {},
            "unexplained": [u["stream"] for u in doc["unexplained"]],
            "degraded": list(doc.get("stages_not_ok", {})), "seconds": dt}


def print_independent(folders: list[Path]) -> list[dict]:
    print("\n| flight | case | found (in order) | right one first? | estimate (truth) | "
          "wind h before -> after | wind w | temperature | unexplained | degraded stages "
          "| s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for folder in folders:
        for case in INDEPENDENT:
            r = run_independent(folder, case)
            rows.append(r)
            ok = ("yes" if r["first_ok"] else "NO") if INDEPENDENT[case][0] else \
                ("yes (nothing)" if not r["found"] else "NO")
            b, a = r["before"], r["after"] or r["before"]
            print(f"| {r['flight']} | {case} | {', '.join(r['found']) or 'none'} | {ok} | "
                  f"{_fmt(r['estimate'])} ({_fmt(r['truth'])}) | "
                  + " | ".join(f"{_fmt(b.get(m))} -> {_fmt(a.get(m))}" for m in ERRORS[:3])
                  + f" | {', '.join(r['unexplained']) or '-'} | "
                  f"{', '.join(r['degraded']) or '-'} | {r['seconds']:.0f} |", flush=True)
    return rows


def parameter_error(row: dict) -> str:
    """Estimate minus truth; for filter-state effects the RMS over components (of truth)."""
    if row["estimate"] is not None and row["truth"] is not None:
        return f"{row['estimate'] - row['truth']:+.3f}"
    if row.get("state_error_rms") is not None:
        std = (f", filter std rms {row['state_std_rms']:.3g}"
               if row.get("state_std_rms") is not None else "")
        return f"rms {row['state_error_rms']:.3g} (of {row['state_truth_rms']:.3g}{std})"
    return "-"


def _fmt(x, nd=3):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else \
        f"{x:.{nd}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--effects", default=",".join(CASES))
    ap.add_argument("--clean", type=int, default=50, help="clean flights for the false alarms")
    ap.add_argument("--clean-scenario", default="short",
                    help="the scenario the clean flights fly (turbulence_leg: 5 min of strong "
                         "turbulence)")
    ap.add_argument("--clean-start", type=int, default=400,
                    help="first seed of the clean flights (300-319 were used to tune)")
    ap.add_argument("--independent", type=Path, nargs="*", default=[],
                    help="folders of independent flights (drive/, aircraft.toml, truth.parquet)")
    ap.add_argument("--nominal", action="store_true",
                    help="the simulator's nominal processes instead of mismatch variants")
    ap.add_argument("--model", action="append", default=[],
                    help="NAME=true|false forced in every configuration")
    ap.add_argument("--json", help="also write the rows here")
    ap.add_argument("--no-declared-true", action="store_true",
                    help="skip the run with each effect declared at its true value (the "
                         "comparator of 'within 10 %%'), except where the loop adds nothing")
    ap.add_argument("--summarise", nargs="+", type=Path, metavar="JSON",
                    help="print the per-effect summary of rows written by --json and stop")
    ap.add_argument("--scenario", help="fly every case in this scenario instead")
    ap.add_argument("--lag-wind", type=int, default=0, metavar="N",
                    help="print the wind change per ms of GPS lag on N clean short flights "
                         "(the basis of gps_lag's negligible size) and stop")
    ap.add_argument("--pairs", type=int, default=1,
                    help="seeds per pair of undeclared effects (0: none)")
    args = ap.parse_args()
    if args.summarise:
        print_summary([r for f in args.summarise for r in json.loads(f.read_text())])
        return
    MISMATCH["mismatch"] = not args.nominal
    if args.lag_wind:
        lag_wind_change(list(range(300, 300 + args.lag_wind)))
        return
    global DECLARED_TRUE
    DECLARED_TRUE = not args.no_declared_true
    print(f"simulated flights: {'nominal processes' if args.nominal else 'mismatch variants'}")
    for m in args.model:
        name, _, value = m.partition("=")
        MODEL_OVERRIDE[name] = value.strip().lower() == "true"
    if MODEL_OVERRIDE:
        print(f"every configuration with [model] {MODEL_OVERRIDE}")
    rows = []
    print("| effect | magnitude | scenario | seed | found (in order) | first? | estimate | truth | "
          "parameter error | wind h rms before -> after | wind w rms | temperature rms | "
          "declared at truth: h, w, T | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for effect in [e for e in args.effects.split(",") if e and e != "none"]:
        scenario, values, _ = CASES[effect]
        scenario = args.scenario or scenario
        for k, value in enumerate(values):
            for seed in range(100 + 10 * k, 100 + 10 * k + args.seeds):
                r = run_case(effect, value, seed, scenario)
                rows.append(r)
                if args.json:  # as it goes: a long grid stopped early keeps its rows
                    Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
                b, a = r["before"], r["after"]
                found = ", ".join(r["found"]) or "none (after: added by hand)"
                print(f"| {effect} | {value:g} | {scenario} | {seed} | {found} | "
                      f"{'yes' if r['first_ok'] else 'NO'} | {_fmt(r['estimate'])} | "
                      f"{_fmt(r['truth'])} | {parameter_error(r)} | {_fmt(b.get(ERRORS[0]))} -> "
                      f"{_fmt(a.get(ERRORS[0]))} | {_fmt(b.get(ERRORS[1]))} -> "
                      f"{_fmt(a.get(ERRORS[1]))} | {_fmt(b.get(ERRORS[2]))} -> "
                      f"{_fmt(a.get(ERRORS[2]))} | "
                      + ", ".join(_fmt(r["declared_true"].get(m)) for m in ERRORS[:3])
                      + f" | {r['seconds']:.0f} |", flush=True)
                for d in r["disagreement"]:
                    print(f"|   | said: {d} |", flush=True)
    if rows:
        print_summary(rows)
    if args.independent:
        rows += print_independent(args.independent)
    if args.pairs:
        rows += print_pairs(args.pairs)
    if args.clean:
        seeds = list(range(args.clean_start, args.clean_start + args.clean))
        alarms, false_alarms, n = clean_alarms(seeds, args.clean_scenario)
        head = f"on {n} clean {args.clean_scenario} flights (seeds {seeds[0]}-{seeds[-1]}) " \
            "at alpha = 0.01 per iteration"
        for what, k in (("flights that added an effect", alarms),
                        ("false alarms (an effect not beyond its negligible size in truth)",
                         false_alarms)):
            print(f"\n{what} {head}: {rate_ci(k, n)} (Clopper-Pearson 95 %), "
                  f"Wilson [{rate_ci(k, n, 'wilson').split('[')[1]}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
