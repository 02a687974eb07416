"""The GPS lag against a fore-aft antenna error on synthetic flights (exact kinematics)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from processing.diagnostics.lag_confounding import lag_lever_confounding
from processing.diagnostics.residual_tests import ResidualStream
from processing.wind import body_rates_from_euler_rates

G = 9.80665


def _flight(speed_change: bool, tas: float = 55.0, bank_deg: float = 30.0):
    """A level coordinated turn at constant speed, then (optionally) a straight leg whose
    speed changes by 20 m/s; 40 Hz navigation, 5 Hz GPS epochs."""
    t = np.arange(0.0, 240.0, 0.025)
    turn = t < 120.0
    roll = np.where(turn, np.radians(bank_deg), 0.0)
    speed = np.where(turn, tas, tas + 10.0 * np.sin(2 * np.pi * (t - 120.0) / 60.0)
                     if speed_change else tas)
    rate = np.where(turn, G * np.tan(roll) / tas, 0.0)
    heading = np.cumsum(rate) * 0.025
    w = body_rates_from_euler_rates(roll, np.zeros_like(t), 0.0, 0.0, rate)
    nav = pd.DataFrame({"gps_time_s": t, "vn_ms": speed * np.cos(heading),
                        "ve_ms": speed * np.sin(heading), "vd_ms": 0.0,
                        "roll_deg": np.degrees(roll), "pitch_deg": 0.0,
                        "heading_deg": np.degrees(heading), "q_rads": w[:, 1],
                        "r_rads": w[:, 2]})
    te = np.arange(5.0, 235.0, 0.2)
    ctx = pd.DataFrame({"manoeuvre": np.where(te < 120.0, "turn_30", "straight")})
    stream = ResidualStream("gps_velocity", te, np.zeros((te.size, 3)),
                            np.full((te.size, 3), 0.02), ["n", "e", "d"], ctx)
    return nav, stream


def test_turns_at_one_speed_cannot_separate_the_lag_from_the_lever_arm():
    """In a steady turn both are lateral and proportional to the turn rate: correlation 1
    (to 1e-3, the smoothing of the acceleration at the turn's ends), and a 1 m fore-aft
    error looks like 1000 / V ms of lag (18.2 ms at 55 m/s, within 1 %)."""
    nav, stream = _flight(speed_change=False)
    c = lag_lever_confounding(stream, nav)
    assert c["correlation"] > 0.999
    assert not c["separable"]
    assert abs(c["lag_ms_per_m"]) == pytest.approx(1000.0 / 55.0, rel=0.01)
    assert "cannot separate" in c["description"]


def test_speed_changes_separate_them():
    """A straight leg whose speed swings by +-10 m/s carries the lag's signature alone:
    the correlation falls (0.9915: the turn's 5.7 m/s^2 outweighs the leg's 1 m/s^2), the
    lever arm's std with the lag free is 7.7 times that with it known, within 0.1 m, and
    the straight leg is where they differ."""
    nav, stream = _flight(speed_change=True)
    c = lag_lever_confounding(stream, nav)
    assert 0.98 < c["correlation"] < 0.995
    ratio = c["dx_std_lag_free_m"] / c["dx_std_lag_known_m"]
    assert ratio == pytest.approx(1.0 / np.sqrt(1.0 - c["correlation"] ** 2), rel=1e-9)
    assert c["separable"] and c["dx_std_lag_free_m"] < 0.1
    assert c["separating_manoeuvres"][0]["manoeuvre"] == "straight"



def test_a_lag_that_wanders_as_the_filter_lets_it_separates_them_less():
    """The bound with the lag a random walk: with a walk of 1e-6 ms/sqrt(s) it is the
    constant lag's (to 1e-4); with the filter's 1.3 ms/sqrt(s) it is larger, and the
    verdict and the sentence follow it."""
    nav, stream = _flight(speed_change=True)
    still = lag_lever_confounding(stream, nav, lag_walk_ms_per_sqrt_s=1e-6)
    assert still["dx_std_lag_walk_m"] == pytest.approx(still["dx_std_lag_free_m"], rel=1e-4)
    walking = lag_lever_confounding(stream, nav, lag_walk_ms_per_sqrt_s=1.3)
    assert walking["dx_std_lag_walk_m"] > 1.5 * walking["dx_std_lag_free_m"]
    assert walking["separable"] == (walking["dx_std_lag_walk_m"] <= 0.1)
    assert "wandering as the filter lets it, 1.3 ms/sqrt(s)" in walking["description"]
