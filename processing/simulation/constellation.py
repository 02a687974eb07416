"""A simple GPS constellation: satellite geometry as seen from the aircraft.

Thirty-two satellites on circular orbits (radius 26 559.7 km, inclination 55 deg, six planes
60 deg apart, five or six per plane, like today's GPS space segment with its spares) give
8-12 satellites above 10 deg at low and mid latitudes, moving across the sky at the real
rates (a few tenths of a degree per minute).  The seed rotates the whole constellation and
assigns PRNs, so flights with different seeds see different skies; the same seed and time
always give the same sky.

Wing masking: an antenna on a wing tip sees nothing below its own ground plane.  A satellite is
lost by a board when its elevation above the local wing plane (dihedral included, the wing
rolling with the aircraft) falls below ``wing_mask_deg``; this is what costs satellites in
banked turns.
"""

from __future__ import annotations

import numpy as np

from processing import frames

GM_EARTH_M3S2 = 3.986004418e14
ORBIT_RADIUS_M = 26_559_700.0
INCLINATION_RAD = np.deg2rad(55.0)
N_PLANES = 6
SLOTS_PER_PLANE = (6, 5, 6, 5, 5, 5)


def geodetic_to_ecef(lat_rad, lon_rad, height_m) -> np.ndarray:
    """WGS-84 geodetic coordinates to ECEF metres, shape (..., 3)."""
    _, n = frames.radii_of_curvature(lat_rad)
    h = np.asarray(height_m, dtype=float)
    cl, sl = np.cos(lat_rad), np.sin(lat_rad)
    out = np.empty(np.broadcast(cl, h).shape + (3,))
    out[..., 0] = (n + h) * cl * np.cos(lon_rad)
    out[..., 1] = (n + h) * cl * np.sin(lon_rad)
    out[..., 2] = (n * (1.0 - frames.WGS84_E2) + h) * sl
    return out


def ned_to_ecef_matrix(lat_rad, lon_rad) -> np.ndarray:
    """C_en: rotates NED vectors at (lat, lon) into ECEF, shape (..., 3, 3)."""
    cl, sl = np.cos(lat_rad), np.sin(lat_rad)
    co, so = np.cos(lon_rad), np.sin(lon_rad)
    c = np.empty(np.broadcast(cl, co).shape + (3, 3))
    c[..., 0, 0] = -sl * co
    c[..., 1, 0] = -sl * so
    c[..., 2, 0] = cl
    c[..., 0, 1] = -so
    c[..., 1, 1] = co
    c[..., 2, 1] = 0.0
    c[..., 0, 2] = -cl * co
    c[..., 1, 2] = -cl * so
    c[..., 2, 2] = -sl
    return c


class Constellation:
    """Circular-orbit GPS constellation, deterministic from ``seed``."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng([int(seed), 0x6D5])
        per_plane = np.array(SLOTS_PER_PLANE)
        n_sat = int(per_plane.sum())
        plane = np.repeat(np.arange(N_PLANES), per_plane)
        slot = np.concatenate([np.arange(n) for n in per_plane])
        # Slots are phased between neighbouring planes as in a Walker pattern; slightly
        # uneven spacing keeps the sky from looking machine-made.
        self.raan_rad = np.deg2rad(plane * 60.0 + rng.uniform(0.0, 60.0))
        self.u0_rad = np.deg2rad(
            slot * 360.0 / per_plane[plane]
            + plane * 12.0
            + rng.uniform(0.0, 360.0)
            + rng.normal(0.0, 4.0, n_sat)
        )
        self.prn = np.sort(rng.choice(np.arange(1, 33), size=n_sat, replace=False))
        self.mean_motion_rads = np.sqrt(GM_EARTH_M3S2 / ORBIT_RADIUS_M**3)

    def positions_ecef(self, gps_time_s) -> np.ndarray:
        """Satellite ECEF positions (m), shape (T, S, 3) for times of shape (T,)."""
        t = np.asarray(gps_time_s, dtype=float)[:, None]
        # Reduce the time to the week so the angles keep full precision.
        tw = np.mod(t, frames.SECONDS_PER_WEEK)
        u = self.u0_rad[None, :] + self.mean_motion_rads * tw
        omega = self.raan_rad[None, :] - frames.EARTH_RATE_RADS * tw
        cu, su = np.cos(u), np.sin(u)
        co, so = np.cos(omega), np.sin(omega)
        ci, si = np.cos(INCLINATION_RAD), np.sin(INCLINATION_RAD)
        out = np.empty(u.shape + (3,))
        out[..., 0] = ORBIT_RADIUS_M * (cu * co - su * ci * so)
        out[..., 1] = ORBIT_RADIUS_M * (cu * so + su * ci * co)
        out[..., 2] = ORBIT_RADIUS_M * su * si
        return out


def line_of_sight(sat_ecef: np.ndarray, rx_ecef: np.ndarray, lat_rad, lon_rad):
    """Unit vectors aircraft->satellite in NED, elevation and azimuth (rad), range (m).

    ``sat_ecef`` (T, S, 3), ``rx_ecef`` (T, 3), ``lat/lon`` (T,).
    """
    delta = sat_ecef - rx_ecef[:, None, :]
    rng_m = np.linalg.norm(delta, axis=-1)
    c_en = ned_to_ecef_matrix(lat_rad, lon_rad)
    los_ned = np.einsum("tji,tsj->tsi", c_en, delta) / rng_m[..., None]
    elevation = np.arcsin(np.clip(-los_ned[..., 2], -1.0, 1.0))
    azimuth = np.mod(np.arctan2(los_ned[..., 1], los_ned[..., 0]), 2.0 * np.pi)
    return los_ned, elevation, azimuth, rng_m


def elevation_above_plane(los_ned: np.ndarray, up_normal_ned: np.ndarray) -> np.ndarray:
    """Elevation (rad) of each line of sight above a plane with unit normal ``up_normal_ned``.

    ``los_ned`` (T, S, 3), ``up_normal_ned`` (T, 3) pointing away from the structure.
    """
    s = np.einsum("tsi,ti->ts", los_ned, up_normal_ned)
    return np.arcsin(np.clip(s, -1.0, 1.0))


def wing_up_normals_body(dihedral_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals of the port and starboard wing planes, pointing up (body axes).

    The starboard wing rises outboard by the dihedral, so its upper normal leans inboard
    (towards -y); mirror for the port wing.  The same normals carry the flexure (Eq. 44).
    """
    g = np.deg2rad(dihedral_deg)
    port = np.array([0.0, np.sin(g), -np.cos(g)])
    starboard = np.array([0.0, -np.sin(g), -np.cos(g)])
    return port, starboard


def tracked_mask(
    elevation_rad: np.ndarray, wing_elevation_rad: np.ndarray, mask_deg: float, wing_mask_deg: float
) -> np.ndarray:
    """Satellites a board reports: above the elevation mask and not hidden by its wing."""
    return (elevation_rad >= np.deg2rad(mask_deg)) & (
        wing_elevation_rad >= np.deg2rad(wing_mask_deg)
    )
