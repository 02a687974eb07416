"""Real data: NSF/NCAR GV N677F, IDEAS-4 rf04, 2013-10-01 20:10-20:15 UTC, 1 Hz.

The air-data and wind equations of flightmet are run on NCAR's own inputs and compared
with NCAR's results in the same file (WSC/WDC wind, ATX temperature, ATTACK/SSLIP).
NCAR's choices reproduced here (nimbus gust.c, Ranadu WindProcessor):
* horizontal ground speed: IRS VNS/VEW complementary-filtered to GPS GGVNS/GGVEW
  (NCAR's VNSC/VEWC are not in the file; GPS_TAU = 120 s is, on LATC);
* rate of climb: GGVSPD (this file has no WIC, so the vertical is not compared);
* radome 4.42 m ahead of the IRS (Ranadu LR), GPS antenna 4.30 m behind (LG = -4.30).
"""


import numpy as np
import pandas as pd
import pytest

from processing import airdata as ad
from processing import wind as wd
from processing.adapters.ncar_raf import list_variables, read_ncar_raf, recompute_wind
from tests.shared_data import data_file

RAF_PARTS = ("flights", "ncar_raf_ideas4_rf04", "RAFdata.nc")
BOOM_M = 4.42
BOOMGPS_M = -4.30


@pytest.fixture(scope="module")
def raf():
    return read_ncar_raf(data_file(*RAF_PARTS))


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def flightmet_wind(df, source="complementary", boom_m=BOOM_M, heading_offset_deg=0.0):
    """wind_ned on the file's inputs: (N, 3) NED and the pieces to cross-check it."""
    res = recompute_wind(df, boom_m, BOOMGPS_M, source, tau_s=120.0,
                         heading_offset_deg=heading_offset_deg)
    return res.wind_ned, res.pieces


def compare_with_ncar(df, w_ned):
    uvw = wd.ned_to_uvw(w_ned)
    u_ref, v_ref = wd.uv_from_speed_direction(df.wind_speed_ms.to_numpy(),
                                              df.wind_from_deg.to_numpy())
    speed, direction = wd.speed_direction(uvw[:, 0], uvw[:, 1])
    return {
        "vector_rms": rms(np.hypot(uvw[:, 0] - u_ref, uvw[:, 1] - v_ref)),
        "u_mean": float(np.mean(uvw[:, 0] - u_ref)),
        "v_mean": float(np.mean(uvw[:, 1] - v_ref)),
        "speed_rms": rms(speed - df.wind_speed_ms.to_numpy()),
        "direction_rms_deg": rms(wd.direction_difference_deg(direction,
                                                             df.wind_from_deg.to_numpy())),
        "mean_speed": float(np.mean(speed)),
        "mean_speed_ncar": float(df.wind_speed_ms.mean()),
    }


def test_reader_columns_units_and_metadata(raf):
    variables = list_variables(data_file(*RAF_PARTS))
    assert (variables.loc[variables.name != "Time", "fill_value"] == -32767.0).all()
    assert len(raf) == 301 and not raf.isna().any().any()
    assert (raf["raf_flags"] == 0).all()  # in flight at 7-9 km: nothing flagged
    assert str(raf.index[0]) == "2013-10-01 20:10:00+00:00"
    assert str(raf.index[-1]) == "2013-10-01 20:15:00+00:00"
    # GPS time: 2013-10-01 20:10:00 UTC is 16 s (the leap seconds then) after it on GPS
    gps0 = (pd.Timestamp("2013-10-01 20:10:00", tz="UTC")
            - pd.Timestamp("1980-01-06", tz="UTC")).total_seconds() + 16.0
    assert raf.gps_time_s.iloc[0] == gps0 and np.all(np.diff(raf.gps_time_s) == 1.0)
    assert "PRELIMINARY" in raf.attrs["global"]["WARNING"]
    assert raf.attrs["columns"]["static_pressure_pa"]["ncar_name"] == "PSXC"
    assert 30000 < raf.static_pressure_pa.min() and raf.static_pressure_pa.max() < 41000
    assert 230 < raf.ambient_temperature_k.mean() < 250
    assert "wind_up_ms" not in raf  # WIC is named in the attributes but not stored


def test_wind_matches_ncar_wsc_wdc(raf):
    """Recomputed wind vs NCAR's WSC/WDC.

    Measured (complementary): 0.51 m/s RMS vector difference, mean speed 42.79 vs 42.29 m/s
    (the data README's careful recomputation: ~0.5 m/s, 42.8 vs 42.3); GPS alone 0.52,
    IRS alone 0.48 (its 0.05 m/s east bias happens to offset part of the difference). The
    difference is almost all a steady eastward (lateral: heading ~3 deg) offset; see
    test_ncar_residual_is_a_constant_lateral_offset. Tolerances: vector and speed RMS
    < 0.6 m/s (measured + 0.09 m/s, i.e. a further 0.02 deg of heading or sideslip error at
    230 m/s fails it), direction RMS < 0.5 deg (measured 0.16 deg).
    """
    results = {}
    for source in ("complementary", "gps", "irs"):
        w, _ = flightmet_wind(raf, source)
        results[source] = compare_with_ncar(raf, w)
    no_boom = compare_with_ncar(raf, flightmet_wind(raf, boom_m=0.0)[0])
    for name, r in {**results, "complementary, no boom": no_boom}.items():
        print(f"\nRAF wind [{name}]: vector RMS {r['vector_rms']:.3f} m/s "
              f"(mean du {r['u_mean']:+.3f}, dv {r['v_mean']:+.3f}), "
              f"speed RMS {r['speed_rms']:.3f} m/s, "
              f"direction RMS {r['direction_rms_deg']:.3f} deg, "
              f"mean speed {r['mean_speed']:.2f} vs NCAR {r['mean_speed_ncar']:.2f}")
    best = results["complementary"]
    assert best["vector_rms"] < 0.6
    assert best["speed_rms"] < 0.6
    assert best["direction_rms_deg"] < 0.5
    assert best["mean_speed"] == pytest.approx(42.8, abs=0.1)
    assert best["mean_speed_ncar"] == pytest.approx(42.3, abs=0.1)
    # the lateral (east) offset explains it; the north component agrees to 0.05 m/s
    assert 0.4 < best["u_mean"] < 0.6 and abs(best["v_mean"]) < 0.05


def test_boom_correction_is_small_here_and_matters_only_in_the_turn(raf):
    """|heading rate| <= 1.2 deg/s in the final turn: boom term <= 4.42 * 0.021 = 0.09 m/s."""
    with_boom, _ = flightmet_wind(raf)
    without, _ = flightmet_wind(raf, boom_m=0.0)
    horizontal = np.hypot(*(with_boom - without)[:, :2].T)
    turning = np.abs(raf.roll_deg.to_numpy()) > 5.0
    print(f"\nboom effect on horizontal wind: straight max {horizontal[~turning].max():.4f}, "
          f"turn max {horizontal[turning].max():.4f} m/s")
    assert horizontal[~turning].max() < 0.02
    assert 0.03 < horizontal[turning].max() < 0.1


def test_ncar_residual_is_a_constant_lateral_offset(raf):
    """One constant heading offset (equivalently sideslip, on a northbound leg) removes it.

    Measured: +0.126 deg, leaving 0.045 m/s RMS. The file's THDG/SSLIP are not what produced
    WSC/WDC to within that offset; flightmet's equations are not the cause.
    """
    from scipy.optimize import minimize_scalar

    def cost(offset):
        return compare_with_ncar(raf, flightmet_wind(raf, heading_offset_deg=offset)[0])[
            "vector_rms"]

    fit = minimize_scalar(cost, bounds=(-1.0, 1.0), method="bounded")
    print(f"\nheading offset that best matches WSC/WDC: {fit.x:+.3f} deg, "
          f"RMS left {fit.fun:.3f} m/s")
    assert 0.08 < fit.x < 0.18
    assert fit.fun < 0.08


def test_wind_from_euler_equals_wind_ned_on_real_data(raf):
    w_vec, (roll, pitch, heading, dpitch, dhead, vn, ve) = flightmet_wind(raf)
    w_classic = wd.wind_from_euler(
        raf.tas_ms.to_numpy(), np.radians(raf.attack_deg.to_numpy()),
        np.radians(raf.sideslip_deg.to_numpy()), pitch, roll, heading, vn, ve,
        raf.gps_rate_of_climb_ms.to_numpy(), dpitch, dhead, boom_m=BOOM_M, boomgps_m=BOOMGPS_M)
    np.testing.assert_allclose(w_classic, w_vec, atol=1e-9, rtol=0)


def test_recovery_correction_reproduces_atx(raf):
    """ATX (= ATHR1) from RTH1 with NCAR's HARCO recovery factor r(M), dry Mach from QCXC/PSXC.

    The file carries no recovery attribute; RTH1/RTH2 are HARCO de-iced sensors and nimbus'
    default constant is 0.985 (initAC.c). Measured: RTH1 with r(M) (~0.983 here) matches
    ATX to 1e-6 K RMS (float32 storage); RTH2 is 0.1 K colder (its own sensor, not used
    for ATX); a constant 0.985 is 0.06 K off. Tolerance 1e-3 K for the reproduction.
    """
    mach = ad.mach_number(raf.impact_pressure_pa, raf.static_pressure_pa)
    r = ad.recovery_factor_harco(mach)
    atx = raf.ambient_temperature_k.to_numpy()
    cases = {
        "RTH1 HARCO r(M)": (raf.recovery_temperature_1_k, r),
        "RTH2 HARCO r(M)": (raf.recovery_temperature_2_k, r),
        "RTH1 r=0.985": (raf.recovery_temperature_1_k, 0.985),
        "RTH2 r=0.985": (raf.recovery_temperature_2_k, 0.985),
    }
    stats = {}
    for name, (t_r, rf) in cases.items():
        diff = ad.static_temperature_from_recovery(t_r.to_numpy(), mach, rf) - atx
        stats[name] = (float(np.mean(diff)), rms(diff))
        print(f"\n{name}: mean {stats[name][0]:+.6f} K, RMS {stats[name][1]:.6f} K")
    print(f"Mach {mach.min():.3f}-{mach.max():.3f}, r(M) {r.min():.4f}-{r.max():.4f}")
    assert stats["RTH1 HARCO r(M)"][1] < 1e-3
    assert stats["RTH2 HARCO r(M)"][1] < 0.3
    assert 0.03 < abs(stats["RTH1 r=0.985"][0]) < 0.1


def test_section6_iteration_on_real_data(raf):
    """The TAS/temperature iteration, started from RTH1, converges to ATX and TASX.

    cp = gamma R/(gamma - 1) makes r V^2/(2 cp) the same heating as r (gamma-1)/2 M^2.
    TASX is humidity-corrected: the moist Mach and sqrt(gamma R T) give it to 0.01 m/s.
    """
    mach = ad.mach_number(raf.impact_pressure_pa, raf.static_pressure_pa)
    sol = ad.tas_with_temperature_iteration(
        raf.impact_pressure_pa.to_numpy(), raf.static_pressure_pa.to_numpy(),
        raf.recovery_temperature_1_k.to_numpy(), recovery=ad.recovery_factor_harco(mach),
        cp_j_kg_k=ad.CP_DRY_J_KG_K)
    assert sol.converged
    print(f"\nsection-6 iteration on RTH1: {sol.iterations} iterations")
    np.testing.assert_allclose(sol.static_temperature_k, raf.ambient_temperature_k, atol=1e-4)
    moist = ad.moist_air_constants(raf.vapour_pressure_pa, raf.static_pressure_pa)
    mach_moist = ad.mach_number(raf.impact_pressure_pa, raf.static_pressure_pa, moist.gamma)
    tas = ad.tas_from_mach(mach_moist, raf.ambient_temperature_k, moist.gamma, moist.r_j_kg_k)
    diff = tas - raf.tas_ms
    print(f"TAS vs TASX: mean {diff.mean():+.4f} m/s, std {diff.std():.4f} m/s")
    assert abs(diff.mean()) < 0.02 and diff.std() < 0.002


def test_flow_angles_are_linear_in_pressure_ratio(raf):
    """SSLIP is linear in BDIFR/QCXC; ATTACK needs a Mach-dependent sensitivity.

    Measured: SSLIP = -0.053 + 21.68 BDIFR/QCXC deg, residual 1e-4 deg RMS; ATTACK linear
    fit 0.027 deg RMS, with (c1 + c2 M) 1e-4 deg RMS (the GV radome calibration has a
    Mach term). Tolerances 1e-3 deg for the exact forms, 0.05 deg for the linear ATTACK.
    """
    mach = ad.mach_number(raf.impact_pressure_pa, raf.static_pressure_pa)
    q = raf.impact_pressure_pa
    beta = ad.fit_flow_angle_calibration(raf.sideslip_deg, raf.p_beta_pa, q)
    alpha = ad.fit_flow_angle_calibration(raf.attack_deg, raf.p_alpha_pa, q)
    alpha_m = ad.fit_flow_angle_calibration(raf.attack_deg, raf.p_alpha_pa, q, mach=mach)
    for name, fit in (("SSLIP linear", beta), ("ATTACK linear", alpha),
                      ("ATTACK c1+c2*M", alpha_m)):
        print(f"\n{name}: c0 {fit.c0_deg:+.4f} c1 {fit.c1_deg:.4f} c2 {fit.c2_deg:.4f} deg, "
              f"residual RMS {fit.residual_rms_deg:.5f} max {fit.residual_max_deg:.5f} deg")
    assert beta.residual_rms_deg < 1e-3
    assert beta.c1_deg == pytest.approx(21.68, abs=0.05)
    assert alpha.residual_rms_deg < 0.05
    assert alpha_m.residual_rms_deg < 1e-3
    recomputed = ad.flow_angle_deg(raf.p_beta_pa, q, beta.c0_deg, beta.c1_deg)
    assert rms(recomputed - raf.sideslip_deg) < 1e-3


# ---------------------------------------------------------------------------------------------
# nimbus's own test files: the ground placeholders (IDEAS-4 rf02, 45 s at Jeffco) and the
# high-rate layout (hrt.nc, EPIC2001: VAR0-4 at 5 Hz, VAR5-9 at 25 Hz, values that are the
# sample's own time in seconds plus 0 or 500, so each sample says where it belongs)

GROUND_PARTS = ("flights", "ncar_nimbus_tests", "IDEAS-4rf02-expected.nc")
HRT_PARTS = ("flights", "ncar_nimbus_tests", "hrt.nc")


def test_ground_placeholders_are_flagged_and_not_measurements():
    from processing.adapters.ncar_raf import (
        FLAG_FLOW_ANGLE_PLACEHOLDER,
        FLAG_GROUND,
        FLAG_QC_CLAMPED,
        FLAG_WIND_PLACEHOLDER,
    )

    path = data_file(*GROUND_PARTS)
    raw = read_ncar_raf(path, mask_placeholders=False)
    df = read_ncar_raf(path)
    assert len(df) == 45
    # weight on wheels all 45 s; WSC = WDC = 0, QCXC = 0.01 hPa, ATTACK = SSLIP = 0 in the file
    assert (raw.weight_on_wheels == 1.0).all()
    assert (raw.wind_speed_ms == 0).all() and (raw.wind_from_deg == 0).all()
    assert np.allclose(raw.impact_pressure_pa, 1.0) and (raw.attack_deg == 0).all()
    for bit in (FLAG_GROUND, FLAG_WIND_PLACEHOLDER, FLAG_QC_CLAMPED,
                FLAG_FLOW_ANGLE_PLACEHOLDER):
        assert ((df.raf_flags & bit) != 0).all()
    assert df.attrs["flag_counts"]["on_ground"] == 45
    # placeholders are NaN, measurements stay (static pressure, ambient temperature)
    for col in ("wind_speed_ms", "wind_from_deg", "impact_pressure_pa", "tas_ms",
                "attack_deg", "sideslip_deg"):
        assert df[col].isna().all(), col
    assert df.static_pressure_pa.between(82000, 82100).all()
    # nimbus fill values (EWX, DPXC all 45 samples here) are NaN and flagged
    assert df.dew_point_k.isna().all() and (df.raf_flags & 1 != 0).all()
    # the wind recomputation skips them all and says so
    res = recompute_wind(raw, BOOM_M, BOOMGPS_M)
    assert np.isnan(res.wind_ned).all()
    assert res.skipped == {"total": 45, "on_ground": 45, "missing_input": 0}


def test_ground_from_speed_without_wow(raf):
    """Without WOW the ground phase is GPS speed < 15 m/s and TAS < 30 m/s: the RAFdata.nc
    flight at 230 m/s has none; the same file slowed down to taxi speed is all ground."""
    from processing.adapters.ncar_raf import flag_ground_placeholders

    assert "weight_on_wheels" not in raf and (raf.raf_flags == 0).all()
    slow = raf.assign(gps_vn_ms=raf.gps_vn_ms * 0.02, gps_ve_ms=raf.gps_ve_ms * 0.02,
                      tas_ms=raf.tas_ms * 0.05)
    flagged = flag_ground_placeholders(slow.drop(columns="raf_flags"))
    assert (flagged.raf_flags & 2 != 0).all()
    assert recompute_wind(flagged, BOOM_M, BOOMGPS_M).skipped["on_ground"] == len(raf)


def test_high_rate_variables_at_their_own_rate():
    from processing.adapters.ncar_raf import read_ncar_raf_rates

    path = data_file(*HRT_PARTS)
    rates = read_ncar_raf_rates(path)
    assert sorted(rates) == [5, 25]
    for rate, cols in ((5, [f"VAR{k}" for k in range(5)]),
                       (25, [f"VAR{k}" for k in range(5, 10)])):
        t = rates[rate]
        assert list(t.columns) == ["gps_time_s", *cols] and len(t) == 60 * rate
        seconds = (t.index - pd.Timestamp("2001-09-20 16:00:00", tz="UTC")).total_seconds()
        # each sample holds its own time (+500 s for VAR5): the offsets k/rate are nimbus's
        # (exact to float32 storage, 1e-4 s at 960)
        offset = 500.0 if rate == 25 else 0.0
        np.testing.assert_allclose(t[cols[0]].to_numpy() - offset, seconds, atol=1e-4)
        assert np.allclose(np.diff(seconds), 1.0 / rate)
    # the 1 Hz table keeps them apart and says so; on request it carries their 1 s means
    apart = read_ncar_raf(path, keep_unmapped=True)
    # no 1 Hz variable in this file: only the time and the flags
    assert list(apart.columns) == ["gps_time_s", "raf_flags"]
    assert apart.attrs["high_rate"] == {**{f"VAR{k}": 5 for k in range(5)},
                                        **{f"VAR{k}": 25 for k in range(5, 10)}}
    means = read_ncar_raf(path, keep_unmapped=True, high_rate="mean")
    # mean of i + k/5 over k = i + 0.4; of 500 + i + k/25 = 500 + i + 0.48
    np.testing.assert_allclose(means.VAR0, np.arange(60) + 0.4, atol=1e-4)
    np.testing.assert_allclose(means.VAR5, 500 + np.arange(60) + 0.48, atol=1e-4)
    assert means.attrs["columns"]["VAR5"]["resampled_from_hz"] == 25


def test_size_distributions_are_listed_not_dropped_silently():
    df = read_ncar_raf(data_file(*GROUND_PARTS))
    assert any(s.startswith("A1DC_LWIO ('Time', 'sps1', 'Vector64')")
               for s in df.attrs["skipped"])
