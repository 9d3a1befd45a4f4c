"""Heading-rate and speed constraints, eq. (14) and Remark 1, as protocol.md orders them.

For each UAV, each control step of length dt:
1. candidate velocity zc = zeta + u dt;
2. below ``hover_speed`` the heading is free (psi+ = angle(zc)); otherwise
   dpsi = wrap(angle(zc) - psi) is clamped to [-theta, theta], theta = max_turn_rate dt.
   (The paper clamps toward "the direction of the resultant force"; for a double
   integrator a pure braking force would then command a U-turn, so the candidate
   velocity is used.)
3. s+ = clamp(zc . [cos psi+, sin psi+], min_speed, max_speed), and |s+ - s| <= max_accel dt
   when max_accel is set;
4. zeta+ = s+ [cos psi+, sin psi+].
Pure numpy; per-UAV bounds are arrays so mixed fleets work.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DynamicLimits:
    """Per-UAV bounds, each (N,): speeds [m/s], max_turn_rate [rad/s] (inf = none),
    hover_speed [m/s] (0 = fixed-wing), max_accel [m/s^2] (inf = none)."""

    min_speed: np.ndarray
    max_speed: np.ndarray
    max_turn_rate: np.ndarray
    hover_speed: np.ndarray
    max_accel: np.ndarray

    @classmethod
    def from_uavs(cls, uavs) -> "DynamicLimits":
        def arr(name, none=np.inf):
            return np.array([none if getattr(u, name) is None else getattr(u, name) for u in uavs],
                            dtype=float)
        return cls(arr("min_speed"), arr("max_speed"), arr("max_turn_rate"),
                   arr("hover_speed"), arr("max_accel"))


@dataclass(frozen=True)
class Admissible:
    """Result of :func:`admissible`. velocity: (N, 2) zeta+ [m/s]; accel: (N, 2)
    (zeta+ - zeta)/dt [m/s^2]; heading_clamped, speed_clamped: (N,) bool."""

    velocity: np.ndarray
    accel: np.ndarray
    heading_clamped: np.ndarray
    speed_clamped: np.ndarray


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def admissible(velocities: np.ndarray, u: np.ndarray, dt: float, lim: DynamicLimits) -> Admissible:
    """Desired acceleration u (N, 2) -> admissible velocity and acceleration for one step.

    The heading change is measured as atan2(e x zc, e . zc) from the current heading e
    (wrap-free); a clamped turn rotates e by +-theta. A UAV at rest that may not hover
    keeps heading +x (atan2(0, 0) = 0).
    """
    zc = velocities + u * dt
    speed = np.sqrt(np.einsum("ij,ij->i", velocities, velocities))
    moving = speed > 0.0
    safe = np.where(moving, speed, 1.0)
    ex = np.where(moving, velocities[:, 0] / safe, 1.0)
    ey = np.where(moving, velocities[:, 1] / safe, 0.0)
    dpsi = np.arctan2(ex * zc[:, 1] - ey * zc[:, 0], ex * zc[:, 0] + ey * zc[:, 1])
    theta = lim.max_turn_rate * dt
    heading_clamped = (speed >= lim.hover_speed) & (np.abs(dpsi) > theta)
    zn = np.sqrt(np.einsum("ij,ij->i", zc, zc))
    zsafe = np.where(zn > 0.0, zn, 1.0)
    hx = np.where(zn > 0.0, zc[:, 0] / zsafe, ex)
    hy = np.where(zn > 0.0, zc[:, 1] / zsafe, ey)
    if heading_clamped.any():
        idx = np.nonzero(heading_clamped)[0]
        th = np.copysign(theta[idx], dpsi[idx])
        c, s = np.cos(th), np.sin(th)
        hx[idx] = c * ex[idx] - s * ey[idx]
        hy[idx] = s * ex[idx] + c * ey[idx]
    proj = zc[:, 0] * hx + zc[:, 1] * hy
    s_new = np.clip(proj, lim.min_speed, lim.max_speed)
    if np.isfinite(lim.max_accel).any():
        s_new = np.clip(s_new, speed - lim.max_accel * dt, speed + lim.max_accel * dt)
    speed_clamped = s_new != proj
    vel = np.stack([s_new * hx, s_new * hy], axis=1)
    return Admissible(vel, (vel - velocities) / dt, heading_clamped, speed_clamped)
