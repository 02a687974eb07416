"""Sensor models of the simulator against an analytic truth.

The truth here is built in closed form (no trajectory module): 180 s of level flight, a 10 s
roll-in to 30 deg bank with a smooth tan(bank) ramp, then a steady coordinated turn, on the
rotating WGS-84 earth, with a 4 Hz wing flexure.  Every quantity is a function of time, so the
tests evaluate expected sensor outputs exactly (window means by Gauss-Legendre quadrature).
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from processing import airdata, frames
from processing.simulation import sensors
from processing.simulation.constellation import wing_up_normals_body
from processing.simulation.effects import (
    EFFECTS,
    REFERENCE_INSTALLATION,
    SensorConfig,
    declared_aircraft,
)
from processing.simulation.truth import TRUTH_COLUMNS, Truth

T0 = 1_300_000_000.0  # GPS seconds, a whole second so GPS epochs fall on truth samples
RATE_HZ = 100.0
DURATION_S = 300.0
LEVEL_END_S, ROLL_IN_S = 180.0, 10.0
TURN_START_S = LEVEL_END_S + ROLL_IN_S
V_MS = 100.0
PITCH = np.deg2rad(2.0)
HEADING0 = np.deg2rad(30.0)
TAN_BANK = np.tan(np.deg2rad(30.0))
LAT0, LON0, H0 = np.deg2rad(22.3), np.deg2rad(113.9), 1500.0
WIND = np.array([3.0, -4.0, 0.0])
FLEX_AMP_M, FLEX_HZ = 0.01, 4.0
G_TURN = 9.79


def _bank_ramp(s):
    """Fraction of the final tan(bank), its first two derivatives and its integral.

    A 7th-order smooth step (zero first to third derivatives at both ends), so the rates are
    smooth enough for the 100 Hz truth to carry them (s = t - T0, seconds).
    """
    u = np.clip((s - LEVEL_END_S) / ROLL_IN_S, 0.0, 1.0)
    r = 35 * u**4 - 84 * u**5 + 70 * u**6 - 20 * u**7
    rd = (140 * u**3 - 420 * u**4 + 420 * u**5 - 140 * u**6) / ROLL_IN_S
    rdd = (420 * u**2 - 1680 * u**3 + 2100 * u**4 - 840 * u**5) / ROLL_IN_S**2
    ri = ROLL_IN_S * (7 * u**5 - 14 * u**6 + 10 * u**7 - 2.5 * u**8)
    ri = ri + np.maximum(s - TURN_START_S, 0.0)
    return r, rd, rdd, ri


def _heading(s):
    return HEADING0 + G_TURN / V_MS * TAN_BANK * _bank_ramp(s)[3]


_FINE_S = np.linspace(-1.0, DURATION_S + 1.0, 200_001)
_FINE_NE = np.column_stack(
    [
        np.r_[0.0, np.cumsum(np.diff(_FINE_S) * 0.5 * (c[1:] + c[:-1]))]
        for c in (V_MS * np.cos(_heading(_FINE_S)), V_MS * np.sin(_heading(_FINE_S)))
    ]
)


def _track(s):
    """North and east distance flown (m) since s = -1 s."""
    return np.interp(s, _FINE_S, _FINE_NE[:, 0]), np.interp(s, _FINE_S, _FINE_NE[:, 1])


def analytic(t):
    """Every truth quantity at GPS times t (closed form)."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    s = t - T0
    r, rd, rdd, ri = _bank_ramp(s)
    tb, tbd, tbdd = TAN_BANK * r, TAN_BANK * rd, TAN_BANK * rdd
    roll = np.arctan(tb)
    roll_d = tbd / (1.0 + tb**2)
    roll_dd = tbdd / (1.0 + tb**2) - 2.0 * tb * tbd**2 / (1.0 + tb**2) ** 2
    c_turn = G_TURN / V_MS
    hdg = HEADING0 + c_turn * TAN_BANK * ri
    hdg_d = c_turn * tb
    hdg_dd = c_turn * tbd
    pitch = np.full_like(s, PITCH)
    v = V_MS * np.column_stack([np.cos(hdg), np.sin(hdg), np.zeros_like(s)])
    a = V_MS * hdg_d[:, None] * np.column_stack([-np.sin(hdg), np.cos(hdg), np.zeros_like(s)])
    cp, sp = np.cos(PITCH), np.sin(PITCH)
    sr, cr = np.sin(roll), np.cos(roll)
    w_nb = np.column_stack([roll_d - hdg_d * sp, hdg_d * cp * sr, hdg_d * cp * cr])
    wdot = np.column_stack(
        [
            roll_dd - hdg_dd * sp,
            hdg_dd * cp * sr + hdg_d * cp * cr * roll_d,
            hdg_dd * cp * cr - hdg_d * cp * sr * roll_d,
        ]
    )
    # Position from a fine trapezoid table of the ground track (the sensors need it only for
    # gravity, earth rate and satellite geometry, so its small integration error is harmless).
    north, east = _track(s)
    m, n = frames.radii_of_curvature(LAT0)
    lat = LAT0 + north / (m + H0)
    lon = LON0 + east / ((n + H0) * np.cos(LAT0))
    h = np.full_like(s, H0)
    c_nb = frames.euler_to_dcm(roll, pitch, hdg)
    w_ie = frames.earth_rate_ned(lat)
    w_en = frames.transport_rate_ned(lat, h, v)
    w_ib = w_nb + frames.mat_t_vec(c_nb, w_ie + w_en)
    g_n = frames.gravity_ned(lat, h)
    f = frames.mat_t_vec(c_nb, a + np.cross(2.0 * w_ie + w_en, v) - g_n)
    om = 2.0 * np.pi * FLEX_HZ
    d = FLEX_AMP_M * np.sin(om * s)
    dd = FLEX_AMP_M * om * np.cos(om * s)
    ddd = -FLEX_AMP_M * om**2 * np.sin(om * s)
    air_b = frames.mat_t_vec(c_nb, v - WIND)
    return {
        "t": t,
        "c_nb": c_nb,
        "roll": roll,
        "pitch": pitch,
        "heading": np.mod(hdg, 2.0 * np.pi),
        "v": v,
        "a": a,
        "w_nb": w_nb,
        "w_ib": w_ib,
        "wdot": wdot,
        "f": f,
        "lat": lat,
        "lon": lon,
        "h": h,
        "d": d,
        "dd": dd,
        "ddd": ddd,
        "air_b": air_b,
    }


def make_test_truth() -> Truth:
    """The analytic flight as a Truth table at 100 Hz."""
    t = T0 + np.arange(int(DURATION_S * RATE_HZ) + 1) / RATE_HZ
    x = analytic(t)
    air = x["air_b"]
    n = t.size
    cols = {
        "gps_time_s": t,
        "lat_rad": x["lat"],
        "lon_rad": x["lon"],
        "height_m": x["h"],
        "vn_ms": x["v"][:, 0],
        "ve_ms": x["v"][:, 1],
        "vd_ms": x["v"][:, 2],
        "an_ms2": x["a"][:, 0],
        "ae_ms2": x["a"][:, 1],
        "ad_ms2": x["a"][:, 2],
        "roll_rad": x["roll"],
        "pitch_rad": x["pitch"],
        "heading_rad": x["heading"],
        "wnb_x_rads": x["w_nb"][:, 0],
        "wnb_y_rads": x["w_nb"][:, 1],
        "wnb_z_rads": x["w_nb"][:, 2],
        "p_rads": x["w_ib"][:, 0],
        "q_rads": x["w_ib"][:, 1],
        "r_rads": x["w_ib"][:, 2],
        "wdot_x_rads2": x["wdot"][:, 0],
        "wdot_y_rads2": x["wdot"][:, 1],
        "wdot_z_rads2": x["wdot"][:, 2],
        "fx_ms2": x["f"][:, 0],
        "fy_ms2": x["f"][:, 1],
        "fz_ms2": x["f"][:, 2],
        "wind_n_ms": np.full(n, WIND[0]),
        "wind_e_ms": np.full(n, WIND[1]),
        "wind_d_ms": np.full(n, WIND[2]),
        "static_pressure_pa": np.full(n, 85000.0),
        "static_temperature_k": np.full(n, 283.15),
        "rh_pct": np.full(n, 60.0),
        "tas_ms": np.linalg.norm(air, axis=1),
        "alpha_rad": np.arctan2(air[:, 2], air[:, 0]),
        "beta_rad": np.arctan2(air[:, 1], air[:, 0]),
        "flex_d_m": x["d"],
        "flex_ddot_ms": x["dd"],
        "flex_dddot_ms2": x["ddd"],
        "phase": np.where(t - T0 < LEVEL_END_S, 3.0, 5.0),
    }
    table = pd.DataFrame(cols)
    assert list(table.columns) == list(TRUTH_COLUMNS)
    return Truth(table=table, rate_hz=RATE_HZ, scenario="analytic", seed=1)


@pytest.fixture(scope="module")
def truth() -> Truth:
    return make_test_truth()


@pytest.fixture(scope="module")
def perfect(truth):
    return sensors.simulate_sensors(truth, SensorConfig.perfect(seed=3))


def _with(cfg: SensorConfig, **effects) -> SensorConfig:
    """A noise-free config with only the named effects on (others off)."""
    mags = {name: 0.0 for name in EFFECTS}
    mags.update(effects)
    return SensorConfig.from_effects(mags, cfg.seed, noise_scale=0.0)


def window_mean_exact(fun, t_end, width, nodes=8):
    """Mean of fun over [t_end - width, t_end] by Gauss-Legendre quadrature."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    acc = 0.0
    for xi, wi in zip(x, w, strict=True):
        acc = acc + wi * fun(t_end - width / 2.0 + xi * width / 2.0)
    return acc / 2.0


def _turn(t):
    return (t - T0 > TURN_START_S + 1.0) & (t - T0 < DURATION_S - 1.0)


def _level(t):
    return (t - T0 > 5.0) & (t - T0 < LEVEL_END_S - 1.0)


def _antenna_velocity(t, r_b, n_b, flex_gain=1.0):
    x = analytic(t)
    rel = np.cross(x["w_nb"], r_b[None, :] + flex_gain * x["d"][:, None] * n_b[None, :])
    rel += flex_gain * x["dd"][:, None] * n_b[None, :]
    return x["v"] + frames.mat_vec(x["c_nb"], rel)


def _probe_air(t, cfg):
    x = analytic(t)
    n_s = wing_up_normals_body(cfg.dihedral_deg)[1]
    r = cfg.probe_pos_m[None, :] + cfg.flex_gain * x["d"][:, None] * n_s[None, :]
    rel = np.cross(x["w_nb"], r) + cfg.flex_gain * x["dd"][:, None] * n_s[None, :]
    return frames.mat_t_vec(x["c_nb"], x["v"] + frames.mat_vec(x["c_nb"], rel) - WIND)


# ------------------------------------------------------------------------------- IMU


def test_perfect_imu_reproduces_truth(perfect):
    """Perfect sensors report the 25 ms mean of the true w_ib and f.

    Tolerance 1e-6 of the signal's peak: the only error is the cubic-spline integral of the
    100 Hz truth, O(h^4) of smooth signals (~1e-10 here); the rest is rounding.
    """
    rate, accel = perfect.messages["IMU_RATE"], perfect.messages["IMU_ACCEL"]
    t = rate["bus_time_s"].to_numpy() - sensors.FRAME_GAP_S
    assert np.allclose(np.diff(t), 0.025, atol=1e-9)
    sel = (t - T0 > 0.1) & (t - T0 < DURATION_S - 0.1)
    t = t[sel]
    want_w = np.rad2deg(window_mean_exact(lambda s: analytic(s)["w_ib"], t, 0.025))
    want_f = window_mean_exact(lambda s: analytic(s)["f"], t, 0.025)
    got_w = rate[["P", "Q", "R"]].to_numpy()[sel]
    got_f = accel[["ax", "ay", "az"]].to_numpy()[sel]
    assert np.max(np.abs(got_w - want_w)) <= 1e-6 * np.max(np.abs(want_w))
    assert np.max(np.abs(got_f - want_f)) <= 1e-6 * np.max(np.abs(want_f))
    # In the steady turn the yaw rate is the coordinated-turn rate g tan(bank)/V.
    turn = _turn(t)
    r_turn = np.deg2rad(got_w[turn, 2])
    expected_r = G_TURN * TAN_BANK / V_MS * np.cos(PITCH) * np.cos(np.arctan(TAN_BANK))
    assert np.allclose(r_turn, expected_r, atol=1e-4)  # earth + transport rate < 1e-4 rad/s


def test_imu_bias_and_cross_axis(truth, perfect):
    """Eqs. 14, 25-26: measured - perfect = bias + M x (exact up to 1e-9, rounding)."""
    cfg = _with(SensorConfig(seed=3), gyro_bias=100.0, gyro_cross_axis=5.0)
    cfg = replace(cfg, gyro_drift_sigma_rads=0.0)
    cfg_a = _with(SensorConfig(seed=3), accel_bias=10.0, accel_cross_axis=5.0)
    got = sensors.simulate_sensors(truth, cfg).messages["IMU_RATE"][["P", "Q", "R"]].to_numpy()
    got_a = sensors.simulate_sensors(truth, cfg_a).messages["IMU_ACCEL"]
    base = perfect.messages["IMU_RATE"][["P", "Q", "R"]].to_numpy()
    base_a = perfect.messages["IMU_ACCEL"][["ax", "ay", "az"]].to_numpy()
    w = np.deg2rad(base)
    want = np.rad2deg(w + cfg.gyro_bias_rads + w @ cfg.gyro_cross_axis.T)
    assert np.max(np.abs(got - want)) < 1e-9
    want_a = base_a + cfg_a.accel_bias_ms2 + base_a @ cfg_a.accel_cross_axis.T
    assert np.max(np.abs(got_a[["ax", "ay", "az"]].to_numpy() - want_a)) < 1e-9
    # The magnitudes are the per-axis 1-sigma scales: 100 deg/h and 10 mg.
    assert 0.0 < np.max(np.abs(cfg.gyro_bias_rads)) < 4 * 100 * np.pi / 180 / 3600
    assert 0.0 < np.max(np.abs(cfg_a.accel_bias_ms2)) < 4 * 10 * 9.80665e-3


# ------------------------------------------------------------------------------- GPS


@pytest.mark.parametrize("flex_gain,lever_error", [(1.0, 0.0), (0.0, 0.0), (1.0, 0.5)])
def test_antenna_velocity_steady_turn(truth, flex_gain, lever_error):
    """GPS velocity = v + C_nb (w x (r + d n) + d' n) with the TRUE antenna position.

    No lag, no noise.  Tolerance 1e-6 m/s: the epochs fall on truth samples, where the
    spline interpolates exactly; the rest is rounding.
    """
    cfg = _with(SensorConfig(seed=3), wing_flex=flex_gain, antenna_lever_arm=lever_error)
    out = sensors.simulate_sensors(truth, cfg)
    ref = REFERENCE_INSTALLATION
    n_port, n_stbd = wing_up_normals_body(ref["dihedral_deg"])
    ant = out.truth_extra["gps_antennas"]
    for board, r_decl, n_b in ((1, ref["gps1_m"], n_port), (2, ref["gps2_m"], n_stbd)):
        vel = out.messages[f"GPS{board}_VEL"][["vn", "ve", "vd"]].to_numpy()
        te = ant.loc[ant["board"] == board, "epoch_gps_time_s"].to_numpy()
        r_true = np.array(r_decl) + np.array([lever_error, 0.0, 0.0])
        want = _antenna_velocity(te, r_true, n_b, flex_gain)
        sel = _turn(te)
        assert sel.sum() > 400
        assert np.max(np.abs(vel[sel] - want[sel])) < 1e-6
        # The lever arm is really there: 9 m at the turn's yaw rate is ~0.5 m/s.
        imu_v = analytic(te[sel])["v"]
        assert np.max(np.abs(vel[sel] - imu_v)) > 0.3


def test_gps_lag_shifts_velocity_by_lag_times_acceleration(truth):
    """The reported velocity is the antenna's velocity at epoch - lag(t).

    Exact check: 5e-6 m/s (epoch - lag is off the truth grid: cubic-spline interpolation of
    the flex-free antenna velocity, largest in the roll-in where the rates change fastest).
    First-order check: the shift equals -lag * a_ant within 0.5 * lag_max^2 * |jerk|
    = 0.5 * 0.12^2 * V (g tan30 / V)^2 < 3e-3 m/s.
    """
    cfg = _with(SensorConfig(seed=5), gps_lag=70.0)
    out = sensors.simulate_sensors(truth, cfg)
    lag = out.truth_extra["gps_lag"]
    te, lag_s = lag["epoch_gps_time_s"].to_numpy(), lag["lag_s"].to_numpy()
    assert 0.040 - 1e-12 <= lag_s.min() and lag_s.max() <= 0.120 + 1e-12
    assert abs(lag_s.mean() - 0.070) < 0.02
    assert np.std(lag_s) > 0.003  # it wanders
    r1 = np.array(REFERENCE_INSTALLATION["gps1_m"])
    n_port = wing_up_normals_body(6.5)[0]
    vel = out.messages["GPS1_VEL"][["vn", "ve", "vd"]].to_numpy()
    want = _antenna_velocity(te - lag_s, r1, n_port, flex_gain=0.0)
    assert np.max(np.abs(vel - want)) < 5e-6
    sel = _turn(te)
    eps = 1e-3
    acc = (
        _antenna_velocity(te + eps, r1, n_port, 0.0) - _antenna_velocity(te - eps, r1, n_port, 0.0)
    ) / (2 * eps)
    shift = vel - _antenna_velocity(te, r1, n_port, 0.0)
    assert np.max(np.abs(shift[sel] + lag_s[sel, None] * acc[sel])) < 3e-3
    assert np.max(np.abs(shift[sel])) > 0.2  # 70 ms x 5.7 m/s^2 is 0.4 m/s


def _phase_table(out, board):
    sv = out.messages[f"GPS{board}_SV"].reset_index(drop=True)
    ph = out.messages[f"GPS{board}_PHASE"].reset_index(drop=True)
    extra = out.truth_extra["gps_phase"]
    extra = extra[extra["board"] == board].reset_index(drop=True)
    tab = pd.DataFrame(
        {
            "epoch": extra["epoch_gps_time_s"],
            "prn": ph["prn"].astype(int),
            "phase": ph["phase"],
            "lock": ph["lock_count"],
            "los_n": sv["los_n"],
            "los_e": sv["los_e"],
            "los_d": sv["los_d"],
        }
    )
    clock = out.truth_extra["gps_clock"]
    clock = clock[clock["board"] == board].set_index("epoch_gps_time_s")["clock_cycles"]
    tab["clock"] = clock.loc[tab["epoch"].to_numpy()].to_numpy()
    return tab


def _single_difference_residual(out):
    """(SD - clock difference - s.d/lambda) per common (epoch, prn), in cycles."""
    t1, t2 = _phase_table(out, 1), _phase_table(out, 2)
    m = t1.merge(t2, on=["epoch", "prn"], suffixes=("1", "2"))
    x = analytic(m["epoch"].to_numpy())
    ref = REFERENCE_INSTALLATION
    n_port, n_stbd = wing_up_normals_body(ref["dihedral_deg"])
    base_b = np.array(ref["gps2_m"]) - np.array(ref["gps1_m"])
    base_b = base_b[None, :] + x["d"][:, None] * (n_stbd - n_port)[None, :]
    d_ned = frames.mat_vec(x["c_nb"], base_b)
    s = m[["los_n1", "los_e1", "los_d1"]].to_numpy()
    geo = np.sum(s * d_ned, axis=1) / frames.L1_WAVELENGTH_M
    res = (m["phase2"] - m["phase1"]) - (m["clock2"] - m["clock1"]) - geo
    return m, res.to_numpy()


def test_carrier_single_difference_is_geometry_modulo_integers(truth):
    """phi2 - phi1 - (clock2 - clock1) = s.d / lambda + integer (Eqs. 15-17).

    Noise-free with cycle slips on (slips are integers too).  Tolerance 1e-3 cycle: the plane
    wave of Eq. 15 differs from the exact ranges by |d|^2 / (2 rho) ~ 1e-5 m, and the line of
    sight is taken at the IMU.
    """
    cfg = _with(SensorConfig(seed=7), wing_flex=1.0, cycle_slips=30.0)
    out = sensors.simulate_sensors(truth, cfg)
    m, res = _single_difference_residual(out)
    assert len(m) > 1000
    frac = res - np.round(res)
    assert np.max(np.abs(frac)) < 1e-3
    ph = out.messages["GPS1_PHASE"]["phase"]
    assert ph.min() >= 0.0 and ph.max() < 2.0**24
    # With 3 mm per antenna the single-difference scatter is sqrt(2) * 3 mm / lambda.
    noisy = sensors.simulate_sensors(truth, replace(cfg, phase_noise_m=0.003))
    _, res_n = _single_difference_residual(noisy)
    sd = np.std(res_n - np.round(res_n))
    assert 0.018 < sd < 0.027


def test_lock_count_ambiguities_and_slips(truth):
    """Within one lock the integer is constant unless an undetected slip (no lock-count
    change) occurs; wing masking in the turn costs satellites and bumps the lock count."""
    cfg = _with(SensorConfig(seed=7), cycle_slips=20.0)
    out = sensors.simulate_sensors(truth, cfg)
    slips = out.truth_extra["cycle_slips"]
    assert len(slips) > 0
    assert np.all(slips["epoch_gps_time_s"] - T0 > LEVEL_END_S)  # banked flight only
    m, res = _single_difference_residual(out)
    starts = out.truth_extra["gps_phase"]
    turn_starts = starts[(starts["epoch_gps_time_s"] - T0 > TURN_START_S) & starts["lock_start"]]
    assert len(turn_starts) > 0  # the banked wing hides satellites, reacquisition = new lock
    for board in (1, 2):
        tab = _phase_table(out, board)
        extra = out.truth_extra["gps_phase"]
        extra = extra[extra["board"] == board].reset_index(drop=True)
        integer = tab["phase"] - tab["clock"] - extra["geometric_cycles"]
        integer = np.mod(integer - extra["ambiguity_cycles"] - extra["slip_total_cycles"], 2**24)
        # What the phase holds beyond geometry and clock is exactly ambiguity + slips.
        assert np.max(np.minimum(integer, 2**24 - integer)) < 1e-5
        for _, g in extra.assign(lock=tab["lock"]).groupby(["prn", "lock"]):
            jumps = np.diff(g["ambiguity_cycles"].to_numpy())
            assert np.all(jumps == 0)  # a new integer only with a new lock count
        board_slips = slips[slips["board"] == board]
        for _, s in board_slips.iterrows():
            rows = tab[(tab["prn"] == s["prn"])]
            before = rows[rows["epoch"] < s["epoch_gps_time_s"]].tail(1)
            after = rows[rows["epoch"] == s["epoch_gps_time_s"]]
            if len(before) and len(after):
                assert before["lock"].iloc[0] == after["lock"].iloc[0]


def test_gps_frames_layout(perfect):
    """Per epoch TIME, VEL, POS1, POS2 then SV/PHASE pairs; arrival 22-122 ms after it."""
    tm = perfect.messages["GPS1_TIME"]
    epoch = tm["week"] * 604800.0 + tm["tow_ms"] / 1000.0
    delay = tm["bus_time_s"] - epoch
    assert delay.min() >= 0.022 and delay.max() <= 0.122
    assert np.all(np.mod(tm["tow_ms"], 200) == 0)
    for a, b in (("TIME", "VEL"), ("VEL", "POS1"), ("POS1", "POS2")):
        da = perfect.messages[f"GPS1_{a}"]["bus_time_s"].to_numpy()
        db = perfect.messages[f"GPS1_{b}"]["bus_time_s"].to_numpy()
        assert np.all(db > da)
    sv, ph = perfect.messages["GPS1_SV"], perfect.messages["GPS1_PHASE"]
    assert np.all(ph["bus_time_s"].to_numpy() > sv["bus_time_s"].to_numpy())
    assert np.all(np.diff(sv["bus_time_s"].to_numpy()) > 0)
    tags = ((tm["tow_ms"] // 200) % 256).to_numpy()
    assert set(np.unique(sv["epoch_tag"])) <= set(tags)
    counts = sv.groupby("epoch_tag").size()
    assert counts.min() >= 4
    los = sv[["los_n", "los_e", "los_d"]].to_numpy()
    assert np.allclose(np.linalg.norm(los, axis=1), 1.0)
    assert np.all(-los[:, 2] >= np.sin(np.deg2rad(10.0)) - 1e-12)
    n_vis = tm["sats_used"]
    assert 6 <= n_vis.median() <= 13


# ------------------------------------------------------------------------------- ADP


def test_flow_angles_invert_with_the_calibration(truth, perfect):
    """alpha = A0 + A1 p_alpha / q recovers the probe's true flow angles (A0, B0 true).

    No flexure here, so the air velocity is smooth and its spline interpolation at ADP sample
    times off the truth grid is good to ~1e-8 deg; tolerance 5e-6 deg.
    """
    cfg = SensorConfig.perfect(seed=3)
    press = perfect.messages["ADP_PRESS"]
    ts = press["bus_time_s"].to_numpy() - sensors.FRAME_GAP_S
    air = _probe_air(ts, replace(cfg, flex_gain=0.0))
    alpha_true = np.rad2deg(np.arctan2(air[:, 2], air[:, 0]))
    beta_true = np.rad2deg(np.arctan2(air[:, 1], air[:, 0]))
    ref = REFERENCE_INSTALLATION
    alpha = ref["a0_deg"] + ref["a1_deg"] * press["p_alpha"] / press["q"]
    beta = ref["b0_deg"] + ref["b1_deg"] * press["p_beta"] / press["q"]
    assert np.max(np.abs(alpha - alpha_true)) < 5e-6
    assert np.max(np.abs(beta - beta_true)) < 5e-6
    tas = np.linalg.norm(air, axis=1)
    # Humid air (60 % RH at 10 degC): speed of sound and pitot relation with moist constants.
    moist = airdata.moist_air_from_rh(60.0, 283.15, 85000.0)
    mach = tas / np.sqrt(moist.gamma * moist.r_j_kg_k * 283.15)
    g = moist.gamma
    q = 85000.0 * ((1.0 + 0.5 * (g - 1.0) * mach**2) ** (g / (g - 1.0)) - 1.0)
    assert np.max(np.abs(press["q"] / q - 1.0)) < 1e-9
    # Offsets: the declared calibration then reads alpha - offset, beta - offset.
    off = sensors.simulate_sensors(
        truth, _with(cfg, probe_alpha_offset=0.4, probe_beta_offset=-0.25)
    ).messages["ADP_PRESS"]
    alpha_o = ref["a0_deg"] + ref["a1_deg"] * off["p_alpha"] / off["q"]
    beta_o = ref["b0_deg"] + ref["b1_deg"] * off["p_beta"] / off["q"]
    assert np.max(np.abs(alpha_o - (alpha_true - 0.4))) < 5e-6
    assert np.max(np.abs(beta_o - (beta_true + 0.25))) < 5e-6


def test_probe_flex_and_lever_arm_reach_the_flow_angles(truth):
    """With flex and a probe position error the flow angles are those at the true, flexing
    probe head.

    Tolerance 3e-5 deg: the cubic-spline bound 5/384 h^4 max|f^(4)| for the 4 Hz flexure
    velocity (0.25 m/s amplitude, h = 10 ms) is ~1.3e-5 m/s, under 1e-5 deg at 100 m/s.
    """
    cfg = _with(SensorConfig(seed=3), wing_flex=1.0, probe_lever_arm=0.3)
    press = sensors.simulate_sensors(truth, cfg).messages["ADP_PRESS"]
    ts = press["bus_time_s"].to_numpy() - sensors.FRAME_GAP_S
    air = _probe_air(ts, cfg)
    alpha_true = np.rad2deg(np.arctan2(air[:, 2], air[:, 0]))
    alpha = 1.5 + 12.8 * press["p_alpha"] / press["q"]
    assert np.max(np.abs(alpha - alpha_true)) < 3e-5
    # Flexure at 4 Hz moves the tip vertically at 0.25 m/s: ~0.14 deg of alpha.
    assert np.ptp(alpha[_level(ts)]) > 0.1


def test_adp_time_offset_delays_samples(truth):
    """ADP values belong to bus time minus the offset (30 ms here); tolerance as above."""
    cfg = _with(SensorConfig(seed=3), adp_time_offset=30.0, wing_flex=1.0)
    out = sensors.simulate_sensors(truth, cfg)
    press = out.messages["ADP_PRESS"]
    ts = press["bus_time_s"].to_numpy() - sensors.FRAME_GAP_S - 0.030
    air = _probe_air(ts, cfg)
    alpha_true = np.rad2deg(np.arctan2(air[:, 2], air[:, 0]))
    alpha = 1.5 + 12.8 * press["p_alpha"] / press["q"]
    assert np.max(np.abs(alpha - alpha_true)) < 3e-5
    assert np.allclose(out.truth_extra["adp"]["sample_gps_time_s"], ts)


def _step_closed_form(s, ls, le, a):
    """Unit-step response of Eq. 65: two exponentials."""
    s = np.maximum(s, 0.0)
    return (
        1.0
        - (1.0 - a) * np.exp(-ls * s)
        - a * (ls * np.exp(-le * s) - le * np.exp(-ls * s)) / (ls - le)
    )


def _step_integral(s, ls, le, a):
    """Integral of the step response from 0 to s."""
    s = np.maximum(s, 0.0)
    one_s = (1.0 - np.exp(-ls * s)) / ls
    one_e = (1.0 - np.exp(-le * s)) / le
    return s - (1.0 - a) * one_s - a * (ls * one_e - le * one_s) / (ls - le)


@pytest.mark.parametrize("lambda_e,alpha", [(0.0155, 0.369), (0.5, 0.8), (0.0155, 0.0)])
def test_thermistor_step_response_matches_eq65(lambda_e, alpha):
    """The lfilter discretisation reproduces the closed-form step response of Eq. 65.

    The simulator's input is linear between samples, so a step between samples k-1 and k is
    a one-sample ramp: the exact response is the ramp average of the step response,
    (I(t - t_{k-1}) - I(t - t_k)) / h.  Tolerance 1e-9 (exact discretisation, rounding only).
    The plain step response is met within h * lambda_s / 2 = 0.05 at the start, and within
    1e-3 after 1 s.
    """
    dt, ls = 0.01, 10.0
    t = np.arange(0, 400.0, dt)
    k = 100
    u = np.where(np.arange(t.size) >= k, 1.0, 0.0)
    y = sensors.thermistor_response(dt, u, ls, lambda_e, alpha)
    if lambda_e == 0.0 or alpha == 0.0:
        want = _step_integral(t - t[k - 1], ls, 1.0, 0.0) - _step_integral(t - t[k], ls, 1.0, 0.0)
    else:
        want = _step_integral(t - t[k - 1], ls, lambda_e, alpha) - _step_integral(
            t - t[k], ls, lambda_e, alpha
        )
    want = want / dt
    assert np.max(np.abs(y - want)) < 1e-9
    step = _step_closed_form(t - 0.5 * (t[k - 1] + t[k]), ls, lambda_e or 1.0, alpha)
    late = t > t[k] + 1.0
    assert np.max(np.abs(y[late] - step[late])) < 1e-3
    # Housing: the slow part alpha of the step arrives with lambda_e (65 s for 0.0155).
    if alpha:
        i = np.searchsorted(t, t[k] + 1.0 / lambda_e)
        assert abs(y[i] - (1.0 - alpha * np.exp(-1.0))) < 0.02


def test_thermistor_stream_and_recovery(truth):
    """Level flight in steady air: thermistor = T + r V^2 / (2 cp) at the probe (r true,
    cp the humid air's: 60 % RH at 10 degC and 850 hPa)."""
    cfg = _with(SensorConfig(seed=3), recovery_factor=0.78, housing_lag=0.0155)
    out = sensors.simulate_sensors(truth, cfg)
    met, adp = out.messages["ADP_MET"], out.truth_extra["adp"]
    cp = airdata.moist_air_from_rh(60.0, 283.15, 85000.0).cp_j_kg_k
    assert 1004.0 < cp < 1020.0
    want = 283.15 + 0.78 * adp["tas_probe_ms"] ** 2 / (2 * cp) - 273.15
    level = _level(adp["sample_gps_time_s"].to_numpy())
    # The air and speed are steady, so lags have settled: 1e-6 K (interpolation).
    assert np.max(np.abs(met["thermistor"][level] - want[level])) < 1e-4
    assert np.allclose(met["static_pressure"], 85000.0)
    assert np.allclose(met["rh"], 60.0)


def test_adp_accelerometer_eq50(truth):
    """Probe specific force: C_21(v0 + gamma d) [f + wdot x R + w x w x R + d'' n + 2 w x d' n].

    Tolerance 2e-4 m/s^2: the 25 ms mean is the spline integral of the 100 Hz truth; for the
    4 Hz flexure (d'' amplitude 6.3 m/s^2) its error is ~(wh)^4/720 relative, ~5e-5 m/s^2.
    """
    cfg = _with(SensorConfig(seed=3), wing_flex=1.0)
    out = sensors.simulate_sensors(truth, cfg)
    acc = out.messages["ADP_ACCEL"]
    ts = acc["bus_time_s"].to_numpy() - 3 * sensors.FRAME_GAP_S
    assert np.allclose(np.diff(ts), 0.025, atol=1e-9)
    n_s = wing_up_normals_body(6.5)[1]
    r_p = np.array(REFERENCE_INSTALLATION["probe_m"])

    def f2(t):
        x = analytic(t)
        r = r_p[None, :] + x["d"][:, None] * n_s[None, :]
        w = x["w_ib"]
        wdot = x["wdot"]
        fb = (
            x["f"]
            + np.cross(wdot, r)
            + np.cross(w, np.cross(w, r))
            + x["ddd"][:, None] * n_s[None, :]
            + 2 * np.cross(w, x["dd"][:, None] * n_s[None, :])
        )
        roll = np.deg2rad(-6.5) - 1.5 / 9.1 * x["d"]
        return frames.mat_vec(frames.roll_matrix(roll), fb)

    sel = (ts - T0 > 1.0) & (ts - T0 < DURATION_S - 1.0)
    want = window_mean_exact(f2, ts[sel], 0.025)
    got = acc[["ax", "ay", "az"]].to_numpy()[sel]
    assert np.max(np.abs(got - want)) < 2e-4
    # Level, the probe frame sees C_21 (0, 0, -g): y = +g sin 6.5, z = -g cos 6.5 (Eq. 52);
    # 0.03 m/s^2 allows for the Coriolis term 2 w_ie x v (~0.015 m/s^2 at 100 m/s).
    lvl = _level(ts[sel])
    g = float(frames.normal_gravity(LAT0, H0))
    assert abs(got[lvl, 1].mean() - g * np.sin(np.deg2rad(6.5)) * np.cos(PITCH)) < 0.03
    assert abs(got[lvl, 2].mean() + g * np.cos(np.deg2rad(6.5)) * np.cos(PITCH)) < 0.03


# ------------------------------------------------------------------------------- effects


_FIELDS = {
    "gyro_bias": ["gyro_bias_rads", "gyro_drift_sigma_rads"],
    "gyro_cross_axis": ["gyro_cross_axis"],
    "accel_bias": ["accel_bias_ms2", "adp_accel_bias_ms2"],
    "accel_cross_axis": ["accel_cross_axis", "adp_accel_cross_axis"],
    "gps_lag": ["gps_lag_mean_s", "gps_lag_sigma_s", "gps_lag_max_s"],
    "antenna_lever_arm": ["gps1_pos_m", "gps2_pos_m"],
    "probe_lever_arm": ["probe_pos_m"],
    "second_order_attitude": ["second_order_attitude"],
    "wing_flex": ["flex_gain"],
    "cycle_slips": ["cycle_slip_rate_per_min"],
    "probe_alpha_offset": ["a0_deg"],
    "probe_beta_offset": ["b0_deg"],
    "adp_time_offset": ["adp_time_offset_s"],
    "housing_lag": ["lambda_e", "alpha_housing"],
    "recovery_factor": ["recovery"],
    "logger_drift": ["logger_drift_ppm"],
}


def _same(a, b) -> bool:
    return bool(np.array_equal(np.asarray(a), np.asarray(b)))


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_effect_switch_zero_removes_it(name):
    """VALUE 0 gives the neutral parameters of that effect and leaves all others alone."""
    assert set(_FIELDS) == set(EFFECTS)
    neutral = SensorConfig.perfect(seed=11)
    default = SensorConfig.from_effects({}, seed=11)
    off = SensorConfig.from_effects({name: 0.0}, seed=11)
    for f in _FIELDS[name]:
        assert _same(getattr(off, f), getattr(neutral, f)), f
        if name not in ("recovery_factor", "second_order_attitude"):
            assert not _same(getattr(default, f), getattr(neutral, f)), f
    others = [f for n, fs in _FIELDS.items() if n != name for f in fs]
    for f in others:
        assert _same(getattr(off, f), getattr(default, f)), f


@pytest.mark.parametrize(
    "name,message,cols",
    [
        ("gyro_bias", "IMU_RATE", ["P", "Q", "R"]),
        ("accel_bias", "ADP_ACCEL", ["ax", "ay", "az"]),
        ("gps_lag", "GPS2_VEL", ["vn", "ve", "vd"]),
        ("antenna_lever_arm", "GPS1_VEL", ["vn", "ve", "vd"]),
        ("housing_lag", "ADP_MET", ["thermistor"]),
        ("cycle_slips", "GPS1_PHASE", ["phase"]),
    ],
)
def test_effect_in_streams_and_switch_off(truth, perfect, name, message, cols):
    """Turning one effect on changes its stream; VALUE 0 gives the perfect stream back."""
    on = _with(SensorConfig(seed=3), **{name: EFFECTS[name][0] * 20})
    off = _with(SensorConfig(seed=3), **{name: 0.0})
    base = perfect.messages[message][cols].to_numpy()
    got_off = sensors.simulate_sensors(truth, off).messages[message][cols].to_numpy()
    assert np.array_equal(got_off, base)
    got_on = sensors.simulate_sensors(truth, on).messages[message][cols].to_numpy()
    assert got_on.shape != base.shape or not np.allclose(got_on, base, rtol=0, atol=1e-9)


def test_unknown_effect_is_refused():
    with pytest.raises(ValueError, match="unknown effect"):
        SensorConfig.from_effects({"gps_lagg": 1.0}, 1)
    with pytest.raises(ValueError, match="unknown effect"):
        declared_aircraft(SensorConfig.from_effects({}, 1), {"nope"})


def test_declared_aircraft():
    """Declared: the TRUE values and model true; undeclared: nominal values and model false."""
    cfg = SensorConfig.from_effects(
        {
            "antenna_lever_arm": 0.4,
            "probe_alpha_offset": 0.5,
            "adp_time_offset": 12.0,
            "recovery_factor": 0.75,
        },
        seed=2,
    )
    dec = declared_aircraft(cfg, set())
    assert set(dec) == {"aircraft", "positions", "probe", "temperature", "model", "clock"}
    # the simulated triads' samples are 25 ms means, which a user reads off the data sheet
    assert dec["clock"] == {"inertial_samples": "interval_mean"}
    assert dec["positions"]["gps1"] == [-3.6, -9.0, -0.6]
    assert dec["probe"]["a0_deg"] == pytest.approx(2.0)
    assert dec["temperature"]["recovery"] == pytest.approx(0.75)
    assert dec["temperature"]["lambda_e"] == pytest.approx(0.0155)
    assert dec["model"]["adp_time_offset"] == {"ms": pytest.approx(12.0)}
    assert set(dec["model"]) == set(EFFECTS)
    assert all(v is True or isinstance(v, dict) for v in dec["model"].values())
    und = declared_aircraft(
        cfg, {"antenna_lever_arm", "probe_alpha_offset", "housing_lag", "recovery_factor"}
    )
    assert und["positions"]["gps1"] == [-4.0, -9.0, -0.6]
    assert und["probe"]["a0_deg"] == 1.5
    assert und["temperature"]["recovery"] == 0.70
    assert "lambda_e" not in und["temperature"]
    for name in ("antenna_lever_arm", "probe_alpha_offset", "housing_lag", "recovery_factor"):
        assert und["model"][name] is False
    assert und["model"]["gps_lag"] is True


# ------------------------------------------------------------------------------- layout


def _dbc_signals() -> dict[str, list[str]]:
    path = Path(__file__).resolve().parents[1] / "processing" / "bus" / "reference_j4100.dbc"
    out, current = {}, None
    for line in path.read_text().splitlines():
        m = re.match(r"BO_ \d+ (\w+):", line)
        if m:
            current = m.group(1)
            out[current] = []
        m = re.match(r"\s+SG_ (\w+) :", line)
        if m and current:
            out[current].append(m.group(1))
    return out


def test_messages_have_the_dbc_signals(perfect):
    dbc = _dbc_signals()
    assert set(perfect.messages) == set(dbc) - {"DIO_STATUS"}
    for name, table in perfect.messages.items():
        assert list(table.columns) == ["bus_time_s"] + dbc[name], name
        assert np.all(np.isfinite(table.to_numpy(float))), name
    txt = "TIME LAT LON ALT TEMP RH PSTAT TAS U V W ROLL PITCH HDG VN VE VD".split()
    assert list(perfect.txt.columns) == txt + ["bus_time_s"]


def test_rates_sequences_and_status(perfect):
    m = perfect.messages
    rate, accel = m["IMU_RATE"], m["IMU_ACCEL"]
    assert np.array_equal(rate["seq"], accel["seq"])
    assert np.all(np.mod(np.diff(rate["seq"]), 256) == 1)
    assert rate["seq"].max() == 255 and rate["seq"].min() == 0
    assert np.all(accel["bus_time_s"].to_numpy() > rate["bus_time_s"].to_numpy())
    assert np.all(rate["status"] == 1) and np.all(accel["status"] == 1)
    st = m["IMU_STATUS"]
    assert np.allclose(np.diff(st["bus_time_s"]), 1.0)
    assert np.all(np.diff(st["cycle_counter"]) == 40)
    press, met = m["ADP_PRESS"], m["ADP_MET"]
    assert np.allclose(np.diff(press["bus_time_s"]), 0.05)
    assert np.array_equal(press["seq"], met["seq"])
    assert np.allclose(np.diff(m["ADP_ACCEL"]["bus_time_s"]), 0.025)
    assert len(m["CPM_ATT"]) == len(m["GPS1_TIME"])


def test_saturation_sets_the_status_bit(truth):
    cfg = replace(SensorConfig.perfect(seed=1), gyro_bias_rads=np.array([0.0, 0.0, 3.0]))
    rate = sensors.simulate_sensors(truth, cfg).messages["IMU_RATE"]
    assert np.all(rate["status"] == 3)
    assert rate["R"].max() <= 163.835


def test_reproducible_from_the_seed(truth):
    a = sensors.simulate_sensors(truth, SensorConfig.from_effects({}, seed=4))
    b = sensors.simulate_sensors(truth, SensorConfig.from_effects({}, seed=4))
    c = sensors.simulate_sensors(truth, SensorConfig.from_effects({}, seed=5))
    for name in a.messages:
        pd.testing.assert_frame_equal(a.messages[name], b.messages[name])
    assert not np.allclose(a.messages["IMU_RATE"]["P"], c.messages["IMU_RATE"]["P"])


# ------------------------------------------------------------------------------- CPM


def test_cpm_before_solution(truth):
    """The in-flight solution is close to the truth, with the old algorithm's errors."""
    cfg = SensorConfig.from_effects({"housing_lag": 0.0}, seed=3)
    out = sensors.simulate_sensors(truth, cfg)
    err = out.truth_extra["cpm_errors"]
    assert np.max(np.abs(err["heading_err_deg"])) < 1.0
    assert np.max(np.abs(err[["roll_err_deg", "pitch_err_deg"]].to_numpy())) < 0.5
    txt = out.txt
    te = err["epoch_gps_time_s"].to_numpy()
    assert np.allclose(txt["TIME"], np.mod(te, 86400.0))
    assert np.allclose(txt["PSTAT"], out.messages["CPM_MET"]["static_pressure"] / 100.0)
    wind_err = np.column_stack([txt["V"] - WIND[0], txt["U"] - WIND[1], txt["W"] + WIND[2]])
    level = _level(te)
    # Level flight: heading error ~0.15 deg x 100 m/s and 2.5 cm/s-class velocity errors.
    assert np.sqrt(np.mean(wind_err[level] ** 2)) < 0.6
    # No lever arm in the turn: the averaged antennas are 4 m behind the IMU.
    turn = _turn(te)
    assert np.mean(np.abs(err["ve_err_ms"][turn]) + np.abs(err["vn_err_ms"][turn])) > 0.1
    # Temperature: thermistor minus 0.70 V^2 / 2cp (recovery 0.70, no housing here).
    assert np.sqrt(np.mean((txt["TEMP"][level] - 10.0) ** 2)) < 0.05
    assert (np.diff(out.messages["CPM_ATT"]["bus_time_s"]) > 0).all()
