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

import math
from dataclasses import dataclass, field

import numpy as np

from .arrays import COLUMNWISE_MIN, amin, div_rows, mul_rows, row_norms2

_MINUS_PLUS = np.array([-1.0, 1.0])



@dataclass(frozen=True)
class DynamicLimits:
    """Per-UAV bounds, each (N,): speeds [m/s], max_turn_rate [rad/s] (inf = none),
    hover_speed [m/s] (0 = fixed-wing), max_accel [m/s^2] (inf = none).

    ``memo``: constants derived from these limits, computed once by the function that
    derives them and kept here under its own key (:func:`step_constants`: dt;
    ``testbed.fast.limits.kernel_constants``: ("kernel", dt))."""

    min_speed: np.ndarray
    max_speed: np.ndarray
    max_turn_rate: np.ndarray
    hover_speed: np.ndarray
    max_accel: np.ndarray
    memo: dict = field(default_factory=dict, init=False, repr=False, compare=False)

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


# the turn test's kinds of theta (per UAV), see _turn_clamped
TURN_ACUTE, TURN_OBTUSE, TURN_NEVER, TURN_ALWAYS = range(4)


@dataclass(frozen=True)
class _Turns:
    """The turn limit's constants of one (limits, dt): theta = max_turn_rate dt, its kind
    (TURN_*), tan theta (acute) or tan(pi - theta) (obtuse), cos theta and sin theta (the
    clamped turn's rotation)."""

    theta: np.ndarray
    kind: np.ndarray  # int64
    tan: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    all_acute: bool

    @classmethod
    def of(cls, theta: np.ndarray) -> "_Turns":
        with np.errstate(invalid="ignore"):
            kind = np.select([theta < 0.0, theta < 0.5 * np.pi, theta < np.pi],
                             [TURN_ALWAYS, TURN_ACUTE, TURN_OBTUSE], TURN_NEVER).astype(np.int64)
            finite = np.where(np.isfinite(theta), theta, 0.0)
            # acute: tan(theta); obtuse: tan(pi - theta), the room left to a U-turn
            arg = np.select([kind == TURN_ACUTE, kind == TURN_OBTUSE], [finite, np.pi - finite],
                            0.0)
            tan = np.where((kind == TURN_ACUTE) | (kind == TURN_OBTUSE), np.tan(arg), np.nan)
            return cls(theta, kind, tan, np.cos(finite), np.sin(finite),
                       bool(np.all(kind == TURN_ACUTE)))


def _turn_clamped(cross: np.ndarray, dot: np.ndarray, turns: _Turns) -> np.ndarray:
    """|atan2(cross, dot)| > theta (the heading change beyond the limit), without atan2.

    With cross = e x zc and dot = e . zc for the unit heading e: theta < pi/2:
    |cross| > dot tan(theta) where dot > 0, and every turn of pi/2 or more (dot <= 0);
    pi/2 <= theta < pi: within pi - theta of a U-turn, |cross| < -dot tan(pi - theta) where
    dot < 0; never for theta >= pi; always for theta < 0. (Tangents, not cosines: a cosine
    cannot resolve angles near 0 or pi.)
    Signed zeros as atan2's: zc = 0 with dot = -0 is a turn of pi (atan2(+-0, -0) = +-pi),
    with dot = +0 none. nan gives no clamp, as atan2's nan does.

    The decision is atan2's up to rounding (1e-16 of the angle for an acute theta) and the
    same in the compiled form: numpy's arctan2 and the C library's atan2 differ in the last
    bit on some inputs, which would move a turn at the limit.
    """
    back = np.signbit(dot)  # dot < 0, or -0: atan2(+-0, -0) = +-pi
    acute = np.where(dot > 0.0, np.abs(cross) > dot * turns.tan,
                     ((cross != 0.0) | back) & (dot <= 0.0) & (cross == cross))
    if turns.all_acute:
        return acute
    kind = turns.kind
    obtuse = ((dot < 0.0) & (np.abs(cross) < -dot * turns.tan)) \
        | ((cross == 0.0) & back & (dot == dot))
    always = (cross == cross) & (dot == dot)
    return np.select([kind == TURN_ACUTE, kind == TURN_OBTUSE, kind == TURN_ALWAYS],
                     [acute, obtuse, always], False)


def step_constants(lim: DynamicLimits, dt: float):
    """(the turn constants, turns never clamped, hover irrelevant, accel limited, the
    common theta's (cos, sin) or None, dt as a 0-d array) of one (limits, dt), computed
    once."""
    c = lim.memo.get(dt)
    if c is None:
        turns = _Turns.of(lim.max_turn_rate * dt)
        theta = turns.theta
        same = len(theta) > 0 and bool(np.all(theta == theta[0]))
        c = lim.memo[dt] = (
            turns,
            bool(np.all(turns.kind == TURN_NEVER)),  # |dpsi| <= pi: never beyond theta
            bool(np.all(lim.hover_speed <= 0.0)),  # speed >= hover_speed unless speed is nan
            bool(np.isfinite(lim.max_accel).any()),
            (float(turns.cos[0]), float(turns.sin[0])) if same else None,
            np.array(float(dt)),  # dt as a 0-d array (no scalar conversion per operation)
        )
    return c


def admissible(velocities: np.ndarray, u: np.ndarray, dt: float, lim: DynamicLimits,
               speed: np.ndarray | None = None, speed_min: float | None = None) -> Admissible:
    """Desired acceleration u (N, 2) -> admissible velocity and acceleration for one step.

    The heading change is atan2(e x zc, e . zc) from the current heading e (wrap-free),
    compared with theta without computing it (:func:`_turn_clamped`); a clamped turn
    rotates e by +-theta. A UAV at rest that may not hover
    keeps heading +x (atan2(0, 0) = 0). ``speed``, ``speed_min``: |velocities| per row and
    its minimum when the caller has them (the same values this function would compute).

    The operations are those of the component-wise form (ex = vx / s, ...), on (N, 2)
    arrays where each element is the same product, quotient or sum; the ``where`` guards
    are skipped when no row needs them (their result is then the unguarded value).
    ``testbed.fast.limits.admissible`` is its compiled form (the same bits).
    """
    turns, turn_free, hover_free, accel_limited, rot0, dt0 = step_constants(lim, dt)
    zc = velocities + u * dt0
    if speed is None:
        speed = np.sqrt(row_norms2(velocities))
        speed_min = None
    n = len(speed)
    if speed_min is None:
        speed_min = float(amin(speed)) if n else math.inf
    if speed_min > 0.0:  # every UAV moving (false for nan)
        e = div_rows(velocities, speed)
    else:
        moving = speed > 0.0
        safe = np.where(moving, speed, 1.0)
        e = np.empty((n, 2))
        e[:, 0] = np.where(moving, velocities[:, 0] / safe, 1.0)
        e[:, 1] = np.where(moving, velocities[:, 1] / safe, 0.0)
    ex, ey = e[:, 0], e[:, 1]
    if turn_free:
        heading_clamped = np.zeros(n, dtype=bool)
    else:
        straight = e * zc  # ex zc_x, ey zc_y
        if n < COLUMNWISE_MIN:
            crossed = e * zc[:, ::-1]  # ex zc_y, ey zc_x
            cross = crossed[:, 0] - crossed[:, 1]
        else:
            cross = ex * zc[:, 1] - ey * zc[:, 0]
    zn = np.sqrt(row_norms2(zc))
    if not turn_free:
        heading_clamped = _turn_clamped(cross, straight[:, 0] + straight[:, 1], turns)
        if not hover_free:
            heading_clamped &= speed >= lim.hover_speed
    zpos = zn > 0.0
    if np.count_nonzero(zpos) == n:
        h = div_rows(zc, zn)
    else:
        zsafe = np.where(zpos, zn, 1.0)
        h = np.empty((n, 2))
        h[:, 0] = np.where(zpos, zc[:, 0] / zsafe, ex)
        h[:, 1] = np.where(zpos, zc[:, 1] / zsafe, ey)
    if not turn_free and np.count_nonzero(heading_clamped):
        # e rotated by +-theta: [c ex - s ey, s ex + c ey], as [c ex, c ey] + [-(s ey), s ex]
        # (cos and sin of +-theta, the sign of the turn's: cos(theta), copysign(sin(theta),
        # cross), as cos is even and sin odd)
        idx = heading_clamped.nonzero()[0]
        if rot0 is not None:
            c = np.full(len(idx), rot0[0])
            s = np.copysign(rot0[1], cross[idx])
        else:
            c, s = turns.cos[idx], np.copysign(turns.sin[idx], cross[idx])
        ei = e.take(idx, axis=0)
        turned = ei * c[:, None]
        other = ei[:, ::-1] * s[:, None]
        other *= _MINUS_PLUS
        turned += other
        h[idx] = turned
    q = zc * h
    proj = q[:, 0] + q[:, 1]
    s_new = np.clip(proj, lim.min_speed, lim.max_speed)
    if accel_limited:
        s_new = np.clip(s_new, speed - lim.max_accel * dt, speed + lim.max_accel * dt)
    speed_clamped = s_new != proj
    vel = mul_rows(h, s_new)
    return Admissible(vel, (vel - velocities) / dt0, heading_clamped, speed_clamped)
