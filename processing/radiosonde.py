"""Aircraft-radiosonde temperature inter-comparison (Foster & Chan 2012, section 10, Figs. 21-25).

1. :func:`find_profiles`: the slant-vertical profiles of a flight, climbs or descents of at
   least ``min_depth_m`` (500 m) with a steady vertical rate (smoothed rate of one sign,
   above ``min_rate_ms``, pauses up to ``max_pause_s`` bridged, coefficient of variation of
   the rate at most ``max_rate_cv``).
2. Each profile is matched to the sounding launched nearest in time within ``max_time_h``
   (3 h) whose launch site lies within ``max_distance_km`` (100 km) of the profile's mean
   position (great-circle distance; a sounding or flight without a position is matched on
   time alone and the match says so).
3. Both are put on one vertical coordinate, by default pressure: the sounding temperature is
   interpolated linearly in ln p (``Sounding.interpolate``) to the aircraft's static
   pressure at every sample. Pressure is the coordinate both instruments measure directly
   (the probe's static port, the sonde's pressure sensor or its GPS-derived hydrostatic
   pressure), and temperature is tied to pressure surfaces, not to heights. Heights would
   need conversions that each carry errors of the size of the effect sought: the aircraft's
   GPS height is above the WGS-84 ellipsoid, the sounding's is geopotential above mean sea
   level; the two differ by the geoid undulation N (-106 to +85 m worldwide, about -3 m at
   Hong Kong, -14 m at Boise) and by the gravity that turns metres into geopotential metres
   (normal gravity differs from g0 by up to 0.3 %: up to 9 m at 3 km). At 6.5 K/km a 15 m height
   error is a 0.1 K bias. ``coordinate='geopotential'`` is offered for flights without a
   usable static pressure: Z = (h - N) gamma(lat, (h - N)/2) / g0 with normal gravity
   gamma, ``geoid_undulation_m`` N given by the user (0 by default).
4. Bias = aircraft minus sounding, per sample, before (``static_temperature_uncorrected_c``)
   and after (``static_temperature_c``) the lag correction: mean bias and RMS about the mean
   per profile, by pressure bin (``bin_hpa``, 50 hPa) or height bin (``bin_m``, 250 m),
   and pooled over climbs, descents and all. Samples with a bad QC flag (invalid, iced,
   low TAS, missing) or outside the sounding's range are left out. A steady vertical rate
   makes equal weight per sample equal weight per height.

:func:`compare_flight` returns a JSON-ready dict (radiosonde.json) that carries, per
profile, the series decimated to about 1 s, so :func:`write_plots` draws the figures from
the dict alone; :func:`radiosonde_stage` fills ``state.documents['radiosonde']`` and
leaves the plots to :func:`write_plots` (the stage has no output folder).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.ndimage import uniform_filter1d

from processing.frames import normal_gravity
from processing.soundings.model import G0, Sounding
from processing.temperature.product import QC_BAD
from processing.timescale import datetime_to_gps, gps_to_datetime

EARTH_RADIUS_KM = 6371.0088
BEFORE, AFTER = "static_temperature_uncorrected_c", "static_temperature_c"


# --------------------------------------------------------------------------- profiles


@dataclass
class Profile:
    """A climb or descent: sample index range [i0, i1) of the temperature table."""

    kind: str
    i0: int
    i1: int
    start_s: float
    end_s: float
    alt_top_m: float
    alt_bottom_m: float
    rate_mean_ms: float
    rate_std_ms: float

    @property
    def depth_m(self) -> float:
        return self.alt_top_m - self.alt_bottom_m


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _bridge(mask: np.ndarray, t: np.ndarray, max_pause_s: float) -> np.ndarray:
    """``mask`` with False runs shorter than ``max_pause_s`` between True runs set True."""
    out = mask.copy()
    for i0, i1 in _runs(~mask):
        if i0 > 0 and i1 < mask.size and t[i1] - t[i0 - 1] <= max_pause_s:
            out[i0:i1] = True
    return out


def find_profiles(time_s, alt_m, min_depth_m: float = 500.0, min_rate_ms: float = 1.0,
                  smooth_s: float = 20.0, max_pause_s: float = 30.0,
                  max_rate_cv: float = 0.6) -> list[Profile]:
    """Climbs and descents of at least ``min_depth_m`` with a steady vertical rate."""
    t = np.asarray(time_s, dtype=float)
    h = np.asarray(alt_m, dtype=float)
    ok = np.isfinite(t) & np.isfinite(h)
    if ok.sum() < 3:
        return []
    idx = np.flatnonzero(ok)
    tt, hh = t[ok], h[ok]
    dt = float(np.median(np.diff(tt)))
    hs = uniform_filter1d(hh, max(1, int(round(smooth_s / dt))), mode="nearest")
    rate = np.gradient(hs, tt)
    out = []
    for kind, sign in (("climb", 1.0), ("descent", -1.0)):
        mask = _bridge(sign * rate > min_rate_ms, tt, max_pause_s)
        for i0, i1 in _runs(mask):
            top, bottom = float(hh[i0:i1].max()), float(hh[i0:i1].min())
            r = rate[i0:i1]
            if top - bottom < min_depth_m or np.std(r) > max_rate_cv * abs(np.mean(r)):
                continue
            out.append(Profile(kind, int(idx[i0]), int(idx[i1 - 1]) + 1, float(tt[i0]),
                               float(tt[i1 - 1]), top, bottom, float(np.mean(r)),
                               float(np.std(r))))
    return sorted(out, key=lambda p: p.start_s)


# --------------------------------------------------------------------------- matching


def great_circle_km(lat1_deg, lon1_deg, lat2_deg, lon2_deg) -> float:
    """Haversine distance (km) on the mean-radius sphere."""
    p1, p2 = np.radians(lat1_deg), np.radians(lat2_deg)
    dl = np.radians(np.asarray(lon2_deg) - np.asarray(lon1_deg))
    a = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return float(2.0 * EARTH_RADIUS_KM * np.arcsin(np.sqrt(a)))


def gps_seconds(ts: pd.Timestamp) -> float:
    """GPS seconds of a UTC timestamp (leap seconds of its date)."""
    return datetime_to_gps(ts)


def _utc_iso(gps_s: float) -> str:
    return pd.Timestamp(gps_to_datetime(gps_s)).isoformat()


@dataclass
class SoundingMatch:
    """Whether a sounding fits a flight or profile, and why not when it does not.

    ``hours_apart``: flight (or profile) time minus launch time [h], positive when the sonde
    went up before; ``distance_km`` None when a position is missing on either side;
    ``reason`` None for a match, else one of ``no launch time``, ``no position``, ``too far:
    ...``, ``too long before: ...``, ``too long after: ...`` with the figures.
    """

    matched: bool
    hours_apart: float | None
    distance_km: float | None
    reason: str | None
    note: str | None = None


def match_sounding(sounding: Sounding, when_gps_s: float, lat_deg: float | None,
                   lon_deg: float | None, max_distance_km: float, max_time_h: float,
                   require_position: bool = False) -> SoundingMatch:
    """Match one sounding to an instant (GPS seconds) and a place; say why when it fails.

    Without a position on either side the match is on time alone (``note`` says so) unless
    ``require_position``, when it fails with ``no position``.
    """
    if sounding.launch_time is None:
        return SoundingMatch(False, None, None, "no launch time")
    dt_h = (when_gps_s - gps_seconds(sounding.launch_time)) / 3600.0
    if dt_h > max_time_h:
        return SoundingMatch(False, dt_h, None, f"too long before: launched {dt_h:.2f} h "
                             f"before (limit {max_time_h:g} h)")
    if -dt_h > max_time_h:
        return SoundingMatch(False, dt_h, None, f"too long after: launched {-dt_h:.2f} h "
                             f"after (limit {max_time_h:g} h)")
    if sounding.lat_deg is None or sounding.lon_deg is None or lat_deg is None \
            or lon_deg is None:
        side = "the sounding" if sounding.lat_deg is None or sounding.lon_deg is None \
            else "the aircraft"
        if require_position:
            return SoundingMatch(False, dt_h, None, f"no position: {side} has none")
        return SoundingMatch(True, dt_h, None, None,
                             f"no position ({side} has none): matched on time alone")
    dist = great_circle_km(lat_deg, lon_deg, sounding.lat_deg, sounding.lon_deg)
    if dist > max_distance_km:
        return SoundingMatch(False, dt_h, dist, f"too far: {dist:.1f} km away (limit "
                             f"{max_distance_km:g} km)")
    return SoundingMatch(True, dt_h, dist, None)


def _match(profile_mid_s, lat, lon, soundings, max_distance_km, max_time_h):
    """(sounding index, distance km or None, time offset h, note or None) of the best match
    or None, and per sounding that did not match the reason."""
    best, why = None, {}
    for k, s in enumerate(soundings):
        m = match_sounding(s, profile_mid_s, lat, lon, max_distance_km, max_time_h)
        if not m.matched:
            why[k] = m.reason
        elif best is None or abs(m.hours_apart) < abs(best[2]):
            best = (k, m.distance_km, m.hours_apart, m.note)
    return best, why


# --------------------------------------------------------------------------- statistics


def bias_statistics(bias) -> dict:
    """n, mean bias, RMS about the mean, RMS and largest |bias| (degC) of finite values."""
    b = np.asarray(bias, dtype=float)
    b = b[np.isfinite(b)]
    if b.size == 0:
        return {"n": 0, "mean_bias_c": None, "rms_about_mean_c": None, "rms_c": None,
                "max_abs_c": None}
    return {"n": int(b.size), "mean_bias_c": float(b.mean()),
            "rms_about_mean_c": float(b.std()), "rms_c": float(np.sqrt(np.mean(b**2))),
            "max_abs_c": float(np.abs(b).max())}


def _bins(coord, before, after, width, unit) -> list[dict]:
    """Mean and spread of the bias per bin of ``coord`` (edges at multiples of ``width``)."""
    ok = np.isfinite(coord) & np.isfinite(before) & np.isfinite(after)
    if not ok.any():
        return []
    key = np.floor(coord[ok] / width).astype(int)
    frame = pd.DataFrame({"k": key, "b": before[ok], "a": after[ok]})
    g = frame.groupby("k")
    stats = pd.DataFrame({"n": g.size(), "bm": g["b"].mean(), "bs": g["b"].std(ddof=0),
                          "am": g["a"].mean(), "as": g["a"].std(ddof=0)})
    return [{f"lower_{unit}": float(k * width), f"upper_{unit}": float((k + 1) * width),
             "n": int(r.n), "bias_before_c": float(r.bm), "std_before_c": float(r.bs),
             "bias_after_c": float(r.am), "std_after_c": float(r["as"])}
            for k, r in stats.iterrows()]


def geopotential_height_m(alt_m, lat_deg, geoid_undulation_m: float = 0.0) -> np.ndarray:
    """Geopotential height (gpm) from ellipsoidal height: (h - N) gamma(lat, (h - N)/2) / g0.

    Normal gravity falls linearly with height to first order, so its value at half the
    height is the column mean.
    """
    h = np.asarray(alt_m, dtype=float) - geoid_undulation_m
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    return h * normal_gravity(lat, 0.5 * h) / G0


def _rounded(x, nd: int = 3) -> list:
    return [None if not math.isfinite(v) else round(float(v), nd) for v in np.asarray(x)]


# --------------------------------------------------------------------------- comparison


def sonde_temperature(table: pd.DataFrame, sounding: Sounding, coordinate: str = "pressure",
                      geoid_undulation_m: float = 0.0) -> np.ndarray:
    """The sounding's temperature (degC) at each aircraft sample, on the chosen coordinate.

    ``pressure``: ln-p interpolation at ``pressure_hpa``; ``geopotential``: at the
    geopotential height of ``alt_m`` (needs ``lat_deg``; 45 deg assumed without it).
    NaN outside the sounding's range.
    """
    if coordinate == "pressure":
        return sounding.interpolate(pressure_hpa=table["pressure_hpa"].to_numpy())[
            "temperature_c"].to_numpy()
    if coordinate == "geopotential":
        lat = table["lat_deg"].to_numpy() if "lat_deg" in table else np.full(len(table), 45.0)
        z = geopotential_height_m(table["alt_m"].to_numpy(), lat, geoid_undulation_m)
        return sounding.interpolate(height_m=z)["temperature_c"].to_numpy()
    raise ValueError(f"coordinate must be 'pressure' or 'geopotential', not {coordinate!r}")


def compare_profile(table: pd.DataFrame, t_sonde_c, coordinate: str = "pressure",
                    bin_hpa: float = 50.0, bin_m: float = 250.0) -> dict:
    """Bias statistics, bins and the ~1 s series of one profile against sounding temperatures.

    ``table``: the profile's samples (``gps_time_s, alt_m, pressure_hpa``, the two
    temperature columns); ``t_sonde_c``: :func:`sonde_temperature` at those samples.
    """
    t_sonde = np.asarray(t_sonde_c, dtype=float)
    before = table[BEFORE].to_numpy() - t_sonde
    after = table[AFTER].to_numpy() - t_sonde
    if coordinate == "pressure":
        bins = _bins(table["pressure_hpa"].to_numpy(), before, after, bin_hpa, "hpa")
    else:
        bins = _bins(table["alt_m"].to_numpy(), before, after, bin_m, "m")
    step = max(1, int(round(1.0 / float(np.median(np.diff(table["gps_time_s"]))))))
    sl = slice(None, None, step)
    series = {
        "gps_time_s": _rounded(table["gps_time_s"].to_numpy()[sl], 2),
        "alt_m": _rounded(table["alt_m"].to_numpy()[sl], 1),
        "pressure_hpa": _rounded(table["pressure_hpa"].to_numpy()[sl], 2),
        "sonde_c": _rounded(t_sonde[sl]),
        "before_c": _rounded(table[BEFORE].to_numpy()[sl]),
        "after_c": _rounded(table[AFTER].to_numpy()[sl]),
    }
    return {"before": bias_statistics(before), "after": bias_statistics(after),
            "bins": bins, "series": series}


def _position(temperature: pd.DataFrame, navigation: pd.DataFrame | None):
    """(lat, lon) arrays (deg) at the temperature samples, or (None, None)."""
    t = temperature["gps_time_s"].to_numpy(float)
    if "lat_deg" in temperature and "lon_deg" in temperature:
        return temperature["lat_deg"].to_numpy(float), temperature["lon_deg"].to_numpy(float)
    if navigation is None or not {"lat_deg", "lon_deg"} <= set(navigation.columns):
        return None, None
    nt = navigation["gps_time_s"].to_numpy(float)
    order = np.argsort(nt)
    return tuple(np.interp(t, nt[order], navigation[c].to_numpy(float)[order],
                           left=np.nan, right=np.nan) for c in ("lat_deg", "lon_deg"))


def _pooled(profiles: list[dict], per_profile_bias: dict) -> dict:
    out = {}
    for group in ("climb", "descent", "all"):
        ids = [p["id"] for p in profiles if group in ("all", p["kind"])]
        if not ids:
            continue
        out[group] = {
            "profiles": len(ids),
            **{w: bias_statistics(np.concatenate([per_profile_bias[i][w] for i in ids]))
               for w in ("before", "after")},
        }
    return out


def compare_flight(temperature_product: pd.DataFrame, soundings: list[Sounding],
                   navigation: pd.DataFrame | None = None, max_distance_km: float = 100.0,
                   max_time_h: float = 3.0, coordinate: str = "pressure",
                   bin_hpa: float = 50.0, bin_m: float = 250.0, min_depth_m: float = 500.0,
                   geoid_undulation_m: float = 0.0) -> dict:
    """radiosonde.json for one flight: every profile matched to a sounding, with statistics.

    ``navigation`` (``gps_time_s, lat_deg, lon_deg``) gives positions when the temperature
    table has none. ``profiles`` is empty when nothing matched (``notes`` say why);
    ``unmatched`` lists, per profile, every sounding that did not match and why
    (:func:`match_sounding`); a profile's ``match_note`` says when its match is on time
    alone (no position).
    """
    tab = temperature_product.sort_values("gps_time_s").reset_index(drop=True)
    lat, lon = _position(tab, navigation)
    if lat is not None:
        tab = tab.assign(lat_deg=lat, lon_deg=lon)
    flags = tab["qc_flags"].to_numpy().astype(np.int64) if "qc_flags" in tab else 0
    good = (np.asarray(flags) & QC_BAD) == 0
    result = {
        "coordinate": coordinate,
        "criteria": {"max_distance_km": max_distance_km, "max_time_h": max_time_h,
                     "min_depth_m": min_depth_m, "bin_hpa": bin_hpa, "bin_m": bin_m,
                     "geoid_undulation_m": geoid_undulation_m,
                     "bias": "aircraft minus sounding, degC",
                     "before": BEFORE, "after": AFTER},
        "soundings": [{"index": k, "station_id": s.station_id, "station_name": s.station_name,
                       "lat_deg": s.lat_deg, "lon_deg": s.lon_deg,
                       "launch_time": None if s.launch_time is None
                       else s.launch_time.isoformat(), "source_name": s.source_name}
                      for k, s in enumerate(soundings)],
        "profiles": [], "summary": {}, "notes": [], "unmatched": [],
    }
    if lat is None:
        result["notes"].append("no aircraft position: soundings matched on time only")
    found = find_profiles(tab["gps_time_s"], tab["alt_m"], min_depth_m)
    if not found:
        result["notes"].append(f"no climb or descent of {min_depth_m:g} m or more")
    biases = {}
    for n, prof in enumerate(found):
        part = tab.iloc[prof.i0:prof.i1]
        part = part[good[prof.i0:prof.i1]]
        mid = 0.5 * (prof.start_s + prof.end_s)
        plat = float(np.nanmean(part["lat_deg"])) if lat is not None and len(part) else None
        plon = float(np.nanmean(part["lon_deg"])) if lat is not None and len(part) else None
        match, why = _match(mid, plat, plon, soundings, max_distance_km, max_time_h)
        result["unmatched"].extend({"profile": n, "sounding": k, "reason": reason}
                                   for k, reason in why.items())
        if match is None or len(part) < 10:
            reasons = "; ".join(f"sounding {k} ({soundings[k].source_name}): {r}"
                                for k, r in why.items()) or "no sounding given"
            result["notes"].append(f"profile {n} ({prof.kind}, {_utc_iso(mid)}): "
                                   + (f"only {len(part)} good sample(s)" if match is not None
                                      else f"no sounding matched ({reasons})"))
            continue
        k, dist, dt_h, match_note = match
        t_sonde = sonde_temperature(part, soundings[k], coordinate, geoid_undulation_m)
        if not np.isfinite(t_sonde).any():
            result["notes"].append(f"profile {n}: outside the range of sounding {k}")
            continue
        stats = compare_profile(part, t_sonde, coordinate, bin_hpa, bin_m)
        pid = f"{prof.kind}_{n}"
        biases[pid] = {"before": part[BEFORE].to_numpy() - t_sonde,
                       "after": part[AFTER].to_numpy() - t_sonde}
        result["profiles"].append({
            "id": pid, "kind": prof.kind, "sounding": k,
            "distance_km": dist, "time_offset_h": dt_h, "match_note": match_note,
            "start_gps_time_s": prof.start_s, "end_gps_time_s": prof.end_s,
            "start_utc": _utc_iso(prof.start_s), "end_utc": _utc_iso(prof.end_s),
            "alt_top_m": prof.alt_top_m, "alt_bottom_m": prof.alt_bottom_m,
            "pressure_range_hpa": [float(part["pressure_hpa"].min()),
                                   float(part["pressure_hpa"].max())],
            "vertical_rate_ms": prof.rate_mean_ms, "vertical_rate_std_ms": prof.rate_std_ms,
            **stats,
        })
    result["summary"] = _pooled(result["profiles"], biases)
    return result


# --------------------------------------------------------------------------- stage and plots


def radiosonde_stage(state, **options) -> None:
    """Chain stage: ``documents['radiosonde']`` when a profile matches a sounding.

    Needs ``products['temperature']``; positions from ``products['navigation']`` or the
    GPS1 stream. ``report['radiosonde']`` always says what happened. Plots: call
    :func:`write_plots` with the document and the flight's output folder.
    """
    temp = state.products.get("temperature")
    if temp is None or not state.soundings:
        why = "no temperature product" if temp is None else "no sounding given"
        state.report["radiosonde"] = {"skipped": why}
        return
    nav = state.products.get("navigation")
    if nav is None:
        gps = state.flight.streams.get("gps1")
        if gps is not None and {"lat_deg", "lon_deg"} <= set(gps.columns):
            col = "epoch_gps_time_s" if "epoch_gps_time_s" in gps else "gps_time_s"
            nav = pd.DataFrame({"gps_time_s": gps[col], "lat_deg": gps["lat_deg"],
                                "lon_deg": gps["lon_deg"]})
    result = compare_flight(temp, state.soundings, nav, **options)
    state.report["radiosonde"] = {"profiles": len(result["profiles"]),
                                  "summary": result["summary"], "notes": result["notes"],
                                  "unmatched": result["unmatched"]}
    if result["profiles"]:
        state.documents["radiosonde"] = result


def _series(profile: dict, key: str) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in profile["series"][key]], dtype=float)


def _fmt(stats: dict) -> str:
    if not stats["n"]:
        return "no data"
    return f"mean {stats['mean_bias_c']:+.2f}, RMS about mean {stats['rms_about_mean_c']:.2f} degC"


def write_plots(result: dict, folder: str | Path) -> list[Path]:
    """PNG figures per profile from a :func:`compare_flight` dict; returns the paths.

    ``{id}_temperature.png`` (Fig. 21: sounding, uncorrected, corrected against height) and
    ``{id}_bias.png`` (Figs. 22-23: aircraft and sounding temperature with the bias on the
    right-hand axis, without and with the lag correction).
    """
    from matplotlib.figure import Figure  # pyplot-free: no global state, Agg canvas for PNG

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for prof in result.get("profiles", []):
        alt = _series(prof, "alt_m")
        sonde, before, after = (_series(prof, k) for k in ("sonde_c", "before_c", "after_c"))
        title = f"{prof['kind']} {prof['start_utc'][:16]} vs sounding {prof['sounding']}"
        fig = Figure(figsize=(6, 7), dpi=100)
        ax = fig.add_subplot()
        ax.plot(sonde, alt, color="tab:blue", lw=3.5, alpha=0.6, label="sounding")
        ax.plot(before, alt, color="tab:red", label="aircraft, uncorrected")
        ax.plot(after, alt, color="black", label="aircraft, lag-corrected")
        ax.set_xlabel("temperature (degC)")
        ax.set_ylabel("aircraft height (m)")
        ax.set_title(title)
        ax.legend(loc="best")
        ax.grid(alpha=0.3)
        paths.append(folder / f"{prof['id']}_temperature.png")
        fig.savefig(paths[-1])

        fig = Figure(figsize=(11, 6), dpi=100)
        for col, (name, series, stats) in enumerate((("without lag correction", before,
                                                      prof["before"]),
                                                     ("with lag correction", after,
                                                      prof["after"]))):
            ax = fig.add_subplot(1, 2, col + 1)
            ax.plot(alt, series, color="tab:red", label="aircraft")
            ax.plot(alt, sonde, color="black", label="sounding")
            ax.set_xlabel("aircraft height (m)")
            ax.set_ylabel("temperature (degC)")
            ax.set_title(f"{name}\n{_fmt(stats)}", fontsize=10)
            ax2 = ax.twinx()
            ax2.plot(alt, series - sonde, color="tab:blue", label="bias")
            ax2.axhline(0.0, color="tab:blue", lw=0.5, ls=":")
            ax2.set_ylabel("bias, aircraft - sounding (degC)", color="tab:blue")
            ax2.set_ylim(-3.0, 3.0)
            ax.legend(loc="upper right")
        fig.suptitle(title)
        fig.tight_layout()
        paths.append(folder / f"{prof['id']}_bias.png")
        fig.savefig(paths[-1])
    return paths
