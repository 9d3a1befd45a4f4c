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
    """Desired acceleration u (N, 2) -> admissible velocity and acceleration for one step."""
    zc = velocities + u * dt
    speed = np.sqrt(np.einsum("ij,ij->i", velocities, velocities))
    psi = np.arctan2(velocities[:, 1], velocities[:, 0])
    psi_c = np.arctan2(zc[:, 1], zc[:, 0])
    theta = lim.max_turn_rate * dt
    dpsi = wrap_angle(psi_c - psi)
    free = speed < lim.hover_speed
    dpsi_clamped = np.clip(dpsi, -theta, theta)
    heading_clamped = ~free & (dpsi_clamped != dpsi)
    psi_new = np.where(free, psi_c, psi + dpsi_clamped)
    c, s = np.cos(psi_new), np.sin(psi_new)
    proj = zc[:, 0] * c + zc[:, 1] * s
    s_new = np.clip(proj, lim.min_speed, lim.max_speed)
    s_new = np.clip(s_new, speed - lim.max_accel * dt, speed + lim.max_accel * dt)
    speed_clamped = s_new != proj
    vel = np.stack([s_new * c, s_new * s], axis=1)
    return Admissible(vel, (vel - velocities) / dt, heading_clamped, speed_clamped)
