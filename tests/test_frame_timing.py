"""The stamp-delay measurement of ``validation.frame_timing``."""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfiltfilt

from validation.frame_timing import best_lag_s, nearest_delay_s, relative


def _air_like(t: np.ndarray, rng) -> np.ndarray:
    """A smooth random signal with power up to about 1 Hz, as the aircraft's rates."""
    fine = np.arange(t[0] - 5.0, t[-1] + 5.0, 0.001)
    x = sosfiltfilt(butter(2, 1.0, fs=1000.0, output="sos"), rng.standard_normal(fine.size))
    return fine, x / x.std()


def test_the_lag_of_a_delayed_channel_is_found_to_a_twentieth_of_a_millisecond():
    """A 40 Hz channel stamped 0.70 ms late against a 20 Hz truth, with noise of a tenth of
    the signal: the lag comes back within 0.05 ms (a fiftieth of the step between truth
    samples; the cross-correlation's parabola refines the 0.05 ms grid)."""
    rng = np.random.default_rng(3)
    fine, x = _air_like(np.array([0.0, 600.0]), rng)
    t_true = np.arange(0.0, 600.0, 0.05)
    t_meas = np.arange(0.0, 600.0, 0.025) + 0.0113
    x_true = np.interp(t_true, fine, x)
    x_meas = 2.0 * np.interp(t_meas - 0.0007, fine, x) + 0.1 * rng.standard_normal(t_meas.size)
    lag = best_lag_s(t_meas, x_meas, 40.0, t_true, x_true, 20.0)
    assert abs(lag - 0.0007) < 5e-5, lag


def test_stamps_against_their_nearest_samples_and_the_adp_relative_to_the_imu():
    samples = np.arange(0.0, 10.0, 0.025)
    stamps = samples[5:-5] + 0.00075
    assert np.allclose(nearest_delay_s(stamps, samples), 0.00075)
    rel = relative({"imu p": 0.25, "imu q": 0.25, "adp_accel x": 0.75, "adp alpha": 0.25})
    assert rel == {"adp_accel - imu": 0.5, "adp - imu": 0.0}
