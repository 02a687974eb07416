"""Synthetic tests of processing.wind (tolerances stated per test)."""

import numpy as np
import pytest

from processing import wind as wd
from processing.airdata import air_velocity_body
from processing.frames import euler_to_dcm, mat_t_vec, mat_vec

RNG = np.random.default_rng(2016_11_03)
R_PROBE = np.array([-2.6, 8.4, 0.4])  # reference installation, starboard wing tip
G = 9.80665


def steady_turn(bank_deg=30.0, tas=100.0, n=72):
    """Level coordinated turn in still air: attitude, body rates, IMU velocity."""
    roll = np.full(n, np.radians(bank_deg))
    pitch = np.zeros(n)
    turn_rate = G * np.tan(roll) / tas  # rad/s
    heading = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    c_nb = euler_to_dcm(roll, pitch, heading)
    w_nb = wd.body_rates_from_euler_rates(roll, pitch, 0.0, 0.0, turn_rate)
    v_imu = tas * np.stack([np.cos(heading), np.sin(heading), np.zeros(n)], axis=1)
    return c_nb, w_nb, v_imu


def test_steady_turn_still_air_needs_the_lever_arm():
    """In still air the probe's air-relative velocity equals its inertial velocity.

    Wind is zero (1e-12 m/s) only with the w x r term; without it the error is
    |w x r_probe|, 0.4 m/s for a 30 deg bank at 100 m/s with the probe 8.4 m out.
    """
    c_nb, w_nb, v_imu = steady_turn()
    v_rel_probe = mat_t_vec(c_nb, v_imu) + np.cross(w_nb, R_PROBE)
    with_arm = wd.wind_ned(v_imu, c_nb, w_nb, R_PROBE, v_rel_probe)
    without = wd.wind_ned(v_imu, c_nb, w_nb, np.zeros(3), v_rel_probe)
    assert np.max(np.abs(with_arm)) < 1e-12
    err = np.linalg.norm(without, axis=1)
    np.testing.assert_allclose(err, np.linalg.norm(np.cross(w_nb, R_PROBE), axis=1), rtol=1e-12)
    assert 0.35 < err.mean() < 0.45
    print(f"steady turn 30 deg / 100 m/s: wind error without lever arm {err.mean():.3f} m/s")


def test_flex_velocity_enters_the_probe_velocity():
    c_nb, w_nb, v_imu = steady_turn(n=8)
    flex = np.tile([0.0, 0.0, 0.25], (8, 1))  # tip moving down 0.25 m/s
    v_rel = mat_t_vec(c_nb, v_imu) + np.cross(w_nb, R_PROBE) + flex
    assert np.max(np.abs(wd.wind_ned(v_imu, c_nb, w_nb, R_PROBE, v_rel, flex))) < 1e-12
    rigid = wd.wind_ned(v_imu, c_nb, w_nb, R_PROBE, v_rel)
    np.testing.assert_allclose(rigid, -mat_vec(c_nb, flex), atol=1e-12)


def test_the_bent_probe_turns_with_the_aircraft():
    """Eq. 45: a probe the wing holds bent by d moves at ``d' n + w x (d n)`` against its
    rigid position. In a 45-degree turn at 55 m/s (pitch rate 0.13 rad/s) a quasi-static
    0.25 m of bending moves it aft at 3 cm/s; the wind is zero (1e-12) only with that term."""
    from types import SimpleNamespace

    import pandas as pd

    from processing.config import reference_aircraft
    from processing.wind_product import flex_velocity_body, wing_normal_body

    c_nb, w_nb, v_imu = steady_turn(bank_deg=45.0, tas=55.0, n=8)
    cfg = reference_aircraft()
    n_up = wing_normal_body(cfg.wing.dihedral_deg)
    t = np.arange(8, dtype=float)
    flex = pd.DataFrame({"gps_time_s": t, "d_m": 0.25, "ddot_ms": 0.0})
    state = SimpleNamespace(products={"flex": flex}, config=cfg)
    bent = flex_velocity_body(state, t, w_nb)
    np.testing.assert_allclose(bent, np.cross(w_nb, 0.25 * n_up), atol=1e-15)
    assert 0.025 < -bent[0, 0] < 0.035  # aft, the same in either turn direction
    v_rel = mat_t_vec(c_nb, v_imu) + np.cross(w_nb, R_PROBE + 0.25 * n_up)
    assert np.max(np.abs(wd.wind_ned(v_imu, c_nb, w_nb, R_PROBE, v_rel, bent))) < 1e-12
    only_rate = np.zeros_like(bent)
    err = wd.wind_ned(v_imu, c_nb, w_nb, R_PROBE, v_rel, only_rate)
    assert np.linalg.norm(err, axis=1).min() > 0.025


def test_the_bent_antennas_turn_with_the_aircraft():
    """The GPS boards see the same Eq. 45 term at each antenna, scaled from the probe's
    bending by the cantilever's span shape: with d' = 0 the removed velocity is exactly
    ``w x (d_ant n)``, aft in a turn."""
    from processing.config import reference_aircraft
    from processing.navigation.antenna_flex import _bending_body, span_shape, wing_normal

    cfg = reference_aircraft()
    _, w_nb, _ = steady_turn(bank_deg=45.0, tas=55.0, n=4)
    for pos in (cfg.gps1_m, cfg.gps2_m):
        scale = span_shape(pos[1], cfg.wing.semi_span_m) / span_shape(
            cfg.probe_m[1], cfg.wing.semi_span_m)
        got = _bending_body(np.zeros(4), pos, cfg, np.full(4, 0.25), w_nb)
        want = np.cross(w_nb, 0.25 * scale * wing_normal(pos[1], cfg.wing.dihedral_deg))
        np.testing.assert_allclose(got, want, atol=1e-15)
        assert (got[:, 0] < -0.02).all()
        assert np.all(_bending_body(np.zeros(4), pos, cfg) == 0.0)


def test_wind_recovered_from_synthetic_flight():
    n = 400
    roll, pitch = np.radians(RNG.uniform(-40, 40, n)), np.radians(RNG.uniform(-10, 10, n))
    heading = RNG.uniform(0, 2 * np.pi, n)
    c_nb = euler_to_dcm(roll, pitch, heading)
    w_nb = RNG.normal(0.0, 0.1, (n, 3))
    wind_true = RNG.normal(0.0, 10.0, (n, 3))
    tas = RNG.uniform(50, 150, n)
    alpha, beta = np.radians(RNG.uniform(-5, 10, n)), np.radians(RNG.uniform(-5, 5, n))
    v_rel = air_velocity_body(tas, alpha, beta)
    v_probe = wind_true + mat_vec(c_nb, v_rel)
    v_imu = v_probe - wd.lever_arm_velocity_ned(c_nb, w_nb, R_PROBE)
    np.testing.assert_allclose(wd.wind_ned(v_imu, c_nb, w_nb, R_PROBE, v_rel), wind_true,
                               atol=1e-11)


def test_wind_from_euler_equals_wind_ned():
    """gust.c's Lenschow form = the vector form, to 1e-10 m/s, for any attitude and rates.

    The boom lies on the body x axis, so only pitch and heading rates move it; the roll
    rate is set to a random value to show that it drops out.
    """
    n = 1000
    roll, pitch = np.radians(RNG.uniform(-60, 60, n)), np.radians(RNG.uniform(-20, 20, n))
    heading = RNG.uniform(0, 2 * np.pi, n)
    droll, dpitch, dhead = (RNG.normal(0, 0.2, n) for _ in range(3))
    tas = RNG.uniform(50, 250, n)
    attack, sslip = np.radians(RNG.uniform(-5, 10, n)), np.radians(RNG.uniform(-5, 5, n))
    vn, ve, roc_gps = RNG.normal(0, 200, n), RNG.normal(0, 200, n), RNG.normal(0, 10, n)
    boom, boomgps = 4.42, -4.30

    c_nb = euler_to_dcm(roll, pitch, heading)
    w_nb = wd.body_rates_from_euler_rates(roll, pitch, droll, dpitch, dhead)
    vd_gps = -roc_gps
    roc_imu = wd.gps_rate_of_climb_at_imu(vd_gps, c_nb, w_nb, np.array([boomgps, 0.0, 0.0]))
    v_imu = np.stack([vn, ve, -roc_imu], axis=1)
    vector = wd.wind_ned(v_imu, c_nb, w_nb, np.array([boom, 0.0, 0.0]),
                         air_velocity_body(tas, attack, sslip))
    classic = wd.wind_from_euler(tas, attack, sslip, pitch, roll, heading, vn, ve, roc_gps,
                                 dpitch, dhead, boom_m=boom, boomgps_m=boomgps)
    np.testing.assert_allclose(classic, vector, atol=1e-10, rtol=0)


def test_memo_sign_antenna_behind_pitching_up():
    """NCAR memo: boomgps < 0 for an antenna behind the INS; pitching up it climbs slower.

    The correction GPS -> INS rate of climb is therefore positive, +|boomgps| theta',
    in the 3-D form and in the memo's Euler form alike.
    """
    boomgps, q = -4.30, np.radians(3.0)  # 3 deg/s nose up, level
    c_nb = euler_to_dcm(0.0, 0.0, 0.0)[None]
    w_nb = np.array([[0.0, q, 0.0]])
    roc_gps = 1.0
    roc_3d = wd.gps_rate_of_climb_at_imu(np.array([-roc_gps]), c_nb, w_nb,
                                         np.array([boomgps, 0.0, 0.0]))
    roc_memo = wd.boomgps_rate_of_climb_at_ins(roc_gps, 0.0, q, boomgps)
    assert roc_3d[0] - roc_gps == pytest.approx(-boomgps * q, rel=1e-12)
    assert roc_memo - roc_gps == pytest.approx(-boomgps * q, rel=1e-12)
    assert roc_memo - roc_gps > 0.0
    print(f"antenna 4.30 m behind, 3 deg/s nose up: ROC correction {roc_memo - roc_gps:+.3f} m/s")


def test_memo_line_as_printed_doubles_the_antenna_error():
    """Pure pitching in still air: the exact vertical wind is 0.

    With GGVSPD from an antenna 4.30 m behind, our correction gives 0; the memo's printed
    line ``t = wp3 + (boomln + boomgps) thedot ch`` leaves 2 |boomgps| theta'.
    """
    boom, boomgps, q, speed = 4.42, -4.30, np.radians(2.0), 200.0
    # level at 200 m/s, pitching about the INS: radome climbs boom*q, antenna sinks
    # |boomgps|*q, and the radome sees the air from above
    roc_gps = boomgps * q
    attack = np.arctan(-boom * q / speed)
    tas = np.hypot(speed, boom * q)
    w = wd.wind_from_euler(tas, attack, 0.0, 0.0, 0.0, 0.0, speed, 0.0, roc_gps, q, 0.0,
                           boom_m=boom, boomgps_m=boomgps)
    assert np.max(np.abs(w)) < 1e-12
    tas_dab_ab = -speed * (-np.tan(attack))  # gust.c's tas_dab * ab for this attitude
    w_up_printed = tas_dab_ab + roc_gps + (boom + boomgps) * q
    assert w_up_printed == pytest.approx(2.0 * boomgps * q, rel=1e-9)


def test_complementary_velocity_keeps_ins_high_and_gps_low_frequencies():
    t = np.arange(0.0, 3000.0, 1.0)
    truth = 100.0 + 3.0 * np.sin(2 * np.pi * t / 20.0)
    ins = truth + 0.5 + 0.2 * np.sin(2 * np.pi * t / 5000.0)  # bias and Schuler-like drift
    gps = truth + RNG.normal(0.0, 0.3, t.size)
    fused = wd.complementary_velocity(ins, gps, 1.0, 150.0)
    core = slice(300, -300)  # away from the filter's ends
    assert np.sqrt(np.mean((fused - truth)[core] ** 2)) < 0.05


def test_uvw_and_meteorological_direction():
    w_ned = np.array([[-10.0, 0.0, -1.0], [0.0, -5.0, 0.5], [3.0, 4.0, 0.0]])
    uvw = wd.ned_to_uvw(w_ned)
    np.testing.assert_array_equal(uvw[0], [0.0, -10.0, 1.0])
    speed, direction = wd.speed_direction(uvw[:, 0], uvw[:, 1])
    # blowing towards south = from north (0); towards west = from east (90)
    np.testing.assert_allclose(speed, [10.0, 5.0, 5.0])
    np.testing.assert_allclose(direction, [0.0, 90.0, np.degrees(np.arctan2(-4, -3)) + 360])
    u, v = wd.uv_from_speed_direction(speed, direction)
    np.testing.assert_allclose(np.stack([u, v], 1), uvw[:, :2], atol=1e-12)
    assert wd.direction_difference_deg(359.0, 1.0) == pytest.approx(-2.0)
