"""Filter 1, its smoother and the navigation stage against the simulator's truth.

Two simulated flights (module fixtures): ``short`` (seed 1, ~4 min airborne, one 30 deg orbit)
for the algebra checks and the stage, ``calibration`` (seed 3, ~25 min: reciprocal legs with
sideslips, orbits at 15/30/45 deg both ways, speed changes) for the accuracy figures. The
calibration flight runs on a mismatch variant (``simulate(..., mismatch=True)``): the lag
process, the GPS velocity and position error colours, the IMU noise levels and the declared
positions differ from the filter's models, and its GPS lag averages 110 ms, away from the
filter's 70 ms prior. Errors are taken after the first 60 s of logged flight (convergence).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
from filterpy.kalman import KalmanFilter

from processing import frames
from processing.config import load_aircraft
from processing.ingest.flights import ingest
from processing.navigation import filter1, smoother, stage, strapdown
from processing.navigation.inputs import build_inputs, regularise_imu_times
from processing.pipeline import FlightState
from processing.simulation.run import simulate

_DEG_H = np.pi / 180.0 / 3600.0
_MG = 9.80665e-3


@dataclasses.dataclass
class Flight:
    state: FlightState
    inputs: object
    truth: pd.DataFrame
    extra: dict
    params: pd.Series


#: True mean GPS lag of the calibration flight (ms): 0.8 prior sigma from the 70 ms prior.
CAL_LAG_MS = 110.0


def _flight(tmp_path_factory, scenario: str, seed: int, effects=None,
            mismatch: bool = False) -> Flight:
    out = tmp_path_factory.mktemp(f"{scenario}{seed}")
    simulate(scenario, seed, out, effects, mismatch=mismatch)
    cfg = load_aircraft(out / "aircraft.toml")
    fl = ingest([out / "drive"]).flights[0]
    tdir = next((out / "truth").iterdir())
    extra = {n: pd.read_parquet(tdir / f"{n}.parquet") for n in ("gps_lag", "imu_errors")}
    params = pd.read_parquet(tdir / "parameters.parquet").set_index("name")["value"]
    return Flight(FlightState(fl, cfg), build_inputs(fl.streams, cfg),
                  pd.read_parquet(tdir / "trajectory.parquet"), extra, params)


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    return _flight(tmp_path_factory, "short", 1)


@pytest.fixture(scope="module")
def cal(tmp_path_factory):
    return _flight(tmp_path_factory, "calibration", 3, {"gps_lag": CAL_LAG_MS}, mismatch=True)


@pytest.fixture(scope="module")
def cal_pass2(cal):
    """The calibration flight's inputs and options as the navigation stage gives them to
    pass 2: the antennas' bending velocity (tenths of a m/s on this wing) removed from the
    GPS velocities at the delay the boards show, and the vertical flex allowance reduced to
    what the removal leaves. Filter 2's fixes are left out, so filter 1 is tested alone."""
    cfg = cal.state.config
    opts = filter1.Filter1Options.from_config(cfg)
    pass1 = filter1.run_filter1(cal.inputs, cfg, None, opts)
    inputs, rep, _ = stage._antenna_flex(cal.state, cal.inputs, pass1, opts)
    assert rep["applied"], rep
    return inputs, stage._after_antenna_flex(opts, rep)


@pytest.fixture(scope="module")
def cal_run(cal, cal_pass2):
    inputs, opts = cal_pass2
    fwd = filter1.run_filter1(inputs, cal.state.config, None, opts)
    return fwd, smoother.smooth(fwd)


def _errors(table: pd.DataFrame, truth: pd.DataFrame, skip_s: float = 60.0) -> dict:
    """RMS errors vs truth: velocity (m/s) per axis, attitude (deg), after ``skip_s``."""
    t = table["gps_time_s"].to_numpy()
    late = t > t[0] + skip_s
    tt = truth["gps_time_s"].to_numpy()
    out = {}
    for c in ("vn", "ve", "vd"):
        e = table[f"{c}_ms"].to_numpy() - np.interp(t, tt, truth[f"{c}_ms"])
        out[c] = float(np.sqrt(np.mean(e[late] ** 2)))
    out["vh"] = float(np.hypot(out["vn"], out["ve"]))
    for c in ("roll", "pitch", "heading"):
        ref = np.interp(t, tt, np.unwrap(truth[f"{c}_rad"].to_numpy()))
        e = frames.wrap_pi(np.deg2rad(table[f"{c}_deg"].to_numpy()) - ref)
        out[c] = float(np.rad2deg(np.sqrt(np.mean(e[late] ** 2))))
    return out


def _turn_rms(innov: pd.DataFrame, axes="ne") -> float:
    """Innovation RMS (m/s) over epochs banked more than 20 deg, horizontal axes (gated
    epochs included: a worse model is gated more often)."""
    sel = (innov["used"] | innov["rejected"]) & (innov["roll_deg"].abs() > 20.0)
    return float(np.sqrt(np.mean(np.concatenate(
        [innov.loc[sel, f"innovation_{a}_ms"].to_numpy() ** 2 for a in axes]))))


# ----------------------------------------------------------------------------- algebra
def test_mechanisation_reproduces_strapdown(short):
    """With no corrections the filter's step is the strapdown's (same algorithm): 2000 real
    IMU samples agree to rounding (1e-9 m/s, 1e-12 rad)."""
    imu = short.inputs.imu
    t, w, f = imu.t_s[:2000], imu.gyro_rads[:2000], imu.accel_ms2[:2000]
    c0 = frames.euler_to_dcm(0.01, 0.02, 1.0)
    init = {"lat_rad": 0.39, "lon_rad": 1.99, "height_m": 10.0,
            "v_ned": np.array([20.0, 3.0, 0.0]), "c_nb": c0}
    ref = strapdown.integrate(t, w, f, init)
    lat, lon, h = init["lat_rad"], init["lon_rad"], init["height_m"]
    v, q = tuple(init["v_ned"]), tuple(strapdown.dcm_to_quaternion(c0))
    prev = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0)
    for k in range(1, t.size):
        dt = t[k] - t[k - 1]
        dth, dv = tuple(w[k] * dt), tuple(f[k] * dt)
        lat, lon, h, v, q = filter1._mech_step(dt, dth, dv, *prev, lat, lon, h, v, q)
        prev = (dth, dv, dt)
    np.testing.assert_allclose(v, ref["v_ned"][-1], atol=1e-9)
    np.testing.assert_allclose(q, ref["q_nb"][-1], atol=1e-12)
    assert abs(lat - ref["lat_rad"][-1]) < 1e-12 and abs(h - ref["height_m"][-1]) < 1e-6


@pytest.fixture(scope="module")
def recorded(short):
    opts = filter1.Filter1Options.from_config(short.state.config, record=True)
    return filter1.run_filter1(short.inputs, short.state.config, None, opts)


def _filterpy_open_loop(res, n_epochs: int):
    """filterpy's KalmanFilter on the open-loop equivalent of the closed-loop run.

    The closed-loop filter resets its estimate after each feedback; the same sequence of
    F (Phi), Q, H, R and innovations fed to an open-loop filter, whose prior is the
    accumulated, propagated feedback c_k, gives x_open = c_k + x+_k and the same P."""
    st = res.store
    e, r = st["e"], st["record"]
    idx = np.arange(min(n_epochs, st["e"]["x"].shape[0]))
    n = st["n"]
    kf = KalmanFilter(dim_x=n, dim_z=1)
    kf.x, kf.P = np.zeros(n), st["p0"].copy()
    xs, ps, cs = [], [], []
    for j in idx:
        kf.predict(F=e["phi"][j], Q=r["q"][j])
        cs.append(kf.x.copy())
        m = int(r["m"][j])
        if m:
            h = r["h"][j, :m]
            kf.update(r["z"][j, :m] + h @ kf.x, R=np.diag(r["r"][j, :m]), H=h)
        xs.append(kf.x.copy())
        ps.append(kf.P.copy())
    return idx, np.array(xs), np.array(ps), np.array(cs), kf


def test_filter_matches_filterpy(recorded):
    """Same Phi, Q, H, R, innovations through filterpy: states agree to 1e-6 of their
    standard deviation and covariances to 1e-8 in correlation units over 300 epochs (the
    numba filter updates row by row, filterpy in one Joseph-form step: only rounding
    differs, and it grows slowly through the recursion)."""
    idx, xs, ps, cs, _ = _filterpy_open_loop(recorded, 300)
    e = recorded.store["e"]
    sig = np.sqrt(np.einsum("kii->ki", e["p"][idx]))
    assert np.max(np.abs(xs - cs - e["x"][idx]) / sig) < 1e-6
    assert np.max(np.abs(ps - e["p"][idx]) / (sig[:, :, None] * sig[:, None, :])) < 1e-8
    # the innovations really were used: a filter that learnt nothing would pass trivially
    # (a few epochs are gated out: the antennas' bending is in these velocities, as pass 1
    # sees them)
    assert np.mean((e["flag"][idx] & filter1.FLAG_VEL_USED) != 0) > 0.9


def test_smoother_matches_filterpy_rts(recorded):
    """Our RTS on the closed-loop store equals filterpy's ``rts_smoother`` (given the
    per-step Fs and Qs) on the open-loop equivalent: e^s_k + c_k = x^s_open, to 1e-6 sigma;
    smoothed variances to 3e-8 relative (was 1e-8: with the noise defaults of the declared
    grade the heading variance, about 4e-6 rad^2, differs by 5e-14 at a few of the 300
    epochs, i.e. 1.1e-8 of rounding through the recursion; a modelling difference would be
    orders of magnitude larger)."""
    idx, xs, ps, cs, kf = _filterpy_open_loop(recorded, 300)
    e, rec = recorded.store["e"], recorded.store["record"]
    xs_s, ps_s, _, _ = kf.rts_smoother(xs, ps, Fs=list(e["phi"][idx]), Qs=list(rec["q"][idx]))
    st = recorded.store
    es, ps_diag, _ = smoother.rts(e["x"][idx], e["p"][idx], e["phi"][idx], e["dt"][idx],
                                  st["qc"], e["qx"][idx])
    sig = np.sqrt(ps_diag)
    assert np.max(np.abs(es + cs - xs_s) / sig) < 1e-6
    np.testing.assert_allclose(ps_diag, np.einsum("kii->ki", ps_s), rtol=3e-8)


def test_imu_time_regularisation_removes_jitter():
    """Arrival jitter of +-20 us is removed (the coning/sculling terms need 25 us)."""
    rng = np.random.default_rng(0)
    n = np.arange(20000)
    true = 100.0 + n * 0.025 * (1 + 20e-6)
    t = true + rng.uniform(-20e-6, 20e-6, n.size)
    reg, period = regularise_imu_times(t, (n % 256).astype(np.uint8))
    assert np.max(np.abs(reg - true)) < 3e-6
    assert period == pytest.approx(0.025 * (1 + 20e-6), rel=1e-7)


# ----------------------------------------------------------------------------- vs truth
def test_alignment_in_motion(short):
    """The ingested streams start in the take-off roll (DIO logs above 20 m/s): TRIAD on
    the specific force and the GPS track gives heading to 1 deg, roll/pitch to 0.3 deg."""
    al = filter1.align(short.inputs, filter1.Filter1Options.from_config(short.state.config))
    assert al.report["heading_source"] == "gps_track"
    assert al.report["ground_speed_ms"] > 15.0
    t0 = short.inputs.imu.t_s[al.k0]
    tr = short.truth
    r, p, h = frames.dcm_to_euler(al.c_nb)
    assert abs(np.rad2deg(r - np.interp(t0, tr.gps_time_s, tr.roll_rad))) < 0.3
    assert abs(np.rad2deg(p - np.interp(t0, tr.gps_time_s, tr.pitch_rad))) < 0.3
    dh = frames.wrap_pi(h - np.interp(t0, tr.gps_time_s, tr.heading_rad))
    assert abs(np.rad2deg(dh)) < 1.0


def test_velocity_and_attitude_vs_truth(cal, cal_run):
    """Calibration flight (mismatch variant), all effects on, no filter 2.

    Velocity: forward horizontal < 0.03 m/s RMS, vertical < 0.02; smoothed < 0.015 and
    0.01: the GPS velocity noise is a few cm/s per antenna and epoch. Attitude, with the
    tolerances of the nominal simulator widened for what the mismatch variant changes (the
    figures are printed by ``python -m validation.navigation``): roll < 0.08 deg (was 0.05)
    and pitch < 0.2 deg (was 0.15), because the declared antenna positions are now off by
    about a centimetre per axis (a centimetre of height difference over the 18 m baseline is
    0.03 deg of roll) and the vertical rows carry the paper's 0.25 m/s flex allowance, which
    weights the vertical velocity less than the simulator's stiffer wing would allow; pitch
    also sees the accelerometer triad's rotation against the gyro frame, to which velocity
    matching is nearly blind in 25 min. Heading < 0.25 deg forward (was 0.15) and < 0.15
    smoothed (was 0.1): heading is seen only through horizontal accelerations, and the
    variant's GPS velocity noise is partly Gauss-Markov over seconds, so the 5 Hz epochs
    carry fewer independent samples of it than the filter's white-noise model assumes.
    """
    fwd, sm = cal_run
    ef, es = _errors(fwd.table, cal.truth), _errors(sm.table, cal.truth)
    assert ef["vh"] < 0.03 and ef["vd"] < 0.02
    assert es["vh"] < 0.015 and es["vd"] < 0.01
    assert ef["roll"] < 0.08 and es["roll"] < 0.08
    assert ef["pitch"] < 0.2 and es["pitch"] < 0.2
    assert ef["heading"] < 0.25 and es["heading"] < 0.15
    assert es["vh"] < 0.7 * ef["vh"]  # the smoother must earn its keep


def test_sensor_biases_vs_simulator(cal, cal_run):
    """Estimated biases against the simulator's true values (SensorConfig via parameters).

    Accelerometer z within 0.2 mg (vertical velocity sees it directly); x, y within 1 mg
    (they trade against tilt and cross-axis, separated only by the orbits); gyro biases
    within 6 deg/h of the true (drifting) bias at the end: the Gauss-Markov drift (9 deg/h,
    900 s) is tracked with a lag of a few minutes."""
    rep = cal_run[0].report
    true_a = np.array([cal.params[f"accel_bias_{a}"] for a in "xyz"]) / _MG
    est_a = np.array(rep["accel_bias_mg"])
    assert abs(est_a[2] - true_a[2]) < 0.2
    assert np.all(np.abs(est_a[:2] - true_a[:2]) < 1.0)
    ie = cal.extra["imu_errors"]
    t_end = cal_run[0].epochs["gps_time_s"].iloc[-1]
    true_g = np.array([np.interp(t_end, ie.gps_time_s, ie[f"gyro_bias_{a}_rads"])
                       for a in "xyz"]) / _DEG_H
    assert np.all(np.abs(np.array(rep["gyro_bias_deg_h"]) - true_g) < 6.0)


def test_gps_lag_estimate(cal, cal_run):
    """The lag state leaves its prior and finds the truth (Eq. 28).

    The true lag's mean is set to 110 ms, 40 ms (0.8 prior sigma) from the 70 ms prior, and
    it wanders by the mismatch draw's process (which moves the flight's average by up to
    15 ms). Mean estimate after the first 60 s within 5 ms of the true mean: in the orbits
    the 7-10 m/s^2 of centripetal acceleration turns each ms of lag into about 1 cm/s of
    velocity, seen by two antennas at 2.5-4 cm/s noise every 200 ms, so a few minutes of
    turns pin the mean to about a millisecond; 5 ms leaves room for the coloured GPS
    velocity noise. The estimate must have moved at least 30 ms from the prior (the truth is
    at least 25 ms beyond that), and the last estimate be within 10 ms of the truth then.
    A lag state stuck at its prior fails both the 5 ms and the 30 ms conditions."""
    rep = cal_run[0].report["gps_lag_ms"]
    lag = cal.extra["gps_lag"]
    true = lag["lag_s"].mean() * 1e3
    assert abs(true - CAL_LAG_MS) < 15.0  # the flight is what this test is about
    assert abs(rep["mean"] - true) < 5.0
    assert abs(rep["mean"] - 70.0) > 30.0
    t_end = cal_run[0].epochs["gps_time_s"].iloc[-1]
    true_end = np.interp(t_end, lag["epoch_gps_time_s"], lag["lag_s"]) * 1e3
    assert abs(rep["final"] - true_end) < 10.0


def test_gps_lag_state_moves_from_the_prior(cal, cal_run):
    """The lag state starts at the prior and moves to the truth: in the first minute it
    is still near 70 ms, at the end it is where the truth is. A state that never moved (a
    lag estimate stuck at its prior, as on a flight whose lag equals the prior) fails."""
    ep = cal_run[0].epochs
    t = ep["gps_time_s"].to_numpy()
    est = ep["gps_lag_s"].to_numpy() * 1e3
    assert abs(est[0] - 70.0) < 5.0  # one update from the prior
    late = t > t[0] + 300.0
    lag = cal.extra["gps_lag"]
    true_late = np.interp(t[late], lag["epoch_gps_time_s"], lag["lag_s"]) * 1e3
    # after five minutes the estimate is nearer the truth than the prior at 95 % of epochs
    nearer = np.abs(est[late] - true_late) < np.abs(est[late] - 70.0)
    assert np.mean(nearer) > 0.95
    assert np.ptp(est) > 30.0


def test_innovations_consistent(cal_run):
    """The filter stays consistent on processes it does not model exactly (the mismatch
    variant: coloured GPS velocity noise, a lag with steps, other IMU noise levels).

    Horizontal innovations normalised by their predicted std have a std of 0.7-1.3 (a
    filter whose noise model were off by a factor 1.3 in sigma, or whose states had
    diverged, leaves this band); the vertical one may be smaller (0.3-1.3): the vertical
    rows carry the paper's 0.25 m/s wing-flex allowance, more than the simulator's stiffer
    wing moves the antennas, so the vertical is conservative, never overconfident. The NIS
    per degree of freedom is 0.5-1.3 for the same reason (it was 0.8-1.3 with a flex
    allowance tuned to the simulator's wing), and the gate rejects few epochs (< 10 %: this
    is filter 1 alone, pass 1, whose GPS velocities still hold the antennas' bending; the
    navigation stage removes it before pass 2)."""
    fwd = cal_run[0]
    inn = fwd.innovations[fwd.innovations["used"]]
    ratio = np.mean(inn["nis"] / inn["nis_dof"])
    assert 0.5 < ratio < 1.3
    assert fwd.report["epochs_rejected_gate"] < 0.10 * fwd.report["epochs"]
    for ax, lo in (("n", 0.7), ("e", 0.7), ("d", 0.3)):
        z = inn[f"innovation_{ax}_ms"] / inn[f"predicted_std_{ax}_ms"]
        assert lo < np.std(z) < 1.3


def test_extension_switches(cal, cal_pass2, cal_run):
    """Each extension switched off moves the result the expected way (calibration flight);
    the bounds leave about a factor two of margin on the factors found when they were set
    (``validation.navigation`` prints the ablation's errors)."""
    cfg = cal.state.config
    fwd, _ = cal_run
    base_turn = _turn_rms(fwd.innovations)
    base = _errors(fwd.table, cal.truth)

    inputs, opts = cal_pass2

    def run(**kw):
        return filter1.run_filter1(inputs, cfg, None, dataclasses.replace(opts, **kw))

    # GPS lag off (no compensation): the IMU velocity is matched to a 70 ms old GPS one
    no_lag = run(gps_lag=False)
    # in a steady turn the filter absorbs most of it into its states (the true error
    # shows it); what is left in the innovations, and the gate, still see it
    assert _turn_rms(no_lag.innovations) > 1.1 * base_turn
    assert no_lag.report["epochs_rejected_gate"] > 1.5 * fwd.report["epochs_rejected_gate"]
    assert _errors(no_lag.table, cal.truth)["vh"] > 5.0 * base["vh"]
    # lever arm off (the old average of the antennas): yaw rate x 4 m in the turns
    avg = run(antenna_lever_arm=False)
    assert _errors(avg.table, cal.truth)["vh"] > 1.8 * base["vh"]
    # accelerometer bias off: a vertical-velocity offset of a few cm/s (the paper's Fig. 7)
    no_ab = run(accel_bias=False, accel_cross_axis=False)
    d_off = abs(no_ab.innovations["innovation_d_ms"].mean())
    # with the biases modelled the vertical innovations' mean is a few mm/s at most
    assert d_off > 0.01 and abs(fwd.innovations["innovation_d_ms"].mean()) < 0.005
    assert _errors(no_ab.table, cal.truth)["vd"] > 2.0 * base["vd"]
    # gyro bias off: the heading drifts between the manoeuvres
    no_gb = run(gyro_bias=False, gyro_cross_axis=False)
    assert _errors(no_gb.table, cal.truth)["heading"] > 4.0 * base["heading"]


def test_attitude_fixes_tighten_heading(short):
    """Roll/heading fixes (here: truth + 0.01 deg noise, as filter 2 would give in steady
    flight) are used and bring the forward heading error under 0.03 deg."""
    tr, cfg = short.truth, short.state.config
    t = short.inputs.gps.t_s
    rng = np.random.default_rng(5)
    sig = np.deg2rad(0.01)
    fix = pd.DataFrame({
        "gps_time_s": t,
        "roll_rad": np.interp(t, tr.gps_time_s, tr.roll_rad) + sig * rng.standard_normal(t.size),
        "heading_rad": np.mod(np.interp(t, tr.gps_time_s, np.unwrap(tr.heading_rad))
                              + sig * rng.standard_normal(t.size), 2 * np.pi),
        "roll_std_rad": sig, "heading_std_rad": sig, "valid": True})
    res = filter1.run_filter1(short.inputs, cfg, fix)
    assert res.report["attitude_fixes_used"] > 0.9 * res.report["attitude_fixes_given"]
    err = _errors(res.table, tr)
    assert err["heading"] < 0.03 and err["roll"] < 0.03


def test_navigation_stage_products(short, monkeypatch):
    """The stage writes the 40 Hz product, the innovation table and the report (filter 2
    stubbed out here: its own tests cover it, and the stage must run without it)."""
    monkeypatch.setattr(stage, "_filter2",
                        lambda state, pass1, baseline_at=None: (None, "skipped in test"))
    st = FlightState(short.state.flight, short.state.config)
    stage.navigation_stage(st)
    nav = st.products["navigation"]
    assert list(nav.columns) == list(stage.PRODUCT_COLUMNS)
    assert np.all(np.isfinite(nav.to_numpy()))
    assert np.all(np.diff(nav["gps_time_s"]) > 0)
    assert np.median(np.diff(nav["gps_time_s"])) == pytest.approx(0.025, abs=1e-4)
    inn = st.residuals["filter1_innovations"]
    for col in ("gps_time_s", "innovation_n_ms", "innovation_e_ms", "innovation_d_ms",
                "predicted_std_n_ms", "predicted_std_e_ms", "predicted_std_d_ms", "nis",
                "roll_deg", "accel_ms2"):
        assert col in inn
    rep = st.report["navigation"]
    for key in ("gyro_bias_deg_h", "accel_bias_mg", "gps_lag_ms", "innovation_rms_ms",
                "extensions", "epochs_rejected_gate", "filter2"):
        assert key in rep
    assert rep["filter2"] == "skipped in test"
    err = _errors(nav, short.truth)
    assert err["vh"] < 0.03


def test_the_colour_factor_reads_the_long_run_variance_of_the_innovations():
    """White normalised innovations give a factor near 1; AR(1) ones with rho = 0.8 per
    0.2 s epoch widen a mean's variance by (1 + rho) / (1 - rho) = 9, a factor of 3.
    Tolerance: 6000 epochs in 10 s blocks read the ratio to about 12 %."""
    rng = np.random.default_rng(5)
    n = 6000
    t = np.arange(n) * 0.2

    def table(z):
        d = {"gps_time_s": t, "used": np.ones(n, bool)}
        for ax in "ned":
            d[f"innovation_{ax}_ms"], d[f"predicted_std_{ax}_ms"] = 0.05 * z, np.full(n, 0.05)
        return pd.DataFrame(d)

    white = rng.standard_normal(n)
    assert 0.9 < filter1.innovation_colour_factor(table(white)) < 1.15
    ar = np.zeros(n)
    for k in range(1, n):
        ar[k] = 0.8 * ar[k - 1] + rng.standard_normal()
    assert abs(filter1.innovation_colour_factor(table(ar)) - 3.0) < 0.4


def test_cross_axis_angles_are_compared_in_the_frame_the_filter_estimates_them_in():
    """Antennas declared 1 cm off across an 18 m baseline turn the filter's frame by 0.56
    mrad about x and z; the accelerometer triad's rotation about the baseline (y) is its
    pitch reference. In that frame the accelerometers' rotation about y vanishes, and a
    gyro triad aligned with the true body shows the frame's rotation in its pairs."""
    true_base = np.array([0.0, 18.0, 0.0])
    declared = true_base + np.array([0.01, 0.0, -0.01])
    accel = np.array([0.5, 2.0, 0.1, -0.3, 1.0, 0.2]) * 1e-3  # theta1, theta3: 1.5 about y
    delta = frames.imu_reference_rotation(true_base, declared, accel)
    assert np.allclose(delta, [0.01 / 18, 1.5e-3, 0.01 / 18])
    a = frames.cross_axis_in_rotated_frame(accel, delta)
    m = frames.cross_axis_matrix(a)
    assert abs(m[0, 2] - m[2, 0]) < 1e-12  # no rotation about y left
    g = frames.cross_axis_in_rotated_frame(np.zeros(6), delta)
    # pairs (psi1, psi2), (theta1, theta3), (phi2, phi3) each move by -delta about z, y, x
    assert np.allclose(g, -np.array([delta[2], delta[1], delta[2], delta[0], delta[1],
                                     delta[0]]))
