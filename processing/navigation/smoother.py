"""Forward-backward (Rauch-Tung-Striebel) smoothing of filter 1 with its time-varying model.

The forward filter is closed-loop: after every epoch's update its estimate x+_k is fed back
into the nominal and reset, so the prior of the next epoch is zero, not Phi x+_k. Written
for e-_k, the error of the nominal just before the update at epoch k, the model is

    e-_k+1 = Phi_k+1 (e-_k - x+_k) + w_k,     z_k = H_k e-_k + v_k

(a known input -Phi x+_k), and the RTS recursion with that input is (Rauch, Tung & Striebel
1965; Gelb 1974, Sect. 5.3)

    C_k   = P+_k Phi_k+1' (P-_k+1)^-1
    e^s_k = x+_k + C_k e^s_k+1
    P^s_k = P+_k + C_k (P^s_k+1 - P-_k+1) C_k'

so the smoothed error of the post-update nominal is d_k = e^s_k - x+_k = C_k e^s_k+1 (zero
at the last epoch). Phi_k+1 is the per-epoch transition the forward pass stored (the
product of the IMU-rate steps of the interval), P+_k the posterior, and P-_k+1 is rebuilt
from them with the interval's process noise exactly as the forward pass built it: the model
varies from step to step and nothing here assumes otherwise.

filterpy (checked for 1.4.5/2.0): ``KalmanFilter.rts_smoother(Xs, Ps, Fs, Qs)`` does take a
list of per-step ``Fs`` (``Fs[k+1]`` is the transition from k to k+1; only when ``Fs`` is
omitted does it use the constant ``self.F``), and the free function
``filterpy.kalman.rts_smoother(Xs, Ps, Fs, Qs)`` indexes ``Fs[k]`` for the same transition,
one step apart. Both predict with ``F x+_k``: they fit an open-loop filter, not this
closed-loop one, and are used only in the tests, on the open-loop equivalent of the run.

Between epochs the smoothed correction of each 40 Hz sample is interpolated linearly in time
from d_k (just after epoch k's update) to e^s_k+1 (just before epoch k+1's): over 200 ms the
error dynamics is close to the identity and the smoothed process noise accrues linearly.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from processing import frames
from processing.navigation import strapdown as sd
from processing.navigation.filter1 import (
    Filter1Result,
    epoch_table,
    innovation_colour_factor,
    nav_table,
    prior_covariance,
    process_noise_discrete,
    sensor_model_summary,
)


@njit(cache=True)
def _rts(x, pp, phi, dt, qc, qx, iv, es, ps_diag, ps_att, ia):
    """Backward pass over epochs 0..M-1 (see module docstring). P-_k+1 is rebuilt from
    Phi_k+1, P+_k and the interval's process noise exactly as the forward pass made it
    (``qx``: the velocity variance a re-acquisition added), which saves storing it.
    ``es`` gets e^s_k; ``ps_diag`` the diagonal of P^s_k and ``ps_att`` its attitude block:
    P^s is kept only for the running step, since the full history would double the memory."""
    m, n = x.shape
    es[m - 1] = x[m - 1]
    ps = pp[m - 1].copy()
    for i in range(n):
        ps_diag[m - 1, i] = ps[i, i]
    ps_att[m - 1] = ps[ia:ia + 3, ia:ia + 3]
    for k in range(m - 2, -1, -1):
        f = phi[k + 1]
        pmk = prior_covariance(f, pp[k], process_noise_discrete(f, qc, dt[k + 1]))
        for a in range(3):
            pmk[iv + a, iv + a] += qx[k + 1, a]
        ct = np.linalg.solve(pmk, f @ pp[k])  # (P-)^-1 Phi P+ = C'
        c = ct.T.copy()
        es[k] = x[k] + c @ es[k + 1]
        ps = pp[k] + c @ (ps - pmk) @ ct
        ps = 0.5 * (ps + ps.T)
        for i in range(n):
            ps_diag[k, i] = ps[i, i]
        ps_att[k] = ps[ia:ia + 3, ia:ia + 3]


def rts(x: np.ndarray, p_post: np.ndarray, phi: np.ndarray, dt: np.ndarray, qc: np.ndarray,
        q_extra: np.ndarray, iv: int = 3):
    """Smoothed errors e^s (M, n) of the pre-update nominal, diag(P^s) (M, n) and the
    attitude block of P^s (M, 3, 3) (attitude states first, as in filter 1's layout).

    ``phi[k]``, ``dt[k]``: transition and length of the interval ending at epoch k;
    ``qc``: the continuous process noise (diagonal); ``q_extra`` (M, 3): velocity variance
    added at re-acquisitions."""
    m, n = x.shape
    es = np.zeros((m, n))
    ps_diag = np.zeros((m, n))
    ps_att = np.zeros((m, 3, 3))
    if m:
        _rts(np.ascontiguousarray(x), p_post, phi, np.ascontiguousarray(dt, dtype=float),
             np.ascontiguousarray(qc, dtype=float), np.ascontiguousarray(q_extra), iv, es,
             ps_diag, ps_att, 0)
    return es, ps_diag, ps_att


def _rotvec_dcm(psi: np.ndarray) -> np.ndarray:
    """Rotation matrices exp([psi x]) of rotation vectors (..., 3) (Rodrigues)."""
    ang = np.linalg.norm(psi, axis=-1)[..., None, None]
    k = np.zeros(psi.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2] = -psi[..., 2], psi[..., 1]
    k[..., 1, 0], k[..., 1, 2] = psi[..., 2], -psi[..., 0]
    k[..., 2, 0], k[..., 2, 1] = -psi[..., 1], psi[..., 0]
    small = ang < 1e-8
    a = np.where(small, 1.0, ang)
    s = np.where(small, 1.0 - ang**2 / 6.0, np.sin(a) / a)
    c = np.where(small, 0.5 - ang**2 / 24.0, (1.0 - np.cos(a)) / a**2)
    return np.eye(3) + s * k + c * (k @ k)


def sample_corrections(t: np.ndarray, k0: int, ep_k: np.ndarray, d_post: np.ndarray,
                       e_pre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample smoothed error (N - k0, n) and the index of the last epoch at or before
    each sample (-1 before the first update)."""
    ts = t[k0:]
    idx = np.searchsorted(ep_k, np.arange(k0, t.size), side="right") - 1
    out = np.zeros((ts.size, d_post.shape[1]))
    for_first = idx < 0
    out[for_first] = e_pre[0]
    mid = ~for_first
    i = idx[mid]
    last = i >= ep_k.size - 1
    inner = np.flatnonzero(mid)[~last]
    ii = i[~last]
    t_a, t_b = t[ep_k[ii]], t[ep_k[ii + 1]]
    w = ((ts[inner] - t_a) / (t_b - t_a))[:, None]
    out[inner] = (1.0 - w) * d_post[ii] + w * e_pre[ii + 1]
    out[np.flatnonzero(mid)[last]] = d_post[-1]
    return out, idx


def _apply(result: Filter1Result, corr: np.ndarray) -> dict:
    """The forward nominal of every sample corrected by the smoothed error."""
    st = result.store
    ix, k0, o = st["ix"], st["k0"], st["o"]
    ia, iv, ip = ix[0], ix[1], ix[2]
    lat, lon, h = o["lat"][k0:].copy(), o["lon"][k0:].copy(), o["h"][k0:].copy()
    v = o["v"][k0:] - corr[:, iv:iv + 3]
    if ip >= 0:
        m, n = sd._radii(lat[0])
        lat = lat - corr[:, ip] / (m + h)
        lon = lon - corr[:, ip + 1] / ((n + h) * np.cos(lat))
        h = h + corr[:, ip + 2]
    c = _rotvec_dcm(corr[:, ia:ia + 3]) @ sd.quaternion_to_dcm(o["q"][k0:])
    q = _dcm_to_quat(c)
    # body rates: a smaller bias estimate raises the corrected rate (w = w_meas - b - M w)
    w = o["wnb"][k0:].copy()
    w_ib = o["wib"][k0:]
    if ix[3] >= 0:
        w += corr[:, ix[3]:ix[3] + 3]
    if ix[4] >= 0:
        dm = corr[:, ix[4]:ix[4] + 6]
        w[:, 0] += w_ib[:, 1] * dm[:, 0] - w_ib[:, 2] * dm[:, 1]
        w[:, 1] += -w_ib[:, 0] * dm[:, 2] + w_ib[:, 2] * dm[:, 3]
        w[:, 2] += w_ib[:, 0] * dm[:, 4] - w_ib[:, 1] * dm[:, 5]
    return {"lat": lat, "lon": lon, "h": h, "v": v, "q": q, "wnb": w}


def _dcm_to_quat(c: np.ndarray) -> np.ndarray:
    """Quaternions (w >= 0) of rotation matrices (N, 3, 3), Shepperd's method vectorised:
    each row takes the branch of its largest diagonal candidate, as
    ``strapdown.dcm_to_quaternion`` does for one matrix."""
    tr = c[:, 0, 0] + c[:, 1, 1] + c[:, 2, 2]
    cand = np.stack([tr, c[:, 0, 0], c[:, 1, 1], c[:, 2, 2]], axis=1)
    br = np.argmax(cand, axis=1)
    q = np.zeros((c.shape[0], 4))
    s21, s02, s10 = c[:, 2, 1] - c[:, 1, 2], c[:, 0, 2] - c[:, 2, 0], c[:, 1, 0] - c[:, 0, 1]
    a01, a02, a12 = c[:, 0, 1] + c[:, 1, 0], c[:, 0, 2] + c[:, 2, 0], c[:, 1, 2] + c[:, 2, 1]
    for b in range(4):
        i = br == b
        if not i.any():
            continue
        if b == 0:
            w = 0.5 * np.sqrt(1.0 + tr[i])
            q[i] = np.column_stack([w, s21[i] / (4 * w), s02[i] / (4 * w), s10[i] / (4 * w)])
        else:
            d = c[i, b - 1, b - 1]
            v = 0.5 * np.sqrt(np.maximum(1.0 + 2.0 * d - tr[i], 0.0))
            if b == 1:
                q[i] = np.column_stack([s21[i] / (4 * v), v, a01[i] / (4 * v),
                                        a02[i] / (4 * v)])
            elif b == 2:
                q[i] = np.column_stack([s02[i] / (4 * v), a01[i] / (4 * v), v,
                                        a12[i] / (4 * v)])
            else:
                q[i] = np.column_stack([s10[i] / (4 * v), a02[i] / (4 * v),
                                        a12[i] / (4 * v), v])
    q[q[:, 0] < 0] *= -1.0
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def smooth(result: Filter1Result) -> Filter1Result:
    """The smoothed counterpart of a forward filter-1 result (same table layouts).

    ``innovations`` stay those of the forward pass (the smoother has no innovations of its
    own); the report gains ``smoothed: true`` and the smoothed sensor-model estimates.
    """
    st = result.store
    ix, e = st["ix"], st["e"]
    x = e["x"]
    es, ps_diag, ps_att = rts(x, e["p"], e["phi"], e["dt"], st["qc"], e["qx"], ix[1])
    d_post = es - x
    corr, _ = sample_corrections(st["t"], st["k0"], e["k"], d_post, es)
    s = _apply(result, corr)
    t = st["t"][st["k0"]:]
    model = st["model"].copy()
    for blk, col, size in ((3, 0, 3), (4, 3, 6), (5, 9, 3), (6, 12, 6), (7, 18, 1)):
        if ix[blk] >= 0:
            model[:, col:col + size] -= corr[:, ix[blk]:ix[blk] + size]
    table = nav_table(t, s["lat"], s["lon"], s["h"], s["v"], s["q"], s["wnb"], model)
    # epochs: smoothed attitude at the epoch (the post-update nominal corrected by d_k),
    # sensor model nominal - d_k, covariances from P^s
    nom = e["nom"].copy()
    for blk, col, size in ((3, 0, 3), (4, 3, 6), (5, 9, 3), (6, 12, 6), (7, 18, 1)):
        if ix[blk] >= 0:
            nom[:, col:col + size] -= d_post[:, ix[blk]:ix[blk] + size]
    att = _smoothed_epoch_attitude(e["att"], d_post[:, ix[0]:ix[0] + 3])
    cov = np.zeros((x.shape[0], x.shape[1], x.shape[1]))
    cov[:, np.arange(x.shape[1]), np.arange(x.shape[1])] = ps_diag
    cov[:, ix[0]:ix[0] + 3, ix[0]:ix[0] + 3] = ps_att
    epochs = epoch_table(st["ep_t"], att, e["rate"], cov, ix, nom)
    report = dict(result.report)
    report["smoothed"] = True
    report.update(sensor_model_summary(epochs, prefix="smoothed_", over_flight=True,
                                       std_factor=innovation_colour_factor(result.innovations)))
    store = dict(st)
    store["smoothed_error"] = es
    return Filter1Result(table, epochs, result.innovations, report, store, smoothed=True)


def _smoothed_epoch_attitude(att: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Euler angles (rad) corrected by the NED rotation psi: C_s = exp([psi x]) C."""
    c = _rotvec_dcm(psi) @ frames.euler_to_dcm(att[:, 0], att[:, 1], att[:, 2])
    r, p, hdg = frames.dcm_to_euler(c)
    return np.column_stack([r, p, hdg])
