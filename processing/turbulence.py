"""Turbulence: wind spectra, the -5/3 slope fit and eddy dissipation rate (paper section 8).

For each steady level segment of at least ``MIN_SEGMENT_S`` of the 20 Hz wind product:

* Welch spectra of u, v, w (linear trend removed, Hann window, ``NPERSEG`` points) and, when
  the flight's wind used the flexure product, of w recomputed without it (the comparison of
  the paper's Figs. 12-13);
* the slope of log E against log f (Eq. 77) by least squares over logarithmically spaced
  frequency bins, so that the many high-frequency Welch points do not outweigh the few low
  ones. The band is ``FIT_BAND_HZ`` = 0.3-3 Hz: above it the 4 Hz first bending mode and
  the probe's pressure-noise floor, below it the aircraft's own response to the air (short
  period and phugoid, tenths of a hertz) and the outer scale of boundary-layer turbulence
  (hundreds of metres at 90 m/s is about 0.2 Hz). The slope over the wide band
  ``WIDE_BAND_HZ`` = 0.1-8 Hz, where the bending mode sits, is reported beside it;
* EDR (eps^(1/3), m^(2/3)/s) from the inertial-range level: with Taylor's hypothesis
  (k = 2 pi f / TAS) the one-sided spectrum is ``S(f) = C eps^(2/3) (TAS / 2 pi)^(2/3)
  f^(-5/3)``, with C_L = 0.53 for the component along the flight path and C_T = 4/3 C_L
  for the transverse ones (the vertical and the cross-track horizontal). The level is the
  mean of log(S f^(5/3)) over the fit band's bins, weighted by their
  number of Welch frequencies (the slope held at -5/3).

Along- and cross-track components need the heading, taken from the navigation product; u, v
and w keep their product meaning (east, north, up).
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import signal

from processing.wind_product import compute_wind

MIN_SEGMENT_S = 60.0
FIT_BAND_HZ = (0.3, 3.0)
WIDE_BAND_HZ = (0.1, 8.0)
NPERSEG = 1024
BINS_PER_DECADE = 10
C_LONGITUDINAL = 0.53
C_TRANSVERSE = 4.0 / 3.0 * C_LONGITUDINAL
#: Level-segment tests on 1 s blocks.
MAX_CLIMB_MS = 2.5  # over 10 s: turbulence moves a level-flown aircraft by 1-2 m/s
MAX_TAS_DEVIATION_MS = 3.0
MAX_ROLL_DEG = 5.0
MIN_TAS_MS = 30.0
GOOD_QC_MASK = 0b111111


# ------------------------------------------------------------------ spectra and fits


def spectrum(x: np.ndarray, fs: float, nperseg: int = NPERSEG) -> tuple[np.ndarray, np.ndarray]:
    """One-sided Welch PSD (units^2/Hz) of a series with its linear trend removed."""
    x = np.asarray(x, float)
    nseg = int(min(nperseg, x.size))
    return signal.welch(x, fs=fs, nperseg=nseg, detrend="linear", window="hann")


def log_bins(f: np.ndarray, p: np.ndarray, band: tuple[float, float],
             per_decade: int = BINS_PER_DECADE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean PSD in logarithmically spaced bins over ``band``: (geometric bin centres, mean
    PSD, number of Welch frequencies in the bin)."""
    edges = np.logspace(np.log10(band[0]), np.log10(band[1]),
                        int(np.ceil(per_decade * np.log10(band[1] / band[0]))) + 1)
    fc, pc, nc = [], [], []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (f >= lo) & (f < hi)
        if sel.any():
            fc.append(np.sqrt(lo * hi))
            pc.append(np.mean(p[sel]))
            nc.append(int(sel.sum()))
    return np.array(fc), np.array(pc), np.array(nc)


def slope_fit(f: np.ndarray, p: np.ndarray, band=FIT_BAND_HZ) -> dict:
    """Least-squares slope and intercept of log10 E against log10 f over ``band`` (Eq. 77).

    Each bin is weighted by the square root of its number of Welch frequencies: the
    scatter of a bin's log mean falls as one over that root, so the few-point low bins
    do not dominate the fit.
    """
    fc, pc, nc = log_bins(f, p, band)
    ok = pc > 0
    if ok.sum() < 3:
        return {"slope": None, "intercept": None, "band_hz": list(band), "bins": int(ok.sum())}
    slope, intercept = np.polyfit(np.log10(fc[ok]), np.log10(pc[ok]), 1, w=np.sqrt(nc[ok]))
    return {"slope": float(slope), "intercept": float(intercept), "band_hz": list(band),
            "bins": int(ok.sum())}


def edr(f: np.ndarray, p: np.ndarray, tas_ms: float, constant: float,
        band=FIT_BAND_HZ) -> float | None:
    """eps^(1/3) (m^(2/3)/s) from the inertial-range level of a frequency spectrum.

    S(f) = C eps^(2/3) (U / 2 pi)^(2/3) f^(-5/3) (Taylor's hypothesis, U = TAS), so
    eps^(1/3) = sqrt(<S f^(5/3)> / (C (U / 2 pi)^(2/3))) with <.> the weighted log-mean over bins.
    """
    fc, pc, nc = log_bins(f, p, band)
    ok = pc > 0
    if ok.sum() < 3 or not tas_ms > 0:
        return None
    level = np.exp(np.average(np.log(pc[ok] * fc[ok] ** (5.0 / 3.0)), weights=nc[ok]))
    eps23 = level / (constant * (tas_ms / (2.0 * np.pi)) ** (2.0 / 3.0))
    return float(np.sqrt(eps23))


# ------------------------------------------------------------------ segments


def level_segments(wind: pd.DataFrame, nav: pd.DataFrame | None,
                   min_s: float = MIN_SEGMENT_S) -> list[tuple[int, int]]:
    """Index ranges [i0, i1) of the 20 Hz wind in steady level flight for >= ``min_s``.

    Steady: every 1 s block has good QC, TAS over 30 m/s and within 3 m/s of the running
    30 s median, height changing under 2.5 m/s (over 10 s) and |roll| under 5 deg.
    """
    t = wind["gps_time_s"].to_numpy(float)
    if t.size < 2:
        return []
    block = np.floor(t - t[0]).astype(int)
    nb = block[-1] + 1
    frame = pd.DataFrame({"b": block, "tas": wind["tas_ms"].to_numpy(float),
                          "alt": wind["alt_m"].to_numpy(float),
                          "bad": (wind["qc_flags"].to_numpy() & GOOD_QC_MASK) != 0})
    if nav is not None and "roll_deg" in nav:
        frame["roll"] = np.interp(t, nav["gps_time_s"].to_numpy(float),
                                  nav["roll_deg"].to_numpy(float))
    else:
        frame["roll"] = 0.0
    g = frame.groupby("b").agg(tas=("tas", "mean"), alt=("alt", "mean"), bad=("bad", "max"),
                               roll=("roll", lambda r: np.max(np.abs(r))))
    g = g.reindex(np.arange(nb))
    tas = g["tas"].to_numpy()
    climb = np.abs(pd.Series(g["alt"].to_numpy()).diff(10).to_numpy() / 10.0)
    climb[:10] = climb[10] if nb > 10 else np.inf
    med = pd.Series(tas).rolling(30, center=True, min_periods=5).median().to_numpy()
    steady = ((g["bad"].to_numpy() == 0) & (tas > MIN_TAS_MS)
              & (np.abs(tas - med) < MAX_TAS_DEVIATION_MS) & (climb < MAX_CLIMB_MS)
              & (g["roll"].to_numpy() < MAX_ROLL_DEG))
    steady = np.nan_to_num(steady.astype(float)) > 0
    out = []
    k = 0
    while k < nb:
        if not steady[k]:
            k += 1
            continue
        j = k
        while j < nb and steady[j]:
            j += 1
        if j - k >= min_s:
            idx = np.flatnonzero((block >= k) & (block < j))
            out.append((int(idx[0]), int(idx[-1]) + 1))
        k = j
    return out


# ------------------------------------------------------------------ the analysis


def track_components(u: np.ndarray, v: np.ndarray, heading_rad: float):
    """(along-track, cross-track-to-starboard) horizontal components from u east, v north."""
    along = v * np.cos(heading_rad) + u * np.sin(heading_rad)
    cross = -v * np.sin(heading_rad) + u * np.cos(heading_rad)
    return along, cross


def analyse_segment(t: np.ndarray, comps: dict[str, np.ndarray], tas_ms: float,
                    heading_rad: float | None) -> dict:
    """Spectra, slopes and EDR of one segment (``comps``: name -> 20 Hz series)."""
    fs = 1.0 / np.median(np.diff(t))
    if heading_rad is not None and "u" in comps and "v" in comps:
        comps = dict(comps)
        comps["along"], comps["cross"] = track_components(comps["u"], comps["v"], heading_rad)
    constants = {"w": C_TRANSVERSE, "w_no_flex": C_TRANSVERSE, "along": C_LONGITUDINAL,
                 "cross": C_TRANSVERSE}
    spectra, fits = {}, {}
    freq = None
    for name, x in comps.items():
        freq, p = spectrum(x, fs)
        spectra[name] = p.tolist()
        fit = slope_fit(freq, p, FIT_BAND_HZ)
        fit["wide_band"] = slope_fit(freq, p, WIDE_BAND_HZ)
        if name in constants:
            fit["edr_m23_s"] = edr(freq, p, tas_ms, constants[name])
            fit["kolmogorov_constant"] = constants[name]
        fit["std"] = float(np.std(x))
        fits[name] = fit
    return {"start_gps_time_s": float(t[0]), "end_gps_time_s": float(t[-1]),
            "duration_s": float(t[-1] - t[0]), "samples": int(t.size), "rate_hz": float(fs),
            "tas_ms": float(tas_ms),
            "heading_deg": None if heading_rad is None else float(np.degrees(heading_rad)),
            "components": fits, "frequency_hz": freq.tolist(), "psd": spectra}


def wind_without_flex(state) -> pd.DataFrame | None:
    """The wind recomputed on a copy of the state whose configuration has wing_flex off."""
    if "navigation" not in state.products:
        return None
    model = dict(state.config.model)
    model["wing_flex"] = False
    shadow = copy.copy(state)
    shadow.config = dataclasses.replace(state.config, model=model)
    shadow.products = {k: v for k, v in state.products.items() if k != "flex"}
    return compute_wind(shadow)


def _flex_was_used(wind: pd.DataFrame) -> bool:
    return bool(len(wind)) and not np.all((wind["qc_flags"].to_numpy() & (1 << 6)) != 0)


def _segment_heading(nav: pd.DataFrame | None, t0: float, t1: float) -> float | None:
    if nav is None or "heading_deg" not in nav:
        return None
    tn = nav["gps_time_s"].to_numpy(float)
    sel = (tn >= t0) & (tn <= t1)
    if not sel.any():
        return None
    h = np.radians(nav["heading_deg"].to_numpy(float)[sel])
    return float(np.arctan2(np.mean(np.sin(h)), np.mean(np.cos(h))))


def analyse(state) -> dict:
    """The turbulence document for a flight with a wind product."""
    wind = state.products["wind"]
    nav = state.products.get("navigation")
    segs = level_segments(wind, nav)
    flex_used = _flex_was_used(wind)
    no_flex = wind_without_flex(state) if (flex_used and segs) else None
    out = []
    for i0, i1 in segs:
        w = wind.iloc[i0:i1]
        t = w["gps_time_s"].to_numpy(float)
        comps = {c: w[f"{c}_ms"].to_numpy(float) for c in ("u", "v", "w")}
        if no_flex is not None:
            comps["w_no_flex"] = no_flex["w_ms"].to_numpy(float)[i0:i1]
        if not all(np.all(np.isfinite(x)) for x in comps.values()):
            continue
        out.append(analyse_segment(t, comps, float(np.mean(w["tas_ms"])),
                                   _segment_heading(nav, t[0], t[-1])))
    return {
        "segments": out,
        "flex_in_wind": flex_used,
        "method": {
            "welch_nperseg": NPERSEG, "window": "hann", "detrend": "linear",
            "fit_band_hz": list(FIT_BAND_HZ), "wide_band_hz": list(WIDE_BAND_HZ),
            "bins_per_decade": BINS_PER_DECADE, "ideal_slope": -5.0 / 3.0,
            "c_longitudinal": C_LONGITUDINAL, "c_transverse": C_TRANSVERSE,
            "taylor_speed": "mean TAS of the segment", "min_segment_s": MIN_SEGMENT_S,
        },
    }


def summary(doc: dict) -> dict:
    """Flight-report figures: per-segment slopes and EDR (w with and without flex)."""
    rows = []
    for s in doc["segments"]:
        c = s["components"]
        row = {"start_gps_time_s": s["start_gps_time_s"], "duration_s": s["duration_s"],
               "slope_w": c["w"]["slope"], "slope_w_wide": c["w"]["wide_band"]["slope"],
               "edr_w_m23_s": c["w"].get("edr_m23_s")}
        if "w_no_flex" in c:
            row["slope_w_no_flex"] = c["w_no_flex"]["slope"]
            row["slope_w_no_flex_wide"] = c["w_no_flex"]["wide_band"]["slope"]
            row["edr_w_no_flex_m23_s"] = c["w_no_flex"].get("edr_m23_s")
        if "along" in c:
            row["edr_along_m23_s"] = c["along"].get("edr_m23_s")
        rows.append(row)
    return {"segments": rows, "flex_in_wind": doc["flex_in_wind"]}


def turbulence_stage(state) -> None:
    """Chain stage: ``state.documents['turbulence']`` and ``state.report['turbulence']``."""
    if "wind" not in state.products:
        state.report["turbulence"] = {"skipped": "no wind product"}
        return
    doc = analyse(state)
    state.documents["turbulence"] = doc
    state.report["turbulence"] = summary(doc)


# ------------------------------------------------------------------ plots


def write_plots(doc: dict, folder: str | Path) -> list[Path]:
    """One PNG per segment: the w spectrum with and without flex, u and v, and the fits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for k, seg in enumerate(doc["segments"]):
        f = np.asarray(seg["frequency_hz"])
        fig, ax = plt.subplots(figsize=(7, 5))
        for name, style in (("u", "C0-"), ("v", "C1-"), ("w", "k-"), ("w_no_flex", "r-")):
            if name not in seg["psd"]:
                continue
            p = np.asarray(seg["psd"][name])
            fit = seg["components"][name]
            label = f"{name} (slope {fit['slope']:.3f})" if fit["slope"] is not None else name
            ax.loglog(f[1:], p[1:], style, lw=0.8, alpha=0.8, label=label)
            if fit["slope"] is not None and name in ("w", "w_no_flex"):
                band = np.asarray(fit["band_hz"])
                ax.loglog(band, 10 ** (fit["intercept"] + fit["slope"] * np.log10(band)),
                          style[:-1] + "--", lw=1.5)
        ax.axvspan(*FIT_BAND_HZ, color="0.9", zorder=0)
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel("PSD (m$^2$ s$^{-2}$ Hz$^{-1}$)")
        ax.set_title(f"segment {k}: {seg['duration_s']:.0f} s at {seg['tas_ms']:.0f} m/s TAS")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        path = folder / f"turbulence_segment{k}.png"
        fig.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    return written
