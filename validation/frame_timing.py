"""How late each stream's stamps are against its samples, on flights with truth.

The chain times IMU and ADP samples by their frames' logger stamps mapped to GPS time
(``processing.ingest.clock``): a frame reaches the logger after its sample by its place in
the module's cycle and its time on the bus (a CAN frame of 8 bytes takes about 0.25 ms at
500 kbit/s). What the loop estimates as ``adp_time_offset`` is therefore the ADP's delay
*relative to the IMU's frames*, this part included; this script measures that part, so that
an estimate can be compared with what the data hold rather than with the offset alone.

* Simulated flights (a ``truth/<flight>/`` folder from ``flightmet simulate``): the stamps
  minus the truth's sample instants, exactly (nearest sample), per stream.
* Flights with a ``truth.parquet`` (``../shared/data/independent``): the delay that best
  aligns each measured channel, low-passed at 1.5 Hz, with the truth's (at 20 Hz) by least
  squares over a grid of lags; the IMU's rates against the truth attitude's rates. The
  common part is the clock map's own offset (the flight's loggers run 16-21 ms off GPS
  time); the differences between streams are what the ADP offset estimate holds.

Run: ``python -m validation.frame_timing FOLDER ...``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.signal import butter, sosfiltfilt

from processing.config import load_aircraft
from processing.ingest.flights import ingest
from processing.wind import body_rates_from_euler_rates

#: low-pass of the cross-correlation (Hz): below the 4 Hz bending mode, which the truth's
#: 20 Hz samples alias
ALIGN_HZ = 1.5
#: lags tried (s) and their step
MAX_LAG_S = 0.040
LAG_STEP_S = 5e-5


def _lowpass(x: np.ndarray, fs_hz: float, hz: float = ALIGN_HZ) -> np.ndarray:
    return sosfiltfilt(butter(4, hz, fs=fs_hz, output="sos"), x)


def best_lag_s(t_meas: np.ndarray, x_meas: np.ndarray, fs_meas_hz: float,
               t_true: np.ndarray, x_true: np.ndarray, fs_true_hz: float) -> float:
    """The lag tau (s) for which ``x_meas(t)`` best matches ``g x_true(t - tau)`` (least
    squares with the gain g free, both low-passed at ``ALIGN_HZ``), refined by a parabola
    through the best grid point and its neighbours. Positive: the stamps are late."""
    xm = _lowpass(np.asarray(x_meas, float), fs_meas_hz)
    xt = _lowpass(np.asarray(x_true, float), fs_true_hz)
    sel = (t_meas > t_true[0] + 2 * MAX_LAG_S + 5.0) & (t_meas < t_true[-1] - 2 * MAX_LAG_S - 5.0)
    lags = np.arange(-MAX_LAG_S, MAX_LAG_S + LAG_STEP_S / 2, LAG_STEP_S)
    rss = np.empty(lags.size)
    for i, lag in enumerate(lags):
        ref = np.interp(t_meas[sel] - lag, t_true, xt)
        gain = np.dot(xm[sel], ref) / np.dot(ref, ref)
        rss[i] = np.sum((xm[sel] - gain * ref) ** 2)
    k = int(np.clip(np.argmin(rss), 1, lags.size - 2))
    a, b, c = rss[k - 1], rss[k], rss[k + 1]
    den = a - 2.0 * b + c
    return float(lags[k] + (0.5 * (a - c) / den * LAG_STEP_S if den > 0 else 0.0))


def nearest_delay_s(stamps: np.ndarray, samples: np.ndarray) -> np.ndarray:
    """Each stamp minus the nearest sample instant (s)."""
    samples = np.sort(samples)
    i = np.clip(np.searchsorted(samples, stamps), 1, samples.size - 1)
    left, right = samples[i - 1], samples[i]
    near = np.where(np.abs(right - stamps) < np.abs(stamps - left), right, left)
    return stamps - near


def _ingested(folder: Path):
    cfg = load_aircraft(folder / "aircraft.toml")
    res = ingest(folder / "drive", bus_path=cfg.dbc, min_latency_s=cfg.gps_min_latency_ms / 1e3)
    return cfg, res.flights[0]


def _declared_adp_s(cfg) -> float:
    model = cfg.model.get("adp_time_offset")
    return float(model["ms"]) * 1e-3 if isinstance(model, dict) else 0.0


def simulated_delays(folder: Path) -> dict:
    """Median stamp delay (ms) of the imu, adp and adp_accel streams from the truth, the
    ADP's beyond the simulated ``adp_time_offset``."""
    _, fl = _ingested(folder)
    truth = folder / "truth" / fl.flight_id
    par = pd.read_parquet(truth / "parameters.parquet").set_index("name")["value"]
    adp_s = float(par.get("adp_time_offset_s", 0.0))
    imu = pd.read_parquet(truth / "imu_errors.parquet").gps_time_s.to_numpy()
    adp = pd.read_parquet(truth / "adp.parquet").sample_gps_time_s.to_numpy()
    acc = pd.read_parquet(truth / "adp_accel.parquet").sample_gps_time_s.to_numpy()
    out = {}
    for name, samples, offset in (("imu", imu, 0.0), ("adp", adp, adp_s),
                                  ("adp_accel", acc, adp_s)):
        stamps = fl.streams[name].gps_time_s.to_numpy() - offset
        out[name] = float(np.median(nearest_delay_s(stamps, samples)) * 1e3)
    return out


def _body_rates(truth: pd.DataFrame) -> dict:
    """p, q, r (rad/s) from the truth's Euler angles and their time derivatives."""
    t = truth.gps_time_s.to_numpy()
    phi, theta = np.deg2rad(truth.roll_deg.to_numpy()), np.deg2rad(truth.pitch_deg.to_numpy())
    psi = np.unwrap(np.deg2rad(truth.heading_deg.to_numpy()))
    w = body_rates_from_euler_rates(phi, theta, *(np.gradient(a, t) for a in (phi, theta, psi)))
    return {"p": w[:, 0], "q": w[:, 1], "r": w[:, 2]}


def truth_file_delays(folder: Path) -> dict:
    """Stamp delay (ms) per channel against ``truth.parquet`` (see the module docstring),
    the ADP's beyond the declared ``adp_time_offset``."""
    cfg, fl = _ingested(folder)
    adp_s = _declared_adp_s(cfg)
    truth = pd.read_parquet(folder / "truth.parquet")
    truth = truth[truth.airborne.astype(bool)].reset_index(drop=True)
    tt = truth.gps_time_s.to_numpy()
    out = {}
    imu = fl.streams["imu"]
    for axis, x in _body_rates(truth).items():
        out[f"imu {axis}"] = best_lag_s(imu.gps_time_s.to_numpy(),
                                        np.deg2rad(imu[f"{axis}_dps"].to_numpy()), 40.0, tt, x,
                                        20.0) * 1e3
    acc = fl.streams["adp_accel"]
    for axis in "xyz":
        out[f"adp_accel {axis}"] = (best_lag_s(
            acc.gps_time_s.to_numpy() - adp_s, acc[f"a{axis}_ms2"].to_numpy(), 40.0, tt,
            truth[f"probe_accel_{axis}_true_mps2"].to_numpy(), 20.0)) * 1e3
    adp = fl.streams["adp"]
    for name, col in (("alpha", "p_alpha_pa"), ("beta", "p_beta_pa")):
        ratio = adp[col].to_numpy() / adp.q_pa.to_numpy()
        out[f"adp {name}"] = best_lag_s(adp.gps_time_s.to_numpy() - adp_s, ratio, 20.0, tt,
                                        truth[f"{name}_deg"].to_numpy(), 20.0) * 1e3
    return out


def relative(delays: dict) -> dict:
    """Each ADP stream's delay less the IMU's (ms): what the ADP offset estimate holds."""
    def mean(prefix):
        v = [x for k, x in delays.items() if k.split()[0] == prefix]
        return float(np.mean(v)) if v else float("nan")
    imu = mean("imu")
    return {"adp_accel - imu": mean("adp_accel") - imu, "adp - imu": mean("adp") - imu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", type=Path, nargs="+")
    args = ap.parse_args()
    for folder in args.folders:
        delays = (truth_file_delays(folder) if (folder / "truth.parquet").exists()
                  else simulated_delays(folder))
        print(f"{folder}: stamp delay, ms: "
              + ", ".join(f"{k} {v:+.3f}" for k, v in delays.items()))
        print("  relative to the IMU's: "
              + ", ".join(f"{k} {v:+.3f} ms" for k, v in relative(delays).items()), flush=True)


if __name__ == "__main__":
    main()
