"""Optimal reciprocal collision avoidance (ORCA) as a velocity filter, and the ``orca`` law.

J. van den Berg, S. J. Guy, M. Lin, D. Manocha, "Reciprocal n-body collision avoidance",
Robotics Research (ISRR 2009), Springer Tracts in Advanced Robotics 70, 2011, pp. 3-19.

For UAV A and a neighbour B (relative position p = xi_B - xi_A, combined radius
R = r_A + r_B + margin, relative velocity w = zeta_A - zeta_B, the current velocities
standing for the optimisation velocities), the velocity obstacle of time horizon tau,

    VO = { w | exists t in [0, tau]: t w in disc(p, R) },

is a cone truncated by the disc (p / tau, R / tau). u is the smallest change of w that
puts it on the boundary of VO, n the outward normal there; each of the two takes half:

    ORCA_A|B = { v | (v - (zeta_A + u / 2)) . n >= 0 }.

The boundary point nearest w lies on the truncating arc when, from the disc's centre, w
points into the arc's sector (w' = w - p / tau: w' . p < 0 and (w' . p)^2 > R^2 |w'|^2),
otherwise on the leg on w's side of p (left when det(p, w') > 0), the lines through 0 at
+-asin(R / |p|) from p. UAVs already overlapping use the horizon dt (the control step) so
that they separate within one step. A static obstacle (disc c, R_o) is a neighbour that
does not move and takes no share: R = R_o + r_A + margin, u in full, horizon
``tau_obstacle`` (a circle is a velocity obstacle of its own, so this is exact for discs,
not ORCA's polygon edges). A moving obstacle (``state.obstacles``: where it is now, its
velocity v_o) is the same neighbour with w = zeta_A - v_o: it takes no share either.

The new velocity is the point of the intersection of the half-planes and the disc
|v| <= max_speed nearest the preferred velocity zeta + u_nom dt: a 2-D program solved
incrementally (each violated half-plane moves the optimum onto its line, a 1-D program
over the earlier ones: de Berg et al.'s randomised incremental method, here in the
neighbours' order). When the half-planes leave nothing, the 3-D program of the paper
(sec. 5.2) minimises the largest violation d over the velocities: solved the same way,
each half-plane that the current point violates by more than d restricting the others to
the set where they are violated no more than it, while the point moves as far into it as
the disc allows; the obstacles' half-planes stay hard. The acceleration that reaches the
new velocity in one control step, (v_new - zeta) / dt, is the filter's output; eq. (14)'s
limits apply after it (a turn they clamp is not ORCA's velocity).

Which summary keys apply: all the run's keys; none from the paper's V or switched weight
when the nominal law is not the paper's. Own implementation in plain Python floats per UAV
(the per-UAV program is short and sequential), half-planes built with numpy.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.spatial import uav_pairs
from .base import ChoiceError, ControlOutput, ObstacleSource, as_output

EPS = 1e-12  # parallel lines, degenerate discs


# ----------------------------------------------------------------- half-planes
def orca_planes(p, w, v_a, radius, tau, dt, share):
    """ORCA half-planes (points q (P, 2), unit normals n (P, 2)): {v : (v - q) . n >= 0}.

    p: (P, 2) neighbour minus own position; w: (P, 2) own minus neighbour velocity; v_a:
    (P, 2) own velocity; radius (P,) combined; tau: horizon [s]; dt: horizon for pairs
    already overlapping; share: 0.5 (reciprocal) or 1.0 (static obstacle)."""
    p, w = np.asarray(p, float).reshape(-1, 2), np.asarray(w, float).reshape(-1, 2)
    r = np.asarray(radius, float)
    px, py, wx, wy = p[:, 0], p[:, 1], w[:, 0], w[:, 1]
    d2 = px * px + py * py
    apart = d2 > r * r
    with np.errstate(invalid="ignore", divide="ignore"):
        # the disc of the horizon: (p / tau, r / tau) apart, (p / dt, r / dt) overlapping
        h = np.where(apart, tau, dt)
        cx, cy = wx - px / h, wy - py / h
        c2 = cx * cx + cy * cy
        c = np.sqrt(c2)
        dot = cx * px + cy * py
        arc = ~apart | ((dot < 0.0) & (dot * dot > r * r * c2))
        dd = np.sqrt(d2)
        degenerate = c < EPS  # w at the disc's centre: leave straight away from B
        away_x = np.where(dd > EPS, -px / np.where(dd > EPS, dd, 1.0), -1.0)
        away_y = np.where(dd > EPS, -py / np.where(dd > EPS, dd, 1.0), 0.0)
        cs = np.where(degenerate, 1.0, c)
        anx = np.where(degenerate, away_x, cx / cs)
        any_ = np.where(degenerate, away_y, cy / cs)
        amag = r / h - c
        # legs: p turned by +-asin(r/|p|); the outward normal on the cone's outer side
        leg = np.sqrt(np.where(apart, d2 - r * r, 0.0))
        d2s = np.where(apart, d2, 1.0)
        left = px * cy - py * cx > 0.0
        dx = np.where(left, px * leg - py * r, px * leg + py * r) / d2s
        dy = np.where(left, px * r + py * leg, -px * r + py * leg) / d2s
        lnx, lny = np.where(left, -dy, dy), np.where(left, dx, -dx)
        sproj = wx * dx + wy * dy
        lmag = (sproj * dx - wx) * lnx + (sproj * dy - wy) * lny  # u . n, u along n
    nrm = np.stack([np.where(arc, anx, lnx), np.where(arc, any_, lny)], axis=1)
    mag = np.where(arc, amag, lmag)
    return np.asarray(v_a, float).reshape(-1, 2) + (share * mag)[:, None] * nrm, nrm


# ----------------------------------------------------------------- the programs
def _on_line(lines, k, vmax, target, direction: bool):
    """The best point on line k, {q_k + s d_k}, d_k = (n_y, -n_x), within the disc and the
    half-planes before k: nearest ``target`` (direction False) or farthest along the
    vector ``target`` (True). None when empty."""
    qx, qy, nx, ny = lines[k]
    dx, dy = ny, -nx
    b = qx * dx + qy * dy
    disc = b * b + vmax * vmax - (qx * qx + qy * qy)
    if disc < 0.0:
        return None
    root = math.sqrt(disc)
    lo, hi = -b - root, -b + root
    for j in range(k):
        ax, ay, mx, my = lines[j]
        den = dx * mx + dy * my  # s den >= (q_j - q_k) . n_j
        num = (ax - qx) * mx + (ay - qy) * my
        if abs(den) <= EPS:
            if num > EPS:  # parallel and q_k outside j
                return None
            continue
        s = num / den
        if den > 0.0:
            lo = max(lo, s)
        else:
            hi = min(hi, s)
        if lo > hi:
            return None
    tx, ty = target
    if direction:
        s = hi if tx * dx + ty * dy > 0.0 else lo
    else:
        s = min(max((tx - qx) * dx + (ty - qy) * dy, lo), hi)
    return qx + s * dx, qy + s * dy


def _program_2d(lines, vmax, target, direction: bool = False):
    """(v, index of the first half-plane that leaves nothing, or len(lines))."""
    tx, ty = target
    if direction:  # target is a unit vector: the farthest point of the disc along it
        vx, vy = tx * vmax, ty * vmax
    else:
        t2 = tx * tx + ty * ty
        if t2 > vmax * vmax:
            sc = vmax / math.sqrt(t2)
            vx, vy = tx * sc, ty * sc
        else:
            vx, vy = tx, ty
    for k, (qx, qy, nx, ny) in enumerate(lines):
        if (vx - qx) * nx + (vy - qy) * ny < 0.0:
            best = _on_line(lines, k, vmax, target, direction)
            if best is None:
                return (vx, vy), k
            vx, vy = best
    return (vx, vy), len(lines)


def _program_3d(lines, n_hard, start, vmax, v):
    """Minimise the largest violation of lines[n_hard:] (the first n_hard stay hard)."""
    vx, vy = v
    dist = 0.0
    for i in range(start, len(lines)):
        qx, qy, nx, ny = lines[i]
        if (qx - vx) * nx + (qy - vy) * ny <= dist:
            continue
        proj = list(lines[:n_hard])
        for j in range(n_hard, i):
            ax, ay, mx, my = lines[j]
            # violation of j <= violation of i: v . (n_j - n_i) >= q_j . n_j - q_i . n_i
            cx, cy = mx - nx, my - ny
            c = math.hypot(cx, cy)
            if c <= EPS:
                continue  # the same direction: j never exceeds i where i is the larger
            rhs = (ax * mx + ay * my) - (qx * nx + qy * ny)
            cx, cy = cx / c, cy / c
            rhs /= c
            proj.append((rhs * cx, rhs * cy, cx, cy))
        cand, fail = _program_2d(proj, vmax, (nx, ny), direction=True)
        if fail == len(proj):
            vx, vy = cand
        dist = (qx - vx) * nx + (qy - vy) * ny
    return vx, vy


def new_velocity(q, n, v_pref, vmax, n_hard: int = 0):
    """ORCA's velocity: nearest v_pref in {|v| <= vmax} and every half-plane (q, n); the
    3-D program when that set is empty. Returns (v (2,), feasible)."""
    lines = [(float(a), float(b), float(c), float(d)) for (a, b), (c, d) in zip(q, n)]
    target = (float(v_pref[0]), float(v_pref[1]))
    v, fail = _program_2d(lines, float(vmax), target)
    if fail == len(lines):
        return np.array(v), True
    hard = n_hard if fail >= n_hard else 0  # the obstacles alone leave nothing: relax all
    return np.array(_program_3d(lines, hard, fail, float(vmax), v)), False


# ----------------------------------------------------------------- the filter
class ORCAFilter:
    """``filter(state, t, u_nominal) -> ControlOutput``: the ORCA velocity of each UAV with
    the preferred velocity zeta + u_nominal dt, as the acceleration (v_new - zeta) / dt.
    ``infeasible_steps``: steps where some UAV needed the 3-D program; ``last_planes``:
    per UAV, the (q, n, hard count) of the last step (for tests)."""

    def __init__(self, scenario, *, tau: float, tau_obstacle: float, margin: float,
                 max_neighbours: int = 10, neighbor_dist: float | None = None):
        self.tau, self.tau_obstacle, self.margin = tau, tau_obstacle, margin
        self.neighbor_dist = neighbor_dist
        self.max_neighbours = max_neighbours
        self.dt = scenario.dt
        self.n = scenario.n_uavs
        self.radii = scenario.radii
        self.max_speed = np.array([u.max_speed for u in scenario.uavs], dtype=float)
        self.source = ObstacleSource(scenario.obstacle_centers, scenario.obstacle_radii)
        self.obstacles = self.source.index
        self.infeasible_steps = 0
        self.last_planes: list = []

    def summary(self) -> dict:
        return {"filter_infeasible_steps": self.infeasible_steps}

    def planes(self, x, v):
        """Per UAV: (q (K, 2), n (K, 2), number of obstacle planes, which come first)."""
        n, vmax = self.n, float(self.max_speed.max()) if self.n else 0.0
        owners, qs, ns = [], [], []
        hard = np.zeros(n, dtype=np.intp)
        speed = np.sqrt((v * v).sum(axis=1))
        if len(self.obstacles):
            # what a UAV can reach within tau_obstacle at its top speed, or touches
            reach = self.tau_obstacle * np.maximum(speed, self.max_speed) + self.radii \
                + self.margin
            oi, ok = self.obstacles.near(x, reach)
            if len(oi):
                p = self.obstacles.centers[ok] - x[oi]
                r = self.obstacles.radii[ok] + self.radii[oi] + self.margin
                moving = self.source.velocities  # (a moving disc: the relative velocity)
                w = v[oi] if moving is None else v[oi] - moving[ok]
                q, nrm = orca_planes(p, w, v[oi], r, self.tau_obstacle, self.dt, 1.0)
                owners.append(oi)
                qs.append(q)
                ns.append(nrm)
                hard = np.bincount(oi, minlength=n)
        if n > 1:
            reach = self.neighbor_dist
            if reach is None:  # what two UAVs can close within tau, or touch
                reach = self.tau * 2.0 * max(vmax, float(speed.max())) \
                    + 2.0 * float(self.radii.max()) + self.margin
            pi, pj = uav_pairs(x, reach)
            if len(pi):
                a = np.concatenate([pi, pj])
                b = np.concatenate([pj, pi])
                if self.max_neighbours:  # each UAV's nearest max_neighbours only
                    d2 = ((x[b] - x[a]) ** 2).sum(axis=1)
                    order = np.lexsort((b, d2, a))  # by owner, then distance
                    a, b = a[order], b[order]
                    first = np.searchsorted(a, a)  # the owner's first row
                    near = np.arange(len(a)) - first < self.max_neighbours
                    a, b = a[near], b[near]
                p = x[b] - x[a]
                r = self.radii[a] + self.radii[b] + self.margin
                q, nrm = orca_planes(p, v[a] - v[b], v[a], r, self.tau, self.dt, 0.5)
                owners.append(a)
                qs.append(q)
                ns.append(nrm)
        if not owners:
            e = np.zeros((0, 2))
            return [(e, e, 0)] * n
        own = np.concatenate(owners)
        q, nrm = np.concatenate(qs), np.concatenate(ns)
        # a half-plane that holds the whole disc |v| <= max_speed (q . n <= -max_speed)
        # cannot change the answer: left out
        keep = (q * nrm).sum(axis=1) > -self.max_speed[own]
        obstacle_rows = np.arange(len(own)) < int(hard.sum())  # the obstacles' come first
        hard = np.bincount(own[keep & obstacle_rows], minlength=n)
        own, q, nrm = own[keep], q[keep], nrm[keep]
        order = np.argsort(own, kind="stable")  # per UAV: obstacles first, then by neighbour
        q, nrm = q[order], nrm[order]
        cuts = np.searchsorted(own[order], np.arange(1, n))
        return [(qq, nn, int(h)) for qq, nn, h in
                zip(np.split(q, cuts), np.split(nrm, cuts), hard)]

    def __call__(self, state, t: float, u_nominal) -> ControlOutput:
        x, v = state.positions, state.velocities
        u_nom = as_output(u_nominal, self.n, "the nominal controller").u
        self.obstacles = self.source.at(state)  # where the obstacles are now
        planes = self.planes(x, v)
        self.last_planes = planes
        pref = v + u_nom * self.dt
        new = pref.copy()
        all_ok = True
        for i, (q, nrm, hard) in enumerate(planes):
            if len(q) == 0:
                s = math.hypot(*pref[i])
                if s > self.max_speed[i]:
                    new[i] = pref[i] * (self.max_speed[i] / s)
                continue
            new[i], ok = new_velocity(q, nrm, pref[i], self.max_speed[i], hard)
            all_ok &= ok
        if not all_ok:
            self.infeasible_steps += 1
        u = (new - v) / self.dt
        return ControlOutput(u=u, terms={"filter": u - u_nom})


def make_filter(scenario, *, tau: float = 2.0, tau_obstacle: float = 2.0,
                margin: float = 0.1, max_neighbours: int = 10,
                neighbor_dist: float | None = None) -> ORCAFilter:
    """The ``orca`` filter. Parameters ([controller.filter_params]): tau [s], the time
    horizon of the UAV-UAV velocity obstacles; tau_obstacle [s], the obstacles'; margin
    [m] added to every combined radius; max_neighbours, the nearest UAVs each UAV takes
    half-planes from (0: every UAV within reach; obstacles always count); neighbor_dist
    [m] > 0, the centre distance within which another UAV is a neighbour (RVO2's
    neighborDist; default, per step, 2 tau max(v_max, fastest speed) + 2 r_max + margin:
    every UAV the pair could close on within tau)."""
    return _make_filter(scenario, "controller.filter_params", tau, tau_obstacle, margin,
                        max_neighbours, neighbor_dist)


def _make_filter(scenario, field, tau, tau_obstacle, margin, max_neighbours,
                 neighbor_dist=None) -> ORCAFilter:
    """:func:`make_filter`, its refusals naming ``field``."""
    from .apf import checked

    if not isinstance(max_neighbours, int) or isinstance(max_neighbours, bool) \
            or max_neighbours < 0:
        raise ChoiceError(f"{field}.max_neighbours",
                          f"must be an integer >= 0, got {max_neighbours!r}")

    return ORCAFilter(scenario, tau=checked(f"{field}.tau", tau, 0.0, True),
                      tau_obstacle=checked(f"{field}.tau_obstacle", tau_obstacle, 0.0, True),
                      margin=checked(f"{field}.margin", margin, 0.0),
                      max_neighbours=max_neighbours,
                      neighbor_dist=None if neighbor_dist is None else
                      checked(f"{field}.neighbor_dist", neighbor_dist, 0.0, True))


def make(scenario, *, k1: float | None = None, k3: float | None = None,
         kv: float | None = None, epsilon: float | None = None, tau: float = 2.0,
         tau_obstacle: float = 2.0, margin: float = 0.1, max_neighbours: int = 10,
         neighbor_dist: float | None = None):
    """The ``orca`` controller: the nominal consensus + attraction + damping law (the
    paper's terms with k2 = k4 = 0; k1, k3, kv, epsilon default to [protocol]'s) whose
    preferred velocity ORCA filters (tau, tau_obstacle, margin, max_neighbours,
    neighbor_dist as in :func:`make_filter`)."""
    from .apf import FieldLaw, gains
    from .cbf import FilteredLaw

    nominal = FieldLaw(scenario, **gains(scenario, k1=k1, k3=k3, kv=kv, epsilon=epsilon,
                                         k2=0.0, k4=0.0))
    return FilteredLaw(nominal, _make_filter(scenario, "controller.params", tau, tau_obstacle,
                                             margin, max_neighbours, neighbor_dist))
