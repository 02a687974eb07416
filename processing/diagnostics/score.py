"""Score (Lagrange-multiplier) tests of candidate effects, propagated through the model.

For a candidate effect with parameters theta (zero in the current model), the whole chain is
rerun with each parameter nudged by ``eps``; the change of every residual stream, divided by
``eps`` and by the residual's predicted std, is the sensitivity ``G`` of the normalised
residuals ``z`` *after* the filters and fits have reacted: what the states absorb is already
taken out, which regressing raw residuals on raw signals cannot do.

With ``z(theta) ~ z0 + G theta``:

* score ``s = -G' z0``; information ``I = G' G``;
* Gauss-Newton estimate ``theta = I^-1 s`` and the residual power it explains
  ``dRSS = s' I^-1 s`` (twice the log-likelihood gain);
* the statistic ``W = s' V^-1 s`` uses a long-run (autocorrelation-consistent) variance
  ``V`` of the score, because residuals of smoothed processes and of the air are not white.
  No single ``V`` serves every effect, so two are used and the better is taken, at twice the
  p-value (Bonferroni over the two: each is a valid test under "no such effect"):

  - ``V0``, Newey-West (Bartlett, 25 samples) of the score contributions of ``z0``, the
    residuals of the model under test: the classical LM test. A large effect inflates it
    with its own signal and caps the statistic (a -0.08 recovery-factor error explaining
    95 % of its level-leg residual came out at p = 0.03).
  - ``V1``, from the residuals the estimate leaves, ``z0 + G theta``, read as the
    orthonormal-series estimator: per stream the per-sample contributions projected on the
    first ``SERIES_TERMS`` cosines of the stream's span, so ``V1`` is read from the
    residuals' lowest frequencies, where a red spectrum (mesoscale motion, long turbulence,
    the lag process) puts its power. With K equal terms ``W (K - p + 1) / (K p)`` is
    F(p, K - p + 1) under "no such effect" (Sun 2013, fixed-smoothing asymptotics). The
    terms are weighed by how they read the signature and the residuals' colour
    (:func:`_series_moments`); one parameter's p-value is then the exact tail of the ratio
    (:func:`ratio_tail`), several parameters' the F with Satterthwaite's degrees. Where
    the chain answers the effect non-linearly (a 90 ms GPS lag whose epochs the filter
    gates, a 0.5 m lever arm), the one step about zero leaves most of the effect in
    ``z0 + G theta`` and ``V1`` is the inflated one.

  The estimate's covariance is the sandwich ``I^-1 V I^-1`` with the ``V`` taken.
"""

from __future__ import annotations

import warnings
import zlib
from dataclasses import dataclass, field

import numpy as np
from scipy import integrate, stats
from scipy.signal import lfilter

from processing.diagnostics.residual_tests import ResidualStream


@dataclass
class Sensitivity:
    """Per-sample normalised residuals and their derivatives, stacked over streams."""

    z0: np.ndarray  # (N,) normalised residuals of the current model
    g: np.ndarray  # (N, p) d z / d theta
    group: np.ndarray  # (N,) sample index for the autocorrelation of the score
    manoeuvre: np.ndarray  # (N,) manoeuvre class of each sample ("" if unknown)
    streams: list[str] = field(default_factory=list)
    #: (N,) int64 identity of each row (stream, time to 0.1 ms, component), to compare two
    #: candidates' sensitivities on the rows both have
    key: np.ndarray | None = None
    #: (N,) the stream of each row
    stream_of: np.ndarray | None = None
    #: (N,) time of each row (s), for the long-run variance
    time_s: np.ndarray | None = None

    def rows(self, mask: np.ndarray) -> Sensitivity:
        """The rows selected by ``mask``."""
        def sel(a):
            return None if a is None else a[mask]

        return Sensitivity(self.z0[mask], self.g[mask], self.group[mask], self.manoeuvre[mask],
                           self.streams, sel(self.key), sel(self.stream_of), sel(self.time_s))


@dataclass
class ScoreResult:
    """The test of one candidate effect."""

    effect: str
    parameters: dict[str, float]
    uncertainty: dict[str, float]
    statistic: float
    dof: int
    p_value: float
    explained_rss: float
    total_rss: float
    samples: int
    streams: list[str]
    #: degrees of freedom of the long-run variance taken (the estimate's t distribution)
    variance_dof: float = float("inf")
    #: the p-value of each variance (``newey_west_model``: V0, ``series_fitted``: V1),
    #: empty for a result that is not a score test
    p_by_variance: dict = field(default_factory=dict)
    #: per stream: the same test on that stream's rows alone (``by_stream``), when the
    #: signature lives in more than one
    by_stream: dict = field(default_factory=dict)
    #: where the parameters came from a dedicated estimator instead of Gauss-Newton steps
    #: (``Candidate.direct_estimate``): its method and details, and the score's own step
    direct: dict = field(default_factory=dict)

    @property
    def variance_choices(self) -> int:
        """How many variances the p-value chose from (its Bonferroni factor)."""
        return max(len(self.p_by_variance), 1)

    @property
    def explained_fraction(self) -> float:
        return self.explained_rss / self.total_rss if self.total_rss > 0 else 0.0


def _aligned(base: ResidualStream, other: ResidualStream):
    """Row indices of the samples both runs have (filters may gate different epochs)."""
    _, ib, io = np.intersect1d(np.round(base.time_s, 4), np.round(other.time_s, 4),
                               assume_unique=False, return_indices=True)
    return ib, io


def sensitivity(base: dict[str, ResidualStream], nudged: list[dict[str, ResidualStream]],
                eps: list[float], streams: list[str],
                refs: list[dict[str, ResidualStream]] | None = None) -> Sensitivity:
    """Stack d z / d theta_j over the named streams (one nudged run per parameter).

    Column j is (nudged_j - refs_j) / eps_j, normalised by the base run's predicted std;
    ``refs`` defaults to the base run for every parameter.
    """
    refs = refs or [base] * len(nudged)
    z_parts, g_parts, grp, man, used, keys, names, times = [], [], [], [], [], [], [], []
    offset = 0
    for name in streams:
        if name not in base:
            continue
        b = base[name]
        ok = b.valid()
        idx = np.flatnonzero(ok)
        cols = []
        for run, ref_run, e in zip(nudged, refs, eps, strict=True):
            o, r = run.get(name), ref_run.get(name)
            col = np.full((b.values.shape[0], b.values.shape[1]), np.nan)
            if o is not None and r is not None:
                ref_vals = np.full(b.values.shape, np.nan)
                ib, ir = _aligned(b, r)
                ref_vals[ib] = r.values[ir]
                ib, io = _aligned(b, o)
                col[ib] = (o.values[io] - ref_vals[ib]) / (b.std[ib] * e)
            cols.append(col)
        g = np.stack(cols, axis=-1)  # (N, K, p)
        keep = idx[np.all(np.isfinite(g[idx]), axis=(1, 2))]
        if keep.size == 0:
            continue
        k = b.values.shape[1]
        stamp = np.round(b.time_s[keep] * 1e4).astype(np.int64)
        code = zlib.crc32(name.encode()) % 997
        keys.append(((code * 10**15 + stamp[:, None] * 8) + np.arange(k)[None, :]).reshape(-1))
        z_parts.append((b.values[keep] / b.std[keep]).reshape(-1))
        g_parts.append(g[keep].reshape(-1, len(eps)))
        grp.append(np.repeat(offset + np.arange(keep.size), k))
        m = (b.context["manoeuvre"].to_numpy()[keep] if b.context is not None
             and "manoeuvre" in b.context else np.full(keep.size, "", dtype=object))
        man.append(np.repeat(m, k))
        names.append(np.full(keep.size * k, name, dtype=object))
        times.append(np.repeat(b.time_s[keep], k))
        offset += keep.size + 1000  # keep streams apart in the autocorrelation
        used.append(name)
    if not z_parts:
        return Sensitivity(np.zeros(0), np.zeros((0, len(eps))), np.zeros(0, int),
                           np.zeros(0, object), [])
    return Sensitivity(np.concatenate(z_parts), np.concatenate(g_parts), np.concatenate(grp),
                       np.concatenate(man), used, np.concatenate(keys), np.concatenate(names),
                       np.concatenate(times))


def by_stream(effect: str, names: list[str], sens: Sensitivity) -> dict:
    """The score test on each stream's rows alone: what each stream asks for."""
    if sens.stream_of is None or len(sens.streams) < 2:
        return {}
    out = {}
    for name in sens.streams:
        r = score_test(effect, names, sens.rows(sens.stream_of == name))
        out[name] = {"parameters": r.parameters, "uncertainty": r.uncertainty,
                     "p_value": r.p_value}
    return out


def disagreement(per_stream: dict, sigmas: float = 4.0) -> str | None:
    """A sentence when two streams ask for values of a parameter more than ``sigmas``
    combined standard deviations apart, at least one of them significantly non-zero."""
    items = list(per_stream.items())
    for i, (a, ra) in enumerate(items):
        for b, rb in items[i + 1:]:
            for k, va in ra["parameters"].items():
                vb = rb["parameters"].get(k)
                sa, sb = ra["uncertainty"].get(k), rb["uncertainty"].get(k)
                if not all(np.isfinite(x) for x in (va, vb, sa, sb)):
                    continue
                sep = abs(va - vb) / max(np.hypot(sa, sb), 1e-300)
                loud = max(abs(va) / max(sa, 1e-300), abs(vb) / max(sb, 1e-300))
                if sep > sigmas and loud > sigmas:
                    return (f"{a} asks for {k} = {va:.3g} +- {sa:.2g}, {b} for "
                            f"{vb:.3g} +- {sb:.2g} ({sep:.0f} sigma apart)")
    return None


#: Bartlett window (samples) of the score's Newey-West variance V0
NEWEY_WEST_LAGS = 25


def newey_west(u: np.ndarray, group: np.ndarray, lags: int) -> np.ndarray:
    """HAC covariance of the sum of per-sample score vectors ``u`` (N, p) over ``group``."""
    order = np.argsort(group, kind="stable")
    u = u[order]
    g = group[order]
    # Sum the components of one sample first: their autocorrelation is across samples.
    uniq, start = np.unique(g, return_index=True)
    per = np.add.reduceat(u, start, axis=0)
    v = per.T @ per
    for lag in range(1, lags + 1):
        w = 1.0 - lag / (lags + 1.0)
        a, b = per[lag:], per[:-lag]
        same = (uniq[lag:] - uniq[:-lag]) == lag  # only neighbours within one stream
        if not same.any():
            continue
        c = (a[same].T @ b[same])
        v += w * (c + c.T)
    return v


#: cosine terms of the series variance V1: more terms, more power; fewer, a variance read
#: from lower frequencies only (robust to a redder residual)
SERIES_TERMS = 12


def series_variance(u: np.ndarray, group: np.ndarray, time_s: np.ndarray | None,
                    stream_of: np.ndarray | None, terms: int = SERIES_TERMS,
                    signature: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Long-run covariance of the sum of per-row score vectors ``u`` (N, p), and the
    weights of the independent chi2(1) terms it is the sum of (in the metric ``I^-1``; see
    the module docstring).

    Rows of one sample (``group``) are summed first: their correlation is the sample's. Per
    stream, ``Lambda_k = sum_i sqrt(2) cos(pi k x_i) u_i`` with ``x`` the sample's position in
    the stream (:func:`_series_position`), and
    ``V_s = sum_k Lambda_k Lambda_k' / K_s``; a stream of few samples uses fewer terms.
    With the ``signature`` (rows' ``g``, the residuals ``e`` with ``u = -g e``, and ``I^-1``)
    each stream's ``V_s`` is corrected for how the terms read the residuals' colour and
    carries the weights of its terms (:func:`_series_moments`); without it each of a
    stream's K terms weighs one K-th of its variance.
    """
    p = u.shape[1]
    t = group.astype(float) if time_s is None else time_s
    of = np.zeros(u.shape[0], dtype=object) if stream_of is None else stream_of
    # scale-free weights of the parameters for the streams' shares of the variance
    metric = np.linalg.pinv(u.T @ u) if u.size else np.zeros((p, p))
    v = np.zeros((p, p))
    weights = []
    for name in dict.fromkeys(of):
        rows = np.flatnonzero(of == name)
        order = rows[np.argsort(group[rows], kind="stable")]
        _, start = np.unique(group[order], return_index=True)
        per = np.add.reduceat(u[order], start, axis=0)
        ts = t[order][start]
        k_s = int(min(terms, per.shape[0] // 4))
        if k_s < 1:
            continue
        x = _series_position(ts)
        phi = np.sqrt(2.0) * np.cos(np.pi * np.outer(np.arange(1, k_s + 1), x))
        lam = phi @ per
        v_s = lam.T @ lam / k_s
        trace = float(np.trace(metric @ v_s))
        w_s = np.full(k_s, trace / k_s)
        if signature is not None:
            g, e, info_inv = signature
            bias, lam_w = _series_moments(phi, g[order], e[order], start, info_inv)
            v_s = v_s * bias
            w_s = trace * bias * lam_w / k_s
        v += v_s
        weights.append(w_s)
    return v, np.concatenate(weights) if weights else np.zeros(0)


def satterthwaite_dof(weights: np.ndarray) -> float:
    """Degrees of freedom of a chi2 matching the first two moments of ``sum w_i chi2(1)``."""
    w = np.asarray(weights, float)
    return float(w.sum() ** 2 / np.sum(w**2)) if w.size and np.sum(w**2) > 0 else 0.0


#: below this the Imhof integral's precision ends (the score test's thresholds are far above)
RATIO_TAIL_FLOOR = 1e-6


def ratio_tail(statistic: float, weights: np.ndarray) -> float:
    """P(Z0^2 / sum l_i Z_i^2 > statistic), Z iid N(0, 1), ``l`` the ``weights`` scaled to
    sum 1: a one-parameter score statistic over its series variance (Imhof 1961: the
    quadratic form ``Z0^2 - statistic sum l_i Z_i^2`` is positive). Where the weights are
    equal this is the F(1, K) tail; unequal weights have a lighter lower tail than the
    Satterthwaite chi2 (their few large terms are seldom all small)."""
    w = np.asarray(weights, float)
    w = w[w > 0]
    if w.size == 0 or not np.isfinite(statistic):
        return 1.0
    if statistic <= 0:
        return 1.0
    lam = np.r_[1.0, -statistic * w / w.sum()]

    def integrand(x):
        theta = 0.5 * np.sum(np.arctan(lam * x))
        rho = np.prod((1.0 + (lam * x) ** 2) ** 0.25)
        return np.sin(theta) / (x * rho)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", integrate.IntegrationWarning)
        val, _ = integrate.quad(integrand, 0.0, np.inf, limit=400)
    p = float(min(max(0.5 + val / np.pi, 0.0), 1.0))
    if p >= RATIO_TAIL_FLOOR:
        return p
    # beyond the integral's precision: the Satterthwaite F tail where it is smaller still
    dof = satterthwaite_dof(w)
    return min(RATIO_TAIL_FLOOR, float(stats.f.sf(statistic, 1, dof)) if dof > 0 else 1.0)


#: a stream's gap longer than this many sample steps is closed in its series positions
#: (twice the Newey-West window: the residuals' correlation does not reach across it)
SERIES_GAP_STEPS = 2 * NEWEY_WEST_LAGS + 1


def _series_position(ts: np.ndarray) -> np.ndarray:
    """Position in [0, 1] of a stream's samples (sorted times, s) for its cosine terms:
    by time, with every gap longer than ``SERIES_GAP_STEPS`` sample steps closed to
    one step. A short gate leaves its gap; a stream that lives on separate stretches (the
    level legs of a calibration flight) spends its terms on its samples, not on the hours
    between them, where the residuals' correlation is gone anyway."""
    dt = np.diff(ts)
    if dt.size == 0:
        return np.zeros(ts.size)
    step = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 1.0
    dt = np.where(dt > SERIES_GAP_STEPS * step, step, dt)
    pos = np.r_[0.0, np.cumsum(dt)]
    return pos / max(float(pos[-1]), 1e-9)


#: set False to read the series variance as if the residuals were white and the signature
#: spread evenly (K degrees of freedom, no colour correction), to measure what it does
SERIES_MOMENTS = True


def _ar1_correlate(x: np.ndarray, rho: float) -> np.ndarray:
    """``R x`` for the AR(1) correlation ``R_ij = rho^|i-j|`` along axis 0 (two passes of a
    first-order recursion instead of the n x n matrix)."""
    if rho <= 0.0:
        return x
    fwd = lfilter([1.0], [1.0, -rho], x, axis=0)
    bwd = lfilter([1.0], [1.0, -rho], x[::-1], axis=0)[::-1]
    return fwd + bwd - x


def _series_moments(phi: np.ndarray, g: np.ndarray, e: np.ndarray, start: np.ndarray,
                    info_inv: np.ndarray) -> tuple[float, float]:
    """How one stream's series variance reads its residuals: the factor that makes its
    expectation the score's variance, and the eigenvalues of ``A`` scaled to sum K (the
    weights of the variance's independent chi2(1) terms; all 1 for K equal terms).

    ``A`` is the covariance of the terms ``Lambda`` (in the metric ``I^-1``) when the
    residuals (rows of one sample: its components) are AR(1) along the samples with the
    lag-one correlation ``e`` shows, seen through the fit that made ``e``: ``Lambda = Phi
    G (I - P) z`` with ``P`` the projection on the stream's ``g``. The score's variance
    is ``g' R g`` and the series variance's expectation ``tr(A) / K``.

    * With a signature spread evenly and white residuals ``A = n I``: factor 1, K equal
      terms.
    * A signature that lives in part of the stream only (the one turn of a short flight
      carries a flow-angle offset) makes the K cosines there far from orthogonal: the terms
      are correlated, a few carry the variance; at the stream's ends, where every
      cosine is 1, the series reads the variance twice.
    * Coloured residuals put less power in the K terms than at the signature's own
      frequencies near zero: the series reads the variance short, and its terms are
      unequal.

    The AR(1) shape only corrects the non-parametric series; its scale stays the data's.
    """
    if not SERIES_MOMENTS:
        return 1.0, np.ones(phi.shape[0])
    n = start.size
    counts = np.diff(np.r_[start, e.size])
    comp = np.arange(e.size) - np.repeat(start, counts)
    sample = np.repeat(np.arange(n), counts)
    es = np.zeros((n, int(comp.max()) + 1))
    gs = np.zeros(es.shape + (g.shape[1],))
    es[sample, comp] = e
    gs[sample, comp] = g
    den = float(np.sum(es**2))
    rho = float(np.sum(es[1:] * es[:-1]) / den) if den > 0 else 0.0
    rho = min(max(rho, 0.0), 0.99)
    w, q = np.linalg.eigh(info_inv)
    h = gs @ (q * np.sqrt(np.clip(w, 0.0, None)))  # (n, comp, p): g' I^-1 g = h' h

    def residual_maker(y):  # (I - P) y: what the fit leaves of y, P the projection on g
        return y - np.einsum("ncq,qk->nck", h, np.einsum("ncq,nck->qk", h, y))

    a = np.zeros((phi.shape[0], phi.shape[0]))
    score_var = 0.0
    for m in range(h.shape[2]):
        col = h[:, :, m]
        if not np.any(col):
            continue
        x = residual_maker(phi.T[:, None, :] * col[:, :, None])  # (n, comp, K)
        a += np.einsum("nck,ncj->kj", x, residual_maker(_ar1_correlate(x, rho)))
        score_var += float(np.sum(col * _ar1_correlate(col, rho)))
    k = phi.shape[0]
    tr_a = float(np.trace(a))
    if tr_a <= 0 or score_var <= 0:
        return 1.0, np.ones(k)
    lam = np.clip(np.linalg.eigvalsh(a), 0.0, None)
    return score_var * k / tr_a, lam * k / max(float(lam.sum()), 1e-300)


def score_test(effect: str, names: list[str], sens: Sensitivity, terms: int = SERIES_TERMS
               ) -> ScoreResult:
    """Score test, estimate and explained residual of one candidate (see module docstring)."""
    z, g = sens.z0, sens.g
    p = g.shape[1]
    if z.size <= p:
        return ScoreResult(effect, dict.fromkeys(names, float("nan")),
                           dict.fromkeys(names, float("nan")), 0.0, p, 1.0, 0.0,
                           float(np.sum(z**2)), int(z.size), sens.streams)
    s = -g.T @ z
    info = g.T @ g
    info_inv = np.linalg.pinv(info)
    theta = info_inv @ s
    v0 = newey_west(-g * z[:, None], sens.group, NEWEY_WEST_LAGS)
    w0 = float(s @ np.linalg.pinv(v0) @ s)
    p0 = float(stats.chi2.sf(w0, p))
    v1, weights = series_variance(-g * (z + g @ theta)[:, None], sens.group, sens.time_s,
                                  sens.stream_of, terms,
                                  signature=(g, z + g @ theta, info_inv))
    w1 = float(s @ np.linalg.pinv(v1) @ s)
    dof = satterthwaite_dof(weights)
    d2 = dof - p + 1
    if p == 1:
        p1 = ratio_tail(w1, weights)
    else:
        p1 = float(stats.f.sf(w1 * d2 / (dof * p), p, d2)) if d2 > 0 else 1.0
    v, w, v_dof = (v0, w0, float("inf")) if p0 <= p1 else (v1, w1, dof)
    cov = info_inv @ v @ info_inv
    return ScoreResult(
        effect=effect,
        parameters={n: float(t) for n, t in zip(names, theta, strict=True)},
        uncertainty={n: float(np.sqrt(max(c, 0.0))) for n, c in
                     zip(names, np.diag(cov), strict=True)},
        statistic=w,
        dof=p,
        p_value=min(1.0, 2.0 * min(p0, p1)),
        explained_rss=float(s @ info_inv @ s),
        total_rss=float(np.sum(z**2)),
        samples=int(z.size),
        streams=sens.streams,
        variance_dof=v_dof,
        p_by_variance={"newey_west_model": p0, "series_fitted": p1},
    )


def confounding(a: Sensitivity, b: Sensitivity) -> dict:
    """How far two candidates' signatures coincide, overall and per manoeuvre class.

    The largest canonical correlation between the two sensitivity spaces: near 1, the data
    cannot tell them apart; the classes where it is lowest are the manoeuvres that separate
    them.
    """
    if a.key is not None and b.key is not None:
        _, ia, ib = np.intersect1d(a.key, b.key, return_indices=True)
        a, b = a.rows(ia), b.rows(ib)
    n = min(len(a.z0), len(b.z0))
    if n == 0 or len(a.z0) != len(b.z0):
        return {"correlation": float("nan"), "separating_manoeuvres": [],
                "note": "no residual in common: the signatures live in different streams"}

    def canon(ga, gb):
        qa, _ = np.linalg.qr(ga)
        qb, _ = np.linalg.qr(gb)
        sv = np.linalg.svd(qa.T @ qb, compute_uv=False)
        return float(sv.max()) if sv.size else float("nan")

    overall = canon(a.g, b.g)
    per = []
    for m in np.unique(a.manoeuvre):
        sel = a.manoeuvre == m
        if sel.sum() > 3 * (a.g.shape[1] + b.g.shape[1]):
            info = float(np.sum(a.g[sel] ** 2) + np.sum(b.g[sel] ** 2))
            per.append({"manoeuvre": str(m), "correlation": canon(a.g[sel], b.g[sel]),
                        "information": info})
    per.sort(key=lambda d: (d["correlation"], -d["information"]))
    return {"correlation": overall, "separating_manoeuvres": per[:3]}
