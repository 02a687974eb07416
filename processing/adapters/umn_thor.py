"""Reader for the University of Minnesota UAV Lab "Thor" flight logs (MATLAB v5 ``.mat``).

The file holds one struct ``flight_data`` with every channel sampled at the 50 Hz frame
rate of the flight computer (``time``, seconds on the flight computer's clock). This
adapter builds the streams the flightmet chain reads (``processing.ingest.streams``
columns) so that a :class:`~processing.ingest.flights.Flight` from it runs through
:class:`~processing.diagnostics.flight_chain.FlightChain` like an ingested dump:

* ``imu`` (50 Hz): ``p q r`` rad/s -> deg/s, ``ax ay az`` m/s^2, body x forward, y right,
  z down, specific force (at rest ``az`` is about -9.8 m/s^2 in the file, which is our
  convention: no sign change). The file's channels are the onboard EKF's bias-corrected
  ones; its bias estimates are added back so the stream is the sensor's output
  (:func:`raw_imu`). ``status`` is 1 (valid) where the file's ``imuStatus`` is
  non-zero: its bit meanings are the UMN software's, not ours, so they are not copied.
* ``gps1`` (about 1 Hz): the file repeats the last GPS solution at every 50 Hz frame; only
  the frames where lat/lon/alt/vn/ve/vd change are kept (the update instants), after the
  receiver's first fix (before it the file holds placeholders, lat 45, lon -93, alt 0).
  ``epoch_gps_time_s`` is the frame time of the update, i.e. the arrival on the flight
  computer: the receiver's latency is left in the data for the diagnostics to find.
* ``gps2``: a copy of ``gps1``. The Thor has one antenna; the chain's two-antenna
  navigation then sees the same antenna twice at the same position (both configured at the
  same lever arm), which is exactly a single-antenna measurement, provided the pair does
  not count one measurement twice: the chain treats the boards' errors as independent, so
  each board's ``sacc_ms`` is sqrt(2) times the single antenna's speed accuracy (the pair
  then carries one antenna's information, in the averaged and in the dual measurement).
  The file records no receiver accuracy: the single-antenna figure is ``speed_sigma_ms``.
* ``adp`` (50 Hz): ``q_pa = Pd``, ``static_pa = Ps``, ``p_alpha_pa = Pd_aoa``,
  ``p_beta_pa = Pd_aos`` (kPa -> Pa). ``Pd_aoa`` and ``Pd_aos`` are the five-hole probe's
  differential pressures between its upper/lower and left/right ports; the flow angles are
  ``a0 + a1 p_alpha/q`` (our linear calibration, fitted to the file's own ``aoa``/``aos``
  in ``thor_aircraft.toml``). The file has no air temperature: ``thermistor_c`` is the
  ISA temperature at the pressure altitude of ``Ps``, so temperature products from it are
  the standard atmosphere, not a measurement. ``rh_pct`` 0 (no hygrometer).

Time: ``gps_time_s`` = file ``time`` + the epoch of :func:`thor_epoch_gps_s`: 00:00:00 UTC of
the flight's date in GPS seconds (leap seconds of that date, :mod:`processing.timescale`), an
arbitrary origin for the flight computer's clock. The date is the one given by the user, else
the file's ``flight_info.date`` (``10-Oct-2012 11:57:29``), else a ``YYYY_MM_DD`` in the file
name; without any of them reading fails and says so. The file's ``GPS_TOW`` (float32, whole
seconds) shows that clock gaining on GPS time by about 240 ppm; :func:`clock_report`
measures it, and the flight's report carries it, but the streams are not re-timed with it
(the chain's GPS lag then absorbs the mean arrival latency; its drift is in the report).

No carrier phase (no ``gps1_phase``/``gps2_phase``): the navigation stage skips filter 2.
"""

from __future__ import annotations

import datetime as dt
import re
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.io

from processing.errors import BadInput
from processing.ingest.flights import Flight
from processing.timescale import datetime_to_gps

#: Single-antenna GPS speed accuracy (m/s, 1 sigma, horizontal) assumed: the file has none.
#: 0.1 m/s (a receiver data sheet's figure) makes filter 1's velocity NIS 6.8 for 3 and
#: gates 23 % of the epochs; 0.3 m/s gives NIS 1.6-2 and gates 2 of 482.
SPEED_SIGMA_MS = 0.3
GPS_PLACEHOLDER_LAT_DEG = 45.0
GPS_MIN_SATS = 4
#: ISA troposphere (ICAO): sea-level temperature (K), pressure (Pa) and the exponent R L / g.
ISA_T0_K, ISA_P0_PA, ISA_EXPONENT = 288.15, 101325.0, 0.190263
GPS_FIELDS = ("lat", "lon", "alt", "vn", "ve", "vd")
#: Fields of ``flight_data`` the adapter reads (a .mat without them is not a Thor log).
REQUIRED_FIELDS = ("time", "p", "q", "r", "ax", "ay", "az", "p_bias", "q_bias", "r_bias",
                   "ax_bias", "ay_bias", "az_bias", *GPS_FIELDS, "satVisible", "imuStatus",
                   "GPS_TOW", "Ps", "Pd", "Pd_aoa", "Pd_aos")
_NAME_DATE_RE = re.compile(r"(?<!\d)(\d{4})_(\d{2})_(\d{2})(?!\d)")


class ThorFormatError(BadInput):
    """A file that is not a readable UMN Thor flight log: names the file and what is wrong."""


def load_flight_data(path: str | Path):
    """The ``flight_data`` struct of a Thor ``.mat`` file (fields as 1-D numpy arrays)."""
    return load_mat(path)[0]


def load_mat(path: str | Path):
    """(``flight_data``, ``flight_info`` or None) of a Thor ``.mat``; checks Thor's fields."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such Thor flight file")
    try:
        mat = scipy.io.loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except (ValueError, TypeError, OSError) as exc:
        raise ThorFormatError(f"{path}: not a readable MATLAB .mat file ({exc})") from exc
    names = sorted(k for k in mat if not k.startswith("__"))
    d = mat.get("flight_data")
    if d is None or not hasattr(d, "_fieldnames"):
        raise ThorFormatError(f"{path}: no 'flight_data' struct (variables: "
                              f"{', '.join(names) or 'none'}); not a UMN Thor flight log")
    missing = [f for f in REQUIRED_FIELDS if f not in d._fieldnames]
    if missing:
        raise ThorFormatError(f"{path}: flight_data lacks the Thor field(s) "
                              f"{', '.join(missing)}; not a UMN Thor flight log")
    info = mat.get("flight_info")
    return d, (info if hasattr(info, "_fieldnames") else None)


def flight_date(path: str | Path, info=None, date: dt.date | str | None = None) -> dt.date:
    """The flight's UTC date: ``date`` if given, else ``flight_info.date``, else the name's."""
    if date is not None:
        return date if isinstance(date, dt.date) else dt.date.fromisoformat(str(date))
    text = getattr(info, "date", None) if info is not None else None
    if isinstance(text, str) and text.strip():
        try:
            return dt.datetime.strptime(text.strip(), "%d-%b-%Y %H:%M:%S").date()
        except ValueError:
            pass  # fall back to the file name below
    m = _NAME_DATE_RE.search(Path(path).stem)
    if m:
        return dt.date(*(int(g) for g in m.groups()))
    raise ThorFormatError(f"{path}: no flight date in the file (flight_info.date) or its name "
                          "(YYYY_MM_DD); give the date (read_thor(..., date='YYYY-MM-DD'))")


def thor_epoch_gps_s(day: dt.date) -> float:
    """00:00:00 UTC of ``day`` in GPS seconds (leap seconds of that date)."""
    return datetime_to_gps(dt.datetime(day.year, day.month, day.day, tzinfo=dt.UTC))


def _field(d, name: str) -> np.ndarray:
    return np.asarray(getattr(d, name), dtype=float)


def isa_temperature_c(static_pa: np.ndarray) -> np.ndarray:
    """ISA temperature (degC) at the pressure altitude of ``static_pa`` (Pa), troposphere."""
    return ISA_T0_K * (np.asarray(static_pa, float) / ISA_P0_PA) ** ISA_EXPONENT - 273.15


def raw_imu(d) -> tuple[np.ndarray, np.ndarray]:
    """Raw body rates (rad/s) and specific forces (m/s^2): the file's IMU channels plus the
    onboard EKF's bias estimates.

    The file logs the rates and accelerations *after* the onboard EKF has removed its bias
    estimates (``p = p_raw - p_bias`` ...): at rest before the EKF starts (file time < 22 s)
    ``p`` is -4132 deg/h, at rest after landing it is +63 deg/h while ``p_bias`` is
    -4200 deg/h, and ``p + p_bias`` is -4137 deg/h, the pre-flight value again (``ax`` and
    ``ay`` the same with their biases). Adding the biases back gives the sensor's output.
    """
    gyro = np.column_stack([_field(d, k) + _field(d, f"{k}_bias") for k in ("p", "q", "r")])
    accel = np.column_stack([_field(d, k) + _field(d, f"{k}_bias") for k in ("ax", "ay", "az")])
    return gyro, accel


def imu_stream(d, t_gps: np.ndarray, raw: bool = True) -> pd.DataFrame:
    """50 Hz ``imu`` stream (deg/s, m/s^2, body axes, specific force); ``raw`` False keeps
    the file's EKF-corrected channels (:func:`raw_imu`)."""
    if raw:
        gyro, accel = raw_imu(d)
    else:
        gyro = np.column_stack([_field(d, k) for k in ("p", "q", "r")])
        accel = np.column_stack([_field(d, k) for k in ("ax", "ay", "az")])
    gyro = np.degrees(gyro)
    status = (np.asarray(d.imuStatus) != 0).astype(np.int64)
    return pd.DataFrame({
        "logger_time_s": _field(d, "time"), "gps_time_s": t_gps,
        "p_dps": gyro[:, 0], "q_dps": gyro[:, 1], "r_dps": gyro[:, 2],
        "ax_ms2": accel[:, 0], "ay_ms2": accel[:, 1], "az_ms2": accel[:, 2],
        "seq": np.arange(t_gps.size) % 256, "status": status,
    })


def gps_update_index(d) -> np.ndarray:
    """Frame indices where a new GPS solution arrives (values change, receiver has a fix)."""
    g = np.column_stack([_field(d, k) for k in GPS_FIELDS])
    changed = np.r_[False, np.any(np.diff(g, axis=0) != 0.0, axis=1)]
    fixed = (_field(d, "lat") != GPS_PLACEHOLDER_LAT_DEG) & (_field(d, "alt") != 0.0)
    return np.flatnonzero(changed & fixed)


def gps_stream(d, t_gps: np.ndarray, speed_sigma_ms: float = SPEED_SIGMA_MS) -> pd.DataFrame:
    """``gps1`` at the update instants; ``sacc_ms`` is per board of a duplicated pair."""
    i = gps_update_index(d)
    sats = np.asarray(d.satVisible).astype(np.int64)[i]
    return pd.DataFrame({
        "logger_time_s": _field(d, "time")[i], "gps_time_s": t_gps[i],
        "epoch_gps_time_s": t_gps[i],
        "vn_ms": _field(d, "vn")[i], "ve_ms": _field(d, "ve")[i], "vd_ms": _field(d, "vd")[i],
        "lat_deg": _field(d, "lat")[i], "lon_deg": _field(d, "lon")[i],
        "height_m": _field(d, "alt")[i], "sats": sats,
        "fix": np.where(sats >= GPS_MIN_SATS, 3, 0).astype(np.int64),
        # the file gives no accuracies: hacc NaN lets the filter use its default
        "hacc_m": np.full(i.size, np.nan),
        "sacc_ms": np.full(i.size, np.sqrt(2.0) * speed_sigma_ms),
    })


def adp_stream(d, t_gps: np.ndarray) -> pd.DataFrame:
    """50 Hz ``adp`` stream in Pa, with the ISA temperature standing in for a thermistor."""
    static_pa = _field(d, "Ps") * 1000.0
    return pd.DataFrame({
        "logger_time_s": _field(d, "time"), "gps_time_s": t_gps,
        "q_pa": _field(d, "Pd") * 1000.0,
        "p_alpha_pa": _field(d, "Pd_aoa") * 1000.0,
        "p_beta_pa": _field(d, "Pd_aos") * 1000.0,
        "static_pa": static_pa, "thermistor_c": isa_temperature_c(static_pa),
        "rh_pct": np.zeros(t_gps.size), "seq": np.arange(t_gps.size) % 256,
        "status": np.ones(t_gps.size, np.int64),
    })


def clock_report(d) -> dict:
    """Flight-computer clock against GPS time, from ``GPS_TOW`` at the GPS updates.

    ``offset_s`` = TOW - time: its slope is the clock's rate error, its spread the arrival
    jitter. TOW is float32 in the file (31 ms steps at 3e5 s): only whole-second TOWs are
    used.
    """
    i = gps_update_index(d)
    tow, t = _field(d, "GPS_TOW")[i], _field(d, "time")[i]
    whole = np.abs(tow - np.round(tow)) < 1e-6
    if whole.sum() < 10:
        return {"available": False}
    off = tow[whole] - t[whole]
    slope, icpt = np.polyfit(t[whole], off, 1)
    resid = off - (icpt + slope * t[whole])
    return {"available": True, "rate_error_ppm": float(slope * 1e6),
            "offset_first_s": float(icpt + slope * t[whole][0]),
            "offset_last_s": float(icpt + slope * t[whole][-1]),
            "arrival_jitter_std_s": float(np.std(resid)), "updates_used": int(whole.sum())}


def read_thor(path: str | Path, speed_sigma_ms: float = SPEED_SIGMA_MS,
              raw: bool = True, date: dt.date | str | None = None) -> Flight:
    """A :class:`Flight` with ``imu``, ``gps1``, ``gps2`` and ``adp`` streams from a Thor log.

    ``speed_sigma_ms``: single-antenna GPS speed accuracy (m/s, 1 sigma) to assume;
    ``raw``: undo the onboard EKF's bias correction of the IMU channels (:func:`raw_imu`);
    ``date``: the flight's UTC date when the file's is missing or wrong (:func:`flight_date`).
    ``flight.report`` gives the rows, the GPS update count and mean rate (Hz), and the clock
    check of :func:`clock_report`.
    """
    path = Path(path)
    d, info = load_mat(path)
    day = flight_date(path, info, date)
    epoch = thor_epoch_gps_s(day)
    t_gps = _field(d, "time") + epoch
    gps1 = gps_stream(d, t_gps, speed_sigma_ms)
    streams = {"imu": imu_stream(d, t_gps, raw), "gps1": gps1, "gps2": gps1.copy(),
               "adp": adp_stream(d, t_gps)}
    span = float(gps1["gps_time_s"].iloc[-1] - gps1["gps_time_s"].iloc[0])
    flight_id = f"thor_{path.stem.split('_')[1]}" if "_" in path.stem else path.stem
    report = {
        "flight_id": flight_id, "source": path.name, "adapter": "processing.adapters.umn_thor",
        "gps_start_s": float(t_gps[0]), "gps_end_s": float(t_gps[-1]),
        "duration_s": float(t_gps[-1] - t_gps[0]),
        "rows": {k: len(v) for k, v in streams.items()},
        "gps_updates": len(gps1),
        "gps_mean_rate_hz": (len(gps1) - 1) / span if span > 0 else float("nan"),
        "epoch": f"file time + {day.isoformat()}T00:00:00Z (GPS seconds), arbitrary",
        "epoch_gps_s": epoch,
        "clock": clock_report(d),
        "no_air_temperature": "thermistor_c is the ISA temperature at the pressure altitude",
        "single_antenna": "gps2 is a copy of gps1",
        "imu": "raw (onboard EKF biases added back)" if raw else "onboard EKF-corrected",
    }
    # no DIO files behind this flight: ``files`` stays empty
    return Flight(flight_id, [], streams, report)
