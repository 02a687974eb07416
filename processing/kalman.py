"""The Kalman filter's time and measurement updates, shared by filter 1, filter 2 and the
flexure filter (numba-compiled; the per-sample loops call them).

Two forms of the measurement update:

- :func:`scalar_update`: one scalar measurement at a time (sequential processing of a vector
  measurement with uncorrelated noise, which equals the batch update); in place, with no
  temporaries, for the 40 Hz loops;
- :func:`kf_update`: a vector measurement in Joseph form (as filterpy's), for filter 2's
  epochs where the double differences are correlated.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def quad(p, hrow, ph):
    """ph <- P h; returns h^T P h (loops: no temporaries in the per-sample path)."""
    m = hrow.size
    acc = 0.0
    for i in range(m):
        v = 0.0
        for j in range(m):
            v += p[i, j] * hrow[j]
        ph[i] = v
        acc += hrow[i] * v
    return acc


@njit(cache=True)
def scalar_update(x, p, hrow, nu, r, ph):
    """One scalar update in place with innovation ``nu`` and noise variance ``r``:
    x += k nu, P -= k h^T P with k = P h / s; ``ph`` is scratch. Returns s = h^T P h + r."""
    s = quad(p, hrow, ph) + r
    m = x.size
    for i in range(m):
        x[i] += ph[i] / s * nu
    for i in range(m):
        ki = ph[i] / s
        for j in range(m):
            p[i, j] -= ki * ph[j]
    return s


@njit(cache=True)
def kf_predict(x, p, f, q):
    """Time update x = F x, P = F P F^T + Q."""
    return f @ x, f @ p @ f.T + q


@njit(cache=True)
def kf_update(x, p, nu, h, r):
    """Vector measurement update with innovation ``nu`` (Joseph form, as filterpy)."""
    s = h @ p @ h.T + r
    k = np.linalg.solve(s, h @ p).T
    ikh = np.eye(x.size) - k @ h
    return x + k @ nu, ikh @ p @ ikh.T + k @ r @ k.T
