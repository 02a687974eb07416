"""The simulator's effect catalogue and sensor configuration.

One vocabulary (``spec/interface.md``): every effect the simulator can put into the data is
named here, with the meaning of the single scalar VALUE a user gives on the command line
(``flightmet simulate --effect NAME=VALUE``), its realistic default and where that default
comes from.  A VALUE of 0 switches the effect off; an effect not given takes its default.

Meaning of each VALUE (per-axis quantities are drawn from the seed with VALUE as the 1-sigma
scale, so the same seed gives the same directions whatever the magnitudes):

=========================  ==========  ===================================================
effect                     unit        VALUE
=========================  ==========  ===================================================
gyro_bias                  deg/h       1-sigma per-axis turn-on bias of the IMU gyros; a
                                       Gauss-Markov drift of 0.3 x VALUE (tau 900 s) rides
                                       on it (Eq. 14 P0, Q0, R0)
gyro_cross_axis            mrad        1-sigma of each of the six Eq. 14 misalignment angles
accel_bias                 mg          1-sigma per-axis accelerometer bias eta (Eq. 25), IMU
                                       and (independent draw) the probe triad (Eq. 49)
accel_cross_axis           mrad        1-sigma of each Eq. 26 angle of mu, IMU and probe
gps_lag                    ms          mean age of the GPS velocity at its epoch; the lag
                                       wanders (OU, tau 60 s) within [4/7, 12/7] x VALUE,
                                       i.e. 40-120 ms around the default 70 ms
antenna_lever_arm          m           true minus declared x (fore-aft) of both antennas
probe_lever_arm            m           true minus declared x (fore-aft) of the probe head
second_order_attitude      1/0         angular accelerations present in the truth (nothing
                                       to add in the sensors; the processing's switch)
wing_flex                  gain        multiplies the truth's flexure d(t) (1 = as in the
                                       truth, 0 = rigid wing)
cycle_slips                1/min       undetected integer slips per minute of banked flight
                                       (|roll| > 10 deg), per board
probe_alpha_offset         deg         true A0 minus declared A0
probe_beta_offset          deg         true B0 minus declared B0
adp_time_offset            ms          how much the ADP samples lag their bus stamps
housing_lag                1/s         lambda_e of Eqs. 61-62 (alpha_housing = 0.369 beside
                                       it); 0 = no housing influence (alpha = 0)
recovery_factor            -           true dynamic-heating recovery factor (declared
                                       0.70); 0 means "as declared" (0.70)
logger_drift               ppm         logger clock rate error; carried for the bus writer
=========================  ==========  ===================================================
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field, replace

import numpy as np

from processing import frames
from processing.simulation.mismatch import Mismatch

#: The reference installation (``spec/dio-dump.md``), body frame at the IMU, metres.
REFERENCE_INSTALLATION: dict = {
    "name": "reference J4100",
    "gps1_m": (-4.0, -9.0, -0.6),
    "gps2_m": (-4.0, 9.0, -0.6),
    "probe_m": (-2.6, 8.4, 0.4),
    "a0_deg": 1.5,
    "a1_deg": 12.8,
    "b0_deg": 0.0,
    "b1_deg": 12.8,
    "accel_roll_deg": -6.5,
    "recovery": 0.70,
    "lambda_s": 10.0,
    "alpha_housing": 0.369,
    "dihedral_deg": 6.5,
    "semi_span_m": 9.1,
}

#: Tip-roll per metre of tip deflection (rad/m, gamma of Eq. 57).  A uniform cantilever
#: under a tip load has tip slope 1.5 d / L; the starboard tip bending up rolls the probe
#: frame further negative (v0 = -6.5 deg is "starboard tip up").
FLEX_ROLL_GAIN_RAD_PER_M = -1.5 / REFERENCE_INSTALLATION["semi_span_m"]

#: name -> (default VALUE, unit, description with source).
EFFECTS: dict[str, tuple[float, str, str]] = {
    "gyro_bias": (
        30.0,
        "deg/h",
        "1-sigma per-axis gyro turn-on bias; MEMS rate sensors of this class have turn-on "
        "biases of 10-100 deg/h and in-run instability of ~10 deg/h (e.g. ADXRS-class "
        "data sheets); Eq. 14 P0,Q0,R0, drifting slowly (paper section 2.1).",
    ),
    "gyro_cross_axis": (
        1.0,
        "mrad",
        "1-sigma of each Eq. 14 misalignment angle; MEMS triads are aligned to ~0.1 deg "
        "(1.7 mrad) without calibration, ~1 mrad after a one-time calibration.",
    ),
    "accel_bias": (
        3.0,
        "mg",
        "1-sigma per-axis accelerometer bias eta (Eq. 25, Eq. 49 for the probe triad); MEMS "
        "accelerometers: 1-10 mg; the paper's old-filter vertical velocity offset of a few "
        "cm/s per 200 ms (Fig. 7) points to a few mg.",
    ),
    "accel_cross_axis": (
        1.0,
        "mrad",
        "1-sigma of each Eq. 26 cross-axis angle (IMU and probe triads).",
    ),
    "gps_lag": (
        70.0,
        "ms",
        "mean GPS velocity lag; the paper's estimate averages 70 ms and ranges 40-120 ms "
        "(Fig. 8); the old CPM assumed a fixed 100 ms.",
    ),
    "antenna_lever_arm": (
        0.20,
        "m",
        "fore-aft error of the declared antenna positions; wing-tip antennas located from "
        "drawings rather than surveyed are typically off by decimetres.",
    ),
    "probe_lever_arm": (
        0.10,
        "m",
        "fore-aft error of the declared probe head position.",
    ),
    "second_order_attitude": (
        1.0,
        "1/0",
        "angular accelerations are in the truth (Eqs. 34-42); nothing to add in sensors.",
    ),
    "wing_flex": (
        1.0,
        "gain",
        "gain on the truth flexure (tip RMS 23 cm, first bending mode near 4 Hz, paper section 8).",
    ),
    "cycle_slips": (
        0.5,
        "1/min",
        "undetected cycle slips per banked minute per board; slips 'frequently occur when "
        "an aircraft rolls into a banked turn' (paper section 2.2).",
    ),
    "probe_alpha_offset": (
        0.3,
        "deg",
        "true minus declared A0; probe mounting and upwash calibration uncertainties are "
        "a few tenths of a degree.",
    ),
    "probe_beta_offset": (
        0.2,
        "deg",
        "true minus declared B0 (sideslip calibration from reciprocal legs is good to ~0.2 deg).",
    ),
    "adp_time_offset": (
        15.0,
        "ms",
        "ADP samples lag their bus stamps by its internal filtering and processing; "
        "tens of ms are typical of smart-sensor nodes.",
    ),
    "housing_lag": (
        0.0155,
        "1/s",
        "lambda_e of Eq. 61; the paper's fit gives 0.0155 1/s (65 s) with alpha = 0.369.",
    ),
    "recovery_factor": (
        0.70,
        "-",
        "true recovery factor of the reverse-flow housing; wind-tunnel value 0.70 "
        "(paper section 6, Eq. 78).",
    ),
    "logger_drift": (
        20.0,
        "ppm",
        "logger clock rate error; the DIO clock drifts by up to 50 ppm (spec).",
    ),
}

#: Order of the six angles in a cross-axis vector (Eqs. 14 and 26).
CROSS_AXIS_ANGLES = ("dpsi1", "dtheta1", "dpsi2", "dphi2", "dtheta3", "dphi3")

_DEG_PER_H = np.pi / 180.0 / 3600.0
_MG = 9.80665e-3


def cross_axis_matrix(angles_rad) -> np.ndarray:
    """The 3x3 matrix of Eqs. 14 and 26 from the six angles of ``CROSS_AXIS_ANGLES`` (rad)."""
    return frames.cross_axis_matrix(angles_rad)


def _unit_draws(seed: int, name: str, n: int) -> np.ndarray:
    """n standard normals reserved for one parameter, independent of every other draw."""
    rng = np.random.default_rng([int(seed), zlib.crc32(name.encode())])
    return rng.standard_normal(n)


@dataclass
class SensorConfig:
    """Every sensor parameter of the simulator: noise grades and effect parameters (SI).

    Build it with :meth:`from_effects`; the fields are plain values so a test or a study
    can ``dataclasses.replace`` any of them.  Vectors are body-frame (x fwd, y stbd, z dn).
    """

    seed: int = 0
    magnitudes: dict = field(default_factory=dict)
    # IMU (40 Hz, each sample the mean over the 25 ms ending at its instant)
    gyro_bias_rads: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_drift_sigma_rads: float = 0.0
    gyro_drift_tau_s: float = 900.0
    gyro_cross_axis: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    gyro_noise_rads: float = 0.0
    accel_bias_ms2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_cross_axis: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    accel_noise_ms2: float = 0.0
    imu_rate_hz: float = 40.0
    # GPS boards
    gps_lag_mean_s: float = 0.0
    gps_lag_sigma_s: float = 0.0
    gps_lag_tau_s: float = 60.0
    gps_lag_min_s: float = 0.0
    gps_lag_max_s: float = 0.0
    gps_lag_steps_per_h: float = 0.0
    gps_lag_step_s: float = 0.0
    gps_vel_noise_h_ms: float = 0.0
    gps_vel_noise_v_ms: float = 0.0
    #: share of the velocity noise variance that is Gauss-Markov with ``gps_vel_tau_s``
    gps_vel_coloured_fraction: float = 0.0
    gps_vel_tau_s: float = 1.0
    #: speed accuracy the boards report (m/s); 0 = 1.2 x the true horizontal noise level
    gps_reported_sacc_ms: float = 0.0
    gps_pos_sigma_h_m: float = 0.0
    gps_pos_sigma_v_m: float = 0.0
    gps_pos_tau_s: float = 300.0
    gps_pos_common_fraction: float = 0.9
    #: horizontal position accuracy the boards report (m); 0 = the true level
    gps_reported_hacc_m: float = 0.0
    gps_serial_delay_s: float = 0.022
    gps_processing_delay_max_s: float = 0.100
    phase_noise_m: float = 0.0
    #: the boards' phase sign: -1 falls as the range grows (accumulated Doppler), +1 grows
    #: with it (RINEX); spec/dio-dump.md
    phase_sign: int = -1
    cycle_slip_rate_per_min: float = 0.0
    elevation_mask_deg: float = 10.0
    wing_mask_deg: float = 5.0
    banked_roll_deg: float = 10.0
    gps1_pos_m: np.ndarray = field(
        default_factory=lambda: np.array(REFERENCE_INSTALLATION["gps1_m"], dtype=float)
    )
    gps2_pos_m: np.ndarray = field(
        default_factory=lambda: np.array(REFERENCE_INSTALLATION["gps2_m"], dtype=float)
    )
    # air-data probe
    probe_pos_m: np.ndarray = field(
        default_factory=lambda: np.array(REFERENCE_INSTALLATION["probe_m"], dtype=float)
    )
    a0_deg: float = REFERENCE_INSTALLATION["a0_deg"]
    a1_deg: float = REFERENCE_INSTALLATION["a1_deg"]
    b0_deg: float = REFERENCE_INSTALLATION["b0_deg"]
    b1_deg: float = REFERENCE_INSTALLATION["b1_deg"]
    adp_time_offset_s: float = 0.0
    adp_rate_hz: float = 20.0
    adp_accel_rate_hz: float = 40.0
    q_noise_pa: float = 0.0
    p_flow_noise_pa: float = 0.0
    static_noise_pa: float = 0.0
    #: share of the pressure noise variance that is Gauss-Markov with ``pressure_tau_s``
    pressure_coloured_fraction: float = 0.0
    pressure_tau_s: float = 0.2
    thermistor_noise_c: float = 0.0
    rh_noise_pct: float = 0.0
    lambda_s: float = REFERENCE_INSTALLATION["lambda_s"]
    lambda_e: float = 0.0
    alpha_housing: float = 0.0
    recovery: float = REFERENCE_INSTALLATION["recovery"]
    #: dry air's c_p (J/(kg K)) that the emulated real-time CPM assumes (the simulated
    #: heating uses the humid air's own)
    cp_jkgk: float = 1004.0
    adp_accel_bias_ms2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    adp_accel_cross_axis: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    adp_accel_noise_ms2: float = 0.0
    accel_roll_deg: float = REFERENCE_INSTALLATION["accel_roll_deg"]
    flex_roll_gain_rad_per_m: float = FLEX_ROLL_GAIN_RAD_PER_M
    dihedral_deg: float = REFERENCE_INSTALLATION["dihedral_deg"]
    # structure and clocks
    flex_gain: float = 0.0
    second_order_attitude: bool = True
    logger_drift_ppm: float = 0.0
    #: the per-seed model mismatch (``mismatch.Mismatch``), None = the nominal processes
    mismatch: Mismatch | None = None

    @classmethod
    def from_effects(
        cls, magnitudes: dict[str, float] | None = None, seed: int = 0, noise_scale: float = 1.0,
        mismatch: Mismatch | None = None,
    ) -> SensorConfig:
        """Configuration from effect VALUEs (module docstring); unspecified = default.

        ``noise_scale`` multiplies every white/coloured noise grade (0 = noise-free
        sensors, for tests); it does not touch the effects. ``mismatch`` replaces the
        nominal processes by a per-seed draw (``processing.simulation.mismatch``).
        """
        given = dict(magnitudes or {})
        unknown = sorted(set(given) - set(EFFECTS))
        if unknown:
            raise ValueError(f"unknown effect name(s): {', '.join(unknown)}")
        mag = {name: float(given.get(name, default[0])) for name, default in EFFECTS.items()}
        cfg = cls(seed=int(seed), magnitudes=mag)
        cfg = _apply_noise_grades(cfg, float(noise_scale))
        cfg = _apply_effects(cfg, mag, int(seed))
        return cfg if mismatch is None else _apply_mismatch(cfg, mismatch)

    @classmethod
    def perfect(cls, seed: int = 0) -> SensorConfig:
        """Every effect off and no noise: sensors that report the truth."""
        return cls.from_effects({name: 0.0 for name in EFFECTS}, seed, noise_scale=0.0)

    def active(self, name: str) -> bool:
        """Whether effect ``name`` is present in the data this configuration makes."""
        return self.magnitudes.get(name, 0.0) != 0.0


def _apply_noise_grades(cfg: SensorConfig, s: float) -> SensorConfig:
    """Noise grades of this class of system, scaled by ``s``.

    Sources: MEMS gyro angle random walk 0.3 deg/sqrt(h) and accelerometer velocity random
    walk 0.06 m/s/sqrt(h), seen through a 25 ms average; GPS velocity 2.5 cm/s horizontal
    and 5 cm/s vertical (paper section 3.2: "less than a few cm/s"); standard-positioning
    position errors of 1.5 m / 2.5 m correlated over minutes; carrier phase 3 mm (paper
    section 2.2: "a few mm"); pressure transducers ~1 Pa; thermistor 0.01 degC.
    """
    imu_window_s = 1.0 / cfg.imu_rate_hz
    arw = 0.3 * np.pi / 180.0 / 60.0  # rad/sqrt(s)
    vrw = 0.06 / 60.0  # m/s/sqrt(s)
    return replace(
        cfg,
        gyro_noise_rads=s * arw / np.sqrt(imu_window_s),
        accel_noise_ms2=s * vrw / np.sqrt(imu_window_s),
        adp_accel_noise_ms2=s * 0.02,
        gps_vel_noise_h_ms=s * 0.025,
        gps_vel_noise_v_ms=s * 0.05,
        gps_pos_sigma_h_m=s * 1.5,
        gps_pos_sigma_v_m=s * 2.5,
        phase_noise_m=s * 0.003,
        q_noise_pa=s * 1.0,
        p_flow_noise_pa=s * 0.5,
        static_noise_pa=s * 2.0,
        thermistor_noise_c=s * 0.01,
        rh_noise_pct=s * 0.5,
    )


def _apply_effects(cfg: SensorConfig, mag: dict[str, float], seed: int) -> SensorConfig:
    """Turn effect VALUEs into physical parameters (per-axis values drawn from the seed)."""
    ref = REFERENCE_INSTALLATION
    mrad = 1e-3
    lag = mag["gps_lag"] * 1e-3
    dx_ant = np.array([mag["antenna_lever_arm"], 0.0, 0.0])
    dx_probe = np.array([mag["probe_lever_arm"], 0.0, 0.0])
    housing = mag["housing_lag"]
    recovery = mag["recovery_factor"] if mag["recovery_factor"] != 0.0 else ref["recovery"]
    return replace(
        cfg,
        gyro_bias_rads=mag["gyro_bias"] * _DEG_PER_H * _unit_draws(seed, "gyro_bias", 3),
        gyro_drift_sigma_rads=0.3 * mag["gyro_bias"] * _DEG_PER_H,
        gyro_cross_axis=cross_axis_matrix(
            mag["gyro_cross_axis"] * mrad * _unit_draws(seed, "gyro_cross_axis", 6)
        ),
        accel_bias_ms2=mag["accel_bias"] * _MG * _unit_draws(seed, "accel_bias", 3),
        accel_cross_axis=cross_axis_matrix(
            mag["accel_cross_axis"] * mrad * _unit_draws(seed, "accel_cross_axis", 6)
        ),
        adp_accel_bias_ms2=mag["accel_bias"] * _MG * _unit_draws(seed, "adp_accel_bias", 3),
        adp_accel_cross_axis=cross_axis_matrix(
            mag["accel_cross_axis"] * mrad * _unit_draws(seed, "adp_accel_cross_axis", 6)
        ),
        gps_lag_mean_s=lag,
        gps_lag_sigma_s=lag * 15.0 / 70.0,
        gps_lag_min_s=lag * 40.0 / 70.0,
        gps_lag_max_s=lag * 120.0 / 70.0,
        gps1_pos_m=np.array(ref["gps1_m"], dtype=float) + dx_ant,
        gps2_pos_m=np.array(ref["gps2_m"], dtype=float) + dx_ant,
        probe_pos_m=np.array(ref["probe_m"], dtype=float) + dx_probe,
        second_order_attitude=mag["second_order_attitude"] != 0.0,
        flex_gain=mag["wing_flex"],
        cycle_slip_rate_per_min=mag["cycle_slips"],
        a0_deg=ref["a0_deg"] + mag["probe_alpha_offset"],
        b0_deg=ref["b0_deg"] + mag["probe_beta_offset"],
        adp_time_offset_s=mag["adp_time_offset"] * 1e-3,
        lambda_e=housing,
        alpha_housing=ref["alpha_housing"] if housing != 0.0 else 0.0,
        recovery=recovery,
        logger_drift_ppm=mag["logger_drift"],
    )


def _apply_mismatch(cfg: SensorConfig, m: Mismatch) -> SensorConfig:
    """The drawn processes in place of the nominal ones; the boards keep reporting the
    accuracy of the nominal grade (a receiver does not know its own error process)."""
    return replace(
        cfg,
        mismatch=m,
        gps_lag_sigma_s=m.gps_lag_sigma_fraction * cfg.gps_lag_mean_s,
        gps_lag_tau_s=m.gps_lag_tau_s,
        gps_lag_steps_per_h=m.gps_lag_steps_per_h if cfg.gps_lag_mean_s else 0.0,
        gps_lag_step_s=m.gps_lag_step_s,
        gps_reported_sacc_ms=1.2 * cfg.gps_vel_noise_h_ms,
        gps_vel_noise_h_ms=m.gps_vel_noise_scale * cfg.gps_vel_noise_h_ms,
        gps_vel_noise_v_ms=m.gps_vel_noise_scale * cfg.gps_vel_noise_v_ms,
        gps_vel_coloured_fraction=m.gps_vel_coloured_fraction,
        gps_vel_tau_s=m.gps_vel_tau_s,
        gps_reported_hacc_m=cfg.gps_pos_sigma_h_m,
        gps_pos_sigma_h_m=m.gps_pos_sigma_scale * cfg.gps_pos_sigma_h_m,
        gps_pos_sigma_v_m=m.gps_pos_sigma_scale * cfg.gps_pos_sigma_v_m,
        gps_pos_tau_s=m.gps_pos_tau_s,
        gps_pos_common_fraction=m.gps_pos_common_fraction,
        q_noise_pa=m.pressure_noise_scale * cfg.q_noise_pa,
        p_flow_noise_pa=m.pressure_noise_scale * cfg.p_flow_noise_pa,
        static_noise_pa=m.pressure_noise_scale * cfg.static_noise_pa,
        pressure_coloured_fraction=m.pressure_coloured_fraction,
        pressure_tau_s=m.pressure_tau_s,
        gyro_noise_rads=m.gyro_noise_scale * cfg.gyro_noise_rads,
        accel_noise_ms2=m.accel_noise_scale * cfg.accel_noise_ms2,
    )


def _vec(v) -> list[float]:
    return [round(float(x), 6) for x in v]


#: Effects that are errors of a declared value rather than processes in the data.
DECLARED_VALUE_EFFECTS = ("antenna_lever_arm", "probe_lever_arm", "probe_alpha_offset",
                          "probe_beta_offset", "recovery_factor")


def _declaration_errors(m: Mismatch | None) -> dict:
    """Declared minus true values of what a user measures (all zero without mismatch)."""
    if m is None:
        return {"gps1": 0.0, "gps2": 0.0, "probe": 0.0, "a0": 0.0, "a1": 0.0, "b0": 0.0,
                "b1": 0.0, "accel_roll": 0.0, "recovery": 0.0, "lambda_s": 0.0,
                "lambda_e": 0.0, "alpha_housing": 0.0}
    return {"gps1": np.array(m.gps1_error_m), "gps2": np.array(m.gps2_error_m),
            "probe": np.array(m.probe_error_m), "a0": m.a0_error_deg,
            "a1": m.a1_error_fraction, "b0": m.b0_error_deg, "b1": m.b1_error_fraction,
            "accel_roll": m.accel_roll_error_deg, "recovery": m.recovery_error,
            "lambda_s": m.lambda_s_error_fraction, "lambda_e": m.lambda_e_error_fraction,
            "alpha_housing": m.alpha_housing_error}


def declared_aircraft(cfg: SensorConfig, undeclared: set[str] | None = None) -> dict:
    """The aircraft configuration a user would declare (TOML-ready dict, ``interface.md``).

    For each effect: if it is declared (not in ``undeclared``), the sections carry the TRUE
    values of the data (true positions, true A0/B0, true recovery, known lambda_e and
    alpha_housing; with ``cfg.mismatch`` each plus the drawn error of a user's survey or
    calibration, and A1/B1, the accelerometer roll and lambda_s too) and ``[model]`` says
    ``true`` when the effect is present in the data (a table where a value is known:
    ``adp_time_offset = {ms = ...}``); an effect that is off in the data has ``false``.
    An undeclared effect keeps the nominal reference-installation values and ``[model]``
    says ``false``, so the processing starts without it and the diagnostics must find it.
    """
    undeclared = set(undeclared or ())
    unknown = sorted(undeclared - set(EFFECTS))
    if unknown:
        raise ValueError(f"unknown effect name(s): {', '.join(unknown)}")
    ref = REFERENCE_INSTALLATION

    def declared(name: str) -> bool:
        return name not in undeclared

    err = _declaration_errors(cfg.mismatch)
    ant = declared("antenna_lever_arm")
    positions = {
        "gps1": _vec(cfg.gps1_pos_m + err["gps1"] if ant else ref["gps1_m"]),
        "gps2": _vec(cfg.gps2_pos_m + err["gps2"] if ant else ref["gps2_m"]),
        "probe": _vec(cfg.probe_pos_m + err["probe"] if declared("probe_lever_arm")
                      else ref["probe_m"]),
    }
    probe = {
        "a0_deg": float(cfg.a0_deg + err["a0"] if declared("probe_alpha_offset")
                        else ref["a0_deg"]),
        "a1_deg": float(cfg.a1_deg * (1.0 + err["a1"])),
        "b0_deg": float(cfg.b0_deg + err["b0"] if declared("probe_beta_offset")
                        else ref["b0_deg"]),
        "b1_deg": float(cfg.b1_deg * (1.0 + err["b1"])),
        "accel_roll_deg": float(cfg.accel_roll_deg + err["accel_roll"]),
    }
    temperature: dict = {
        "recovery": float(cfg.recovery + err["recovery"] if declared("recovery_factor")
                          else ref["recovery"]),
        "lambda_s": float(cfg.lambda_s * (1.0 + err["lambda_s"])),
    }
    if declared("housing_lag") and cfg.active("housing_lag"):
        temperature["lambda_e"] = float(cfg.lambda_e * (1.0 + err["lambda_e"]))
        temperature["alpha_housing"] = float(cfg.alpha_housing + err["alpha_housing"])
    model: dict = {}
    for name in EFFECTS:
        # An error of a declared value (a lever arm, a calibration offset, the recovery) is
        # modelled whenever it is declared, even at zero: the declared value is then right
        # and the processing should use it (lever-arm kinematics, the calibration).
        on = declared(name) and (cfg.active(name) or name in DECLARED_VALUE_EFFECTS)
        if on and name == "adp_time_offset":
            model[name] = {"ms": float(cfg.adp_time_offset_s * 1e3)}
        else:
            model[name] = bool(on)
    return {
        "aircraft": {"name": ref["name"]},
        "positions": positions,
        "probe": probe,
        "temperature": temperature,
        "model": model,
        # The simulated triads report means over the 25 ms before each sample (sensors.py).
        "clock": {"inertial_samples": "interval_mean"},
    }
