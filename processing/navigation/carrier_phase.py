"""Carrier-phase preprocessing for filter 2 (Foster & Chan 2012, section 2.2, Eqs. 15-18).

Input: the ingested ``gps1_phase`` / ``gps2_phase`` tables (one row per epoch and satellite:
``epoch_gps_time_s prn phase_cycles lock_count cn0_dbhz los_n los_e los_d``).  The accumulated
L1 phase of each board is modulo 2^24 cycles; its sign against the range is the receiver's
(grows with the range, RINEX, or falls, accumulated Doppler: :func:`phase_sign_evidence` finds
it from the data); per satellite and board it carries an integer from the start of its lock
and a receiver clock term common to all satellites of that board.

Steps, each vectorised over the whole flight:

1. :func:`unwrap_phase` - per board and satellite, split into arcs (a gap in tracking or a
   change of the lock counter starts a new arc) and unwrap the modulo-2^24 phase inside each
   arc.  A lock-counter change while the satellite stayed tracked is a *flagged* slip.
2. :func:`single_differences` - board 2 minus board 1 per epoch and satellite:
   ``SD_j = s_j^T C_nb r_b / lambda + (clk_2 - clk_1) + (N_2j - N_1j)`` with
   ``r_b = r_gps2 - r_gps1`` (Eqs. 15-18 with the accumulated-Doppler sign: the antenna
   nearer the satellite has the larger phase; :func:`to_model_sign` turns SDs of the RINEX
   sign into it).  An SD arc lasts while both boards' arcs do.
   :func:`phase_sign_evidence` - the receivers' phase sign, from the SDs' changes against
   the range changes the line of sight and the prior attitude predict.
3. :func:`detect_unflagged_slips` - slips the boards did not flag: the epoch-to-epoch change
   of each SD, minus the change predicted from the prior (filter 1) attitude, minus the
   common (clock) part of all satellites at that epoch, is geometry-free and ambiguity-free;
   an integer jump there is a slip, and the SD arc is split at it.
4. :func:`double_differences` - against a reference satellite, removing both boards' clocks
   (used by tests and diagnostics; the filter forms its own DDs with a reference it keeps
   while the reference's ambiguity is known).

Frames per :mod:`processing.frames`: LOS unit vectors are NED, aircraft to satellite.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from processing import frames

PHASE_MODULUS_CYCLES = 2.0**24
GPS_EPOCH_S = 0.2
#: Two epochs further apart than this (s) are not consecutive: the lock may have been lost.
MAX_CONSECUTIVE_S = 1.5 * GPS_EPOCH_S
#: Fewest satellites with an epoch-to-epoch change for the common (clock) part to be
#: separable from a slip on one of them by a median.
MIN_SATS_FOR_SLIP_TEST = 3

_SD_COLUMNS = ("epoch_gps_time_s", "prn", "sd_cycles", "sd_arc", "flagged_slip",
               "unflagged_slip", "slip_estimate_cycles", "los_n", "los_e", "los_d",
               "elevation_rad", "cn0_dbhz")


def wrap_cycles(x, modulus: float = PHASE_MODULUS_CYCLES):
    """Wrap a phase difference (cycles) into [-modulus/2, modulus/2)."""
    half = 0.5 * modulus
    return np.mod(np.asarray(x, dtype=float) + half, modulus) - half


def unwrap_phase(phase: pd.DataFrame, max_gap_s: float = MAX_CONSECUTIVE_S) -> pd.DataFrame:
    """Arcs and unwrapped accumulated phase of one board (cycles).

    Returns the rows sorted by (prn, epoch) with ``arc`` (int, unique in the table),
    ``phase_unwrapped_cycles`` (continuous within an arc: the first value of the arc plus the
    sum of the wrapped epoch-to-epoch steps, so one wrap of 2^24 anywhere in the arc leaves no
    trace), ``arc_start`` and ``flagged_slip`` (the lock counter changed while tracked).
    The steps of a 200 ms epoch are at most a few thousand cycles, far below 2^23.
    """
    df = phase.sort_values(["prn", "epoch_gps_time_s"], kind="stable").reset_index(drop=True)
    prn = df["prn"].to_numpy()
    t = df["epoch_gps_time_s"].to_numpy(float)
    lock = df["lock_count"].to_numpy()
    ph = df["phase_cycles"].to_numpy(float)
    n = len(df)
    same_sat = np.zeros(n, dtype=bool)
    consecutive = np.zeros(n, dtype=bool)
    lock_changed = np.zeros(n, dtype=bool)
    if n > 1:
        same_sat[1:] = prn[1:] == prn[:-1]
        consecutive[1:] = same_sat[1:] & (np.diff(t) <= max_gap_s)
        lock_changed[1:] = lock[1:] != lock[:-1]
    start = ~consecutive | lock_changed
    steps = np.zeros(n)
    if n > 1:
        steps[1:] = wrap_cycles(np.diff(ph))
    steps[start] = 0.0
    arc = np.cumsum(start) - 1
    first = np.flatnonzero(start)
    csum = np.cumsum(steps)
    df["arc"] = arc.astype(np.int64)
    df["phase_unwrapped_cycles"] = ph[first][arc] + csum - csum[first][arc]
    df["arc_start"] = start
    df["flagged_slip"] = consecutive & lock_changed
    return df


def single_differences(phase1: pd.DataFrame, phase2: pd.DataFrame,
                       max_gap_s: float = MAX_CONSECUTIVE_S) -> pd.DataFrame:
    """Between-board single differences SD = phi_2 - phi_1 (cycles) per epoch and satellite.

    Eq. 15-17 for one satellite: the geometric part s^T d / lambda plus the two boards'
    clock difference (common to all satellites at an epoch) plus an integer per SD arc.
    ``sd_arc`` changes whenever either board's arc changes or the pair is interrupted;
    ``flagged_slip`` marks the row at which either board reported a slip.
    """
    u1, u2 = unwrap_phase(phase1, max_gap_s), unwrap_phase(phase2, max_gap_s)
    keys = ["epoch_gps_time_s", "prn"]
    cols = keys + ["phase_unwrapped_cycles", "arc", "flagged_slip", "cn0_dbhz",
                   "los_n", "los_e", "los_d"]
    m = u1[cols].merge(u2[cols], on=keys, suffixes=("_1", "_2"), how="inner")
    m = m.sort_values(["prn", "epoch_gps_time_s"], kind="stable").reset_index(drop=True)
    los = m[["los_n_1", "los_e_1", "los_d_1"]].to_numpy(float)
    los2 = m[["los_n_2", "los_e_2", "los_d_2"]].to_numpy(float)
    los = np.where(np.isfinite(los), los, los2)
    # A phase without its line of sight (SV frame lost) cannot be predicted: not used.
    has_los = np.all(np.isfinite(los), axis=1)
    m, los = m[has_los].reset_index(drop=True), los[has_los]
    los /= np.linalg.norm(los, axis=1, keepdims=True)
    n = len(m)
    prn = m["prn"].to_numpy()
    t = m["epoch_gps_time_s"].to_numpy(float)
    a1, a2 = m["arc_1"].to_numpy(), m["arc_2"].to_numpy()
    cont = np.zeros(n, dtype=bool)
    if n > 1:
        cont[1:] = ((prn[1:] == prn[:-1]) & (np.diff(t) <= max_gap_s)
                    & (a1[1:] == a1[:-1]) & (a2[1:] == a2[:-1]))
    out = pd.DataFrame({
        "epoch_gps_time_s": t,
        "prn": prn,
        "sd_cycles": (m["phase_unwrapped_cycles_2"].to_numpy(float)
                      - m["phase_unwrapped_cycles_1"].to_numpy(float)),
        "sd_arc": (np.cumsum(~cont) - 1).astype(np.int64),
        "flagged_slip": (m["flagged_slip_1"].to_numpy() | m["flagged_slip_2"].to_numpy()),
        "unflagged_slip": np.zeros(n, dtype=bool),
        "slip_estimate_cycles": np.zeros(n),
        "los_n": los[:, 0], "los_e": los[:, 1], "los_d": los[:, 2],
        "elevation_rad": np.arcsin(np.clip(-los[:, 2], -1.0, 1.0)),
        "cn0_dbhz": np.fmin(m["cn0_dbhz_1"].to_numpy(float), m["cn0_dbhz_2"].to_numpy(float)),
    })
    return out[list(_SD_COLUMNS)]


def geometric_cycles(los_ned: np.ndarray, roll, pitch, heading,
                     baseline_body_m: np.ndarray) -> np.ndarray:
    """Eqs. 15, 16, 18: s^T C_nb(phi, theta, psi) r_b / lambda in cycles, per row."""
    c_nb = frames.euler_to_dcm(roll, pitch, heading)
    d_ned = frames.mat_vec(c_nb, np.broadcast_to(baseline_body_m, np.shape(los_ned)))
    return np.einsum("...i,...i->...", los_ned, d_ned) / frames.L1_WAVELENGTH_M


@dataclass
class PriorAtEpochs:
    """Filter-1 attitude interpolated to the GPS epochs (rad, rad/s; heading unwrapped)."""

    t: np.ndarray
    angles: np.ndarray  # (T, 3) roll, pitch, heading
    body_rates: np.ndarray  # (T, 3) w_nb
    angle_std: np.ndarray  # (T, 3)
    covered: np.ndarray  # (T,) epoch inside the prior's time span


DEFAULT_PRIOR_STD_RAD = np.deg2rad(0.2)


def prior_at_epochs(prior: pd.DataFrame, t: np.ndarray) -> PriorAtEpochs:
    """Interpolate the prior (any rate) to epochs ``t``; heading is unwrapped first."""
    tp = prior["gps_time_s"].to_numpy(float)
    order = np.argsort(tp, kind="stable")
    tp = tp[order]
    t = np.asarray(t, dtype=float)

    def col(name, default=None):
        if name not in prior:
            return np.full(t.size, default)
        return np.interp(t, tp, prior[name].to_numpy(float)[order])

    heading = np.unwrap(prior["heading_rad"].to_numpy(float)[order])
    angles = np.column_stack([col("roll_rad"), col("pitch_rad"), np.interp(t, tp, heading)])
    rates = np.column_stack([col(c) for c in ("p_rads", "q_rads", "r_rads")])
    std = np.column_stack([col(c, DEFAULT_PRIOR_STD_RAD)
                           for c in ("roll_std_rad", "pitch_std_rad", "heading_std_rad")])
    covered = (t >= tp[0]) & (t <= tp[-1])
    return PriorAtEpochs(t=t, angles=angles, body_rates=rates, angle_std=std, covered=covered)


def euler_rates(angles: np.ndarray, w_nb: np.ndarray) -> np.ndarray:
    """Euler 3-2-1 angle rates (rad/s) from body rates w_nb: the IMU rate measurement."""
    r, p = angles[:, 0], angles[:, 1]
    sr, cr, tp, cp = np.sin(r), np.cos(r), np.tan(p), np.cos(p)
    q_, r_ = w_nb[:, 1], w_nb[:, 2]
    yz = q_ * sr + r_ * cr
    return np.column_stack([w_nb[:, 0] + tp * yz, q_ * cr - r_ * sr, yz / cp])


def detect_unflagged_slips(sd: pd.DataFrame, prior: PriorAtEpochs, baseline_body_m: np.ndarray,
                           threshold_cycles: float = 0.4) -> pd.DataFrame:
    """Mark and split at slips the boards did not flag (returns a new SD table).

    Per SD arc, ``e = dSD_obs - dSD_pred - median_epoch(dSD_obs - dSD_pred)`` between
    consecutive epochs: the prediction (Eqs. 15-18 with the prior attitude at both epochs)
    removes the geometry, the difference in time removes the integer, the median over the
    satellites of the epoch removes the clock difference.  The prior's absolute attitude
    error (~0.2 deg) enters only multiplied by the 200 ms attitude change, a few hundredths
    of a cycle even in a roll-in, so ``|e|`` above ``threshold_cycles`` (about ten times the
    noise of a 3 mm phase) is a slip of ``round(e)`` cycles on that satellite (either board).
    """
    out = sd.copy()
    t = out["epoch_gps_time_s"].to_numpy(float)
    idx = np.clip(np.searchsorted(prior.t, t), 0, prior.t.size - 1)
    ang = prior.angles[idx]
    los = out[["los_n", "los_e", "los_d"]].to_numpy(float)
    geo = geometric_cycles(los, ang[:, 0], ang[:, 1], ang[:, 2], baseline_body_m)
    arc = out["sd_arc"].to_numpy()
    resid = out["sd_cycles"].to_numpy(float) - geo
    diff = np.full(len(out), np.nan)
    if len(out) > 1:
        same = arc[1:] == arc[:-1]
        diff[1:] = np.where(same, np.diff(resid), np.nan)
    grp = pd.Series(diff).groupby(t)
    common = grp.transform("median").to_numpy()
    count = grp.transform("count").to_numpy()
    e = diff - common
    slip = np.isfinite(e) & (count >= MIN_SATS_FOR_SLIP_TEST) & (np.abs(e) > threshold_cycles)
    out["unflagged_slip"] = slip & ~out["flagged_slip"].to_numpy()
    out["slip_estimate_cycles"] = np.where(slip, np.round(e), 0.0)
    split = np.zeros(len(out), dtype=bool)
    if len(out) > 1:
        split[1:] = (arc[1:] != arc[:-1]) | slip[1:]
    split[0] = True
    out["sd_arc"] = (np.cumsum(split) - 1).astype(np.int64)
    return out


#: The receiver's sign of the accumulated phase against the range (spec/dio-dump.md):
#: +1 grows with the range (RINEX), -1 falls (accumulated Doppler).
PHASE_SIGN_RINEX = 1
PHASE_SIGN_DOPPLER = -1
#: The sign Eqs. 15-18 are written for here (the antenna nearer the satellite has the larger
#: phase): single differences of the other sign are negated before filter 2 sees them.
MODEL_PHASE_SIGN = PHASE_SIGN_DOPPLER


@dataclass
class PhaseSignOptions:
    """How :func:`phase_sign_evidence` tests the sign (epochs, cycles, fractions)."""

    lag_epochs: int = 10  # change over 2 s: ambiguity-free inside an arc, attitude-dominated
    min_change_cycles: float = 0.3  # |predicted DD change| that counts: ~6x the DD noise
    min_pairs: int = 30  # fewest counted changes for a verdict
    min_agreement: float = 0.8  # fraction of changes that must agree with the winning sign


def phase_sign_evidence(sd: pd.DataFrame, prior: PriorAtEpochs, baseline_body_m: np.ndarray,
                        options: PhaseSignOptions | None = None) -> dict:
    """The receivers' phase sign from the data: between-antenna phase against the range.

    ``sd``: raw single differences (:func:`single_differences` of the phases as reported).
    With sign ``k``, ``SD = k (rho_2 - rho_1) / lambda + clock + integer`` and the range
    difference ``rho_2 - rho_1 = -s^T C_nb r_b`` follows from the line of sight and the
    prior's (filter 1's) attitude.  Over ``lag_epochs`` inside one SD arc the integer drops
    out; against the highest satellite of the epoch the clocks drop out; the satellites'
    own motion is common to both antennas.  So each satellite's change of DD is ``k`` times
    its predicted change of range difference; the prior's attitude error, slowly varying,
    enters only through the attitude change and cannot flip it.  Changes are counted where
    the prediction exceeds ``min_change_cycles``; a cycle slip spoils one count, not the
    verdict.  The windows follow one another without overlap (adjacent ones share an end
    epoch), so the counts are close to independent.

    Returns ``sign`` (+1, -1, or None when the data do not decide), ``pairs`` (changes
    counted), ``fraction_rinex`` (fraction agreeing with +1), ``slope`` (median observed
    over predicted change, about ``sign``), ``correlation`` and the options used.
    """
    opt = options or PhaseSignOptions()
    out = {"sign": None, "pairs": 0, "fraction_rinex": None, "slope": None,
           "correlation": None, "lag_s": opt.lag_epochs * GPS_EPOCH_S,
           "min_change_cycles": opt.min_change_cycles, "min_pairs": opt.min_pairs,
           "min_agreement": opt.min_agreement}
    if sd.empty:
        return out
    t = sd["epoch_gps_time_s"].to_numpy(float)
    idx = np.clip(np.searchsorted(prior.t, t), 0, prior.t.size - 1)
    ang = prior.angles[idx]
    los = sd[["los_n", "los_e", "los_d"]].to_numpy(float)
    rows = pd.DataFrame({
        "arc": sd["sd_arc"].to_numpy(),
        "k": np.round(t / GPS_EPOCH_S).astype(np.int64),
        "obs": sd["sd_cycles"].to_numpy(float),
        # (rho_2 - rho_1) / lambda up to a constant
        "pred": -geometric_cycles(los, ang[:, 0], ang[:, 1], ang[:, 2], baseline_body_m),
        "el": sd["elevation_rad"].to_numpy(float),
    })
    rows = rows[prior.covered[idx]]
    start = rows[rows["k"] % opt.lag_epochs == 0]
    end = start[["arc", "k", "obs", "pred"]].assign(k=start["k"] - opt.lag_epochs)
    ch = start.merge(end, on=["arc", "k"], suffixes=("", "_end"))
    if ch.empty:
        return out
    ch["d_obs"] = ch["obs_end"] - ch["obs"]
    ch["d_pred"] = ch["pred_end"] - ch["pred"]
    ref = ch.loc[ch.groupby("k")["el"].idxmax(), ["k", "arc", "d_obs", "d_pred"]]
    ch = ch.merge(ref, on="k", suffixes=("", "_ref"))
    ch = ch[ch["arc"] != ch["arc_ref"]]
    o = (ch["d_obs"] - ch["d_obs_ref"]).to_numpy()
    p = (ch["d_pred"] - ch["d_pred_ref"]).to_numpy()
    sel = np.abs(p) >= opt.min_change_cycles
    o, p = o[sel], p[sel]
    out["pairs"] = int(o.size)
    if o.size < 2:
        return out
    frac = float(np.mean(np.sign(o) == np.sign(p)))
    out["fraction_rinex"] = frac
    out["slope"] = float(np.median(o / p))
    out["correlation"] = float(np.corrcoef(o, p)[0, 1])
    if o.size >= opt.min_pairs and max(frac, 1.0 - frac) >= opt.min_agreement:
        out["sign"] = PHASE_SIGN_RINEX if frac > 0.5 else PHASE_SIGN_DOPPLER
    return out


def to_model_sign(sd: pd.DataFrame, sign: int) -> pd.DataFrame:
    """Single differences of phases of ``sign`` in the model's sign (:data:`MODEL_PHASE_SIGN`).

    Negating both boards' phases negates the SD, its integers and the clock difference: the
    integers stay integers and the clocks stay common, so nothing else changes.
    """
    if sign not in (PHASE_SIGN_RINEX, PHASE_SIGN_DOPPLER):
        raise ValueError(f"phase sign must be +1 or -1, not {sign!r}")
    if sign == MODEL_PHASE_SIGN:
        return sd
    out = sd.copy()
    out["sd_cycles"] = -out["sd_cycles"]
    return out


def double_differences(sd: pd.DataFrame) -> pd.DataFrame:
    """DD_jk = SD_j - SD_k (cycles) against the highest satellite of each epoch.

    Both boards' clock terms are common to all SDs of an epoch and cancel; what is left is
    (s_j - s_k)^T C_nb r_b / lambda + N_jk (Eqs. 15-18).
    """
    ref_row = sd.groupby("epoch_gps_time_s")["elevation_rad"].idxmax()
    ref = sd.loc[ref_row.to_numpy(), ["epoch_gps_time_s", "prn", "sd_cycles",
                                      "los_n", "los_e", "los_d"]]
    ref = ref.rename(columns={"prn": "reference_prn", "sd_cycles": "sd_ref",
                              "los_n": "ref_n", "los_e": "ref_e", "los_d": "ref_d"})
    dd = sd.merge(ref, on="epoch_gps_time_s")
    dd = dd[dd["prn"] != dd["reference_prn"]].reset_index(drop=True)
    dd["dd_cycles"] = dd["sd_cycles"] - dd["sd_ref"]
    for a, b in (("n", "n"), ("e", "e"), ("d", "d")):
        dd[f"dlos_{a}"] = dd[f"los_{a}"] - dd[f"ref_{b}"]
    return dd[["epoch_gps_time_s", "prn", "reference_prn", "dd_cycles",
               "dlos_n", "dlos_e", "dlos_d"]]


@dataclass
class EpochArrays:
    """The SD table on a dense (epoch, satellite slot) grid for the filter loop."""

    t: np.ndarray  # (T,)
    prn: np.ndarray  # (S,) PRN of each slot
    sd: np.ndarray  # (T, S) cycles, NaN where absent
    arc: np.ndarray  # (T, S) int64 SD arc, -1 where absent
    los: np.ndarray  # (T, S, 3) NED unit vectors
    elevation: np.ndarray  # (T, S) rad


def epoch_arrays(sd: pd.DataFrame, epochs: np.ndarray) -> EpochArrays:
    """Scatter the SD rows onto the epoch grid ``epochs`` (sorted GPS seconds)."""
    prn = np.unique(sd["prn"].to_numpy())
    t_n, s_n = epochs.size, prn.size
    ti = np.searchsorted(epochs, sd["epoch_gps_time_s"].to_numpy(float))
    si = np.searchsorted(prn, sd["prn"].to_numpy())
    val = np.full((t_n, s_n), np.nan)
    arc = np.full((t_n, s_n), -1, dtype=np.int64)
    los = np.zeros((t_n, s_n, 3))
    el = np.full((t_n, s_n), np.nan)
    val[ti, si] = sd["sd_cycles"].to_numpy(float)
    arc[ti, si] = sd["sd_arc"].to_numpy()
    los[ti, si] = sd[["los_n", "los_e", "los_d"]].to_numpy(float)
    el[ti, si] = sd["elevation_rad"].to_numpy(float)
    return EpochArrays(t=np.asarray(epochs, dtype=float), prn=prn, sd=val, arc=arc, los=los,
                       elevation=el)
