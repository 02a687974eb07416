"""The simulator's truth: kinematic consistency, scenario structure, atmosphere."""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import pytest
from scipy.integrate import solve_ivp
from scipy.signal import welch

from processing import frames
from processing.navigation import strapdown
from processing.simulation import trajectory
from processing.simulation.atmosphere import R_DRY_J_KGK, Atmosphere
from processing.simulation.scenarios import (
    DEFAULT_ORIGIN,
    SCENARIOS,
    default_start_gps_time_s,
    make_truth,
)
from processing.simulation.truth import TRUTH_COLUMNS

V_COLS = ["vn_ms", "ve_ms", "vd_ms"]
A_COLS = ["an_ms2", "ae_ms2", "ad_ms2"]
G_COLS = ["p_rads", "q_rads", "r_rads"]
F_COLS = ["fx_ms2", "fy_ms2", "fz_ms2"]
WNB_COLS = ["wnb_x_rads", "wnb_y_rads", "wnb_z_rads"]
WDOT_COLS = ["wdot_x_rads2", "wdot_y_rads2", "wdot_z_rads2"]


@pytest.fixture(scope="module")
def short200():
    return make_truth("short", 7, rate_hz=200.0)


@pytest.fixture(scope="module")
def calibration():
    return make_truth("calibration", 2)


@pytest.fixture(scope="module")
def turbulence():
    return make_truth("turbulence_leg", 4)


# ---------------------------------------------------------------------- helpers
def _elapsed(df: pd.DataFrame) -> np.ndarray:
    return df["gps_time_s"].to_numpy() - df["gps_time_s"].iloc[0]


def _c_nb(df: pd.DataFrame) -> np.ndarray:
    return frames.euler_to_dcm(
        df["roll_rad"].to_numpy(), df["pitch_rad"].to_numpy(), df["heading_rad"].to_numpy()
    )


def _interval_means(x: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Output-sample indices every ``step`` samples and trapezoid means over each interval."""
    idx = np.arange(0, (x.shape[0] - 1) // step * step + 1, step)
    w = np.ones(step + 1)
    w[[0, -1]] = 0.5
    w /= step
    out = np.zeros((idx.size, x.shape[1]))
    for i, wi in enumerate(w):
        out[1:] += wi * x[idx[:-1] + i]
    return idx, out


def _strapdown_errors(df: pd.DataFrame, step: int):
    """Integrate the truth's interval-mean gyro and specific force; errors against truth."""
    idx, gyro = _interval_means(df[G_COLS].to_numpy(), step)
    _, accel = _interval_means(df[F_COLS].to_numpy(), step)
    r0 = df.iloc[0]
    init = {
        "lat_rad": r0["lat_rad"],
        "lon_rad": r0["lon_rad"],
        "height_m": r0["height_m"],
        "v_ned": r0[V_COLS].to_numpy(float),
        "c_nb": _c_nb(df.iloc[:1])[0],
    }
    out = strapdown.integrate(_elapsed(df)[idx], gyro, accel, init)
    sub = df.iloc[idx]
    d = np.einsum("nji,njk->nik", _c_nb(sub), out["c_nb"])
    vee = np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]], -1)
    att_deg = np.rad2deg(np.arcsin(np.clip(0.5 * np.linalg.norm(vee, axis=1), 0, 1)))
    dv = out["v_ned"] - sub[V_COLS].to_numpy()
    m, n = frames.radii_of_curvature(sub["lat_rad"].to_numpy())
    dn = (out["lat_rad"] - sub["lat_rad"].to_numpy()) * m
    de = (out["lon_rad"] - sub["lon_rad"].to_numpy()) * n * np.cos(sub["lat_rad"].to_numpy())
    dh = out["height_m"] - sub["height_m"].to_numpy()
    return att_deg.max(), np.abs(dv).max(), np.hypot(dn, de).max(), np.abs(dh).max()


def _central_diff(x: np.ndarray, dt: float) -> np.ndarray:
    return (x[2:] - x[:-2]) / (2.0 * dt)


def _runs(mask: np.ndarray) -> list[slice]:
    """Contiguous True runs of a boolean array."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(int), [0]))))
    return [slice(a, b) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _slope(freq: np.ndarray, psd: np.ndarray, lo: float, hi: float) -> float:
    m = (freq > lo) & (freq < hi)
    return float(np.polyfit(np.log(freq[m]), np.log(psd[m]), 1)[0])


# ---------------------------------------------------------------------- contract
def test_table_contract_and_meta(short200):
    df = short200.table
    assert list(df.columns) == list(TRUTH_COLUMNS)
    assert all(df[c].dtype == np.float64 for c in TRUTH_COLUMNS if c != "phase")
    assert df["phase"].dtype == np.int8
    assert not df.isna().any().any()
    meta = short200.meta
    assert meta["origin"] == DEFAULT_ORIGIN
    assert meta["start_gps_time_s"] == default_start_gps_time_s(7) == df["gps_time_s"].iloc[0]
    assert meta["bank_class_deg"].shape == (len(df),)
    # GPS seconds near 1.46e9 resolve 2.4e-7 s in float64
    np.testing.assert_allclose(np.diff(df["gps_time_s"].to_numpy()), 1.0 / 200.0, atol=1e-6)
    assert np.rad2deg(df["lat_rad"].iloc[0]) == pytest.approx(DEFAULT_ORIGIN[0], abs=1e-12)
    assert df["height_m"].iloc[0] == pytest.approx(DEFAULT_ORIGIN[2], abs=1e-9)
    assert set(SCENARIOS) == {"calibration", "sonde_descent", "turbulence_leg", "long", "short"}


# ---------------------------------------------------------------------- (a) strapdown
def test_strapdown_reproduces_short_flight_at_40_hz(short200):
    """Perfect 40 Hz IMU (25 ms means of the 200 Hz truth) integrated over the whole flight.

    The residual comes from the trapezoid averaging and the one-interval algorithm (both
    O(dt^2)), well inside the tolerances. Tolerances 0.002 deg and
    0.005 m/s sit far below what any missing term produces over these 7 min: earth rate
    15 deg/h (1.7 deg), transport rate 100 m/s / R (0.2 deg), Coriolis 2 W v (3 m/s),
    a gravity error of 1e-5 g (0.04 m/s).
    """
    att_deg, dv, dpos, dh = _strapdown_errors(short200.table, step=5)
    assert att_deg < 0.002
    assert dv < 0.005
    assert dpos < 0.5
    assert dh < 0.5


def test_strapdown_reproduces_calibration_orbits_at_100_hz(calibration):
    """100 Hz truth (pair means) through take-off, legs, sideslips and all six orbits.

    25 min at 100 Hz: attitude < 0.002 deg; velocity < 0.02 m/s, looser than the short
    flight because the inertial vertical channel amplifies any residual with a ~570 s
    time constant.
    """
    df = calibration.table
    df = df[_elapsed(df) <= 1500.0]
    att_deg, dv, dpos, dh = _strapdown_errors(df, step=1)
    assert att_deg < 0.002
    assert dv < 0.02
    assert dpos < 10.0
    assert dh < 5.0


def test_derivative_columns_match_finite_differences(short200):
    """a = dv/dt, v_d = -dh/dt, w_nb from dC_nb/dt, wdot = dw_nb/dt, flex derivatives.

    Central differences at 200 Hz carry an O(dt^2 x third derivative) error, largest on the
    acceleration in gusts; the tolerances leave about a factor two over it and stay far
    below any sign or scale mistake.
    """
    df = short200.table
    dt = 1.0 / short200.rate_hz
    v = df[V_COLS].to_numpy()
    assert np.abs(_central_diff(v, dt) - df[A_COLS].to_numpy()[1:-1]).max() < 5e-3
    h = df["height_m"].to_numpy()
    assert np.abs(-_central_diff(h, dt) - v[1:-1, 2]).max() < 1e-4
    c = _c_nb(df)
    dc = (c[2:] - c[:-2]) / (2.0 * dt)
    skew = np.einsum("nji,njk->nik", c[1:-1], dc)  # C^T dC/dt = [w_nb x]
    w_fd = np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], -1)
    w_nb = df[WNB_COLS].to_numpy()
    assert np.abs(w_fd - w_nb[1:-1]).max() < 2e-4
    # The gust-driven attitude wobble has a rough third derivative: the bound is 5 % of
    # |wdot|, which reaches 0.4 rad/s^2.
    assert np.abs(_central_diff(w_nb, dt) - df[WDOT_COLS].to_numpy()[1:-1]).max() < 0.02
    d, dd = df["flex_d_m"].to_numpy(), df["flex_ddot_ms"].to_numpy()
    # At the 4 Hz mode the central difference is off by (w dt)^2 / 6 = 2.6e-3 (relative).
    assert np.abs(_central_diff(d, dt) - dd[1:-1]).max() < 5e-3 * np.abs(dd).max()
    ddd = df["flex_dddot_ms2"].to_numpy()
    assert np.abs(_central_diff(dd, dt) - ddd[1:-1]).max() < 2e-2 * np.abs(ddd).max()


def test_gyro_is_body_rate_plus_earth_and_transport_rate(short200):
    df = short200.table
    c = _c_nb(df)
    lat, h, v = df["lat_rad"].to_numpy(), df["height_m"].to_numpy(), df[V_COLS].to_numpy()
    w_in = frames.earth_rate_ned(lat) + frames.transport_rate_ned(lat, h, v)
    expect = df[WNB_COLS].to_numpy() + frames.mat_t_vec(c, w_in)
    np.testing.assert_allclose(df[G_COLS].to_numpy(), expect, atol=1e-15, rtol=0)


def test_flow_angles_rebuild_the_wind(calibration):
    """wind = v_n - C_nb TAS (1, tan b, tan a)/sqrt(1 + tan^2 a + tan^2 b) (airborne)."""
    df = calibration.table
    df = df[df["phase"].between(2, 7)]
    ta, tb = np.tan(df["alpha_rad"].to_numpy()), np.tan(df["beta_rad"].to_numpy())
    rel_b = np.stack([np.ones_like(ta), tb, ta], -1) / np.sqrt(1 + ta**2 + tb**2)[:, None]
    rel_b *= df["tas_ms"].to_numpy()[:, None]
    wind = df[V_COLS].to_numpy() - frames.mat_vec(_c_nb(df), rel_b)
    np.testing.assert_allclose(wind, df[["wind_n_ms", "wind_e_ms", "wind_d_ms"]], atol=1e-9)


# ---------------------------------------------------------------------- (b) at rest
def test_at_rest_specific_force_is_minus_g_and_gyro_is_earth_rate(short200):
    df = short200.table
    t = _elapsed(df)
    moving = (np.linalg.norm(df[V_COLS].to_numpy(), axis=1) > 1e-9) | (
        np.linalg.norm(df[A_COLS].to_numpy(), axis=1) > 1e-9
    )
    assert t[np.argmax(moving)] >= 60.0
    assert t[-1] - t[np.flatnonzero(moving)[-1]] >= 20.0
    rest = df[~moving]
    c = _c_nb(rest)
    lat, h = rest["lat_rad"].to_numpy(), rest["height_m"].to_numpy()
    f = rest[F_COLS].to_numpy()
    np.testing.assert_allclose(
        f, -frames.mat_t_vec(c, frames.gravity_ned(lat, h)), atol=1e-9, rtol=0
    )
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), frames.normal_gravity(lat, h), rtol=1e-12)
    g = float(frames.normal_gravity(lat[0], h[0]))
    assert np.abs(f - [0.0, 0.0, -g]).max() < 0.1  # ground attitude is within 0.5 deg of level
    gyro = rest[G_COLS].to_numpy()
    # w_nb at rest is the spline's rounding noise of constant angles (heading unwrapped over
    # several turns), ~1e-12 rad/s
    w_ie_b = frames.mat_t_vec(c, frames.earth_rate_ned(lat))
    np.testing.assert_allclose(gyro, w_ie_b, atol=1e-11, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(gyro, axis=1), frames.EARTH_RATE_RADS, atol=1e-11)


# ---------------------------------------------------------------------- (c) structure
def test_calibration_orbits_bank_classes(calibration):
    df, meta = calibration.table, calibration.meta
    classes = meta["bank_class_deg"]
    assert set(np.unique(classes)) == {0.0, 15.0, 30.0, 45.0, -15.0, -30.0, -45.0}
    assert np.flatnonzero(classes > 0).max() < np.flatnonzero(classes < 0).min()  # right first
    roll = np.rad2deg(df["roll_rad"].to_numpy())
    heading = np.rad2deg(np.unwrap(df["heading_rad"].to_numpy()))
    orbits = [s for s in meta["segments"] if s["phase"] == 5]
    assert [s["bank_class_deg"] for s in orbits] == [15.0, 30.0, 45.0, -15.0, -30.0, -45.0]
    for run in _runs(classes != 0.0):
        n = run.stop - run.start
        cls = classes[run.start]
        middle = slice(run.start + n // 4, run.stop - n // 4)
        assert np.median(roll[middle]) == pytest.approx(cls, abs=1.0)
        assert heading[run.stop - 1] - heading[run.start] == pytest.approx(
            np.sign(cls) * 360, abs=3
        )
        assert np.all(df["phase"].to_numpy()[run] == 5)


def test_calibration_speed_changes_sideslips_and_ground_speed(calibration):
    df, meta = calibration.table, calibration.meta
    phase = df["phase"].to_numpy()
    h, tas = df["height_m"].to_numpy(), df["tas_ms"].to_numpy()
    speed_runs = _runs(phase == 6)
    for run in speed_runs:
        assert np.abs(h[run] - np.median(h[run])).max() < 25.0
    block = np.concatenate([np.arange(r.start, r.stop) for r in speed_runs[-3:]])
    assert tas[block].min() < 72.0 and tas[block].max() > 98.0
    beta = np.rad2deg(df["beta_rad"].to_numpy())
    peaks = [beta[r][np.argmax(np.abs(beta[r]))] for r in _runs(phase == 4)]
    assert sorted(np.sign(peaks)) == [-1, -1, 1, 1]
    assert np.abs(np.abs(peaks) - 5.0).max() < 1.5
    gs = np.hypot(df["vn_ms"], df["ve_ms"]).to_numpy()
    first_fast = np.argmax(gs > 20.0)
    last_moving = np.flatnonzero(gs > 5.0)[-1]
    assert phase[first_fast] == 1 and gs[:first_fast].max() <= 20.0
    assert phase[last_moving] == 8
    airborne_min = (meta["events"]["touchdown_s"] - meta["events"]["liftoff_s"]) / 60.0
    assert 22.0 < airborne_min < 30.0
    assert {2, 3, 7, 9} <= set(np.unique(phase))
    assert phase[0] == 0 and phase[-1] == 0


def test_short_scenario_is_short(short200):
    meta = short200.meta
    airborne_min = (meta["events"]["touchdown_s"] - meta["events"]["liftoff_s"]) / 60.0
    assert 3.0 < airborne_min < 5.5
    assert set(np.unique(meta["bank_class_deg"])) == {0.0, 30.0}
    assert short200.table["height_m"].iloc[-1] == pytest.approx(DEFAULT_ORIGIN[2], abs=1e-6)


# ---------------------------------------------------------------------- (d) seeds
def test_same_seed_same_truth_other_seed_other_truth():
    a, b = make_truth("short", 5), make_truth("short", 5)
    pd.testing.assert_frame_equal(a.table, b.table, check_exact=True)
    np.testing.assert_array_equal(a.meta["bank_class_deg"], b.meta["bank_class_deg"])
    c = make_truth("short", 6)
    assert not np.allclose(a.table["heading_rad"].iloc[0], c.table["heading_rad"].iloc[0])
    assert c.meta["start_gps_time_s"] - a.meta["start_gps_time_s"] == 86400.0


# ---------------------------------------------------------------------- (e) atmosphere
def test_atmosphere_hydrostatic_and_profiles():
    atm = Atmosphere(11)
    h = np.arange(0.0, 12000.0, 10.0)
    dlnp = np.gradient(np.log(atm.pressure_pa(h)), h)
    expect = -atm.gravity_ms2(h) / (R_DRY_J_KGK * atm.virtual_temperature_k(h))
    np.testing.assert_allclose(dlnp[1:-1], expect[1:-1], rtol=1e-4)
    assert 20.0 < atm.temperature_k(0.0) - 273.15 < 30.0
    assert 1000e2 < atm.pressure_pa(0.0) < 1020e2
    base, depth = atm.inversion_base_m, atm.inversion_depth_m
    assert 1200.0 < base < 1700.0
    assert atm.temperature_k(base + depth) - atm.temperature_k(base) == pytest.approx(3.0, abs=0.05)
    lapse = (atm.temperature_k(200.0) - atm.temperature_k(1000.0)) / 0.8
    assert lapse == pytest.approx(6.5, abs=0.01)  # K/km below the inversion
    assert atm.rh_pct(base + depth + 100) < atm.rh_pct(base - 100) - 20.0
    w = atm.mean_wind_ned([0.0, 3000.0])
    assert np.hypot(*w[0, :2]) == pytest.approx(5.0, abs=1.01)
    assert np.hypot(*w[1, :2]) == pytest.approx(15.0, abs=2.01)
    snd = atm.sounding_profile(top_m=12000, step_m=50)
    assert list(snd.columns) == [
        "height_m",
        "pressure_hpa",
        "temperature_c",
        "dewpoint_c",
        "rh_pct",
        "wind_dir_deg",
        "wind_speed_ms",
    ]
    assert len(snd) == 241 and snd["height_m"].iloc[-1] == 12000.0
    assert np.all(np.diff(snd["pressure_hpa"]) < 0) and np.all(
        snd["dewpoint_c"] <= snd["temperature_c"]
    )
    veer = snd.set_index("height_m")["wind_dir_deg"]
    assert 30.0 <= (veer[3000.0] - veer[0.0]) % 360.0 <= 40.0
    assert atm.turbulence_sigma_ms(300.0) > 3.0 * atm.turbulence_sigma_ms(3000.0)


def test_turbulence_field_spectrum_slope():
    """Unit-variance fields, -5/3 slope in the inertial range (wavelength 6-125 m)."""
    field = Atmosphere(4).turbulence_field(2.0**19)
    for comp in field:
        assert comp.var() == pytest.approx(1.0)
        k, psd = welch(comp, fs=2.0 * np.pi, nperseg=8192)  # 1 m spacing: k in rad/m
        assert _slope(k, psd, 0.05, 1.0) == pytest.approx(-5.0 / 3.0, abs=0.2)


def test_turbulence_leg_wind_spectrum_and_flexure(turbulence):
    """Along the 5 min leg: wind spectra fall as -5/3 (0.5-8 Hz), flexure as specified."""
    df = turbulence.table
    leg = df[df["phase"] == 3]
    for col in ("wind_n_ms", "wind_e_ms", "wind_d_ms"):
        f, psd = welch(leg[col].to_numpy() - leg[col].mean(), fs=turbulence.rate_hz, nperseg=4096)
        assert _slope(f, psd, 0.5, 8.0) == pytest.approx(-5.0 / 3.0, abs=0.2)
        assert 0.7 < leg[col].std() < 1.3  # sigma 1 m/s below the inversion
    # the wing bends 0.6 m per g of load; in this turbulence its tip moves at tenths of m/s
    assert 0.2 < leg["flex_ddot_ms"].std() < 0.6
    assert abs(leg["flex_d_m"].mean()) < 0.01
    assert np.abs(df["height_m"][df["phase"] == 3] - 410.0).max() < 25.0


def test_flexure_is_the_exact_ode_solution():
    """First-order-hold discretisation against an adaptive ODE solver, random input."""
    rate = 100.0
    u = np.random.default_rng(1).normal(0.0, 0.1, 300)
    u[:5] = 0.0
    t = np.arange(u.size) / rate
    d, dd, ddd = trajectory.flexure_response(u, rate, 4.0, 0.04, 0.2)
    w = 2 * np.pi * 4.0

    def rhs(tt, x):
        return [x[1], w * w * 0.2 * np.interp(tt, t, u) - 2 * 0.04 * w * x[1] - w * w * x[0]]

    sol = solve_ivp(rhs, (0, t[-1]), [0.0, 0.0], t_eval=t, rtol=1e-11, atol=1e-13, max_step=1e-3)
    np.testing.assert_allclose(d, sol.y[0], atol=1e-9)
    np.testing.assert_allclose(dd, sol.y[1], atol=1e-7)
    np.testing.assert_allclose(
        ddd, [rhs(tt, x)[1] for tt, x in zip(t, sol.y.T, strict=True)], atol=1e-5
    )


# ---------------------------------------------------------------------- long
@pytest.mark.slow
def test_long_flight_builds_fast():
    start = time.perf_counter()
    truth = make_truth("long", 1)
    elapsed = time.perf_counter() - start
    df = truth.table
    assert elapsed < 60.0
    assert _elapsed(df)[-1] == pytest.approx(4 * 3600.0, abs=1.0)
    assert set(np.unique(df["phase"])) == set(range(10))
    assert df["height_m"].max() > 3000.0


def test_sonde_descent_profile():
    """Climb to about 3 km, level, slant descent at about 5 m/s (20 Hz is enough here)."""
    df = make_truth("sonde_descent", 3, rate_hz=20.0).table
    h, vd = df["height_m"].to_numpy(), df["vd_ms"].to_numpy()
    assert 2950.0 < h.max() < 3100.0
    descent = df["phase"].to_numpy() == 7
    assert np.median(vd[descent]) == pytest.approx(5.0, abs=0.2)
    assert descent.sum() / 20.0 > 400.0


def test_the_aircraft_rolls_away_from_a_lateral_gust_and_turns_its_nose_into_the_air():
    """Signs of the simulated attitude response to gusts, as a stable aircraft gives them:
    a gust to starboard brings the air from port, the port wing (leading the sideslip)
    gains lift and the aircraft rolls right (dihedral, C_l_beta < 0) while its nose turns to
    port, into the air (C_n_beta > 0); an updraft pitches the nose down (C_m_alpha < 0)."""
    from types import SimpleNamespace

    rate = 20.0
    n = int(1200 * rate)
    tas = np.full(n, 100.0)
    c = SimpleNamespace(path_m=np.cumsum(tas) / rate, height_cmd=np.full(n, 500.0),
                        track=np.zeros(n), tas=tas, air=np.ones(n))
    atm = Atmosphere(seed=3)
    gust = atm.turbulence_along_path(c.path_m, c.height_cmd)
    _, _, wobble = trajectory._gust_responses(c, atm, trajectory.AircraftModel(), rate)
    r = [np.corrcoef(wobble[:, k], gust[:, j])[0, 1] for k, j in ((0, 1), (1, 2), (2, 1))]
    assert r[0] > 0.5, f"roll with the gust to starboard: r = {r[0]:+.2f}"
    assert r[1] < -0.5, f"pitch with the updraft: r = {r[1]:+.2f}"
    assert r[2] < -0.5, f"heading with the gust to starboard: r = {r[2]:+.2f}"
