"""The simulated aircraft's true motion: smooth commands in, kinematically exact truth out.

A :class:`FlightPlan` is a list of manoeuvres (take-off, climbs, legs, sideslips, orbits,
speed changes, slant descent, landing). Each manoeuvre schedules C3 smooth-step transitions
of six command channels:

* ``tas``   true airspeed (on the runway: ground speed along the runway), m/s
* ``bank``  bank angle about the air-relative velocity, rad (right wing down positive)
* ``climb`` commanded rate of climb, m/s (up positive)
* ``beta``  commanded sideslip, rad (air from starboard positive)
* ``air``   0 on the runway, 1 airborne: weight of the wind drift and the gust response
* ``aero``  0 on the runway, 1 airborne: weight of the aerodynamic angle of attack

:func:`fly` turns a plan and an :class:`~processing.simulation.atmosphere.Atmosphere` into
the truth table of :data:`processing.simulation.truth.TRUTH_COLUMNS`:

1. air track by coordinated-turn integration (turn rate = g tan(bank) / TAS), flight-path
   angle asin(climb / TAS), height from the climb command plus the aircraft's heave
   response to vertical gusts;
2. earth-relative velocity = air-relative velocity + (mean wind + the aircraft's low-passed
   response to horizontal gusts), so the ground track differs from the air track;
3. attitude C_nb = C_n,wind(bank, path angle, track) C_wind,body(alpha, beta), with
   alpha = alpha0 + k n / V^2 and small gust-driven roll/pitch/yaw perturbations; so
   pitch ~ path angle + alpha and heading ~ air track - beta (positive beta = air from
   starboard = nose left of the air track) to first order in the angles;
4. quintic interpolating splines of (v_n, v_e, h) and of the Euler angles give exact
   derivatives: d(v_n)/dt, v_d = -dh/dt, Euler rates and accelerations; from them
   w_nb, d(w_nb)/dt, the gyro rate w_ib = w_nb + C_bn (w_ie + w_en) and the specific force
   f_b = C_bn (dv_n/dt + (2 w_ie + w_en) x v_n - g_n), so a perfect IMU integrated on the
   rotating WGS-84 earth reproduces the attitude and velocity;
5. air-relative velocity v_n - wind_n in body axes gives tas, alpha, beta (on the runway
   they describe the wind over the parked aircraft, beyond +-90 deg in a tailwind); the
   atmosphere gives pressure, temperature and humidity at the aircraft; the wing-tip
   flexure is a second-order system driven by the load-factor change.

The aircraft's responses to the gusts (heave, drift, attitude wobble) use the gust
intensity at the commanded height; the wind columns use the flown height.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.interpolate import make_interp_spline
from scipy.signal import butter, cont2discrete, lfilter, lfilter_zi

from processing import frames
from processing.simulation.atmosphere import Atmosphere, smooth_step
from processing.simulation.truth import TRUTH_COLUMNS

CHANNELS = ("tas", "bank", "climb", "beta", "air", "aero")

_CHUNK = 262144  # samples per block of the (N, 3, 3) algebra: bounds the peak memory
_SPLINE_OVERLAP = 256  # samples either side of a spline block; the join error is < 1e-15


@dataclass
class AircraftModel:
    """Flight-mechanics constants of the simulated aircraft (J4100-like defaults)."""

    liftoff_speed_ms: float = 55.0
    approach_speed_ms: float = 65.0
    alpha0_rad: float = 0.0
    #: alpha = alpha0 + k n / V^2: 2 deg at 100 m/s and 1 g
    alpha_gain_rad_m2_s2: float = float(np.deg2rad(2.0)) * 100.0**2
    ground_pitch_rad: float = float(np.deg2rad(0.5))
    min_flight_speed_ms: float = 30.0
    takeoff_roll_s: float = 32.0
    #: rotation to the flying attitude starts this long before lift-off and takes rotation_s
    rotation_lead_s: float = 3.0
    rotation_s: float = 4.0
    #: the wind drift builds up after lift-off and is removed (de-crab) before touchdown
    liftoff_drift_s: float = 10.0
    decrab_s: float = 12.0
    derotation_delay_s: float = 0.5
    brake_delay_s: float = 2.0
    rollout_s: float = 35.0
    #: labels: the first seconds after lift-off are "takeoff", the last before it "landing"
    initial_climb_label_s: float = 20.0
    final_approach_label_s: float = 30.0
    climb_ramp_s: float = 8.0
    sideslip_ramp_s: float = 4.0
    max_speed_ramp_accel_ms2: float = 0.8
    #: vertical gust response: 2 m / (rho S V CL_alpha), about 1 s at 100 m/s
    heave_time_constant_s: float = 0.9
    #: the wing's finite chord smooths short gusts (Sears function, first-order fit)
    gust_penetration_hz: float = 3.0
    altitude_hold_time_constant_s: float = 10.0
    horizontal_response_time_constant_s: float = 3.0
    #: dihedral effect: roll per m/s of lateral gust. A gust to starboard brings the air from
    #: port (beta < 0); the port wing, leading the sideslip, gains lift, so the aircraft rolls
    #: to starboard, away from the side the air comes from (C_l_beta < 0)
    roll_gust_gain_rad_per_ms: float = 0.02
    #: weathercock stability: fraction of the gust flow angle (w/V, v/V) the nose follows
    pitch_gust_gain: float = 0.5
    yaw_gust_gain: float = 0.5
    #: second-order low-pass cut-offs of the attitude response to gusts
    roll_response_hz: float = 0.7
    pitch_yaw_response_hz: float = 1.0
    flex_frequency_hz: float = 4.0
    #: structural damping (about 0.03) plus the aerodynamic damping of the wing's plunge,
    #: rho V S CL_alpha / (4 m w), about 0.05 at 100 m/s for a J4100-class semi-span
    flex_damping_ratio: float = 0.08
    #: tip deflection per g of wing load: a J4100-class wing (9.1 m semi-span) bends a
    #: quarter of a metre in a 45 deg turn and droops 0.6 m when parked
    flex_gain_m_per_g: float = 0.6
    #: along-path distance keeps advancing on the ground so the turbulence evolves
    path_speed_floor_ms: float = 5.0

    def speed_ramp_s(self, delta_ms: float) -> float:
        """Duration of a speed transition (peak acceleration 2.19 x mean)."""
        return max(8.0, abs(delta_ms) / self.max_speed_ramp_accel_ms2)

    def bank_ramp_s(self, bank_rad: float) -> float:
        """Duration of a roll-in or roll-out (about 6 deg/s mean roll rate)."""
        return max(4.0, abs(np.rad2deg(bank_rad)) / 6.0)


@dataclass
class Segment:
    """One labelled time span of the flight (seconds from the start of the truth)."""

    t0_s: float
    t1_s: float
    phase: int
    bank_class_deg: float = 0.0


@dataclass
class FlightPlan:
    """Builder of a smooth command history from manoeuvres; times in s from the start."""

    runway_heading_rad: float
    #: g of the coordinated-turn law, the same value for planning and sampling the turns
    gravity_ms2: float = 9.788
    aircraft: AircraftModel = field(default_factory=AircraftModel)
    t_s: float = 0.0
    height_agl_m: float = 0.0
    segments: list[Segment] = field(default_factory=list)
    transitions: dict = field(default_factory=lambda: {c: [] for c in CHANNELS})
    targets: dict = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0.0))
    events: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ primitives
    def ramp(self, channel: str, target: float, duration_s: float, start_s: float | None = None):
        """Schedule a smooth transition of ``channel`` to ``target`` (per channel in time order)."""
        start = self.t_s if start_s is None else start_s
        delta = target - self.targets[channel]
        if delta != 0.0:
            self.transitions[channel].append((start, duration_s, delta))
        self.targets[channel] = target

    def segment(self, phase: int, duration_s: float, bank_class_deg: float = 0.0) -> None:
        """Label the next ``duration_s`` seconds and advance the plan's clock."""
        self.segments.append(Segment(self.t_s, self.t_s + duration_s, phase, bank_class_deg))
        self.t_s += duration_s

    def _vertical(self, height_agl_m: float, rate_ms: float) -> float:
        """Schedule a climb or descent at ``rate_ms``; returns its duration (s).

        Ramp-in and ramp-out have the same length, so the height change is exactly
        rate x (time between the ramp starts).
        """
        dh = height_agl_m - self.height_agl_m
        if dh == 0.0 or rate_ms == 0.0:
            raise ValueError("a climb or descent needs a height change and a non-zero rate")
        rate = np.sign(dh) * abs(rate_ms)
        steady = dh / rate
        ramp = self.aircraft.climb_ramp_s
        self.ramp("climb", rate, ramp)
        self.ramp("climb", 0.0, ramp, start_s=self.t_s + steady)
        self.height_agl_m = height_agl_m
        return steady + ramp

    def _turn(self, heading_change_rad: float, bank_rad: float, phase: int, bank_class: float):
        """Bank, hold and roll out so that the air track turns by ``heading_change_rad``."""
        tas = self.targets["tas"]
        if tas < self.aircraft.min_flight_speed_ms:
            raise ValueError("turns are flown in the air: set a flight speed first")
        bank = np.sign(heading_change_rad) * abs(bank_rad)
        ramp = self.aircraft.bank_ramp_s(bank)
        g = self.gravity_ms2
        x = np.linspace(0.0, 1.0, 4001)
        ramp_turn = np.trapezoid(np.tan(bank * smooth_step(x)), x) * ramp * g / tas
        hold = (heading_change_rad - 2.0 * ramp_turn) / (g * np.tan(bank) / tas)
        if hold < 0.0:
            raise ValueError("heading change too small for this bank: roll-in and out overshoot")
        self.ramp("bank", bank, ramp)
        self.ramp("bank", 0.0, ramp, start_s=self.t_s + ramp + hold)
        self.segment(phase, 2.0 * ramp + hold, bank_class)

    # ------------------------------------------------------------------ manoeuvres
    def ground(self, duration_s: float) -> FlightPlan:
        """Stand still on the runway."""
        self.segment(0, duration_s)
        return self

    def takeoff(self, height_agl_m: float, climb_rate_ms: float, climb_speed_ms: float):
        """Take-off roll, rotation, lift-off and climb to ``height_agl_m``."""
        a = self.aircraft
        self.ramp("tas", a.liftoff_speed_ms, a.takeoff_roll_s)
        rotate = self.t_s + a.takeoff_roll_s - a.rotation_lead_s
        self.ramp("aero", 1.0, a.rotation_s, start_s=rotate)
        self.segment(1, a.takeoff_roll_s)
        self.events["liftoff_s"] = float(self.t_s)
        self.ramp("air", 1.0, a.liftoff_drift_s)
        self.ramp("tas", climb_speed_ms, a.speed_ramp_s(climb_speed_ms - a.liftoff_speed_ms))
        duration = self._vertical(height_agl_m, climb_rate_ms)
        initial = min(a.initial_climb_label_s, duration)
        self.segment(1, initial)
        self.segment(2, duration - initial)
        return self

    def climb_to(self, height_agl_m: float, rate_ms: float = 5.0) -> FlightPlan:
        """Climb (phase climb) or descend (phase descent) to ``height_agl_m``."""
        if height_agl_m == self.height_agl_m:
            return self
        phase = 2 if height_agl_m > self.height_agl_m else 7
        self.segment(phase, self._vertical(height_agl_m, rate_ms))
        return self

    def level(self, duration_s: float) -> FlightPlan:
        """Straight and level."""
        self.segment(3, duration_s)
        return self

    def sideslip(self, beta_deg: float, hold_s: float = 20.0) -> FlightPlan:
        """Steady sideslip of ``beta_deg`` held for ``hold_s`` on a straight leg."""
        ramp = self.aircraft.sideslip_ramp_s
        self.ramp("beta", np.deg2rad(beta_deg), ramp)
        self.ramp("beta", 0.0, ramp, start_s=self.t_s + ramp + hold_s)
        self.segment(4, 2.0 * ramp + hold_s)
        return self

    def orbit(self, bank_deg: float) -> FlightPlan:
        """360 deg orbit: positive bank turns right, negative left."""
        self._turn(np.sign(bank_deg) * 2.0 * np.pi, np.deg2rad(bank_deg), 5, float(bank_deg))
        return self

    def turn(self, heading_change_deg: float, bank_deg: float = 25.0) -> FlightPlan:
        """Turn the air track by ``heading_change_deg`` (positive right)."""
        self._turn(np.deg2rad(heading_change_deg), np.deg2rad(bank_deg), 9, 0.0)
        return self

    def speed_change(self, tas_ms: float, hold_s: float = 30.0) -> FlightPlan:
        """Accelerate or decelerate at constant height, then hold the new speed."""
        ramp = self.aircraft.speed_ramp_s(tas_ms - self.targets["tas"])
        self.ramp("tas", tas_ms, ramp)
        self.segment(6, ramp + hold_s)
        return self

    def land(self, descent_rate_ms: float = 4.0, rest_s: float = 30.0) -> FlightPlan:
        """Slant descent at ``descent_rate_ms`` with flare, touchdown, roll-out and rest."""
        a = self.aircraft
        t_start = self.t_s
        approach_ramp = a.speed_ramp_s(a.approach_speed_ms - self.targets["tas"])
        self.ramp("tas", a.approach_speed_ms, approach_ramp)
        touchdown = t_start + self._vertical(0.0, descent_rate_ms)
        self.ramp("air", 0.0, a.decrab_s, start_s=touchdown - a.decrab_s)
        self.ramp("aero", 0.0, a.rotation_s, start_s=touchdown + a.derotation_delay_s)
        self.ramp("tas", 0.0, a.rollout_s, start_s=touchdown + a.brake_delay_s)
        stop = touchdown + a.brake_delay_s + a.rollout_s
        self.events["touchdown_s"] = float(touchdown)
        final = max(touchdown - a.final_approach_label_s, t_start)
        self.segment(7, final - t_start)
        self.segment(8, stop - final)
        self.ground(rest_s)
        return self


# ---------------------------------------------------------------------- signal helpers
def command_history(t_s: np.ndarray, transitions: list, rate_hz: float) -> np.ndarray:
    """Sum of smooth-step transitions (start, duration, delta) sampled at ``t_s`` (from 0)."""
    out = np.zeros(t_s.size)
    steps = np.zeros(t_s.size + 1)
    for start, duration, delta in transitions:
        i0 = min(max(int(np.ceil(start * rate_hz - 1e-9)), 0), t_s.size)
        i1 = min(max(int(np.ceil((start + duration) * rate_hz - 1e-9)), 0), t_s.size)
        out[i0:i1] += delta * smooth_step((t_s[i0:i1] - start) / duration)
        steps[i1] += delta
    return out + np.cumsum(steps)[:-1]


def cumulative_trapezoid(y: np.ndarray, dt_s: float) -> np.ndarray:
    """Running trapezoid integral from 0 (same length as y, first value 0)."""
    out = np.empty_like(y, dtype=float)
    out[0] = 0.0
    np.cumsum(0.5 * dt_s * (y[1:] + y[:-1]), axis=0, out=out[1:])
    return out


def lowpass(x: np.ndarray, cutoff_hz: float, rate_hz: float, order: int = 1) -> np.ndarray:
    """Butterworth low-pass along axis 0, started in steady state on the first sample."""
    b, a = butter(order, cutoff_hz, btype="low", fs=rate_hz)
    return _filter_steady(b, a, x)


def highpass(x: np.ndarray, cutoff_hz: float, rate_hz: float) -> np.ndarray:
    """First-order Butterworth high-pass along axis 0."""
    b, a = butter(1, cutoff_hz, btype="high", fs=rate_hz)
    return _filter_steady(b, a, x)


def _filter_steady(b: np.ndarray, a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """lfilter along axis 0 with the state initialised for a constant input x[0]."""
    zi = lfilter_zi(b, a)
    zi = zi.reshape((-1,) + (1,) * (x.ndim - 1)) * x[:1]
    return lfilter(b, a, x, axis=0, zi=zi)[0]


def spline_derivatives(t_s: np.ndarray, y: np.ndarray, orders=(1, 2)) -> list[np.ndarray]:
    """Derivatives of the quintic interpolating spline through (t, y), y of shape (N, m).

    Fitted in overlapping blocks: a quintic interpolant's dependence on far samples decays
    by a factor of about 0.4 per sample, so blocks with 256 samples of overlap are identical
    to the global spline to rounding while the memory stays bounded.
    """
    n = t_s.size
    out = [np.empty_like(y) for _ in orders]
    for a in range(0, n, _CHUNK):
        lo, hi = max(0, a - _SPLINE_OVERLAP), min(n, a + _CHUNK + _SPLINE_OVERLAP)
        spl = make_interp_spline(t_s[lo:hi], y[lo:hi], k=5)
        sl = slice(a, min(n, a + _CHUNK))
        for arr, nu in zip(out, orders, strict=True):
            arr[sl] = spl(t_s[sl], nu)
    return out


def wing_load_factor(n_body: np.ndarray, air: np.ndarray, tas_ms: np.ndarray,
                     liftoff_speed_ms: float) -> np.ndarray:
    """The load the lift puts on the wing, in g: what bends it.

    In the air the lift carries the aircraft, so the wing's load is the body load factor
    (turns, pull-ups and the gusts' heave all in it). On the runway the wheels carry what the
    lift does not: the lift grows with the dynamic pressure, ``(V / V_liftoff)^2`` of the
    weight, so a parked wing droops by the gain's full 1 g below its flight shape.
    """
    ground = np.clip((np.asarray(tas_ms) / liftoff_speed_ms) ** 2, 0.0, 1.0)
    return air * n_body + (1.0 - air) * ground


def flexure_response(
    load_change_g: np.ndarray,
    rate_hz: float,
    frequency_hz: float,
    damping: float,
    gain_m_per_g: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wing-tip deflection d, d' and d'' of d'' + 2 z w d' + w^2 d = w^2 K u(t).

    Exact discretisation for an input that is linear between samples (first-order hold), so
    the three outputs are the ODE's solution at the sample times; d'' follows from the ODE.
    """
    w = 2.0 * np.pi * frequency_hz
    den = [1.0, 2.0 * damping * w, w * w]
    dt = 1.0 / rate_hz
    out = []
    for num in ([gain_m_per_g * w * w], [gain_m_per_g * w * w, 0.0]):
        b, a, _ = cont2discrete((num, den), dt, method="foh")
        out.append(_filter_steady(np.ravel(b), np.ravel(a), load_change_g))
    d, d_dot = out
    d_ddot = gain_m_per_g * w * w * load_change_g - 2.0 * damping * w * d_dot - w * w * d
    return d, d_dot, d_ddot


def wind_to_body_dcm(alpha_rad: np.ndarray, beta_rad: np.ndarray) -> np.ndarray:
    """C_bw: wind axes (x along the air-relative velocity) to body axes.

    ``beta_rad`` here is the sideslip in the flow-angle convention of the spec
    (tan beta = v/u); the wind-axis angle is asin(v/V) = atan(tan beta cos alpha).
    """
    b = np.arctan(np.tan(beta_rad) * np.cos(alpha_rad))
    ca, sa, cb, sb = np.cos(alpha_rad), np.sin(alpha_rad), np.cos(b), np.sin(b)
    c = np.zeros(np.shape(alpha_rad) + (3, 3))
    c[..., 0, 0] = ca * cb
    c[..., 0, 1] = -ca * sb
    c[..., 0, 2] = -sa
    c[..., 1, 0] = sb
    c[..., 1, 1] = cb
    c[..., 2, 0] = sa * cb
    c[..., 2, 1] = -sa * sb
    c[..., 2, 2] = ca
    return c


def body_rates_from_euler(ang: np.ndarray, rate: np.ndarray, acc: np.ndarray):
    """(w_nb, d(w_nb)/dt) in body axes from Euler angles and their 1st/2nd derivatives.

    Columns of the inputs: roll, pitch, heading (rad, rad/s, rad/s^2).
    """
    sr, cr = np.sin(ang[:, 0]), np.cos(ang[:, 0])
    sp, cp = np.sin(ang[:, 1]), np.cos(ang[:, 1])
    dr, dp, dh = rate.T
    ar, ap, ah = acc.T
    w = np.empty_like(ang)
    w[:, 0] = dr - dh * sp
    w[:, 1] = dp * cr + dh * cp * sr
    w[:, 2] = -dp * sr + dh * cp * cr
    wd = np.empty_like(ang)
    wd[:, 0] = ar - ah * sp - dh * dp * cp
    wd[:, 1] = ap * cr - dp * dr * sr + ah * cp * sr - dh * dp * sp * sr + dh * dr * cp * cr
    wd[:, 2] = -ap * sr - dp * dr * cr + ah * cp * cr - dh * dp * sp * cr - dh * dr * cp * sr
    return w, wd


# ---------------------------------------------------------------------- the truth
@dataclass
class _Commands:
    """Sampled command histories and the air-relative kinematics derived from them."""

    t: np.ndarray
    tas: np.ndarray
    bank: np.ndarray
    beta: np.ndarray
    air: np.ndarray
    aero: np.ndarray
    track: np.ndarray
    path_angle: np.ndarray
    height_cmd: np.ndarray
    path_m: np.ndarray


def _sample_commands(plan: FlightPlan, rate_hz: float, h0_m: float) -> _Commands:
    """Sample the plan's channels; integrate air track, height command and air-path distance."""
    a = plan.aircraft
    n = int(round(plan.t_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    ch = {c: command_history(t, plan.transitions[c], rate_hz) for c in CHANNELS}
    dt = 1.0 / rate_hz
    tas = ch["tas"]
    v_eff = np.maximum(tas, a.min_flight_speed_ms)
    turn_rate = plan.gravity_ms2 * np.tan(ch["bank"]) / v_eff
    return _Commands(
        t=t,
        tas=tas,
        bank=ch["bank"],
        beta=ch["beta"],
        air=ch["air"],
        aero=ch["aero"],
        track=plan.runway_heading_rad + cumulative_trapezoid(turn_rate, dt),
        path_angle=np.arcsin(np.clip(ch["climb"] / v_eff, -1.0, 1.0)),
        height_cmd=h0_m + _height_above_runway(t, ch["climb"], plan.events.get("touchdown_s")),
        path_m=cumulative_trapezoid(tas + a.path_speed_floor_ms, dt),
    )


def _height_above_runway(t_s: np.ndarray, climb_ms: np.ndarray, touchdown_s) -> np.ndarray:
    """Integrated climb command (m), exactly 0 after touchdown.

    The plan makes the climbs and descents cancel exactly; setting the roll-out to 0 removes
    the ~1e-11 m rounding residue of the running sum, so the aircraft at rest has exactly
    zero vertical velocity and acceleration.
    """
    h = cumulative_trapezoid(climb_ms, t_s[1] - t_s[0])
    if touchdown_s is not None:
        h[t_s >= touchdown_s] = 0.0
    return h


def _gust_responses(c: _Commands, atm: Atmosphere, a: AircraftModel, rate_hz: float):
    """Aircraft response to the gusts: height change, horizontal drift, attitude wobble."""
    gust = atm.turbulence_along_path(c.path_m, c.height_cmd)  # long, lat, up
    # Vertical: heave lag behind the gust, washed out by the altitude hold.
    down = lowpass(-gust[:, 2], a.gust_penetration_hz, rate_hz)
    heave = lowpass(down, 1.0 / (2.0 * np.pi * a.heave_time_constant_s), rate_hz)
    held = highpass(heave, 1.0 / (2.0 * np.pi * a.altitude_hold_time_constant_s), rate_hz)
    dh = -c.air * cumulative_trapezoid(held, 1.0 / rate_hz)
    # Horizontal: the aircraft's inertia lets it follow only the slow gusts.
    ct, st = np.cos(c.track), np.sin(c.track)
    g_ne = np.column_stack([gust[:, 0] * ct - gust[:, 1] * st, gust[:, 0] * st + gust[:, 1] * ct])
    f_h = 1.0 / (2.0 * np.pi * a.horizontal_response_time_constant_s)
    drift = c.air[:, None] * lowpass(g_ne, f_h, rate_hz, order=2)
    # Attitude: dihedral roll away from the relative wind (right wing down for a gust to
    # starboard) and weathercock pitch/yaw into it (nose down in an updraft, nose to port
    # for a gust to starboard).
    v_eff = np.maximum(c.tas, a.min_flight_speed_ms)
    roll = a.roll_gust_gain_rad_per_ms * lowpass(gust[:, 1], a.roll_response_hz, rate_hz, 2)
    pitch = -a.pitch_gust_gain * lowpass(gust[:, 2], a.pitch_yaw_response_hz, rate_hz, 2) / v_eff
    yaw = -a.yaw_gust_gain * lowpass(gust[:, 1], a.pitch_yaw_response_hz, rate_hz, 2) / v_eff
    wobble = c.air[:, None] * np.column_stack([roll, pitch, yaw])
    return dh, drift, wobble


def _euler_history(c: _Commands, wobble: np.ndarray, a: AircraftModel) -> np.ndarray:
    """Euler angles (N, 3) from wind-axis attitude and the commanded flow angles."""
    v_eff = np.maximum(c.tas, a.min_flight_speed_ms)
    load = np.cos(c.path_angle) / np.cos(c.bank)
    alpha_aero = a.alpha0_rad + a.alpha_gain_rad_m2_s2 * load / v_eff**2
    alpha = c.aero * alpha_aero + (1.0 - c.aero) * a.ground_pitch_rad
    out = np.empty((c.t.size, 3))
    for s in range(0, c.t.size, _CHUNK):
        sl = slice(s, s + _CHUNK)
        c_nw = frames.euler_to_dcm(
            c.bank[sl] + wobble[sl, 0],
            c.path_angle[sl] + wobble[sl, 1],
            c.track[sl] + wobble[sl, 2],
        )
        c_nb = c_nw @ np.swapaxes(wind_to_body_dcm(alpha[sl], c.beta[sl]), -1, -2)
        out[sl] = np.column_stack(frames.dcm_to_euler(c_nb))
    out[:, 2] = np.unwrap(out[:, 2])
    return out


def _geodetic(lat0: float, lon0: float, h: np.ndarray, v_ne: np.ndarray, dt: float):
    """Latitude and longitude (rad) by integrating the position rates of frames."""
    lat = np.full(h.size, lat0)
    for _ in range(2):  # second pass evaluates the radii at the flown latitude
        dlat, dlon, _ = frames.position_rates(lat, h, np.column_stack([v_ne, np.zeros(h.size)]))
        lat = lat0 + cumulative_trapezoid(dlat, dt)
    dlat, dlon, _ = frames.position_rates(lat, h, np.column_stack([v_ne, np.zeros(h.size)]))
    return lat, lon0 + cumulative_trapezoid(dlon, dt)


def _wind_at_aircraft(atm: Atmosphere, c: _Commands, height: np.ndarray) -> np.ndarray:
    """True wind (N, 3) NED: mean profile plus the frozen gusts rotated from track axes,
    plus the atmosphere's mesoscale vertical motion."""
    gust = atm.turbulence_along_path(c.path_m, height)  # along track, to starboard, up
    ct, st = np.cos(c.track), np.sin(c.track)
    wind = atm.mean_wind_ned(height)
    wind[:, 0] += gust[:, 0] * ct - gust[:, 1] * st
    wind[:, 1] += gust[:, 0] * st + gust[:, 1] * ct
    wind[:, 2] -= gust[:, 2] + atm.mesoscale_up_ms(c.t)
    return wind


def _body_kinematics(euler, rate, accel, lat, h, vel, acc, wind) -> dict[str, np.ndarray]:
    """Body rates, gyro rates, specific force and flow angles of one block of samples."""
    w_nb, w_dot = body_rates_from_euler(euler, rate, accel)
    c_nb = frames.euler_to_dcm(euler[:, 0], euler[:, 1], euler[:, 2])
    w_ie = frames.earth_rate_ned(lat)
    w_en = frames.transport_rate_ned(lat, h, vel)
    w_ib = w_nb + frames.mat_t_vec(c_nb, w_ie + w_en)
    coriolis = np.cross(2.0 * w_ie + w_en, vel)
    f_b = frames.mat_t_vec(c_nb, acc + coriolis - frames.gravity_ned(lat, h))
    v_rel = frames.mat_t_vec(c_nb, vel - wind)
    out = {}
    for names, values in (
        (("wnb_x_rads", "wnb_y_rads", "wnb_z_rads"), w_nb),
        (("p_rads", "q_rads", "r_rads"), w_ib),
        (("wdot_x_rads2", "wdot_y_rads2", "wdot_z_rads2"), w_dot),
        (("fx_ms2", "fy_ms2", "fz_ms2"), f_b),
    ):
        out.update({name: values[:, k] for k, name in enumerate(names)})
    out["tas_ms"] = np.linalg.norm(v_rel, axis=1)
    # arctan2 keeps the angles defined at rest in a tailwind (then beyond +-90 deg)
    out["alpha_rad"] = np.arctan2(v_rel[:, 2], v_rel[:, 0])
    out["beta_rad"] = np.arctan2(v_rel[:, 1], v_rel[:, 0])
    return out


def _labels(plan: FlightPlan, n: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample phase code (int8) and nominal bank class (deg) from the plan's segments."""
    phase = np.zeros(n, dtype=np.int8)
    bank_class = np.zeros(n)
    for seg in plan.segments:
        i0, i1 = int(round(seg.t0_s * rate_hz)), int(round(seg.t1_s * rate_hz))
        phase[i0:i1] = seg.phase
        bank_class[i0:i1] = seg.bank_class_deg
    phase[-1] = plan.segments[-1].phase
    return phase, bank_class


def fly(
    plan: FlightPlan,
    atm: Atmosphere,
    *,
    rate_hz: float,
    origin_rad: tuple[float, float, float],
    start_gps_time_s: float,
) -> tuple[pd.DataFrame, dict]:
    """Truth table (TRUTH_COLUMNS) and per-sample extras of a flight plan.

    ``origin_rad`` is (lat rad, lon rad, ellipsoidal height m) of the IMU at rest on the
    runway. Returns the table and a dict with ``bank_class_deg`` (per sample).
    """
    a = plan.aircraft
    lat0, lon0, h0 = origin_rad
    c = _sample_commands(plan, rate_hz, h0)
    n = c.t.size
    dh, drift, wobble = _gust_responses(c, atm, a, rate_hz)
    height = c.height_cmd + dh
    v_air_h = c.tas * np.cos(c.path_angle)
    v_ne = np.column_stack([v_air_h * np.cos(c.track), v_air_h * np.sin(c.track)])
    v_ne += c.air[:, None] * (atm.mean_wind_ned(height)[:, :2] + drift)
    del drift

    # Spline the height above the runway: small numbers keep the rounding noise of the
    # second derivative (amplified by 1/dt^2) at the 1e-10 m/s^2 level.
    d1, d2 = spline_derivatives(c.t, np.column_stack([v_ne, height - h0]))
    vel = np.column_stack([v_ne, -d1[:, 2]])
    acc = np.column_stack([d1[:, :2], -d2[:, 2]])
    del d1, d2
    lat, lon = _geodetic(lat0, lon0, height, v_ne, 1.0 / rate_hz)
    euler = _euler_history(c, wobble, a)
    del wobble
    rate, accel = spline_derivatives(c.t, euler)
    wind = _wind_at_aircraft(atm, c, height)

    # One (columns, N) block filled in place: the DataFrame wraps it without a copy.
    cols = np.empty((len(TRUTH_COLUMNS) - 1, n))
    idx = {name: i for i, name in enumerate(TRUTH_COLUMNS)}
    direct = {
        "gps_time_s": start_gps_time_s + c.t,
        "lat_rad": lat,
        "lon_rad": lon,
        "height_m": height,
        "roll_rad": euler[:, 0],
        "pitch_rad": euler[:, 1],
        "heading_rad": np.mod(euler[:, 2], 2.0 * np.pi),
        "static_pressure_pa": atm.pressure_pa(height),
        "static_temperature_k": atm.temperature_k(height),
        "rh_pct": atm.rh_pct(height),
    }
    for k, axis in enumerate("ned"):
        direct[f"v{axis}_ms"] = vel[:, k]
        direct[f"a{axis}_ms2"] = acc[:, k]
        direct[f"wind_{axis}_ms"] = wind[:, k]
    for name, values in direct.items():
        cols[idx[name]] = values
    del direct
    for s in range(0, n, _CHUNK):
        sl = slice(s, s + _CHUNK)
        block = _body_kinematics(
            euler[sl], rate[sl], accel[sl], lat[sl], height[sl], vel[sl], acc[sl], wind[sl]
        )
        for name, values in block.items():
            cols[idx[name], sl] = values
    del rate, accel, euler, vel, acc, wind

    load_change = wing_load_factor(-cols[idx["fz_ms2"]] / frames.normal_gravity(lat, height),
                                   c.air, c.tas, a.liftoff_speed_ms) - 1.0
    flex = flexure_response(
        load_change, rate_hz, a.flex_frequency_hz, a.flex_damping_ratio, a.flex_gain_m_per_g
    )
    for name, values in zip(("flex_d_m", "flex_ddot_ms", "flex_dddot_ms2"), flex, strict=True):
        cols[idx[name]] = values

    table = pd.DataFrame(cols.T, columns=list(TRUTH_COLUMNS)[:-1], copy=False)
    phase, bank_class = _labels(plan, n, rate_hz)
    table["phase"] = phase
    return table, {"bank_class_deg": bank_class}
