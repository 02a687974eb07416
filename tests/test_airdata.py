"""Synthetic tests of processing.airdata (tolerances stated per test)."""

import numpy as np
import pytest

from processing import airdata as ad

RNG = np.random.default_rng(20120601)


def forward_state(n=500):
    """A random subsonic state: true TAS, static T and p, and what a probe would read."""
    tas = RNG.uniform(40.0, 150.0, n)
    t_s = RNG.uniform(220.0, 310.0, n)
    p = RNG.uniform(30000.0, 101000.0, n)
    return tas, t_s, p


def impact_pressure_pa(mach, p_pa, gamma=ad.GAMMA_DRY):
    """Isentropic Pitot relation, the forward model of mach_number."""
    return p_pa * ((1.0 + 0.5 * (gamma - 1.0) * mach**2) ** (gamma / (gamma - 1.0)) - 1.0)


def test_mach_formula_is_the_dry_air_form():
    # M^2 = 5 ((q/p + 1)^(2/7) - 1) for gamma = 1.4, to rounding
    q, p = np.array([500.0, 4000.0, 15000.0]), np.array([101325.0, 70000.0, 30000.0])
    expected = np.sqrt(5.0 * ((q / p + 1.0) ** (2.0 / 7.0) - 1.0))
    np.testing.assert_allclose(ad.mach_number(q, p), expected, rtol=1e-12)


def test_mach_inverts_pitot_relation():
    mach = np.linspace(0.05, 0.95, 50)
    p = np.full_like(mach, 50000.0)
    np.testing.assert_allclose(ad.mach_number(impact_pressure_pa(mach, p), p), mach, rtol=1e-12)


def test_tas_iteration_inverts_forward_model():
    """Section 6: T_m = T_s + r V^2/(2 cp); the iteration recovers V to 1e-6 m/s."""
    tas, t_s, p = forward_state()
    mach = tas / np.sqrt(ad.GAMMA_DRY * ad.R_DRY_J_KG_K * t_s)
    q = impact_pressure_pa(mach, p)
    t_m = t_s + ad.RECOVERY_AIMMS * tas**2 / (2.0 * ad.CP_PAPER_J_KG_K)
    sol = ad.tas_with_temperature_iteration(q, p, t_m)
    assert sol.converged
    assert sol.iterations <= 12  # contraction r gamma R M^2/(2 cp) < 0.03 here
    np.testing.assert_allclose(sol.tas_ms, tas, atol=1e-6, rtol=0)
    np.testing.assert_allclose(sol.static_temperature_k, t_s, atol=1e-7, rtol=0)


def test_tas_iteration_matches_closed_form_and_reports_iterations():
    """The fixed point is T_s = T_m / (1 + r gamma R M^2 / (2 cp)); one step is not enough."""
    q, p, t_m = np.array([3000.0, 9000.0]), np.array([90000.0, 60000.0]), np.array([290.0, 265.0])
    mach = ad.mach_number(q, p)
    closed = t_m / (1.0 + ad.RECOVERY_AIMMS * ad.GAMMA_DRY * ad.R_DRY_J_KG_K * mach**2
                    / (2.0 * ad.CP_PAPER_J_KG_K))
    sol = ad.tas_with_temperature_iteration(q, p, t_m, tol_ms=1e-12)
    np.testing.assert_allclose(sol.static_temperature_k, closed, atol=1e-10, rtol=0)
    one = ad.tas_with_temperature_iteration(q, p, t_m, max_iter=1)
    assert not one.converged and one.iterations == 1
    assert np.all(np.abs(one.static_temperature_k - closed) > 1e-4)


def test_tas_iteration_skips_missing_samples():
    q = np.array([3000.0, np.nan, 5000.0])
    sol = ad.tas_with_temperature_iteration(q, np.full(3, 80000.0), np.full(3, 280.0))
    assert sol.converged and np.isnan(sol.tas_ms[1]) and np.all(np.isfinite(sol.tas_ms[[0, 2]]))


def test_recovery_correction_is_the_same_fixed_point_when_cp_is_consistent():
    """T_r/(1 + r (g-1)/2 M^2) equals the section-6 iteration with cp = g R/(g-1)."""
    tas, t_s, p = forward_state(50)
    mach = tas / np.sqrt(ad.GAMMA_DRY * ad.R_DRY_J_KG_K * t_s)
    t_r = t_s * (1.0 + 0.985 * 0.2 * mach**2)
    np.testing.assert_allclose(ad.static_temperature_from_recovery(t_r, mach, 0.985), t_s,
                               rtol=1e-13)
    sol = ad.tas_with_temperature_iteration(impact_pressure_pa(mach, p), p, t_r, recovery=0.985,
                                            cp_j_kg_k=ad.CP_DRY_J_KG_K, tol_ms=1e-12)
    np.testing.assert_allclose(sol.static_temperature_k, t_s, atol=1e-9, rtol=0)


def test_harco_recovery_factor_typical_values():
    # 0.988 at M = 1 by construction; ~0.983 at the GV's cruise Mach 0.75
    assert ad.recovery_factor_harco(1.0) == pytest.approx(0.988)
    assert 0.98 < ad.recovery_factor_harco(0.75) < 0.986


def test_flow_angle_calibration_inverts():
    """Reference installation: A0 = 1.5, A1 = 12.8, B0 = 0, B1 = 12.8 degrees."""
    alpha = RNG.uniform(-5.0, 12.0, 200)
    q = RNG.uniform(800.0, 9000.0, 200)
    p_alpha = ad.flow_angle_pressure_pa(alpha, q, 1.5, 12.8)
    np.testing.assert_allclose(ad.flow_angle_deg(p_alpha, q, 1.5, 12.8), alpha, atol=1e-12)
    fit = ad.fit_flow_angle_calibration(alpha, p_alpha, q)
    assert fit.c0_deg == pytest.approx(1.5, abs=1e-10)
    assert fit.c1_deg == pytest.approx(12.8, abs=1e-10)
    assert fit.residual_rms_deg < 1e-10


def test_flow_angle_fit_with_mach_dependent_sensitivity():
    ratio = RNG.uniform(-0.1, 0.1, 300)
    mach = RNG.uniform(0.4, 0.8, 300)
    angle = 4.6 + ratio * (19.0 + 7.0 * mach)
    fit = ad.fit_flow_angle_calibration(angle, ratio * 1e4, np.full(300, 1e4), mach=mach)
    assert (fit.c0_deg, fit.c1_deg, fit.c2_deg) == pytest.approx((4.6, 19.0, 7.0), abs=1e-9)


def test_air_velocity_norm_is_tas_and_angles_are_recovered():
    tas = RNG.uniform(30.0, 250.0, 100)
    alpha = np.radians(RNG.uniform(-10.0, 15.0, 100))
    beta = np.radians(RNG.uniform(-10.0, 10.0, 100))
    v = ad.air_velocity_body(tas, alpha, beta)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), tas, rtol=1e-14)
    # alpha = atan(w/u): positive with the air from below; beta = atan(v/u)
    np.testing.assert_allclose(np.arctan2(v[:, 2], v[:, 0]), alpha, atol=1e-14)
    np.testing.assert_allclose(np.arctan2(v[:, 1], v[:, 0]), beta, atol=1e-14)


def test_saturation_vapour_pressure_known_values():
    # Bolton 1980: 611.2 Pa at 0 degC by construction; 2339 Pa at 20 degC (WMO table 2338.8)
    assert ad.saturation_vapour_pressure_pa(273.15) == pytest.approx(611.2, rel=1e-12)
    assert ad.saturation_vapour_pressure_pa(293.15) == pytest.approx(2338.8, rel=2e-3)


def test_moist_air_constants():
    dry = ad.moist_air_constants(0.0, 90000.0)
    assert dry.r_j_kg_k == pytest.approx(287.07, abs=0.01)
    assert dry.cp_j_kg_k == pytest.approx(1004.7, abs=0.1)
    assert dry.gamma == pytest.approx(1.4, abs=1e-12)
    # R T equals R_d T_v, T_v = T / (1 - (e/p)(1 - eps))
    t, p = 300.0, 95000.0
    moist = ad.moist_air_from_rh(80.0, t, p)
    e = ad.vapour_pressure_pa(80.0, t)
    t_v = t / (1.0 - e / p * (1.0 - ad.EPSILON))
    assert moist.r_j_kg_k * t == pytest.approx(ad.R_DRY_J_KG_K * t_v, rel=1e-12)
    # humid air: larger R and cp, smaller gamma (vapour has more degrees of freedom)
    assert moist.r_j_kg_k > dry.r_j_kg_k and moist.cp_j_kg_k > dry.cp_j_kg_k
    assert moist.gamma < dry.gamma
    # specific-humidity form cp = (1 - s) cp_d + s cp_v with cp_v = 4 R_v, to rounding
    s = ad.EPSILON * e / (p - (1.0 - ad.EPSILON) * e)
    r_v = ad.R_UNIVERSAL_J_KMOL_K / ad.MOLAR_MASS_WATER_KG_KMOL
    assert moist.cp_j_kg_k == pytest.approx((1 - s) * ad.CP_DRY_J_KG_K + s * 4 * r_v, rel=1e-12)
