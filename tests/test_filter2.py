"""Filter 2 (carrier-phase attitude) against the simulator's phase model and its truth.

Most tests fly the simulator's ``short`` scenario (take-off, a 30 deg orbit, landing) with
the realistic sensor defaults (3 mm phase noise, wing flex, antenna lever-arm error) and a
prior standing in for filter 1: the true attitude plus smooth errors of 0.15 deg (roll,
pitch) and 0.3 deg (heading), correlated over minutes like a velocity-matching filter's.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
from filterpy.kalman import KalmanFilter
from scipy.ndimage import gaussian_filter1d

from processing import frames
from processing.config import ConfigError, parse_aircraft, reference_aircraft
from processing.navigation import carrier_phase as cp
from processing.navigation import filter2 as f2
from processing.simulation.effects import SensorConfig
from processing.simulation.scenarios import make_truth
from processing.simulation.sensors import PHASE_MODULUS_CYCLES, simulate_sensors

LAM = frames.L1_WAVELENGTH_M
CFG = reference_aircraft()
R_B = CFG.gps2_m - CFG.gps1_m
DEG = np.pi / 180.0


# ------------------------------------------------------------------ helpers
def _phase_tables(streams):
    """Ingest-format phase tables from the simulator's frames, quantised as on the bus.

    The PHASE/SV frames and the truth's gps_phase rows come from the same (epoch, sat)
    nonzero() order, so the truth supplies the epoch time of each frame.
    """
    truth = streams.truth_extra["gps_phase"]
    out = []
    for b in (1, 2):
        ph, sv = streams.messages[f"GPS{b}_PHASE"], streams.messages[f"GPS{b}_SV"]
        tr = truth[truth["board"] == b]
        q = lambda v, s: np.round(v.to_numpy() / s) * s  # noqa: E731
        out.append(pd.DataFrame({
            "epoch_gps_time_s": tr["epoch_gps_time_s"].to_numpy(),
            "prn": ph["prn"].to_numpy().astype(np.uint8),
            "phase_cycles": np.mod(q(ph["phase"], 2.0**-8), PHASE_MODULUS_CYCLES),
            "lock_count": ph["lock_count"].to_numpy().astype(np.uint8),
            "cn0_dbhz": q(ph["cn0"], 0.25),
            "los_n": q(sv["los_n"], 1 / 32767), "los_e": q(sv["los_e"], 1 / 32767),
            "los_d": q(sv["los_d"], 1 / 32767),
        }))
    return out[0], out[1]


def _smooth_error(rng, n, dt, sigma):
    x = gaussian_filter1d(np.cumsum(rng.standard_normal(n)), 20.0 / dt, mode="nearest")
    x = x - x.mean()
    return x / x.std() * sigma


def _prior(truth, seed=0, sigma_deg=0.15, offset_deg=(0.0, 0.0, 0.0)):
    """Filter-1 stand-in at 40 Hz: truth + smooth errors (+ offsets), w_nb + gyro noise."""
    tab = truth.table.iloc[::int(round(truth.rate_hz / 40.0))]
    n, dt = len(tab), 1.0 / 40.0
    rng = np.random.default_rng(seed)
    s = sigma_deg * DEG
    out = pd.DataFrame({"gps_time_s": tab["gps_time_s"].to_numpy()})
    for k, (c, scale) in enumerate((("roll_rad", 1.0), ("pitch_rad", 1.0), ("heading_rad", 2.0))):
        out[c] = tab[c].to_numpy() + _smooth_error(rng, n, dt, scale * s) + offset_deg[k] * DEG
        out[c.replace("_rad", "_std_rad")] = scale * s + abs(offset_deg[k]) * DEG
    out["heading_rad"] = np.mod(out["heading_rad"], 2 * np.pi)
    for c, tc in (("p_rads", "wnb_x_rads"), ("q_rads", "wnb_y_rads"), ("r_rads", "wnb_z_rads")):
        out[c] = tab[tc].to_numpy() + rng.standard_normal(n) * 0.03 * DEG
    return out


def _truth_at(truth, t):
    tab = truth.table
    tt = tab["gps_time_s"].to_numpy()
    out = {c: np.interp(t, tt, tab[c].to_numpy()) for c in ("roll_rad", "pitch_rad", "phase")}
    out["heading_rad"] = np.interp(t, tt, np.unwrap(tab["heading_rad"].to_numpy()))
    return out


def _errors_deg(fix, truth):
    tr = _truth_at(truth, fix["gps_time_s"].to_numpy())
    roll = np.rad2deg(fix["roll_rad"] - tr["roll_rad"])
    heading = np.rad2deg(frames.wrap_pi(fix["heading_rad"] - tr["heading_rad"]))
    h_given_pitch = fix["heading_rad"] + fix["heading_pitch_slope"] * (
        tr["pitch_rad"] - fix["pitch_rad"])
    heading_gp = np.rad2deg(frames.wrap_pi(h_given_pitch - tr["heading_rad"]))
    return roll, heading, heading_gp, np.round(tr["phase"])


def _rms(x):
    return float(np.sqrt(np.nanmean(np.asarray(x) ** 2)))


@pytest.fixture(scope="module")
def short():
    """The short scenario with realistic sensors; slips off so each test injects its own.

    Rigid wing: filter 2's baseline is the declared one, and a bending wing moves both tips
    inboard by d sin(dihedral) (7 cm shorter with the parked droop), which its model leaves
    out; the chain's tests run with the bending on."""
    truth = make_truth("short", 3)
    streams = simulate_sensors(truth, SensorConfig.from_effects({"cycle_slips": 0.0,
                                                                 "wing_flex": 0.0}, 3))
    p1, p2 = _phase_tables(streams)
    return truth, streams, p1, p2, _prior(truth, 3)


@pytest.fixture(scope="module")
def short_run(short):
    truth, _, p1, p2, prior = short
    return f2.run_filter2(p1, p2, prior, R_B, CFG)


# ------------------------------------------------------------------ preprocessing
def test_unwrap_handles_the_2_24_wrap():
    t = 1e9 + 0.2 * np.arange(400)
    true = 2.0**24 - 50_000.0 + 1234.5678 * np.arange(400)  # crosses 2^24 once
    df = pd.DataFrame({"epoch_gps_time_s": t, "prn": 7, "phase_cycles": np.mod(true, 2**24),
                       "lock_count": 3})
    u = cp.unwrap_phase(df)
    assert u["arc"].nunique() == 1
    # The arc starts below 2^24, so the unwrapped phase is the true one; exact to float64.
    np.testing.assert_allclose(u["phase_unwrapped_cycles"], true, rtol=0, atol=1e-6)


def test_dd_removes_both_board_clocks(short):
    _, _, p1, p2, _ = short
    rng = np.random.default_rng(1)
    epochs = np.unique(p1["epoch_gps_time_s"])
    clocks = []
    for _ in range(2):
        # On the bus scale (2^-8 cycle), as a receiver reports its phase.
        c = pd.Series(rng.integers(0, 2**32, epochs.size) / 256.0, index=epochs)
        clocks.append(c)
    q1, q2 = p1.copy(), p2.copy()
    for q, c in ((q1, clocks[0]), (q2, clocks[1])):
        q["phase_cycles"] = np.mod(q["phase_cycles"] + c.reindex(q["epoch_gps_time_s"])
                                   .to_numpy(), 2**24)
    dd0 = cp.double_differences(cp.single_differences(p1, p2))
    dd1 = cp.double_differences(cp.single_differences(q1, q2))
    # The clock steps between epochs make the per-satellite phases jump arbitrarily, but a
    # per-epoch term common to a board is all they are: DDs differ by whole 2^24 multiples
    # at most (taken up by the arcs' integers), never by a fraction.
    d = (dd1["dd_cycles"] - dd0["dd_cycles"]).to_numpy()
    frac = d - np.round(d)
    assert np.max(np.abs(frac)) < 1e-6


def test_phase_sign_convention_matches_simulator(short):
    """DD_obs - (s_j - s_k)^T C_nb r_b / lambda is an integer per arc (Eqs. 15-18 signs)."""
    truth, _, p1, p2, _ = short
    dd = cp.double_differences(cp.single_differences(p1, p2))
    tr = _truth_at(truth, dd["epoch_gps_time_s"].to_numpy())
    dlos = dd[["dlos_n", "dlos_e", "dlos_d"]].to_numpy()
    geo = cp.geometric_cycles(dlos, tr["roll_rad"], tr["pitch_rad"], tr["heading_rad"], R_B)
    res = dd["dd_cycles"].to_numpy() - geo
    frac = res - np.round(res)
    # 3 mm phase noise -> 0.03 cycles per DD; flexure adds a little: 0.1 is > 3 sigma.
    assert _rms(frac) < 0.05
    wrong = dd["dd_cycles"].to_numpy() + geo
    assert _rms(wrong - np.round(wrong)) > 0.2  # the opposite sign would not be integer


def test_dcm_partials_match_frames():
    ang = np.array([0.3, -0.1, 2.0])
    m = f2.dcm_and_partials(*ang)
    np.testing.assert_allclose(m[0], frames.euler_to_dcm(*ang), atol=1e-15)
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1e-6
        num = (frames.euler_to_dcm(*(ang + d)) - frames.euler_to_dcm(*(ang - d))) / 2e-6
        np.testing.assert_allclose(m[k + 1], num, atol=1e-9)


# ------------------------------------------------------------------ ambiguities
def test_ambiguity_search_with_prior_off_by_0p3_deg(short):
    truth, streams, p1, p2, prior = short
    sd = cp.single_differences(p1, p2)
    tr_phase = streams.truth_extra["gps_phase"]
    tab = _truth_at(truth, sd["epoch_gps_time_s"].to_numpy())
    airborne = np.flatnonzero(np.isin(tab["phase"], [3.0, 5.0]))
    t_e = sd["epoch_gps_time_s"].to_numpy()[airborne[len(airborne) // 2]]
    rows = sd[sd["epoch_gps_time_s"] == t_e].sort_values("elevation_rad", ascending=False)
    ref, oth = rows.iloc[0], rows.iloc[1:]
    y = oth["sd_cycles"].to_numpy() - ref["sd_cycles"]
    cols = ["los_n", "los_e", "los_d"]
    dlos = oth[cols].to_numpy(float) - ref[cols].to_numpy(float)[None, :]
    tt = _truth_at(truth, np.array([t_e]))
    ang0 = np.array([tt["roll_rad"][0], tt["pitch_rad"][0], tt["heading_rad"][0]])
    ang0 = ang0 + np.array([0.3, 0.1, -0.3]) * DEG
    sig = np.array([0.2, 0.2, 0.2]) * DEG
    ok, nint, ang, ratio, _, _ = f2.search_ambiguities(
        y, dlos, ang0, sig, 0.0, R_B, LAM, np.sqrt(2) * 0.0035 / LAM, 4.0, 3 * DEG, 3.0)
    assert ok and ratio > 3.0
    # Truth integers: the simulator's per-lock ambiguities (+ slips, none here); our
    # unwrapped phase starts from the value modulo 2^24, hence the comparison modulo 2^24.
    at = tr_phase[tr_phase["epoch_gps_time_s"] == t_e].set_index(["board", "prn"])
    n_true = at["ambiguity_cycles"] + at["slip_total_cycles"]

    def sd_int(prn):
        return n_true.loc[(2, prn)] - n_true.loc[(1, prn)]

    n_dd_true = np.array([sd_int(p) - sd_int(ref["prn"]) for p in oth["prn"]])
    # Clocks cancel exactly in the DD; unwrapping from the phase modulo 2^24 adds a whole
    # multiple of 2^24 per arc, so the integers must agree modulo 2^24, exactly.
    d = wrap = np.mod(nint - n_dd_true, 2**24)
    d = np.where(wrap > 2**23, wrap - 2**24, wrap)
    np.testing.assert_array_equal(d, 0.0)
    true_ang = ang0 - np.array([0.3, 0.1, -0.3]) * DEG
    # Roll and heading come back from 0.3 deg off to within the 0.1 deg pitch offset's
    # coupling (tan(roll) x 0.1 deg) plus noise.
    assert np.max(np.abs(np.rad2deg(ang - true_ang)[[0, 2]])) < 0.15


def test_filter_resolves_with_biased_prior(short):
    truth, _, p1, p2, _ = short
    prior = _prior(truth, 5, offset_deg=(0.3, 0.0, 0.3))
    res = f2.run_filter2(p1, p2, prior, R_B, CFG)
    roll, heading, _, phase = _errors_deg(res.attitude_fix, truth)
    level = res.attitude_fix["valid"].to_numpy() & (phase == 3)
    assert res.report["searches_accepted"] >= 1 and res.report["ambiguity_success"] == 1.0
    # A wrong integer set would show as >= 0.3 deg (a third of a cycle over 95 cycles).
    assert _rms(roll[level]) < 0.03 and _rms(heading[level]) < 0.03


# ------------------------------------------------------------------ accuracy
def test_fix_accuracy_level_and_turn(short, short_run):
    truth = short[0]
    fix = short_run.attitude_fix
    roll, heading, heading_gp, phase = _errors_deg(fix, truth)
    v = fix["valid"].to_numpy()
    level, orbit = v & (phase == 3), v & (phase == 5)
    assert level.sum() > 100 and orbit.sum() > 300
    assert v[(phase >= 3) & (phase <= 5)].mean() > 0.97
    # 3 mm phase over an 18 m baseline: ~0.02 deg per DD, fewer in a filter; 0.03 deg is
    # the brief's upper target.
    assert _rms(roll[level]) < 0.03 and _rms(heading[level]) < 0.02
    assert _rms(roll[orbit]) < 0.03
    # In the 30 deg bank the heading of a single baseline follows the prior's pitch error
    # (d psi = d theta tan phi, prior pitch 0.15 deg); given the true pitch it is as good
    # as level.
    assert _rms(heading_gp[orbit]) < 0.03
    assert _rms(heading[orbit]) < 0.15 * np.tan(30 * DEG) * 1.5 + 0.03
    # The reported standard deviations are honest to within a factor of two.
    assert 0.5 < _rms(roll[level]) / np.rad2deg(np.nanmedian(fix["roll_std_rad"][level])) < 2


def test_innovations_consistent(short_run):
    inn = short_run.innovations
    used = inn[inn["used"]]
    per_epoch = used.groupby("gps_time_s").first()
    nis_per_dd = (per_epoch["nis"] / per_epoch["n_dd"]).mean()
    # A consistent filter gives 1; 0.5-1.5 allows the conservative 3.5 mm phase sigma.
    assert 0.4 < nis_per_dd < 1.5
    assert {"gps_time_s", "prn", "reference_prn", "innovation_cycles",
            "predicted_std_cycles", "nis"} <= set(inn.columns)


# ------------------------------------------------------------------ slips
def _sat_with_long_arc(p1, t_from):
    counts = p1[p1["epoch_gps_time_s"] > t_from].groupby("prn").size()
    return int(counts.idxmax())


def test_flagged_slip_re_resolves(short, short_run):
    truth, _, p1, p2, prior = short
    t_slip = p2["epoch_gps_time_s"].quantile(0.6)
    prn = _sat_with_long_arc(p2, t_slip)
    q2 = p2.copy()
    after = (q2["prn"] == prn) & (q2["epoch_gps_time_s"] >= t_slip)
    q2.loc[after, "lock_count"] = (q2.loc[after, "lock_count"].astype(int) + 1) % 256
    q2.loc[after, "phase_cycles"] = np.mod(q2.loc[after, "phase_cycles"] + 123457.0, 2**24)
    res = f2.run_filter2(p1, q2, prior, R_B, CFG)
    assert res.report["slips_flagged"] == 1
    assert res.report["arc_breaks"] >= short_run.report["arc_breaks"] + 1
    assert res.report["ambiguities_rounded"] >= short_run.report["ambiguities_rounded"] + 1
    roll, heading, _, phase = _errors_deg(res.attitude_fix, truth)
    v = res.attitude_fix["valid"].to_numpy() & (res.attitude_fix["gps_time_s"] >= t_slip)
    assert _rms(roll[v & (phase == 5)]) < 0.03 and _rms(heading[v & (phase == 3)]) < 0.03


def test_unflagged_one_cycle_slip_detected(short):
    truth, _, p1, p2, prior = short
    t_slip = float(p1["epoch_gps_time_s"].quantile(0.55))
    t_slip = p1["epoch_gps_time_s"].to_numpy()[np.argmin(np.abs(p1["epoch_gps_time_s"]
                                                                 - t_slip))]
    prn = _sat_with_long_arc(p1, t_slip)
    q1 = p1.copy()
    after = (q1["prn"] == prn) & (q1["epoch_gps_time_s"] >= t_slip)
    q1.loc[after, "phase_cycles"] = np.mod(q1.loc[after, "phase_cycles"] + 1.0, 2**24)
    res = f2.run_filter2(q1, p2, prior, R_B, CFG)
    sd = res.single_differences
    hit = sd[sd["unflagged_slip"]]
    assert len(hit) == 1
    assert hit["prn"].iloc[0] == prn and hit["epoch_gps_time_s"].iloc[0] == t_slip
    assert hit["slip_estimate_cycles"].iloc[0] == -1.0  # board 1 up -> SD (2 - 1) down
    roll, heading, _, phase = _errors_deg(res.attitude_fix, truth)
    v = res.attitude_fix["valid"].to_numpy()
    assert _rms(roll[v & (phase == 5)]) < 0.03 and _rms(heading[v & (phase == 3)]) < 0.03


def test_simulated_slips_in_turns_are_caught(short):
    """The simulator's own undetected slips (a high rate, banked flight only)."""
    truth, _, _, _, prior = short
    streams = simulate_sensors(truth, SensorConfig.from_effects({"cycle_slips": 6.0}, 3))
    p1, p2 = _phase_tables(streams)
    res = f2.run_filter2(p1, p2, prior, R_B, CFG)
    slips = streams.truth_extra["cycle_slips"]
    # A slip shows in the SD unless both boards slipped alike on that satellite and epoch.
    signed = slips.assign(j=np.where(slips["board"] == 2, 1.0, -1.0) * slips["jump_cycles"])
    net = signed.groupby(["epoch_gps_time_s", "prn"])["j"].sum()
    expected = int((net != 0).sum())
    assert expected >= 5
    assert res.report["slips_unflagged"] >= expected - 1
    roll, heading, heading_gp, phase = _errors_deg(res.attitude_fix, truth)
    v = res.attitude_fix["valid"].to_numpy()
    clean = f2.run_filter2(*_phase_tables(simulate_sensors(
        truth, SensorConfig.from_effects({"cycle_slips": 0.0}, 3))), prior, R_B, CFG)
    _, _, hgp0, _ = _errors_deg(clean.attitude_fix, truth)
    orbit = v & (phase == 5)
    # Detected, not absorbed: the orbit's heading error barely moves (brief: < +50 %).
    assert _rms(heading_gp[orbit]) < 1.5 * _rms(hgp0[orbit])


# ------------------------------------------------------------------ loss of satellites
def test_too_few_satellites_reports_invalid(short):
    truth, _, p1, p2, prior = short
    t = np.unique(p1["epoch_gps_time_s"])
    t0, t1 = t[len(t) // 2], t[len(t) // 2] + 20.0
    keep_prns = p1[p1["epoch_gps_time_s"] == t0]["prn"].to_numpy()[:3]
    win = lambda p: ((p["epoch_gps_time_s"] >= t0) & (p["epoch_gps_time_s"] < t1)  # noqa: E731
                     & ~p["prn"].isin(keep_prns))
    q1, q2 = p1[~win(p1)], p2[~win(p2)]
    res = f2.run_filter2(q1, q2, prior, R_B, CFG)
    fix = res.attitude_fix
    inside = (fix["gps_time_s"] >= t0 + 1.2) & (fix["gps_time_s"] < t1)
    assert not fix.loc[inside, "valid"].any()
    assert fix.loc[inside, ["roll_rad", "heading_rad"]].isna().all().all()
    assert res.report["reinit_too_few_satellites"] >= 1
    after = (fix["gps_time_s"] > t1 + 5.0) & (fix["gps_time_s"] < t1 + 60.0)
    assert fix.loc[after, "valid"].mean() > 0.9
    roll, heading, _, _ = _errors_deg(fix, truth)
    ok = after & fix["valid"]
    assert _rms(roll[ok]) < 0.03


# ------------------------------------------------------------------ rate measurements
def _with_corrections(prior, seed=0, step_deg=(0.03, 0.0, 0.08), keep=0.97):
    """The prior's attitude with filter-1-like corrections at the 5 Hz epochs: AR(1) jumps
    (0.03 deg roll, 0.08 deg heading per update, ~0.3 deg standing heading error) that its
    body rates, the gyros, do not contain."""
    out = prior.copy()
    t = out["gps_time_s"].to_numpy()
    k = np.floor((t - t[0]) / 0.2).astype(int)
    rng = np.random.default_rng(seed)
    for c, s in zip(("roll_rad", "pitch_rad", "heading_rad"), step_deg, strict=True):
        e = np.zeros(k.max() + 1)
        w = rng.standard_normal(e.size) * s * DEG
        for i in range(1, e.size):
            e[i] = keep * e[i - 1] + w[i]
        out[c] = out[c] + e[k]
        std = c.replace("_rad", "_std_rad")
        out[std] = np.hypot(out[std], s * DEG / np.sqrt(1.0 - keep**2))
    return out


def test_gyro_rates_ignore_the_priors_corrections(short):
    """Filter 1's updates move its attitude without a rotation: the attitude change between
    epochs is no rate measurement (it drags filter 2 off its integers); the gyros are."""
    truth, _, p1, p2, prior = short
    res = f2.run_filter2(p1, p2, _with_corrections(prior), R_B, CFG)
    roll, _, heading_gp, _ = _errors_deg(res.attitude_fix, truth)
    v = res.attitude_fix["valid"].to_numpy()
    assert v.mean() > 0.95 and res.health.status == "ok"
    # As with a smooth prior (test_fix_accuracy_level_and_turn): a wrong integer would be
    # >= 0.3 deg.  Heading given the true pitch: the prior's pitch error is not the DDs'.
    assert _rms(roll[v]) < 0.03 and _rms(heading_gp[v]) < 0.03


# ------------------------------------------------------------------ phase sign
@pytest.fixture(scope="module")
def both_signs(short):
    """The short flight's phase written with either sign (same draws), slips at their default
    rate, and a prior with 0.15/0.3 deg smooth errors."""
    truth = short[0]
    cfg = SensorConfig.from_effects({"wing_flex": 0.0}, 4)  # rigid wing, as ``short``
    tables = {sign: _phase_tables(simulate_sensors(truth, dataclasses.replace(
        cfg, phase_sign=sign))) for sign in (cp.PHASE_SIGN_RINEX, cp.PHASE_SIGN_DOPPLER)}
    return truth, tables, _prior(truth, 4)


@pytest.fixture(scope="module")
def sign_runs(both_signs):
    truth, tables, prior = both_signs
    return {sign: f2.run_filter2(p1, p2, prior, R_B, CFG) for sign, (p1, p2) in tables.items()}


def test_phase_sign_detected_from_the_data(both_signs):
    truth, tables, prior = both_signs
    for sign, (p1, p2) in tables.items():
        sd = cp.single_differences(p1, p2)
        pri = cp.prior_at_epochs(prior, np.unique(sd["epoch_gps_time_s"]))
        ev = cp.phase_sign_evidence(sd, pri, R_B)
        assert ev["sign"] == sign
        # A 0.05-cycle DD noise against >= 0.3-cycle changes: a wrong vote needs a 6-sigma
        # error or a slip inside the 2 s, a few in a thousand; 0.97 leaves room for slips.
        agree = ev["fraction_rinex"] if sign > 0 else 1.0 - ev["fraction_rinex"]
        assert ev["pairs"] >= 200 and agree > 0.97
        assert abs(ev["slope"] - sign) < 0.05  # the prediction is the range change itself


def test_both_phase_signs_give_the_same_heading(both_signs, sign_runs):
    truth = both_signs[0]
    rms = {}
    for sign, res in sign_runs.items():
        rep = res.report["phase_sign"]
        assert (rep["detected"], rep["used"], rep["source"]) == (sign, sign, "data")
        assert rep["warning"] is None and res.health.status == "ok"
        assert res.report["valid_fraction"] > 0.8
        _, heading, _, _ = _errors_deg(res.attitude_fix, truth)
        rms[sign] = _rms(heading)
    # The sign only flips the phase noise seen by the filter (same draws): the heading error
    # RMS of the two runs agrees to 0.01 deg (the requirement).
    assert abs(rms[1] - rms[-1]) < 0.01, rms
    assert max(rms.values()) < 0.1


def test_declared_sign_contradicted_by_the_data_warns(both_signs):
    truth, tables, prior = both_signs
    cfg = dataclasses.replace(CFG, phase_sign=cp.PHASE_SIGN_DOPPLER)
    res = f2.run_filter2(*tables[cp.PHASE_SIGN_RINEX], prior, R_B, cfg)
    rep = res.report["phase_sign"]
    assert rep["declared"] == -1 and rep["used"] == 1
    assert "contradicted by the data" in rep["warning"]
    # A warning that reaches the job, not a degradation: the data's sign gives sound fixes.
    assert res.health.status == "ok" and rep["warning"] in res.health.warnings
    assert res.report["valid_fraction"] > 0.8  # the data's sign was used


def test_wrong_sign_without_detection_says_why(both_signs):
    truth, tables, prior = both_signs
    cfg = dataclasses.replace(CFG, phase_sign=cp.PHASE_SIGN_DOPPLER)
    opt = f2.Filter2Options(detect_phase_sign=False)
    res = f2.run_filter2(*tables[cp.PHASE_SIGN_RINEX], prior, R_B, cfg, opt)
    assert res.report["valid_fraction"] < 0.05  # DDs of the wrong sign fit no attitude
    why = " ".join(res.report["why_few_fixes"])
    assert "phase sign -1 declared, not confirmed by the data" in why
    assert "ambiguities not" in why
    assert res.health.status == "degraded"
    assert res.health.checks["fix_fraction"]["why_few"] == res.report["why_few_fixes"]


def test_three_satellites_say_why(short):
    truth, _, p1, p2, prior = short
    keep = p1.groupby("prn").size().sort_values().index[-3:]
    res = f2.run_filter2(p1[p1["prn"].isin(keep)], p2[p2["prn"].isin(keep)], prior, R_B, CFG)
    assert res.report["epochs_valid"] == 0
    assert any(w.startswith("too few common satellites: fewer than 5 on 100%")
               for w in res.report["why_few_fixes"])
    assert res.health.status == "degraded"


def test_phase_sign_config_key():
    base = {"positions": {"gps1": [0, -9, 0], "gps2": [0, 9, 0], "probe": [0, 8, 0]}}
    assert parse_aircraft(base).phase_sign == "auto"
    for v in ("auto", 1, -1):
        assert parse_aircraft({**base, "gps": {"phase_sign": v}}).phase_sign == v
    for bad in (0, 2, "rinex", True, 1.0):
        with pytest.raises(ConfigError, match=r"\[gps\]\.phase_sign"):
            parse_aircraft({**base, "gps": {"phase_sign": bad}})


# ------------------------------------------------------------------ second order (Eqs. 34-42)
def _synthetic_roll_in(seed=0):
    """Phase tables from a smooth roll-in (0 -> 45 deg in 2.5 s) with the simulator's model:
    phase = -range / lambda + clock_board + N (mod 2^24), far-field geometry."""
    rng = np.random.default_rng(seed)
    t = 1.4e9 + 0.2 * np.arange(300)
    tau = np.clip((t - t[100]) / 2.5, 0, 1)
    roll = 45 * DEG * (tau**3 * (10 - 15 * tau + 6 * tau**2))  # C2-smooth step
    pitch = np.full(t.size, 2 * DEG)
    heading = 1.0 + np.cumsum(np.r_[0, np.diff(t)] * 9.81 / 80 * np.tan(roll))
    el = np.deg2rad([80, 60, 45, 35, 25, 20, 50, 15])
    az = np.deg2rad([0, 50, 120, 200, 260, 320, 160, 80])
    los = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
    c_nb = frames.euler_to_dcm(roll, pitch, heading)
    tables = []
    for r in (CFG.gps1_m, CFG.gps2_m):
        ant = frames.mat_vec(c_nb, np.broadcast_to(r, (t.size, 3)))
        rho = 2.2e7 + 600.0 * (t - t[0])[:, None] - ant @ los.T
        clock = rng.uniform(0, 2**24) + 80.0 * (t - t[0])
        total = (-rho / LAM + clock[:, None] + rng.integers(-2**22, 2**22, 8)
                 + rng.standard_normal(rho.shape) * 0.003 / LAM)
        tables.append(pd.DataFrame({
            "epoch_gps_time_s": np.repeat(t, 8), "prn": np.tile(np.arange(1, 9), t.size),
            "phase_cycles": np.mod(total, 2**24).ravel(), "lock_count": 1, "cn0_dbhz": 45.0,
            "los_n": np.tile(los[:, 0], t.size), "los_e": np.tile(los[:, 1], t.size),
            "los_d": np.tile(los[:, 2], t.size)}))
    w = np.gradient(np.column_stack([roll, pitch, heading]), t, axis=0)
    prior = pd.DataFrame({"gps_time_s": t, "roll_rad": roll, "pitch_rad": pitch,
                          "heading_rad": heading})
    # Body rates whose Euler rates are the true ones (the inverse of euler_rates).
    sr, cr = np.sin(roll), np.cos(roll)
    cp_, sp = np.cos(pitch), np.sin(pitch)
    prior["p_rads"] = w[:, 0] - sp * w[:, 2]
    prior["q_rads"] = cr * w[:, 1] + sr * cp_ * w[:, 2]
    prior["r_rads"] = -sr * w[:, 1] + cr * cp_ * w[:, 2]
    return tables[0], tables[1], prior, t[100], t[100] + 2.5


def test_second_order_lowers_roll_in_prediction_residual():
    p1, p2, prior, t_a, t_b = _synthetic_roll_in()
    rms = {}
    for second in (False, True):
        opt = f2.Filter2Options(second_order=second, rate_source="epoch")
        res = f2.run_filter2(p1, p2, prior, R_B, None, opt)
        inn = res.innovations
        sel = (inn["gps_time_s"] >= t_a) & (inn["gps_time_s"] <= t_b)
        rms[second] = _rms(inn.loc[sel, "innovation_cycles"])
        assert res.attitude_fix["valid"].iloc[-50:].all()
    # Eqs. 19-24 miss 1/2 phi'' dt^2 (~0.1 deg, ~0.15 cycles) entering the turn.
    assert rms[True] < 0.7 * rms[False]


def test_euler_rates_inverse():
    ang = np.array([[0.4, 0.1, 1.0]])
    w = np.array([[0.05, -0.02, 0.1]])
    e = cp.euler_rates(ang, w)
    c0 = frames.euler_to_dcm(*ang[0])
    c1 = frames.euler_to_dcm(*(ang[0] + 1e-6 * e[0]))
    skew = (c0.T @ (c1 - c0)) / 1e-6  # C_nb' = C_nb [w_nb x]
    np.testing.assert_allclose([skew[2, 1], skew[0, 2], skew[1, 0]], w[0], atol=1e-6)


# ------------------------------------------------------------------ filterpy cross-check
@pytest.mark.parametrize("second", [False, True])
def test_kalman_steps_match_filterpy(second):
    rng = np.random.default_rng(4)
    opt = f2.Filter2Options(second_order=second)
    n = f2._n_states(second, True)
    x = np.r_[0.1, 0.02, 1.0, 0.01, 0.0, 0.02, np.zeros(n - 6)]
    p = np.diag(np.r_[np.full(3, (0.2 * DEG) ** 2), np.full(n - 3, 1e-4)])
    kf = KalmanFilter(dim_x=n, dim_z=6 + 5)
    kf.x, kf.P = x.copy(), p.copy()
    dlos = rng.normal(size=(5, 3)) * 0.5
    for _ in range(6):
        f = f2.transition_matrix(0.2, second, True)
        q = f2.process_noise(0.2, opt, second, True)
        x, p = f2.kf_predict(x, p, f, q)
        kf.predict(F=f, Q=q)
        y = rng.normal(size=5) * 0.05 + f2.dd_geometry(x[:3], x[-1], dlos, R_B, LAM)[0]
        nu, h, r = f2.measurement_model(
            x, x[:3] + rng.normal(size=3) * 1e-3, x[3:6] + rng.normal(size=3) * 1e-4,
            np.full(3, 0.2 * DEG), 0.02 * DEG, 0.1, y, dlos, R_B, LAM, 0.026, second, True)
        # filterpy's linear update sees z - H x; the EKF innovation is nu = z - h(x).
        kf.update(nu + h @ kf.x, R=r, H=h)
        x, p = f2.kf_update(x, p, nu, h, r)
        np.testing.assert_allclose(x, kf.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(p, kf.P, rtol=1e-7, atol=1e-15)


def test_report_and_columns(short_run):
    fix = short_run.attitude_fix
    for c in ("gps_time_s", "roll_rad", "heading_rad", "pitch_rad", "roll_std_rad",
              "heading_std_rad", "valid", "n_sats", "ambiguity_state"):
        assert c in fix
    assert set(fix["ambiguity_state"]) <= set(f2.STATE_NAMES.values())
    rep = short_run.report
    for k in ("epochs", "epochs_valid", "searches_accepted", "slips_flagged",
              "slips_unflagged", "reinitialisations", "ambiguity_success"):
        assert k in rep
    assert fix.loc[~fix["valid"], "roll_rad"].isna().all()


def test_the_search_fits_the_baseline_scale_of_antennas_surveyed_to_centimetres():
    """The declared baseline 3.3 cm short of the true one (0.18 %, the mismatch draw of the
    turbulence leg's seed 608: antennas surveyed to 1 cm per axis): with the scale held no
    candidate passes the chi-square check, and filter 2 fixed 23 % of that flight's epochs;
    with the scale fitted within its prior (2e-3) the true integers are found, and that
    flight fixes 99.7 %. One epoch's eight DDs (5 mm of noise each) give the scale to a few
    1e-4 (6 mm of baseline); filter 2's scale state refines it from there."""
    rng = np.random.default_rng(4)
    m = 8
    los = rng.normal(size=(m + 1, 3))
    los[:, 2] = -np.abs(los[:, 2])  # satellites above the horizon
    los /= np.linalg.norm(los, axis=1)[:, None]
    dlos = los[1:] - los[0]
    ang = np.array([2.0, 3.0, 40.0]) * DEG
    true_scale = 0.033 / np.linalg.norm(R_B)
    pred, _ = f2.dd_geometry(ang, true_scale, dlos, R_B, LAM)
    n_true = rng.integers(-40, 40, size=m).astype(float)
    sigma_sd = np.sqrt(2) * 0.0035 / LAM
    y = pred + n_true + rng.multivariate_normal(np.zeros(m), f2.dd_covariance(m, sigma_sd))
    ang0 = ang + np.array([0.05, 0.02, -0.08]) * DEG
    sig = np.array([0.1, 0.05, 0.15]) * DEG
    held = f2.search_ambiguities(y, dlos, ang0, sig, 0.0, R_B, LAM, sigma_sd, 4.0, 3 * DEG, 3.0)
    fitted = f2.search_ambiguities(y, dlos, ang0, sig, 0.0, R_B, LAM, sigma_sd, 4.0, 3 * DEG,
                                   3.0, 2e-3)
    assert not held[0] and held[4] > m + 5.0 * np.sqrt(2.0 * m)
    ok, nint, _, ratio, chi, scale = fitted
    assert ok and ratio > 3.0 and chi < m + 5.0 * np.sqrt(2.0 * m)
    assert np.array_equal(nint, n_true)
    assert scale == pytest.approx(true_scale, abs=5e-4)
