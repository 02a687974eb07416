"""The score test's series variance: its tail under "no such effect" (processing.diagnostics.score).

Monte Carlo on synthetic streams, no chain: the residuals are AR(1) noise, the signature a
known column, so the rejection rate under "no such effect" is known (the nominal level).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.signal import lfilter

from processing.diagnostics import score
from processing.diagnostics.score import Sensitivity, ratio_tail, score_test

N = 300
T = np.arange(N, dtype=float)
#: a short flight's one turn: a flow-angle offset's signature lives in 80 of 300 s
TURN = np.where((T > 100) & (T < 180), np.sin(2 * np.pi * (T - 100) / 80), 0.0)


def _rejections(signature: np.ndarray, tau_s: float, draws: int, level: float) -> float:
    """Share of draws whose series-variance p-value is under ``level``."""
    rng = np.random.default_rng(7)
    a = np.exp(-1.0 / tau_s)
    noise = lfilter([np.sqrt(1 - a * a)], [1.0, -a], rng.normal(size=(draws, N)), axis=1)
    p = []
    for z in noise:
        sens = Sensitivity(z, signature[:, None], np.arange(N), np.full(N, "", object), ["s"],
                           None, np.full(N, "s", object), T)
        p.append(score_test("x", ["x"], sens).p_by_variance["series_fitted"])
    return float(np.mean(np.asarray(p) < level))


def test_ratio_tail_is_the_f_tail_for_equal_terms():
    """With K equal terms the ratio's tail is F(1, K); unequal terms of the same sum have a
    heavier upper tail than F(1, K), lighter than F(1, 1)."""
    for w in (1.0, 5.0, 30.0):
        assert ratio_tail(w, np.ones(12)) == pytest.approx(stats.f.sf(w, 1, 12), rel=1e-6)
    uneven = ratio_tail(30.0, np.r_[np.full(3, 3.0), np.full(9, 1 / 3)])
    assert stats.f.sf(30.0, 1, 12) < uneven < stats.f.sf(30.0, 1, 1)


def test_a_signature_in_one_turn_keeps_the_nominal_level(monkeypatch):
    """Residuals coloured like the wind's (AR(1), 5 s), the signature in one turn: at a
    nominal 5 % the weighted series rejects 5.5 % of 600 draws (the bounds are 2.5 binomial
    standard errors); read as K equal terms 24 %: the clean flights' false alarms on
    flow-angle offsets."""
    rate = _rejections(TURN, 5.0, 600, 0.05)
    assert 0.028 < rate < 0.072, rate
    monkeypatch.setattr(score, "SERIES_MOMENTS", False)
    assert _rejections(TURN, 5.0, 600, 0.05) > 0.12


def test_a_signature_along_the_stream_keeps_the_nominal_level():
    """A signature spread along the stream (a recovery factor on a long leg) is the case the
    equal terms were made for: the weights leave it near the nominal 5 % (6.5 % measured;
    bounds as above)."""
    rate = _rejections(1.0 + 0.3 * np.sin(T / 20.0), 5.0, 600, 0.05)
    assert 0.028 < rate < 0.072, rate


def test_long_gaps_are_closed_in_the_series_positions():
    """Two legs an hour apart: the cosines spend their span on the samples, a short gate
    keeps its gap."""
    ts = np.r_[np.arange(100.0), 3600.0 + np.arange(100.0)]
    x = score._series_position(ts)
    assert x[100] - x[99] == pytest.approx(x[1] - x[0])
    gated = np.r_[np.arange(50.0), 60.0 + np.arange(50.0)]
    y = score._series_position(gated)
    assert y[50] - y[49] == pytest.approx(11 * (y[1] - y[0]))
