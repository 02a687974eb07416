"""What a 40 Hz inertial sample stands for ([clock] inertial_samples), and the attitude
reference of filter 1's accelerometer angles."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from processing.config import ConfigError, load_aircraft
from processing.inertial_samples import as_interval_means, consecutive, inertial_stream
from processing.navigation import filter1


def _stream(t, x, seq=None):
    df = pd.DataFrame({"gps_time_s": t, "p_dps": x, "q_dps": x, "r_dps": x, "ax_ms2": x,
                       "ay_ms2": x, "az_ms2": x})
    df["seq"] = (np.arange(t.size) if seq is None else seq) % 256
    return df


def test_instantaneous_samples_become_the_cycle_means():
    """Point samples of a 4 Hz sinusoid (the bending mode, 40 Hz): their trapezoid is the
    mean over the 25 ms before each stamp to the line's error ((w dt)^2 / 12 = 3.3 % of the
    amplitude), where taking the samples for the means is off by half a cycle (31 %)."""
    f, dt = 4.0, 0.025
    t = np.arange(2000) * dt
    w = 2 * np.pi * f
    out = as_interval_means(_stream(t, np.sin(w * t)), ("p_dps",))
    exact_mean = (np.cos(w * (t - dt)) - np.cos(w * t)) / (w * dt)
    err = out["p_dps"].to_numpy()[1:] - exact_mean[1:]
    assert np.max(np.abs(err)) < 0.035
    assert np.max(np.abs(np.sin(w * t) - exact_mean)[1:]) > 0.30
    # the first sample has no predecessor and is kept as it is
    assert out["p_dps"].iloc[0] == pytest.approx(0.0)


def test_a_gap_keeps_the_sample_after_it():
    t = np.r_[np.arange(10) * 0.025, 0.5 + np.arange(10) * 0.025]
    seq = np.r_[np.arange(10), 30 + np.arange(10)]
    s = _stream(t, np.arange(20.0), seq)
    follows = consecutive(s)
    assert not follows[0] and not follows[10] and follows[1:10].all() and follows[11:].all()
    out = as_interval_means(s, ("ax_ms2",))
    assert out["ax_ms2"].iloc[10] == 10.0 and out["ax_ms2"].iloc[11] == 10.5


def test_interval_means_are_left_alone_and_the_stream_is_not_changed():
    t = np.arange(50) * 0.025
    s = _stream(t, np.random.default_rng(1).normal(size=50))
    before = s.copy()
    assert inertial_stream({"imu": s}, "imu", "interval_mean") is s
    conv = inertial_stream({"imu": s}, "imu", "instantaneous")
    pd.testing.assert_frame_equal(s, before)
    assert not np.allclose(conv["p_dps"], s["p_dps"])
    pd.testing.assert_series_equal(conv["seq"], s["seq"])


POSITIONS = "[positions]\ngps1 = [-4.0, -9.0, -0.6]\ngps2 = [-4.0, 9.0, -0.6]\n" \
    "probe = [-2.6, 8.4, 0.4]\n"


def test_configuration_key(tmp_path):
    f = tmp_path / "a.toml"
    f.write_text(POSITIONS + "[clock]\ninertial_samples = \"interval_mean\"\n")
    assert load_aircraft(f).inertial_samples == "interval_mean"
    f.write_text(POSITIONS)
    assert load_aircraft(f).inertial_samples == "instantaneous"
    f.write_text(POSITIONS + "[clock]\ninertial_samples = \"averaged\"\n")
    with pytest.raises(ConfigError, match="inertial_samples"):
        load_aircraft(f)


def test_accelerometer_triad_is_the_pitch_reference():
    """P0 of the accelerometers' x-z angles: their rotation about body y (dtheta_a1 =
    dtheta_a3, indistinguishable from pitch) gets the small prior, their non-orthogonal part
    (dtheta_a1 = -dtheta_a3) the cross-axis prior; the other angles stay independent."""
    opts = filter1.Filter1Options()
    ix, n = filter1.state_layout(opts)
    p0 = filter1.initial_covariance(opts, ix, n, 5.0)
    k = ix[[name for name, _ in filter1.BLOCKS].index("accel_cross_axis")]
    a1, a3 = k + 1, k + 4
    rot = np.zeros(n)
    rot[[a1, a3]] = 0.5  # unit rotation about y, as the mean of the two angles
    sym = np.zeros(n)
    sym[a1], sym[a3] = 0.5, -0.5
    assert np.sqrt(rot @ p0 @ rot) == pytest.approx(opts.accel_pitch_rotation_sigma_mrad * 1e-3)
    assert np.sqrt(sym @ p0 @ sym) == pytest.approx(opts.accel_cross_sigma_mrad * 1e-3)
    assert np.all(np.linalg.eigvalsh(p0) > 0)
    others = [i for i in range(k, k + 6) if i not in (a1, a3)]
    off = p0[np.ix_(others, others)] - np.diag(np.diag(p0[np.ix_(others, others)]))
    assert np.all(off == 0)
