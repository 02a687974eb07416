"""The aircraft configuration (``aircraft.toml``, spec/interface.md) as one typed object.

Positions are body-frame metres at the IMU (x forward, y starboard, z down). The ``[model]``
table says which effects the processing models: ``true``/``false``, or a table with a known
value (``adp_time_offset = { ms = 12.0 }``). An effect absent from ``[model]`` is not modelled:
the diagnostics look for it. The configuration hash identifies a configuration in the
provenance of every product.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from processing.errors import BadInput

#: Effect names of spec/interface.md, one vocabulary for simulator, configuration, diagnostics.
EFFECT_NAMES = (
    "gyro_bias", "gyro_cross_axis", "accel_bias", "accel_cross_axis", "gps_lag",
    "antenna_lever_arm", "probe_lever_arm", "second_order_attitude", "wing_flex",
    "cycle_slips", "probe_alpha_offset", "probe_beta_offset", "adp_time_offset",
    "housing_lag", "recovery_factor", "logger_drift",
)


class ConfigError(BadInput):
    """The aircraft configuration is missing a field or has one of the wrong kind."""


@dataclass
class ProbeConfig:
    """Flow-angle calibration alpha = a0 + a1 p_alpha/q, beta = b0 + b1 p_beta/q (deg)."""

    a0_deg: float = 1.5
    a1_deg: float = 12.8
    b0_deg: float = 0.0
    b1_deg: float = 12.8
    accel_roll_deg: float = -6.5  # v0 of Eq. 47


@dataclass
class TemperatureConfig:
    """Housing recovery and time response (section 6); None means 'estimate it'."""

    recovery: float = 0.70
    lambda_s: float = 10.0  # 1/s, thermistor
    lambda_e: float | None = None  # 1/s, enclosure
    alpha_housing: float | None = None
    #: the temperature the bus's relative humidity refers to: "static" (the ambient air's,
    #: as the probe's compensated output and both flight generators give it) or "sensor"
    #: (the housing's, which the air reaches warmed by the dynamic heating)
    rh_reference: str = "static"


@dataclass
class WingConfig:
    """The wing that carries the probe ([wing] table; reference J4100 defaults)."""

    dihedral_deg: float = 6.5  # the starboard wing rises outboard by this much
    semi_span_m: float = 9.1  # root to tip; sets the tip roll per metre of bending
    #: on the ground the wing droops below its flight shape by the bending per g times the
    #: weight the lift does not carry (filter 2's baseline there); false: flight shape
    parked_droop: bool = True


@dataclass
class AircraftConfig:
    """Everything a processing run needs to know about the installation."""

    name: str = "reference J4100"
    gps1_m: np.ndarray = field(default_factory=lambda: np.array([-4.0, -9.0, -0.6]))
    gps2_m: np.ndarray = field(default_factory=lambda: np.array([-4.0, 9.0, -0.6]))
    probe_m: np.ndarray = field(default_factory=lambda: np.array([-2.6, 8.4, 0.4]))
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    temperature: TemperatureConfig = field(default_factory=TemperatureConfig)
    wing: WingConfig = field(default_factory=WingConfig)
    model: dict = field(default_factory=dict)
    gps_min_latency_ms: float = 22.0
    #: products stamped on GPS time by the carrier phase's check of the clock map
    align_to_carrier_phase: bool = True
    #: [clock] inertial_samples: what a 40 Hz IMU or probe-accelerometer value stands for,
    #: "instantaneous" or "interval_mean" (processing.inertial_samples)
    inertial_samples: str = "instantaneous"
    dbc: str | None = None
    #: filter-1 options for this aircraft's IMU grade ([imu] table; field names of
    #: processing.navigation.filter1.Filter1Options, e.g. gyro_bias_sigma_deg_h)
    imu: dict = field(default_factory=dict)
    #: lowest true airspeed at which the probe calibration holds (m/s)
    tas_min_ms: float = 30.0
    #: [gps] phase_sign: +1 the accumulated phase grows with the range (RINEX), -1 it falls
    #: (accumulated Doppler), "auto" found from the data (filter 2)
    phase_sign: int | str = "auto"
    #: largest plausible |value| per effect parameter for the closed loop ([plausibility]
    #: table, e.g. {"probe_alpha_offset": {"deg": 6.0}}); absent: the reference defaults
    plausibility: dict = field(default_factory=dict)
    source: str = "<defaults>"

    def models(self, effect: str) -> bool:
        """Whether the processing models ``effect`` (a table counts as modelled)."""
        v = self.model.get(effect, False)
        return bool(v) if not isinstance(v, dict) else True

    def known(self, effect: str) -> dict | None:
        """The known parameter table of an effect, if the configuration gives one."""
        v = self.model.get(effect)
        return v if isinstance(v, dict) else None

    def as_dict(self) -> dict:
        d = asdict(self)
        for k in ("gps1_m", "gps2_m", "probe_m"):
            d[k] = [float(x) for x in np.asarray(getattr(self, k))]
        d.pop("source")
        if not d["plausibility"]:
            d.pop("plausibility")  # hashes of configurations without one stay as they were
        return d

    def config_hash(self) -> str:
        """sha256 of the canonical JSON of the configuration (source path excluded)."""
        blob = json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()


def _vec(table: dict, key: str, source: str) -> np.ndarray:
    v = table.get(key)
    if v is None:
        raise ConfigError(f"{source}: [positions] needs {key} = [x, y, z] (metres)")
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ConfigError(f"{source}: [positions].{key} must be three finite numbers")
    return a


def _number(table: dict, key: str, default, source: str, section: str):
    v = table.get(key, default)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{source}: [{section}].{key} must be a number, not {v!r}")
    return float(v)


def parse_aircraft(data: dict, source: str = "<dict>") -> AircraftConfig:
    """An AircraftConfig from the TOML tables (validated, with the reference defaults)."""
    from processing.config_checks import check_tables

    check_tables(data, source)
    cfg = AircraftConfig(source=source)
    cfg.name = str(data.get("aircraft", {}).get("name", cfg.name))
    pos = data.get("positions")
    if pos is None:
        raise ConfigError(f"{source}: missing [positions] (gps1, gps2, probe)")
    cfg.gps1_m, cfg.gps2_m, cfg.probe_m = (_vec(pos, k, source) for k in ("gps1", "gps2",
                                                                          "probe"))
    p = data.get("probe", {})
    cfg.probe = ProbeConfig(**{k: _number(p, k, getattr(cfg.probe, k), source, "probe")
                               for k in ("a0_deg", "a1_deg", "b0_deg", "b1_deg",
                                         "accel_roll_deg")})
    t = data.get("temperature", {})
    cfg.temperature = TemperatureConfig(
        recovery=_number(t, "recovery", 0.70, source, "temperature"),
        lambda_s=_number(t, "lambda_s", 10.0, source, "temperature"),
        lambda_e=_number(t, "lambda_e", None, source, "temperature"),
        alpha_housing=_number(t, "alpha_housing", None, source, "temperature"),
        rh_reference=t.get("rh_reference", "static"),
    )
    if cfg.temperature.rh_reference not in ("static", "sensor"):
        raise ConfigError(f"{source}: [temperature].rh_reference must be \"static\" or "
                          f"\"sensor\", not {cfg.temperature.rh_reference!r}")
    w = data.get("wing", {})
    droop = w.get("parked_droop", True)
    if not isinstance(droop, bool):
        raise ConfigError(f"{source}: [wing].parked_droop must be true or false, not {droop!r}")
    cfg.wing = WingConfig(**{k: _number(w, k, getattr(cfg.wing, k), source, "wing")
                             for k in ("dihedral_deg", "semi_span_m")}, parked_droop=droop)
    if not (0.5 <= cfg.wing.semi_span_m <= 40.0) or abs(cfg.wing.dihedral_deg) > 20.0:
        raise ConfigError(f"{source}: [wing] semi_span_m must be 0.5-40 m and dihedral_deg "
                          f"within +-20 deg, not {cfg.wing.semi_span_m}, "
                          f"{cfg.wing.dihedral_deg}")
    model = data.get("model", {})
    unknown = set(model) - set(EFFECT_NAMES)
    if unknown:
        raise ConfigError(f"{source}: [model] has unknown effect(s) {', '.join(sorted(unknown))}"
                          f"; known: {', '.join(EFFECT_NAMES)}")
    for k, v in model.items():
        if not isinstance(v, (bool, dict)):
            raise ConfigError(f"{source}: [model].{k} must be true/false or a table")
    cfg.model = dict(model)
    clock = data.get("clock", {})
    cfg.gps_min_latency_ms = _number(clock, "gps_min_latency_ms", 22.0, source, "clock")
    align = clock.get("align_to_carrier_phase", True)
    if not isinstance(align, bool):
        raise ConfigError(f"{source}: [clock].align_to_carrier_phase must be true or false, "
                          f"not {align!r}")
    cfg.align_to_carrier_phase = align
    samples = clock.get("inertial_samples", "instantaneous")
    if samples not in ("instantaneous", "interval_mean"):
        raise ConfigError(f"{source}: [clock].inertial_samples must be \"instantaneous\" or "
                          f"\"interval_mean\", not {samples!r}")
    cfg.inertial_samples = samples
    cfg.dbc = data.get("bus", {}).get("dbc")
    imu = data.get("imu", {})
    if not isinstance(imu, dict):
        raise ConfigError(f"{source}: [imu] must be a table")
    cfg.imu = dict(imu)
    cfg.tas_min_ms = _number(p, "tas_min_ms", 30.0, source, "probe")
    cfg.phase_sign = _phase_sign(data.get("gps", {}), source)
    cfg.plausibility = _plausibility(data.get("plausibility", {}), source)
    return cfg


def _phase_sign(gps, source: str) -> int | str:
    """``[gps].phase_sign``: "auto" (the default), 1 or -1."""
    if not isinstance(gps, dict):
        raise ConfigError(f"{source}: [gps] must be a table")
    v = gps.get("phase_sign", "auto")
    if v == "auto" or (isinstance(v, int) and not isinstance(v, bool) and v in (1, -1)):
        return v
    raise ConfigError(f"{source}: [gps].phase_sign must be \"auto\", 1 or -1, not {v!r}")


def _plausibility(table, source: str) -> dict:
    """``[plausibility]``: effect -> {parameter: largest plausible |value| (> 0)}."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [plausibility] must be a table")
    out = {}
    for effect, bounds in table.items():
        if effect not in EFFECT_NAMES:
            raise ConfigError(f"{source}: [plausibility] has unknown effect {effect!r}; "
                              f"known: {', '.join(EFFECT_NAMES)}")
        if not isinstance(bounds, dict):
            raise ConfigError(f"{source}: [plausibility].{effect} must be a table such as "
                              f"{{ deg = 6.0 }}")
        for k in bounds:
            v = _number(bounds, k, None, source, f"plausibility.{effect}")
            if v is None or not np.isfinite(v) or v <= 0:
                raise ConfigError(f"{source}: [plausibility].{effect}.{k} must be > 0")
        out[effect] = {k: float(v) for k, v in bounds.items()}
    return out


def load_aircraft(path: str | Path) -> AircraftConfig:
    """Read and validate an aircraft.toml."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: no such aircraft configuration") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    cfg = parse_aircraft(data, str(path))
    if cfg.dbc and not Path(cfg.dbc).is_absolute():
        cfg.dbc = str((path.parent / cfg.dbc).resolve())
    return cfg


def reference_aircraft() -> AircraftConfig:
    """The reference installation with every effect modelled (the embedded default)."""
    return AircraftConfig(name="reference J4100", model={e: True for e in EFFECT_NAMES},
                          source="<reference>")
