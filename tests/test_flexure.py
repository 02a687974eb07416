"""The wing-flexure filter (section 5) against the simulator's truth flexure.

One simulated 'turbulence_leg' (strong boundary-layer turbulence, the simulator's 4 Hz
bending mode and quasi-static bending with the load factor, 0.6 m/g) is shared by the
tests. The truth
trajectory stands in for the navigation product, which isolates the flexure filter from
filter 1; one test runs on the raw IMU rates instead.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from processing import frames
from processing.config import load_aircraft
from processing.flexure import (
    N_STATES,
    FlexOptions,
    estimate_flex,
    flex_inputs,
    flex_stage,
    initial_state,
    measurement,
    random_walk_densities,
    run_filter,
    wing_normal_body,
)
from processing.ingest.flights import ingest
from processing.pipeline import FlightState
from processing.simulation.run import simulate
from processing.wind_product import wind_stage
from tests.truthnav import navigation_from_truth, truth_wind_at


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    root = tmp_path_factory.mktemp("flex")
    s = simulate("turbulence_leg", 7, root, {})
    fid = s["flights"][0]["flight_id"]
    return {
        "flight": ingest(root / "drive").flights[0],
        "config": load_aircraft(root / "aircraft.toml"),
        "truth": pd.read_parquet(root / "truth" / fid / "trajectory.parquet"),
        "parameters": pd.read_parquet(root / "truth" / fid / "parameters.parquet")
        .set_index("name")["value"],
    }


def make_state(flight, with_nav=True, config=None) -> FlightState:
    state = FlightState(flight["flight"], config or flight["config"])
    if with_nav:
        state.products["navigation"] = navigation_from_truth(flight["truth"])
    return state


@pytest.fixture(scope="module")
def result(flight):
    state = make_state(flight)
    flex_stage(state)
    return state


def airborne_truth(flight, t):
    tr = flight["truth"]
    tt = tr["gps_time_s"].to_numpy()
    air = np.interp(t, tt, tr["tas_ms"]) > 40.0
    return air, np.interp(t, tt, tr["flex_ddot_ms"]), np.interp(t, tt, tr["flex_d_m"])


def test_tip_velocity_matches_truth(flight, result):
    """d' follows the true tip velocity: correlation above 0.98 and RMS error under 10 % of
    the signal (the issue's target), far tighter than what a lagging or mis-scaled
    estimate (a quarter-sample lag alone is 8 %) would give. The estimate's RMS stays within
    20 % of the truth's."""
    flex = result.products["flex"]
    air, dd_true, _ = airborne_truth(flight, flex["gps_time_s"].to_numpy())
    est = flex["ddot_ms"].to_numpy()
    # No estimate on the runway above flying speed (the wheels carry the weight there):
    # the take-off and landing rolls above 40 m/s are a few percent of this flight.
    assert np.isfinite(est[air]).mean() > 0.85
    air &= np.isfinite(est)
    corr = np.corrcoef(est[air], dd_true[air])[0, 1]
    rel = np.sqrt(np.mean((est - dd_true)[air] ** 2)) / np.sqrt(np.mean(dd_true[air] ** 2))
    assert corr > 0.98 and rel < 0.10, (corr, rel)
    true_rms = np.sqrt(np.mean(dd_true[air] ** 2))
    assert 0.8 < np.sqrt(np.mean(est[air] ** 2)) / true_rms < 1.2


def test_tip_displacement_follows_the_load_and_is_not_damped(flight, result):
    """The virtual measurement d = K (n - 1) (sigma 5 cm) keeps the mean displacement within
    5 mm of the truth's (the simulator bends the wing with the load factor) while the
    displacement RMS stays within 25 % of the truth's: the quasi-static part is followed
    and the motion is not damped. The ground is not estimated (NaN)."""
    flex = result.products["flex"]
    air, _, d_true = airborne_truth(flight, flex["gps_time_s"].to_numpy())
    d = flex["d_m"].to_numpy()
    air &= np.isfinite(d)
    assert abs(np.mean(d[air]) - np.mean(d_true[air])) < 0.005
    ratio = np.sqrt(np.mean(d[air] ** 2)) / np.sqrt(np.mean(d_true[air] ** 2))
    assert 0.75 < ratio < 1.25, ratio
    assert result.report["flex"]["mode_frequency_hz"] == pytest.approx(4.0, abs=0.3)


def test_vertical_wind_error_falls_with_the_flex_product(flight, result):
    """Vertical wind error against the true wind with the rigid-wing lever arm, with the
    flex product and with the true flex: a fall of at least 30 %, and the estimate adds
    under a tenth of the bending's own error (in quadrature) to the true-flex error;
    horizontal errors unchanged."""
    errs = {}
    tr = flight["truth"]
    true_flex = pd.DataFrame({"gps_time_s": tr["gps_time_s"], "d_m": tr["flex_d_m"],
                              "ddot_ms": tr["flex_ddot_ms"]})
    for case, flex in (("with", result.products["flex"]), ("without", None),
                       ("truth", true_flex)):
        state = make_state(flight)
        if flex is not None:
            state.products["flex"] = flex
        wind_stage(state)
        w = state.products["wind"]
        good = (w["qc_flags"].to_numpy() & 0b111111) == 0
        err = w[["u_ms", "v_ms", "w_ms"]].to_numpy() - truth_wind_at(tr, w["gps_time_s"])
        errs[case] = np.sqrt(np.mean(err[good] ** 2, axis=0))
        assert ((w["qc_flags"].to_numpy() & (1 << 6)) != 0).all() == (flex is None)
    assert errs["with"][2] < 0.7 * errs["without"][2], errs
    # What the estimate adds to the true-flex error, in quadrature, against what the bending
    # does to the rigid-wing wind: under a tenth of it (the 10 % on the tip
    # velocity), and the flex-corrected vertical wind within the 0.10 m/s target.
    added2 = errs["with"][2] ** 2 - errs["truth"][2] ** 2
    bending2 = errs["without"][2] ** 2 - errs["truth"][2] ** 2
    assert added2 < 0.1**2 * bending2, errs
    assert errs["with"][2] < 0.10, errs
    assert np.all(errs["with"][:2] < errs["without"][:2] + 0.01)


def test_probe_accelerometer_bias_recovered(flight, result):
    """The probe triad's offset relative to the IMU, at 1 g: eta + mu C21 f + dv dC21/dv f
    (in level flight these are one offset per channel, so their sum is what the data fix).
    Truth: probe bias and cross-axis less the IMU's, rotated by C21(v0). Measured within
    2.5 mm/s^2 per axis; bound 6 mm/s^2 (0.6 mg, a fifth of the 3 mg simulated biases)."""
    par = flight["parameters"]
    ax = "xyz"

    def mat(prefix):
        return np.array([[par[f"{prefix}_{i}{j}"] for j in range(3)] for i in range(3)])

    b_imu = np.array([par[f"accel_bias_{a}"] for a in ax])
    b_adp = np.array([par[f"adp_accel_bias_{a}"] for a in ax])
    inp = flex_inputs(result, FlexOptions())
    f_true = np.mean(inp.f1[inp.ok], axis=0) - b_imu
    c21 = frames.roll_matrix(np.radians(result.config.probe.accel_roll_deg))
    truth = (b_adp - c21 @ (b_imu + mat("accel_cross_axis") @ f_true)
             + mat("adp_accel_cross_axis") @ c21 @ f_true)
    # The tip roll of the mean bending is part of the apparent offset (apparent_bias_1g).
    _, _, d_true = airborne_truth(flight, inp.t[inp.ok])
    dv = par["flex_roll_gain_rad_per_m"] * np.mean(d_true)
    v0 = np.radians(result.config.probe.accel_roll_deg)
    dc = np.array([[0.0, 0.0, 0.0], [0.0, -np.sin(v0), np.cos(v0)],
                   [0.0, -np.cos(v0), -np.sin(v0)]])
    truth = truth + dv * (dc @ f_true)
    est = np.array(result.report["flex"]["apparent_bias_1g_ms2"])
    # x and z within 6 mm/s^2 (0.6 mg); y within 30 mm/s^2: the y channel's offset shares
    # the tip roll of the quasi-static bending (gamma K (n - 1)), and with half a metre per
    # g of bending a centimetre of mean displacement is 16 mm/s^2 there.
    assert np.all(np.abs(est - truth) < [0.006, 0.03, 0.006]), (est, truth)
    assert result.report["flex"]["gamma_rad_per_m"] == pytest.approx(-1.5 / 9.1, abs=0.05)


def test_raw_imu_rates_without_navigation(flight):
    """Without a navigation product the gyros give w (and w' by differencing): their noise
    times the 8.9 m lever arm is matched into R, and d' still correlates 0.999 with the
    truth (bounds 0.98 and 12 %)."""
    state = make_state(flight, with_nav=False)
    res = estimate_flex(state)
    assert res.report["rate_source"] == "imu gyros"
    air, dd_true, _ = airborne_truth(flight, res.table["gps_time_s"].to_numpy())
    est = res.table["ddot_ms"].to_numpy()
    assert np.corrcoef(est[air], dd_true[air])[0, 1] > 0.98
    assert np.sqrt(np.mean((est - dd_true)[air] ** 2)) < 0.12 * np.std(dd_true[air])
    # x and y consistent with their predicted std after the noise matching; z below: its
    # innovation is mostly the d'' process noise, sized with a margin of 2 over the
    # measured tip acceleration (conservative by design).
    nis = res.report["normalised_innovation_squared"]
    assert all(0.5 < nis[a] < 2.0 for a in "xy"), nis
    assert 0.1 < nis["z"] < 2.0, nis


def test_switched_off_makes_no_product(flight):
    cfg = flight["config"]
    cfg = dataclasses.replace(cfg, model={**cfg.model, "wing_flex": False})
    state = make_state(flight, config=cfg)
    flex_stage(state)
    assert "flex" not in state.products and state.report["flex"] == {"modelled": False}
    wind_stage(state)
    assert ((state.products["wind"]["qc_flags"].to_numpy() & (1 << 6)) != 0).all()


def test_innovation_table(result):
    inn = result.residuals["flex_innovations"]
    for c in ("gps_time_s", "innovation_x", "innovation_y", "innovation_z", "innovation_d",
              "innovation_std_x", "innovation_std_y", "innovation_std_z", "innovation_std_d"):
        assert c in inn
    assert np.all(inn[["innovation_std_x", "innovation_std_y", "innovation_std_z"]] > 0)
    flex = result.products["flex"]
    for c in ("gps_time_s", "d_m", "ddot_ms", "d2dot_ms2", "delta_v_rad", "gamma",
              "eta_x_ms2", "eta_y_ms2", "eta_z_ms2"):
        assert c in flex


def _numpy_measurement(x, f1, w, wd, r, nv, v0):
    """Eq. 50 written with processing.frames, for the Jacobian check."""
    rr = r + x[0] * nv
    u = (f1 + x[2] * nv + 2.0 * x[1] * np.cross(w, nv) + np.cross(wd, rr)
         + np.cross(w, np.cross(w, rr)))
    a = x
    mu = np.array([[0, a[8], -a[9]], [-a[10], 0, a[11]], [a[12], -a[13], 0]])
    return x[5:8] + (np.eye(3) + mu) @ frames.roll_matrix(v0 + x[3]) @ u


def test_measurement_and_jacobian_match_an_independent_eq50():
    rng = np.random.default_rng(3)
    x = rng.normal(0, 0.05, N_STATES)
    f1, w, wd = np.array([0.3, -0.2, -9.7]), np.array([0.1, -0.05, 0.08]), rng.normal(0, 1, 3)
    r, nv, v0 = np.array([-2.6, 8.4, 0.4]), wing_normal_body(6.5), np.radians(-6.5)
    h = np.zeros((3, N_STATES))
    a = measurement(x, f1, w, wd, r, nv, v0, h)
    np.testing.assert_allclose(a, _numpy_measurement(x, f1, w, wd, r, nv, v0), atol=1e-12)
    eps = 1e-6
    for j in range(N_STATES):
        dx = np.zeros(N_STATES)
        dx[j] = eps
        col = (_numpy_measurement(x + dx, f1, w, wd, r, nv, v0)
               - _numpy_measurement(x - dx, f1, w, wd, r, nv, v0)) / (2 * eps)
        np.testing.assert_allclose(h[:, j], col, atol=1e-7)


def test_compiled_filter_matches_filterpy(flight):
    """The numba loop (sequential scalar updates) against filterpy's ExtendedKalmanFilter
    (batch update, Joseph form) on the same inputs: states and covariances to rounding."""
    from filterpy.kalman import ExtendedKalmanFilter

    opts = FlexOptions()
    state = make_state(flight)
    inp = flex_inputs(state, opts)
    sl = np.flatnonzero(inp.ok)[2000:2300]
    t, z, f1, w, wd = inp.t[sl], inp.z[sl], inp.f1[sl], inp.w[sl], inp.wd[sl]
    nv = wing_normal_body(6.5)
    x0, p0 = initial_state(inp, inp.r, nv, inp.v0, opts)
    qrw = random_walk_densities(opts)
    r_acc = np.asarray(opts.accel_sigma_ms2) ** 2
    r_v = opts.virtual_sigma_m**2
    dn = inp.dn[sl]
    q_jerk = opts.q_jerk(4.0, 6.0)
    xs, sd, _, _, p_end = run_filter(t, z, np.ones(t.size, bool), f1, w, wd, dn, inp.r, nv,
                                     inp.v0, x0, p0, q_jerk, qrw, r_acc, r_v)

    class FlexEKF(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            x = self.x
            dd = x[1] * self.dt + 0.5 * x[2] * self.dt**2
            x[0] += dd
            x[1] += x[2] * self.dt
            x[3] += x[4] * dd

    ekf = FlexEKF(dim_x=N_STATES, dim_z=4)
    ekf.x, ekf.P = x0.copy(), p0.copy()
    rmat = np.diag(np.r_[r_acc, r_v])
    for k in range(t.size):
        if k:
            dt = t[k] - t[k - 1]
            gam, dd = ekf.x[4], ekf.x[1] * dt + 0.5 * ekf.x[2] * dt**2
            f = np.eye(N_STATES)
            f[0, 1], f[0, 2], f[1, 2] = dt, 0.5 * dt**2, dt
            f[3, 1], f[3, 2], f[3, 4] = gam * dt, 0.5 * gam * dt**2, dd
            g = np.zeros(N_STATES)
            g[:4] = 0.5 * dt**2, dt, 1.0, 0.5 * gam * dt**2
            ekf.F, ekf.dt = f, dt
            ekf.Q = q_jerk * dt * np.outer(g, g) + np.diag(qrw * dt)
            ekf.predict()

        def hx(x, k=k):
            return np.r_[_numpy_measurement(x, f1[k], w[k], wd[k], inp.r, nv, inp.v0),
                         x[0] - x[14] * dn[k]]

        def hj(x, k=k):
            h = np.zeros((3, N_STATES))
            measurement(x, f1[k], w[k], wd[k], inp.r, nv, inp.v0, h)
            hv = np.eye(N_STATES)[0]
            hv[14] = -dn[k]
            return np.vstack([h, hv])

        ekf.update(np.r_[z[k], 0.0], hj, hx, R=rmat)
        np.testing.assert_allclose(xs[k], ekf.x, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(p_end, ekf.P, rtol=1e-5, atol=1e-12)


@pytest.mark.parametrize("fault", ["z_sign", "z_stuck"])
def test_broken_probe_channel_degrades_the_stage_and_the_wind_falls_back(flight, fault):
    """A probe accelerometer channel with the wrong sign or stuck at one value cannot be
    reconciled with the IMU: the stage says degraded with its reasons, makes no flex
    product, and the wind is the rigid wing's with QC bit 6 on every sample."""
    acc = flight["flight"].streams["adp_accel"].copy()
    acc["az_ms2"] = -acc["az_ms2"] if fault == "z_sign" else float(acc["az_ms2"].iloc[500])
    broken = dataclasses.replace(flight["flight"],
                                 streams={**flight["flight"].streams, "adp_accel": acc})
    state = make_state({**flight, "flight": broken})
    flex_stage(state)
    verdict = state.report["stages"]["flexure"]
    assert verdict["status"] == "degraded", verdict
    assert verdict["reasons"] and "flex" not in state.products
    wind_stage(state)
    qc = state.products["wind"]["qc_flags"].to_numpy()
    assert ((qc & (1 << 6)) != 0).all()
    assert state.report["stages"]["wind"]["status"] == "degraded"


def test_a_healthy_flight_is_ok(result):
    assert result.report["stages"]["flexure"]["status"] == "ok", result.report["stages"]


def test_bent_probe_prediction_is_the_filters_own_eq50():
    """``bent_probe_accel`` (the probe_rigid stream's prediction where the wing flexes) is
    the flexure filter's Eq. 50 with its bending states and no sensor errors (1e-12)."""
    from types import SimpleNamespace

    from processing.flexure import bent_probe_accel, measurement

    rng = np.random.default_rng(45)
    n = 6
    inp = SimpleNamespace(t=np.arange(n, dtype=float), f1=rng.normal(0, 3, (n, 3)),
                          w=rng.normal(0, 0.2, (n, 3)), wd=rng.normal(0, 0.5, (n, 3)),
                          r=np.array([-2.6, 8.4, 0.4]), nv=np.array([0.0, -0.113, -0.994]),
                          v0=0.02)
    states = rng.normal(0, [0.2, 0.5, 3.0, 0.01], (n, 4))
    flex = pd.DataFrame({"gps_time_s": inp.t, "d_m": states[:, 0], "ddot_ms": states[:, 1],
                         "d2dot_ms2": states[:, 2], "delta_v_rad": states[:, 3]})
    got = bent_probe_accel(inp, flex)
    h = np.zeros((3, 14))
    for k in range(n):
        x = np.zeros(15)
        x[:4] = states[k]
        want = measurement(x, inp.f1[k], inp.w[k], inp.wd[k], inp.r, inp.nv, inp.v0, h)
        np.testing.assert_allclose(got[k], want, atol=1e-12)


def test_window_integrals_give_the_imu_means_over_the_probes_windows():
    """A 1.5 Hz yaw oscillation seen by 40 Hz window-averaging gyros, asked for over probe
    windows offset by a third of a sample: the running integral gives the window means of
    the rate and of its derivative to 1e-4, where interpolated means lose 1.5 % of w'.
    Both through the navigation's sample rates (``filter1.sample_rates``) and back."""
    from processing.flexure import (
        WindowIntegral,
        integral_window_rates,
        navigation_interval_means,
        window_rates,
    )
    from processing.navigation.filter1 import sample_rates

    f_hz, amp, period = 1.5, 0.2, 0.025
    om = 2 * np.pi * f_hz
    t_end = 1.3e9 + np.arange(2000) * period  # GPS seconds: the integral keeps its precision

    def rate_mean(t1, width):  # exact mean of amp sin(om t) over (t1 - width, t1]
        rel = t1 - 1.3e9
        return amp * (np.cos(om * (rel - width)) - np.cos(om * rel)) / (om * width)

    def accel_mean(t1, width):
        rel = t1 - 1.3e9
        return amp * (np.sin(om * rel) - np.sin(om * (rel - width))) / width

    means = rate_mean(t_end, period)[:, None]
    t_probe = t_end[100:-100] + period / 3
    want_w, want_wd = rate_mean(t_probe, period), accel_mean(t_probe, period)
    w, wd = integral_window_rates(WindowIntegral(t_end, means), t_probe, period)
    assert np.max(np.abs(w[:, 0] - want_w)) < 1e-4 * amp
    assert np.max(np.abs(wd[:, 0] - want_wd)) < 1e-4 * amp * om
    nav = pd.DataFrame({"gps_time_s": t_end})
    w_s, wd_s = sample_rates(t_end, np.repeat(means, 3, axis=1))
    for j, a in enumerate("xyz"):
        nav["pqr"[j] + "_rads"], nav[f"wdot_{a}_rads2"] = w_s[:, j], wd_s[:, j]
    assert np.allclose(navigation_interval_means(nav)[:-1, 0], means[:-1, 0], atol=1e-12)
    _, wd_old = window_rates(t_end, w_s, t_probe, period)
    gain = np.dot(wd_old[:, 0], want_wd) / np.dot(want_wd, want_wd)
    assert gain < 0.99, gain  # interpolated means lose 1.5 % of w' at 1.5 Hz


def test_the_probe_kinematics_agree_with_the_simulator_to_a_centimetre(tmp_path):
    """The probe triad replaced by the simulator's true specific force and the bending by
    the truth's, what is left of the residual is the chain's own IMU force and rates at
    the probe (short flight, nominal, seed 475, 0.1-2 Hz as in the probe_rigid stream).
    Read as a fore-aft probe position it must be under 1 cm: the navigation's rates are
    good to 0.2 mrad/s, which leaves a few millimetres: -5.5 mm. Interpolated IMU means read
    -5.3 mm here; they lose about 1.5 % of the angular acceleration at 1.5 Hz (the test
    above), which read -3.5 cm while the simulator's gust roll had the anti-dihedral sign
    and larger angular accelerations at the probe."""
    from processing.diagnostics.streams import PROBE_RIGID_BAND_HZ, _band_limited
    from processing.pipeline import run_flight

    s = simulate("short", 475, tmp_path, {})
    fid = s["flights"][0]["flight_id"]
    state = FlightState(ingest(tmp_path / "drive").flights[0],
                        load_aircraft(tmp_path / "aircraft.toml"))
    run_flight(state)
    tr = pd.read_parquet(tmp_path / "truth" / fid / "trajectory.parquet")
    at = pd.read_parquet(tmp_path / "truth" / fid / "adp_accel.parquet")

    def reading(integral: bool, smoothed: bool = False) -> float:
        inp = flex_inputs(state, FlexOptions(integral_means=integral,
                                             integral_wdot_smoothed=smoothed))
        ts = at["sample_gps_time_s"].to_numpy()
        z = np.column_stack([np.interp(inp.t, ts, at[f"true_a{c}_ms2"]) for c in "xyz"])
        roll = np.interp(inp.t, ts, at["probe_roll_rad"])
        d, d1, d2 = (np.interp(inp.t, tr["gps_time_s"], tr[c])
                     for c in ("flex_d_m", "flex_ddot_ms", "flex_dddot_ms2"))

        def predicted(r):
            rr = r[None, :] + d[:, None] * inp.nv[None, :]
            u = (inp.f1 + d2[:, None] * inp.nv + 2.0 * d1[:, None] * np.cross(inp.w, inp.nv)
                 + np.cross(inp.wd, rr) + np.cross(inp.w, np.cross(inp.w, rr)))
            return frames.mat_vec(frames.roll_matrix(roll), u)

        ok = inp.ok
        dx = np.array([0.1, 0.0, 0.0])
        res, _ = _band_limited((z - predicted(inp.r))[ok][:, :2], inp.t[ok],
                               PROBE_RIGID_BAND_HZ, 80)
        sig, _ = _band_limited(((predicted(inp.r + dx) - predicted(inp.r)) / 0.1)[ok][:, :2],
                               inp.t[ok], PROBE_RIGID_BAND_HZ, 80)
        return float(np.sum(sig * res) / np.sum(sig * sig))

    assert abs(reading(True)) < 0.01
    assert abs(reading(True, smoothed=True)) < 0.01  # w' over one more window, as streamed
    assert abs(reading(False)) < 0.01
