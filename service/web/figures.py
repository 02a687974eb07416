"""The flight page's fixed figures as SVG: track, radiosonde profiles and bias, spectra.

Each reads a product or a result document defensively: a missing key gives no figure and a
sentence saying why, never an error page.
"""

from __future__ import annotations

import numpy as np

from service.web.svg import Chart, Line

EARTH_RADIUS_KM = 6371.0
TRACK_POINTS = 3000
BIAS_BIN_M = 250.0  # the chain's default height bin (processing.radiosonde.compare_flight)


def project_km(lat_deg: np.ndarray, lon_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """East and north (km) from the track's mean position, equirectangular.

    Good to well under 1 % over the tens of km a flight spans (no map tiles here).
    """
    lat0, lon0 = np.nanmean(lat_deg), np.nanmean(lon_deg)
    east = np.radians(lon_deg - lon0) * np.cos(np.radians(lat0)) * EARTH_RADIUS_KM
    north = np.radians(lat_deg - lat0) * EARTH_RADIUS_KM
    return east, north


def stride(n: int, points: int = TRACK_POINTS) -> slice:
    """Every k-th sample so a plan-view path keeps about ``points`` vertices."""
    return slice(None, None, max(1, n // points))


def track_svg(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray) -> str:
    """Plan view (km east/north) and altitude against distance flown, two SVGs joined."""
    sl = stride(lat.size)
    east, north = project_km(lat, lon)
    e, n, a = east[sl], north[sl], alt[sl]
    plan = Chart("Track (projected, km from the mean position)", "east (km)", "north (km)",
                 [Line(e, n, "track"), Line(e[:1], n[:1], "start", marker=True)],
                 equal_aspect=True)
    step = np.hypot(np.diff(east), np.diff(north))
    dist = np.r_[0.0, np.nancumsum(step)][sl]
    profile = Chart("Altitude along the track", "distance flown (km)", "altitude (m)",
                    [Line(dist, a, "altitude (WGS-84 height)")])
    return plan.render() + profile.render()


def _floats(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values or []], dtype=float)


def bias_by_height(alt_m, sonde_c, before_c, after_c, width_m: float):
    """Bin centres (m) and the mean aircraft-minus-sounding bias (degC) per height bin,
    before and after the lag correction, from the profile's ~1 s series."""
    alt, sonde, before, after = (np.asarray(a, float) for a in (alt_m, sonde_c, before_c,
                                                                 after_c))
    ok = np.isfinite(alt) & np.isfinite(sonde) & np.isfinite(before) & np.isfinite(after)
    k = np.floor(alt[ok] / width_m).astype(np.int64)
    keys, inverse, counts = np.unique(k, return_inverse=True, return_counts=True)
    mean = [np.bincount(inverse, weights=(x[ok] - sonde[ok])) / counts for x in (before, after)]
    return (keys + 0.5) * width_m, mean[0], mean[1]


def radiosonde_figures(doc: dict) -> list[dict]:
    """Per profile: temperature against height, and the bias by height before and after."""
    out = []
    for prof in doc.get("profiles") or []:
        series = prof.get("series") or {}
        alt = _floats(series.get("alt_m"))
        sonde, before, after = (_floats(series.get(k)) for k in ("sonde_c", "before_c",
                                                                  "after_c"))
        if not alt.size or not (sonde.size == before.size == after.size == alt.size):
            continue
        title = f"{prof.get('kind', 'profile')} {str(prof.get('start_utc', ''))[:16]}"
        profile = Chart(f"Temperature profile, {title}", "temperature (degC)", "height (m)",
                        [Line(sonde, alt, "sounding", width=3),
                         Line(before, alt, "aircraft, uncorrected"),
                         Line(after, alt, "aircraft, lag-corrected")])
        width = float((doc.get("criteria") or {}).get("bin_m") or BIAS_BIN_M)
        mid, before_bias, after_bias = bias_by_height(alt, sonde, before, after, width)
        bias = Chart(f"Bias by height ({width:.0f} m bins), aircraft - sounding",
                     "bias (degC)", "height (m)",
                     [Line(before_bias, mid, "before lag correction"),
                      Line(after_bias, mid, "after lag correction")])
        out.append({"id": prof.get("id"), "title": title, "before": prof.get("before") or {},
                    "after": prof.get("after") or {}, "distance_km": prof.get("distance_km"),
                    "time_offset_h": prof.get("time_offset_h"),
                    "svg": profile.render() + (bias.render() if mid.size else "")})
    return out


def spectrum_figures(doc: dict) -> list[dict]:
    """Per segment: PSDs on log axes with a -5/3 line through the w fit, and the EDRs."""
    out = []
    for k, seg in enumerate(doc.get("segments") or []):
        f = _floats(seg.get("frequency_hz"))
        psd = seg.get("psd") or {}
        comps = seg.get("components") or {}
        lines = [Line(f[1:], _floats(p)[1:], name, width=1.0)
                 for name, p in psd.items() if len(p) == f.size and name in
                 ("u", "v", "w", "w_no_flex")]
        w_fit = comps.get("w") or {}
        band = w_fit.get("band_hz")
        if band and w_fit.get("intercept") is not None and w_fit.get("slope") is not None:
            b = np.asarray(band, float)
            mid = np.sqrt(b[0] * b[1])
            level = 10 ** (w_fit["intercept"] + w_fit["slope"] * np.log10(mid))
            ref = np.array([b[0] / 3, b[1] * 3])
            lines.append(Line(ref, level * (ref / mid) ** (-5.0 / 3.0), "-5/3 slope",
                              dash="4 4", width=2))
        if not lines:
            continue
        chart = Chart(f"Spectra, segment {k} ({seg.get('duration_s', 0):.0f} s at "
                      f"{seg.get('tas_ms', 0):.0f} m/s)", "frequency (Hz)",
                      "PSD (m2 s-2 Hz-1)", lines, xlog=True, ylog=True)
        edr = {name: c.get("edr_m23_s") for name, c in comps.items()
               if isinstance(c, dict) and c.get("edr_m23_s") is not None}
        slopes = {name: c.get("slope") for name, c in comps.items()
                  if isinstance(c, dict) and c.get("slope") is not None}
        out.append({"index": k, "svg": chart.render(), "edr": edr, "slopes": slopes,
                    "start_gps_s": seg.get("start_gps_time_s"),
                    "duration_s": seg.get("duration_s")})
    return out
