"""The simulated atmosphere: mean profiles, hydrostatic pressure, mean wind and turbulence.

One :class:`Atmosphere` is drawn per flight from a seed. The aircraft flies through it
(``trajectory``) and the radiosonde is drawn from the same mean profile
(:meth:`Atmosphere.sounding_profile`), so the two can be compared like the paper's
radiosonde validation.

Heights are metres above mean sea level; the simulator takes the WGS-84 ellipsoid as the
sea-level surface (geoid undulation ignored), so an aircraft's ``height_m`` is used directly.

Turbulence is frozen (Taylor's hypothesis): three 1-D fields of along-air-path distance,
generated once by FFT synthesis from von Karman spectra (longitudinal for the along-track
component, transverse for the lateral and vertical ones; -5/3 inertial range), with unit
variance, then scaled by a height-dependent intensity that is strong in the boundary layer
below the capping inversion.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.interpolate import CubicSpline

from processing import frames

R_DRY_J_KGK = 287.05
EPSILON = 0.622  # R_d / R_v
VON_KARMAN_A = 1.339  # wavenumber scale of the von Karman spectra
#: Default gust sigma (m/s, each component) in the boundary layer and above it.
TURBULENCE_SIGMA_BL_MS = 0.6
TURBULENCE_SIGMA_FT_MS = 0.15


def smooth_step(x) -> np.ndarray:
    """C3 step from 0 (x <= 0) to 1 (x >= 1): 35x^4 - 84x^5 + 70x^6 - 20x^7."""
    x = np.clip(np.asarray(x, dtype=float), 0.0, 1.0)
    return x**4 * (35.0 - 84.0 * x + 70.0 * x**2 - 20.0 * x**3)


def saturation_vapour_pressure_pa(t_k) -> np.ndarray:
    """Saturation vapour pressure over water (Bolton 1980), Pa."""
    tc = np.asarray(t_k, dtype=float) - 273.15
    return 611.2 * np.exp(17.67 * tc / (tc + 243.5))


def dewpoint_from_vapour_pressure_k(e_pa) -> np.ndarray:
    """Dew point (K) from vapour pressure (Pa), inverse of the Bolton formula."""
    x = np.log(np.asarray(e_pa, dtype=float) / 611.2)
    return 273.15 + 243.5 * x / (17.67 - x)


def von_karman_psd(wavenumber_radm, length_m: float, transverse: bool) -> np.ndarray:
    """One-sided von Karman spectrum (m^2/s^2 per rad/m) of a unit-variance component.

    Longitudinal: 2L/pi / (1 + (aL k)^2)^(5/6); transverse (lateral, vertical):
    L/pi (1 + 8/3 (aL k)^2) / (1 + (aL k)^2)^(11/6). Both integrate to 1 over k in [0, inf)
    and fall as k^(-5/3) in the inertial range.
    """
    x2 = (VON_KARMAN_A * length_m * np.asarray(wavenumber_radm, dtype=float)) ** 2
    if transverse:
        return length_m / np.pi * (1.0 + 8.0 / 3.0 * x2) / (1.0 + x2) ** (11.0 / 6.0)
    return 2.0 * length_m / np.pi / (1.0 + x2) ** (5.0 / 6.0)


def synthesize_field(
    n: int, spacing_m: float, length_m: float, transverse: bool, rng: np.random.Generator
) -> np.ndarray:
    """Periodic Gaussian field of n samples with the von Karman spectrum, unit variance."""
    k = 2.0 * np.pi * np.fft.rfftfreq(n, d=spacing_m)
    dk = k[1] - k[0]
    amp = 0.5 * n * np.sqrt(von_karman_psd(k, length_m, transverse) * dk)
    amp[0] = 0.0  # zero mean: the mean wind lives in the profile, not in the gusts
    if n % 2 == 0:
        amp[-1] = 0.0  # the Nyquist bin of a real series cannot carry a random phase
    spec = amp * (rng.standard_normal(k.size) + 1j * rng.standard_normal(k.size))
    field = np.fft.irfft(spec, n=n)
    # Normalise the realised variance so that the configured sigma is what is flown.
    return field / field.std()


class Atmosphere:
    """Seeded mean atmosphere with frozen turbulence (heights in m above MSL).

    Parameters left as ``None`` are drawn from the seed around Hong Kong spring values.
    ``turbulence_sigma_bl_ms`` is the gust standard deviation (each component) in the
    boundary layer, ``turbulence_sigma_ft_ms`` above it; the boundary-layer top is the
    inversion base. ``mesoscale_w_rms_ms`` (0 = none) is a slowly varying upward air
    motion, the sum of sinusoids in time of ``mesoscale_periods_s`` and phases.
    """

    def __init__(
        self,
        seed: int,
        *,
        lat_rad: float = np.deg2rad(22.31),
        surface_temperature_k: float | None = None,
        surface_pressure_pa: float | None = None,
        lapse_rate_k_per_m: float = 0.0065,
        inversion_base_m: float | None = None,
        inversion_depth_m: float = 200.0,
        inversion_rise_k: float = 3.0,
        surface_rh_pct: float | None = None,
        surface_wind_ms: float | None = None,
        wind_3km_ms: float | None = None,
        surface_wind_from_deg: float | None = None,
        veer_3km_deg: float | None = None,
        turbulence_sigma_bl_ms: float = TURBULENCE_SIGMA_BL_MS,
        turbulence_sigma_ft_ms: float = TURBULENCE_SIGMA_FT_MS,
        integral_length_m: float = 300.0,
        turbulence_spacing_m: float = 1.0,
        mesoscale_w_rms_ms: float = 0.0,
        mesoscale_periods_s: tuple = (),
        mesoscale_phases_rad: tuple = (),
    ) -> None:
        rng = np.random.default_rng([seed, 1])
        self.seed = seed
        self.lat_rad = float(lat_rad)
        self.t0_k = _or(surface_temperature_k, 298.15 + rng.normal(0.0, 1.0))
        self.p0_pa = _or(surface_pressure_pa, 101000.0 + rng.normal(0.0, 200.0))
        self.lapse_k_per_m = lapse_rate_k_per_m
        self.inversion_base_m = _or(inversion_base_m, 1400.0 + rng.uniform(-100.0, 100.0))
        self.inversion_depth_m = inversion_depth_m
        self.inversion_rise_k = inversion_rise_k
        self.rh0_pct = _or(surface_rh_pct, 78.0 + rng.uniform(-5.0, 5.0))
        self.wind0_ms = _or(surface_wind_ms, 5.0 + rng.uniform(-1.0, 1.0))
        self.wind3_ms = _or(wind_3km_ms, 15.0 + rng.uniform(-2.0, 2.0))
        self.wind0_from_deg = _or(surface_wind_from_deg, rng.uniform(0.0, 360.0))
        self.veer_deg = _or(veer_3km_deg, rng.uniform(30.0, 40.0))
        self.sigma_bl_ms = turbulence_sigma_bl_ms
        self.sigma_ft_ms = turbulence_sigma_ft_ms
        self.integral_length_m = integral_length_m
        self.turbulence_spacing_m = turbulence_spacing_m
        self.mesoscale_w_rms_ms = float(mesoscale_w_rms_ms)
        self.mesoscale_periods_s = tuple(mesoscale_periods_s)
        self.mesoscale_phases_rad = tuple(mesoscale_phases_rad)
        self._fields: dict[int, np.ndarray] = {}
        self._ln_p = self._integrate_hydrostatic()

    # ----------------------------------------------------------------- mean profile
    def temperature_k(self, h) -> np.ndarray:
        """Static air temperature (K): constant lapse rate plus a smooth inversion layer.

        Across the inversion layer the temperature rises by ``inversion_rise_k`` in total.
        """
        h = np.asarray(h, dtype=float)
        bump = self.inversion_rise_k + self.lapse_k_per_m * self.inversion_depth_m
        x = (h - self.inversion_base_m) / self.inversion_depth_m
        return self.t0_k - self.lapse_k_per_m * h + bump * smooth_step(x)

    def rh_pct(self, h) -> np.ndarray:
        """Relative humidity over water (%): moist boundary layer, dry above the inversion."""
        h = np.asarray(h, dtype=float)
        below = self.rh0_pct - 10.0 * h / self.inversion_base_m
        above = 35.0 * np.exp(-np.maximum(h - self.inversion_base_m, 0.0) / 6000.0)
        w = smooth_step((h - self.inversion_base_m) / self.inversion_depth_m)
        return (1.0 - w) * below + w * above

    def vapour_pressure_pa(self, h) -> np.ndarray:
        """Water-vapour partial pressure (Pa)."""
        return self.rh_pct(h) / 100.0 * saturation_vapour_pressure_pa(self.temperature_k(h))

    def dewpoint_k(self, h) -> np.ndarray:
        """Dew point (K)."""
        return dewpoint_from_vapour_pressure_k(self.vapour_pressure_pa(h))

    def virtual_temperature_k(self, h, p_pa=None) -> np.ndarray:
        """Virtual temperature T (1 + 0.61 q) (K); ``p_pa`` defaults to the profile's."""
        p = self.pressure_pa(h) if p_pa is None else p_pa
        e = self.vapour_pressure_pa(h)
        q = EPSILON * e / (p - (1.0 - EPSILON) * e)
        return self.temperature_k(h) * (1.0 + (1.0 / EPSILON - 1.0) * q)

    def pressure_pa(self, h) -> np.ndarray:
        """Hydrostatic static pressure (Pa)."""
        return np.exp(self._ln_p(np.asarray(h, dtype=float)))

    def gravity_ms2(self, h) -> np.ndarray:
        """Normal gravity at the atmosphere's latitude (m/s^2)."""
        return frames.normal_gravity(self.lat_rad, h)

    def _integrate_hydrostatic(self) -> CubicSpline:
        """ln p(h) from dp/dh = -p g / (R_d T_v), two passes for the humidity dependence."""
        h = np.arange(-500.0, 20000.0 + 1.0, 5.0)
        g = self.gravity_ms2(h)
        tv = self.temperature_k(h)  # first pass: dry
        ln_p = None
        for _ in range(3):
            integrand = -g / (R_DRY_J_KGK * tv)
            # Trapezoid on 5 m steps: relative error ~1e-9, far below any sensor resolution.
            ln_p = np.concatenate(([0.0], np.cumsum(0.5 * (integrand[1:] + integrand[:-1]) * 5.0)))
            ln_p += np.log(self.p0_pa) - np.interp(0.0, h, ln_p)
            tv = self.virtual_temperature_k(h, np.exp(ln_p))
        return CubicSpline(h, ln_p)

    def mean_wind_ned(self, h) -> np.ndarray:
        """Mean wind vector (air velocity over the earth) in NED, shape (N, 3), m/s.

        Speed grows from the surface value to the 3 km value and beyond (e-folding 2 km);
        the direction it blows from veers (turns clockwise) with height.
        """
        h = np.atleast_1d(np.asarray(h, dtype=float))
        shape = (1.0 - np.exp(-h / 2000.0)) / (1.0 - np.exp(-3000.0 / 2000.0))
        speed = np.maximum(self.wind0_ms + (self.wind3_ms - self.wind0_ms) * shape, 0.0)
        from_rad = np.deg2rad(self.wind0_from_deg + self.veer_deg * shape)
        out = np.zeros(h.shape + (3,))
        out[..., 0] = -speed * np.cos(from_rad)
        out[..., 1] = -speed * np.sin(from_rad)
        return out

    def sounding_profile(self, top_m: float = 12000.0, step_m: float = 50.0) -> pd.DataFrame:
        """Mean profile from MSL to ``top_m`` for drawing a radiosonde from this atmosphere.

        Columns: height_m (above MSL), pressure_hpa, temperature_c, dewpoint_c, rh_pct,
        wind_dir_deg (direction the wind blows from), wind_speed_ms.
        """
        h = np.arange(0.0, top_m + 0.5 * step_m, step_m)
        w = self.mean_wind_ned(h)
        speed = np.hypot(w[:, 0], w[:, 1])
        wdir = np.mod(np.rad2deg(np.arctan2(-w[:, 1], -w[:, 0])), 360.0)
        return pd.DataFrame(
            {
                "height_m": h,
                "pressure_hpa": self.pressure_pa(h) / 100.0,
                "temperature_c": self.temperature_k(h) - 273.15,
                "dewpoint_c": self.dewpoint_k(h) - 273.15,
                "rh_pct": self.rh_pct(h),
                "wind_dir_deg": wdir,
                "wind_speed_ms": speed,
            }
        )

    # ----------------------------------------------------------------- turbulence
    def turbulence_sigma_ms(self, h) -> np.ndarray:
        """Gust standard deviation (m/s, each component): strong below the inversion."""
        h = np.asarray(h, dtype=float)
        w = smooth_step((h - self.inversion_base_m + 150.0) / 300.0)
        return (1.0 - w) * self.sigma_bl_ms + w * self.sigma_ft_ms

    def turbulence_field(self, path_length_m: float) -> np.ndarray:
        """Unit-variance frozen fields on the distance grid, shape (3, n): long, lat, up.

        The grid covers ``path_length_m`` (rounded up to a power of two samples); the same
        seed and length class always gives the same field.
        """
        n = 1 << int(np.ceil(np.log2(max(path_length_m / self.turbulence_spacing_m, 2.0) + 2)))
        if n not in self._fields:
            rng = np.random.default_rng([self.seed, 2, n])
            self._fields[n] = np.stack(
                [
                    synthesize_field(n, self.turbulence_spacing_m, self.integral_length_m, tr, rng)
                    for tr in (False, True, True)
                ]
            )
        return self._fields[n]

    def mesoscale_up_ms(self, t_s) -> np.ndarray:
        """Mesoscale upward air motion (m/s) at times ``t_s`` (s from the start)."""
        t = np.asarray(t_s, dtype=float)
        if self.mesoscale_w_rms_ms == 0.0 or not self.mesoscale_periods_s:
            return np.zeros(t.shape)
        amp = self.mesoscale_w_rms_ms * np.sqrt(2.0 / len(self.mesoscale_periods_s))
        return amp * sum(np.sin(2.0 * np.pi * t / p + ph) for p, ph in
                         zip(self.mesoscale_periods_s, self.mesoscale_phases_rad, strict=True))

    def turbulence_along_path(self, xi_m, h) -> np.ndarray:
        """Gusts (m/s) at along-air-path distances ``xi_m`` and heights ``h``, shape (N, 3).

        Components: along the air track (forward), across it (to starboard), and up.
        """
        xi = np.asarray(xi_m, dtype=float)
        field = self.turbulence_field(float(np.max(xi)) if xi.size else 1.0)
        grid = np.arange(field.shape[1]) * self.turbulence_spacing_m
        sigma = self.turbulence_sigma_ms(h)
        return np.stack([np.interp(xi, grid, f) * sigma for f in field], axis=-1)


def _or(value: float | None, default: float) -> float:
    """``value`` unless it is None."""
    return float(default if value is None else value)
