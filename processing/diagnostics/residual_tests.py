"""What a correct model leaves in its residuals, tested per stream.

A residual stream is a table with ``gps_time_s``, one or more residual columns and, for each,
its predicted standard deviation (the filter's innovation covariance, or a measured noise
level). A correct model leaves residuals that are

* zero-mean: the mean over the record is within its standard error (computed with the
  effective sample size, since residuals of a smoothed process are not independent);
* white: the Ljung-Box statistic over ``lags`` autocorrelations is within chi-square;
* consistent with their predicted covariance: the normalised innovation squared (NIS)
  averages to the number of components (chi-square with ``n_samples * dof`` degrees);

and where they fail, the failure has a place: a manoeuvre class (level, turn, speed change,
climb/descent) whose normalised residual power stands out, or a frequency band whose power
exceeds the white level.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import fft, signal, stats


@dataclass
class ResidualStream:
    """Residuals of one model part: values, predicted std, and the context of each sample."""

    name: str
    time_s: np.ndarray  # (N,)
    values: np.ndarray  # (N, K)
    std: np.ndarray  # (N, K) predicted standard deviation of each component
    components: list[str]
    context: pd.DataFrame | None = None  # per-sample: manoeuvre, bank_deg, accel_ms2 ...
    rate_hz: float = 5.0
    meta: dict = field(default_factory=dict)

    @property
    def normalised(self) -> np.ndarray:
        return self.values / self.std

    def valid(self) -> np.ndarray:
        return np.all(np.isfinite(self.values) & np.isfinite(self.std) & (self.std > 0), axis=1)

    def subset(self, mask: np.ndarray) -> ResidualStream:
        ctx = None if self.context is None else self.context[mask].reset_index(drop=True)
        return ResidualStream(self.name, self.time_s[mask], self.values[mask], self.std[mask],
                              self.components, ctx, self.rate_hz, self.meta)


def autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Sample autocorrelation at lags 1..max_lag (FFT, mean removed)."""
    x = np.asarray(x, float) - np.mean(x)
    n = x.size
    # zero-padded to a fast length: 2n itself may hold a large prime (20 times slower)
    m = fft.next_fast_len(2 * n - 1, real=True)
    f = fft.rfft(x, m)
    acov = fft.irfft(f * np.conj(f), m)[: max_lag + 1] / n
    return acov[1:] / acov[0] if acov[0] > 0 else np.zeros(max_lag)


def ljung_box(x: np.ndarray, lags: int = 20) -> tuple[float, float]:
    """Ljung-Box Q over lags 1..lags and its chi-square p-value."""
    n = x.size
    if n <= lags + 1:
        return float("nan"), float("nan")
    r = autocorrelation(x, lags)
    q = n * (n + 2) * np.sum(r**2 / (n - np.arange(1, lags + 1)))
    return float(q), float(stats.chi2.sf(q, lags))


def effective_n(x: np.ndarray, max_lag: int = 50) -> float:
    """Effective number of independent samples (Bartlett-truncated autocorrelation sum)."""
    n = x.size
    if n < 4:
        return float(n)
    r = autocorrelation(x, min(max_lag, n - 2))
    # Sum until the autocorrelation first turns negative (Geyer's initial positive sequence).
    cut = np.flatnonzero(r <= 0)
    r = r[: cut[0]] if cut.size else r
    return float(n / max(1.0 + 2.0 * np.sum(r), 1.0))


def mean_test(z: np.ndarray) -> dict:
    """Mean of normalised residuals, its standard error with the effective n, and p."""
    neff = effective_n(z)
    mean = float(np.mean(z))
    se = float(np.std(z) / np.sqrt(neff)) if neff > 0 else float("nan")
    t = mean / se if se > 0 else 0.0
    return {"mean": mean, "std_error": se, "n_eff": neff,
            "p_value": float(2 * stats.norm.sf(abs(t)))}


def nis_test(z: np.ndarray) -> dict:
    """NIS of samples with K components against chi-square(N K) (two-sided p)."""
    z = np.atleast_2d(z)
    nis = np.sum(z**2, axis=1)
    dof = z.shape[0] * z.shape[1]
    total = float(np.sum(nis))
    p_hi = stats.chi2.sf(total, dof)
    p_lo = stats.chi2.cdf(total, dof)
    return {"mean_nis": float(np.mean(nis)), "expected": float(z.shape[1]),
            "p_value": float(min(1.0, 2 * min(p_hi, p_lo)))}


def band_excess(z: np.ndarray, rate_hz: float, bands_hz=None) -> list[dict]:
    """Power of normalised residuals per frequency band relative to white (1.0 = white)."""
    if z.size < 64:
        return []
    f, p = signal.welch(z - z.mean(), fs=rate_hz, nperseg=min(256, z.size // 4))
    white = 2.0 / rate_hz * np.var(z) if np.var(z) > 0 else 1.0
    nyq = rate_hz / 2.0
    bands_hz = bands_hz or [(0.0, 0.01 * nyq), (0.01 * nyq, 0.1 * nyq), (0.1 * nyq, 0.4 * nyq),
                            (0.4 * nyq, nyq)]
    out = []
    for lo, hi in bands_hz:
        sel = (f > lo) & (f <= hi)
        if sel.any():
            out.append({"band_hz": [float(lo), float(hi)],
                        "power_ratio": float(np.mean(p[sel]) / white * np.var(z))})
    return out


#: the aircraft's own motion a residual is tested against (columns of a stream's context)
MOTION = {"p_dps": "roll rate", "q_dps": "pitch rate", "r_dps": "yaw rate",
          "accel_along_ms2": "acceleration along the track",
          "accel_down_ms2": "vertical acceleration"}


def _partial_out(x: np.ndarray, controls: np.ndarray | None) -> np.ndarray:
    """``x`` less its least-squares fit on ``controls`` (and a constant), where finite."""
    if controls is None:
        return x
    a = np.column_stack([np.ones(x.shape[0]), controls])
    ok = np.isfinite(x) & np.all(np.isfinite(a), axis=1)
    out = np.full(x.shape, np.nan)
    if ok.sum() > a.shape[1]:
        coef, *_ = np.linalg.lstsq(a[ok], x[ok], rcond=None)
        out[ok] = x[ok] - a[ok] @ coef
    return out


def motion_correlation(z: np.ndarray, context: pd.DataFrame | None, components: list[str],
                       max_lag: int = 50, control: list[str] | None = None) -> list[dict]:
    """Correlation of each normalised residual component with the aircraft's own motion.

    The classic check of an air-data system (pitch and yaw oscillations in still air): a
    correct model leaves a wind that does not follow the aircraft's rates and accelerations.
    The p-value uses Fisher's z with an effective sample size from both series'
    autocorrelations (Bartlett), since both are smooth. Rows: component, regressor, r, p.
    With ``control`` (motion columns the stream carries by construction) the correlations
    are partial: the residual and each other motion are taken less their fit on those
    columns, so a motion that only co-varies with them (the pitch rate of a steady turn with
    its load factor) is not counted again.
    """
    if context is None:
        return []
    ctrl = [c for c in (control or []) if c in context]
    controls = context[ctrl].to_numpy(float) if ctrl else None
    z = np.column_stack([_partial_out(z[:, k], controls) for k in range(z.shape[1])]) \
        if controls is not None else z
    out = []
    for col, label in MOTION.items():
        if col not in context or col in ctrl:
            continue
        x = _partial_out(context[col].to_numpy(float), controls)
        for k, comp in enumerate(components):
            zk = z[:, k]
            ok = np.isfinite(x) & np.isfinite(zk)
            if ok.sum() < 50 or np.std(x[ok]) == 0 or np.std(zk[ok]) == 0:
                continue
            a, b = zk[ok], x[ok]
            r = float(np.corrcoef(a, b)[0, 1])
            lags = min(max_lag, a.size - 2)
            rho = autocorrelation(a, lags) * autocorrelation(b, lags)
            n_eff = a.size / max(1.0 + 2.0 * float(np.sum(rho)), 1.0)
            zf = np.arctanh(np.clip(r, -0.999999, 0.999999)) * np.sqrt(max(n_eff - 3.0, 1.0))
            out.append({"component": comp, "motion": label, "column": col, "r": r,
                        "n_eff": float(n_eff), "p_value": float(2 * stats.norm.sf(abs(zf)))})
    return sorted(out, key=lambda d: d["p_value"])


def manoeuvre_breakdown(z: np.ndarray, context: pd.DataFrame | None) -> list[dict]:
    """Mean NIS per manoeuvre class, so a misfit can be placed."""
    if context is None or "manoeuvre" not in context:
        return []
    out = []
    nis = np.sum(np.atleast_2d(z) ** 2, axis=1) / z.shape[1]
    for name, idx in context.groupby("manoeuvre").indices.items():
        out.append({"manoeuvre": str(name), "samples": int(idx.size),
                    "mean_nis_per_component": float(np.mean(nis[idx]))})
    return sorted(out, key=lambda d: -d["mean_nis_per_component"])


def stream_tests(stream: ResidualStream, lags: int = 20) -> dict:
    """All tests of one stream: per component and jointly; the motion correlations are
    partial on the motions the stream carries by construction (``meta["expected_motion"]``)."""
    ok = stream.valid()
    z = stream.normalised[ok]
    vals = stream.values[ok]
    comps = {}
    for k, name in enumerate(stream.components):
        lb_q, lb_p = ljung_box(z[:, k], lags)
        comps[name] = {
            "rms": float(np.sqrt(np.mean(vals[:, k] ** 2))) if vals.size else float("nan"),
            "mean": mean_test(z[:, k]) if z.shape[0] > 3 else {},
            "ljung_box": {"q": lb_q, "p_value": lb_p, "lags": lags},
            "bands": band_excess(z[:, k], stream.rate_hz),
        }
    ctx = None if stream.context is None else stream.context[ok].reset_index(drop=True)
    return {
        "stream": stream.name,
        "samples": int(ok.sum()),
        "components": comps,
        "nis": nis_test(z) if z.size else {},
        "by_manoeuvre": manoeuvre_breakdown(z, ctx) if z.size else [],
        "motion": motion_correlation(z, ctx, stream.components,
                                     control=stream.meta.get("expected_motion")) if z.size else [],
    }


def classify_manoeuvres(roll_deg: np.ndarray, accel_along_ms2: np.ndarray,
                        vertical_speed_ms: np.ndarray) -> np.ndarray:
    """Manoeuvre class per sample from the navigation solution (no truth needed)."""
    out = np.full(roll_deg.shape, "level", dtype=object)
    out[np.abs(vertical_speed_ms) > 2.0] = "climb_descent"
    out[np.abs(accel_along_ms2) > 0.3] = "speed_change"
    bank = np.abs(roll_deg)
    out[(bank > 8) & (bank <= 22)] = "turn_15"
    out[(bank > 22) & (bank <= 37)] = "turn_30"
    out[bank > 37] = "turn_45"
    return out
