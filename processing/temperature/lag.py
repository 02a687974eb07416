"""Thermistor + housing response (Foster & Chan 2012, Eqs. 59-69): forward model and inverse.

Model (section 6.1), all temperatures in one unit (degC or K), rates in 1/s::

    dT/dt   = -lambda_s (T - (1 - alpha) T_A - alpha T_E)        (Eq. 62)
    dT_E/dt = -lambda_e (T_E - T_A)                              (Eq. 61)

with T the thermistor, T_E the enclosure and T_A the air entering the housing (here: the
recovery temperature, static temperature plus the housing's dynamic heating). Eliminating
T_E gives the transfer function of Eq. 65,

    H(s) = lambda_s ((1 - alpha) s + lambda_e) / ((s + lambda_s)(s + lambda_e)),

whose inverse (Eq. 69) has one stable pole at ``-lambda_e / (1 - alpha)`` and grows like
``s / (lambda_s (1 - alpha))`` at high frequency: the deconvolution amplifies noise.

Inverse in the time domain (the default, :func:`deconvolve`): with ``T_v`` the ventilating
flow temperature of Eq. 60,

    T_v = T + (1/lambda_s) dT/dt                                  (Eq. 59 solved for T_v)
    dT_E/dt = lambda_e / (1 - alpha) (T_v - T_E)                  (Eqs. 60-61 with T_A removed)
    T_A = (T_v - alpha T_E) / (1 - alpha)                         (Eq. 60)

The second line is a stable first-order low-pass of T_v (exact first-order-hold recursion,
``lfilter``), started in steady state (T_E = T_v at the first sample). The paper's FFT
deconvolution (Eq. 68) is :func:`deconvolve_fft`; on a record that starts and ends steady
the two agree to 1e-6 K (the central difference against i omega; see the tests).

Noise control: the measured temperature is low-passed with a zero-phase Butterworth filter
(``sosfiltfilt``, order ``order``, coefficients from ``cutoff_hz``; -6 dB at the cut-off, the
square of the single-pass response) before the derivative is taken, so the whole inverse is
band-limited: the recovered T_A is exact from DC to about half the cut-off and rolls off
above (-3 dB at 0.90 ``cutoff_hz`` for order 4). White input noise comes out multiplied by
a gain below one for the default cut-off and growing with it (without the low-pass,
``cutoff_hz=None``, above one): :func:`noise_gain` computes the gain for any setting
(checked by Monte Carlo in the tests), and ``python -m validation.temperature`` prints the
band and the noise it leaves for the defaults. Atmospheric structure above the band is
lost, not corrupted.

Ends and gaps: every function here works on one contiguous, uniformly sampled block without
NaN; :func:`deconvolve_series` splits a record at gaps, puts each block on a uniform grid,
deconvolves it with the enclosure in steady state at its first sample and maps the result
back to the sample times. The steady-state start is wrong by the lag present at the block
start; that error decays as ``exp(-t lambda_e / (1 - alpha))`` (:func:`settling_time_s`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import (
    butter,
    cont2discrete,
    lfilter,
    lfilter_zi,
    sosfiltfilt,
    sosfreqz,
    ss2tf,
)

#: Paper values (section 10): thermistor 10 1/s (fixed), enclosure fit 0.0155 1/s, 0.369.
PAPER_LAMBDA_S = 10.0
PAPER_LAMBDA_E = 0.0155
PAPER_ALPHA = 0.369
DEFAULT_CUTOFF_HZ = 1.0
DEFAULT_ORDER = 4
#: Thermistor resolution on the bus (spec/dio-dump.md, ADP_MET), degC per count.
THERMISTOR_STEP_C = 0.005


@dataclass(frozen=True)
class LagParameters:
    """Sensor (lambda_s, 1/s), enclosure (lambda_e, 1/s) and coupling (alpha, -) of Eqs. 59-62."""

    lambda_s: float = PAPER_LAMBDA_S
    lambda_e: float = PAPER_LAMBDA_E
    alpha: float = PAPER_ALPHA

    def __post_init__(self):
        if not (self.lambda_s > 0 and self.lambda_e > 0 and 0.0 <= self.alpha < 1.0):
            raise ValueError(f"lag parameters need lambda_s > 0, lambda_e > 0, 0 <= alpha < 1;"
                             f" got {self}")

    @property
    def delay_s(self) -> float:
        """Steady lag behind a ramp, ``1/lambda_s + alpha/lambda_e`` (s): -dH/ds at s = 0."""
        return 1.0 / self.lambda_s + self.alpha / self.lambda_e

    @property
    def enclosure_rate(self) -> float:
        """Rate of the inverse's enclosure low-pass, ``lambda_e / (1 - alpha)`` (1/s)."""
        return self.lambda_e / (1.0 - self.alpha)


# --------------------------------------------------------------------------- transfer functions


def transfer_function(freq_hz, p: LagParameters) -> np.ndarray:
    """H at frequencies ``freq_hz`` (Eq. 65): thermistor output over air input."""
    s = 2j * np.pi * np.asarray(freq_hz, dtype=float)
    return (p.lambda_s * (1.0 - p.alpha) / (p.lambda_s + s)
            + p.alpha * p.lambda_s * p.lambda_e / ((p.lambda_s + s) * (p.lambda_e + s)))


def inverse_transfer_function(freq_hz, p: LagParameters) -> np.ndarray:
    """H^-1 (Eq. 69) = (s + lambda_s)(s + lambda_e) / (lambda_s ((1 - alpha) s + lambda_e))."""
    s = 2j * np.pi * np.asarray(freq_hz, dtype=float)
    return (s + p.lambda_s) * (s + p.lambda_e) / (p.lambda_s * ((1.0 - p.alpha) * s + p.lambda_e))


def lowpass_sos(dt_s: float, cutoff_hz: float, order: int = DEFAULT_ORDER) -> np.ndarray:
    """Butterworth low-pass (second-order sections) with its -3 dB point at ``cutoff_hz``."""
    nyquist = 0.5 / dt_s
    if not 0.0 < cutoff_hz < nyquist:
        raise ValueError(f"cutoff {cutoff_hz} Hz must lie between 0 and the Nyquist {nyquist} Hz")
    return butter(order, cutoff_hz / nyquist, output="sos")


def zero_phase_gain(freq_hz, dt_s: float, cutoff_hz: float | None,
                    order: int = DEFAULT_ORDER) -> np.ndarray:
    """Gain of the forward-backward low-pass (|B|^2, real, no phase); 1 without a cut-off."""
    f = np.asarray(freq_hz, dtype=float)
    if cutoff_hz is None:
        return np.ones_like(f)
    _, b = sosfreqz(lowpass_sos(dt_s, cutoff_hz, order), worN=2.0 * np.pi * f * dt_s)
    return np.abs(b) ** 2


# --------------------------------------------------------------------------- forward model


def _state_space(p: LagParameters):
    """(A, B, C, D) of Eqs. 61-62 with state (T, T_E) and input T_A."""
    a = np.array([[-p.lambda_s, p.alpha * p.lambda_s], [0.0, -p.lambda_e]])
    b = np.array([[(1.0 - p.alpha) * p.lambda_s], [p.lambda_e]])
    return a, b, np.array([[1.0, 0.0]]), np.zeros((1, 1))


def forward_response(t_air, dt_s: float, p: LagParameters, hold: str = "foh") -> np.ndarray:
    """Thermistor temperature for an air-temperature record (Eqs. 61-62), started in equilibrium.

    Exact discretisation: ``hold='foh'`` for an input linear between samples (exact for ramps),
    ``'zoh'`` for one constant between samples (exact for steps). One contiguous block.
    """
    u = np.asarray(t_air, dtype=float)
    ad, bd, cd, dd, _ = cont2discrete(_state_space(p), dt_s, method=hold)
    num, den = ss2tf(ad, bd, cd, dd)
    num = np.atleast_1d(np.squeeze(num))
    return lfilter(num, den, u, zi=lfilter_zi(num, den) * u[0])[0]


def step_response(t_s, p: LagParameters) -> np.ndarray:
    """Closed form of Eq. 65 for a unit step at t = 0: 1 + A e^(-lambda_s t) + B e^(-lambda_e t)."""
    t = np.asarray(t_s, dtype=float)
    ls, le, al = p.lambda_s, p.lambda_e, p.alpha
    a = ((1.0 - al) * ls - le) / (le - ls)
    b = -al * ls / (ls - le)
    return np.where(t >= 0.0, 1.0 + a * np.exp(-ls * t) + b * np.exp(-le * t), 0.0)


def ramp_response(t_s, p: LagParameters) -> np.ndarray:
    """Closed form of Eq. 65 for a unit ramp from t = 0 (input t, so the output is in s).

    ``t - delay + C e^(-lambda_s t) + D e^(-lambda_e t)``, delay = 1/lambda_s + alpha/lambda_e.
    """
    t = np.asarray(t_s, dtype=float)
    ls, le, al = p.lambda_s, p.lambda_e, p.alpha
    c = (le - (1.0 - al) * ls) / (ls * (le - ls))
    d = al * ls / ((ls - le) * le)
    return np.where(t >= 0.0, t - p.delay_s + c * np.exp(-ls * t) + d * np.exp(-le * t), 0.0)


# --------------------------------------------------------------------------- inverse


def ventilation_temperature(t_meas, dt_s: float, lambda_s: float,
                            cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
                            order: int = DEFAULT_ORDER) -> np.ndarray:
    """T_v = T + (1/lambda_s) dT/dt (Eq. 59) of the zero-phase low-passed thermistor record.

    The derivative is the central difference (one-sided at the ends) of the filtered record.
    The filter pads by odd reflection over ``3/cutoff`` s so a trend runs on through the ends.
    """
    x = np.asarray(t_meas, dtype=float)
    if cutoff_hz is not None and x.size > 1:
        pad = int(min(x.size - 1, np.ceil(3.0 / (cutoff_hz * dt_s))))
        x = sosfiltfilt(lowpass_sos(dt_s, cutoff_hz, order), x, padtype="odd", padlen=pad)
    if x.size < 2:
        return x.copy()
    return x + np.gradient(x, dt_s) / lambda_s


def enclosure_filter(dt_s: float, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) of dy/dt = rate (x - y), exact for x linear between samples (first-order hold)."""
    phi = np.exp(-rate * dt_s)
    g = (1.0 - phi) / (rate * dt_s)
    return np.array([1.0 - g, g - phi]), np.array([1.0, -phi])


def air_from_ventilation(t_v, dt_s: float, p: LagParameters) -> np.ndarray:
    """T_A from T_v: enclosure low-pass (steady start), then Eq. 60 solved for T_A."""
    t_v = np.asarray(t_v, dtype=float)
    if p.alpha == 0.0:
        return t_v.copy()
    b, a = enclosure_filter(dt_s, p.enclosure_rate)
    t_e = lfilter(b, a, t_v, zi=lfilter_zi(b, a) * t_v[0])[0]
    return (t_v - p.alpha * t_e) / (1.0 - p.alpha)


def deconvolve(t_meas, dt_s: float, p: LagParameters,
               cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
               order: int = DEFAULT_ORDER) -> np.ndarray:
    """Air temperature from one contiguous, uniform thermistor block (time-domain inverse)."""
    return air_from_ventilation(ventilation_temperature(t_meas, dt_s, p.lambda_s, cutoff_hz,
                                                        order), dt_s, p)


def deconvolve_fft(t_meas, dt_s: float, p: LagParameters,
                   cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
                   order: int = DEFAULT_ORDER) -> np.ndarray:
    """The paper's deconvolution T_A = F^-1(H^-1 F(T)) (Eq. 68), with the same zero-phase low-pass.

    The block is extended by its mirror image so the periodic FFT sees no jump at the ends;
    the mirrored half acts as the record's past, so the first ``settling_time_s`` differ from
    :func:`deconvolve` (steady start) unless the record starts steady.
    """
    x = np.asarray(t_meas, dtype=float)
    ext = np.concatenate([x, x[::-1]])
    f = np.fft.rfftfreq(ext.size, dt_s)
    g = inverse_transfer_function(f, p) * zero_phase_gain(f, dt_s, cutoff_hz, order)
    return np.fft.irfft(np.fft.rfft(ext) * g, n=ext.size)[: x.size]


def overall_gain(freq_hz, dt_s: float, p: LagParameters, cutoff_hz: float | None,
                 order: int = DEFAULT_ORDER) -> np.ndarray:
    """Complex frequency response of :func:`deconvolve` (thermistor in, air temperature out).

    Low-pass ``|B|^2``, central difference ``i sin(w dt)/dt``, then the enclosure recursion.
    """
    f = np.asarray(freq_hz, dtype=float)
    w_dt = 2.0 * np.pi * f * dt_s
    tv = zero_phase_gain(f, dt_s, cutoff_hz, order) * (1.0 + 1j * np.sin(w_dt)
                                                        / (p.lambda_s * dt_s))
    if p.alpha == 0.0:
        return tv
    b, a = enclosure_filter(dt_s, p.enclosure_rate)
    z = np.exp(-1j * w_dt)
    enclosure = (b[0] + b[1] * z) / (a[0] + a[1] * z)
    return tv * (1.0 - p.alpha * enclosure) / (1.0 - p.alpha)


def noise_gain(dt_s: float, p: LagParameters, cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
               order: int = DEFAULT_ORDER, n_freq: int = 8192) -> float:
    """Output RMS per unit RMS of white input noise through :func:`deconvolve` (Parseval)."""
    f = np.linspace(0.0, 0.5 / dt_s, n_freq)
    return float(np.sqrt(np.mean(np.abs(overall_gain(f, dt_s, p, cutoff_hz, order)) ** 2)))


def band_edge_hz(dt_s: float, cutoff_hz: float | None, order: int = DEFAULT_ORDER) -> float:
    """Frequency (Hz) where the zero-phase low-pass falls to -3 dB (Nyquist without one)."""
    if cutoff_hz is None:
        return 0.5 / dt_s
    f = np.linspace(0.0, 0.5 / dt_s, 20001)
    g = zero_phase_gain(f, dt_s, cutoff_hz, order)
    return float(f[np.argmax(g < 10 ** (-3.0 / 20.0))])


def settling_time_s(p: LagParameters, factor: float = 3.0) -> float:
    """``factor`` time constants of the enclosure recursion, (1 - alpha)/lambda_e (s).

    An error in the initial enclosure state is multiplied by exp(-factor) after this time
    (5 % for the default 3).
    """
    return factor / p.enclosure_rate


def edge_time_s(cutoff_hz: float | None, dt_s: float) -> float:
    """Time (s) over which the zero-phase filter and the derivative feel a block's end."""
    return 2.0 * dt_s if cutoff_hz is None else 3.0 / cutoff_hz


# --------------------------------------------------------------------------- records with gaps


@dataclass
class Blocks:
    """A record split at gaps, each block on its own uniform grid.

    ``grids``: per block the uniform times (s); ``values``: the record interpolated on them;
    ``index``: per block the record's sample indices it covers. Samples not in any block
    (NaN values or times) have ``block`` -1.
    """

    dt_s: float
    grids: list[np.ndarray]
    values: list[np.ndarray]
    index: list[np.ndarray]
    block: np.ndarray
    time_s: np.ndarray

    def to_samples(self, per_block: list[np.ndarray]) -> np.ndarray:
        """Map per-block grid values back to the record's samples (NaN outside blocks)."""
        out = np.full(self.time_s.size, np.nan)
        for grid, vals, idx in zip(self.grids, per_block, self.index, strict=True):
            out[idx] = np.interp(self.time_s[idx], grid, vals)
        return out

    def since_start_s(self) -> np.ndarray:
        """Seconds since the first sample of each sample's block (NaN outside blocks)."""
        return self.to_samples([g - g[0] for g in self.grids])

    def to_end_s(self) -> np.ndarray:
        """Seconds to the last sample of each sample's block (NaN outside blocks)."""
        return self.to_samples([g[-1] - g for g in self.grids])


def split_blocks(time_s, values, max_gap_s: float = 1.0, dt_s: float | None = None,
                 min_samples: int = 2) -> Blocks:
    """Contiguous blocks of finite samples; a time step above ``max_gap_s`` starts a new one.

    Steps up to ``max_gap_s`` (dropped frames) are bridged by linear interpolation on the
    uniform grid only to keep the recursions in step; nothing is reported at those times.
    ``dt_s`` defaults to the median sample step.
    """
    t = np.asarray(time_s, dtype=float)
    x = np.asarray(values, dtype=float)
    ok = np.flatnonzero(np.isfinite(t) & np.isfinite(x))
    block = np.full(t.size, -1)
    if ok.size < min_samples:
        return Blocks(dt_s or np.nan, [], [], [], block, t)
    if dt_s is None:
        dt_s = float(np.median(np.diff(t[ok])))
    cut = np.flatnonzero(np.diff(t[ok]) > max_gap_s) + 1
    grids, vals, index = [], [], []
    for idx in np.split(ok, cut):
        if idx.size < min_samples:
            continue
        n = int(np.floor((t[idx[-1]] - t[idx[0]]) / dt_s + 1e-6)) + 1
        grid = t[idx[0]] + dt_s * np.arange(n)
        if grid[-1] < t[idx[-1]]:
            grid = np.append(grid, grid[-1] + dt_s)
        block[idx] = len(grids)
        grids.append(grid)
        vals.append(np.interp(grid, t[idx], x[idx]))
        index.append(idx)
    return Blocks(dt_s, grids, vals, index, block, t)


def deconvolve_series(time_s, t_meas, p: LagParameters,
                      cutoff_hz: float | None = DEFAULT_CUTOFF_HZ, order: int = DEFAULT_ORDER,
                      max_gap_s: float = 1.0) -> tuple[np.ndarray, Blocks]:
    """Deconvolve a record with gaps block by block; returns (T_A at the samples, blocks)."""
    blocks = split_blocks(time_s, t_meas, max_gap_s)
    out = [deconvolve(v, blocks.dt_s, p, cutoff_hz, order) for v in blocks.values]
    return blocks.to_samples(out), blocks
