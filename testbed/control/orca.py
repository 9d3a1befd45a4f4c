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
that they separate within one step. An obstacle (disc c, R_o, where ``state.obstacles``
has it now, moving at v_o) is a neighbour that takes no share: R = R_o + r_A + margin,
w = zeta_A - v_o, u in full, horizon ``tau_obstacle`` (exact for discs, velocity
obstacles of their own, not ORCA's polygon edges).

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

With [sensing] (``testbed.core.sensing``): an obstacle or UAV beyond the range (true
surface or centre distance) gives no half-plane; the others are seen at the sensed
relative position (the reach tests and the planes use it), velocities exact.

Which summary keys apply: all the run's keys; none from the paper's V or switched weight
when the nominal law is not the paper's. Own implementation, loops over the UAVs, their
obstacles and neighbours, compiled (:mod:`testbed.core.jit`): :func:`orca_velocities` gives
the swarm's new velocities in one call. Its numpy reference: tests/reference/orca.py.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.jit import law
from ..core.sensing import beyond, law_args, obstacle_seen, pair_seen, step_of
from .base import ChoiceError, ControlOutput, ObstacleSource, as_output

EPS = 1e-12  # parallel lines, degenerate discs


# ----------------------------------------------------------------- half-planes
@law(inline=True)
def _plane(px, py, wx, wy, vax, vay, r, tau, dt, share, vmax, line) -> bool:
    """The half-plane ORCA_A|B = {v : (v - q) . n >= 0} of one neighbour, written into
    ``line`` = (q_x, q_y, n_x, n_y). p: neighbour minus own position [m]; w: own minus
    neighbour velocity [m/s]; va: own velocity [m/s]; r: combined radius [m]; tau: the
    horizon [s]; dt: the horizon of a pair already overlapping [s]; share: 0.5 (reciprocal)
    or 1.0 (an obstacle takes none). Returns whether it cuts the disc |v| <= vmax
    (q . n > -vmax): one that holds the whole disc cannot change the answer."""
    d2 = px * px + py * py
    apart = d2 > r * r
    h = tau if apart else dt  # VO truncated by the disc (p / h, r / h)
    cx, cy = wx - px / h, wy - py / h  # w' = w - p / h
    c2 = cx * cx + cy * cy
    c = math.sqrt(c2)
    dot = cx * px + cy * py
    if not apart or (dot < 0.0 and dot * dot > r * r * c2):  # nearest point on the arc
        if c < EPS:  # w at the disc's centre: leave straight away from B
            dd = math.sqrt(d2)
            nx, ny = (-px / dd, -py / dd) if dd > EPS else (-1.0, 0.0)
        else:
            nx, ny = cx / c, cy / c
        mag = r / h - c  # u . n
    else:  # on the leg on w's side: p turned by +-asin(r / |p|), the outward normal
        leg = math.sqrt(d2 - r * r)
        if px * cy - py * cx > 0.0:  # the left leg
            dx, dy = (px * leg - py * r) / d2, (px * r + py * leg) / d2
            nx, ny = -dy, dx
        else:
            dx, dy = (px * leg + py * r) / d2, (-px * r + py * leg) / d2
            nx, ny = dy, -dx
        s = wx * dx + wy * dy  # w projected on the leg
        mag = (s * dx - wx) * nx + (s * dy - wy) * ny  # u . n
    line[0], line[1] = vax + share * mag * nx, vay + share * mag * ny  # q = v_A + share u
    line[2], line[3] = nx, ny
    return line[0] * nx + line[1] * ny > -vmax


@law(inline=True)
def _nearest(x, i, reach2, srange, nb, nd2) -> int:
    """The UAVs j != i with |x_j - x_i|^2 <= reach2 and within the sensing range
    |x_j - x_i| <= srange [m], nearest first (ties: the lower index), at most len(nb)
    (RVO2's rule): their count; indices in nb, squared distances in nd2."""
    cap, cnt = len(nb), 0
    if cap == 0:
        return 0
    for j in range(len(x)):
        dx, dy = x[j, 0] - x[i, 0], x[j, 1] - x[i, 1]
        d2 = dx * dx + dy * dy
        if j == i or not d2 <= reach2 or (cnt == cap and d2 >= nd2[cap - 1]) \
                or beyond(d2, 0.0, srange):
            continue
        k = min(cnt, cap - 1)
        while k > 0 and nd2[k - 1] > d2:  # after every one as near as j
            nb[k], nd2[k] = nb[k - 1], nd2[k - 1]
            k -= 1
        nb[k], nd2[k] = j, d2
        cnt = min(cnt + 1, cap)
    return cnt


# ----------------------------------------------------------------- the programs
@law(inline=True)
def _on_line(lines, k, vmax, tx, ty, direction):
    """The best point on line k, {q_k + s d_k}, d_k = (n_y, -n_x), within the disc and the
    half-planes before k: nearest (tx, ty) (direction False) or farthest along the vector
    (tx, ty) (True). (found, v_x, v_y)."""
    qx, qy, nx, ny = lines[k, 0], lines[k, 1], lines[k, 2], lines[k, 3]
    dx, dy = ny, -nx
    b = qx * dx + qy * dy
    disc = b * b + vmax * vmax - (qx * qx + qy * qy)
    if disc < 0.0:
        return False, 0.0, 0.0
    root = math.sqrt(disc)
    lo, hi = -b - root, -b + root
    for j in range(k):
        mx, my = lines[j, 2], lines[j, 3]
        den = dx * mx + dy * my  # s den >= (q_j - q_k) . n_j
        num = (lines[j, 0] - qx) * mx + (lines[j, 1] - qy) * my
        if abs(den) <= EPS:
            if num > EPS:  # parallel and q_k outside j
                return False, 0.0, 0.0
            continue
        s = num / den
        if den > 0.0:
            lo = max(lo, s)
        else:
            hi = min(hi, s)
        if lo > hi:
            return False, 0.0, 0.0
    if direction:
        s = hi if tx * dx + ty * dy > 0.0 else lo
    else:
        s = min(max((tx - qx) * dx + (ty - qy) * dy, lo), hi)
    return True, qx + s * dx, qy + s * dy


@law
def _program_2d(lines, count, vmax, tx, ty, direction):
    """The 2-D program over lines[:count] and the disc |v| <= vmax, solved incrementally:
    (v_x, v_y, index of the first half-plane that leaves nothing, or count)."""
    if direction:  # (tx, ty) a unit vector: the farthest point of the disc along it
        vx, vy = tx * vmax, ty * vmax
    else:
        t2 = tx * tx + ty * ty
        if t2 > vmax * vmax:
            sc = vmax / math.sqrt(t2)
            vx, vy = tx * sc, ty * sc
        else:
            vx, vy = tx, ty
    for k in range(count):
        if (vx - lines[k, 0]) * lines[k, 2] + (vy - lines[k, 1]) * lines[k, 3] < 0.0:
            found, bx, by = _on_line(lines, k, vmax, tx, ty, direction)
            if not found:
                return vx, vy, k
            vx, vy = bx, by
    return vx, vy, count


@law
def _program_3d(lines, count, n_hard, start, vmax, vx, vy, proj):
    """The 3-D program (sec. 5.2): minimise the largest violation d of lines[n_hard:count]
    (the first n_hard stay hard), from the half-plane ``start`` on; ``proj`` a scratch
    (count, 4). (v_x, v_y)."""
    dist = 0.0
    for i in range(start, count):
        qx, qy, nx, ny = lines[i, 0], lines[i, 1], lines[i, 2], lines[i, 3]
        if (qx - vx) * nx + (qy - vy) * ny <= dist:
            continue
        proj[:n_hard] = lines[:n_hard]
        m = n_hard
        for j in range(n_hard, i):
            ax, ay, mx, my = lines[j, 0], lines[j, 1], lines[j, 2], lines[j, 3]
            # violation of j <= violation of i: v . (n_j - n_i) >= q_j . n_j - q_i . n_i
            cx, cy = mx - nx, my - ny
            c = math.hypot(cx, cy)
            if c <= EPS:
                continue  # the same direction: j never exceeds i where i is the larger
            rhs = ((ax * mx + ay * my) - (qx * nx + qy * ny)) / c
            cx, cy = cx / c, cy / c
            proj[m, 0], proj[m, 1], proj[m, 2], proj[m, 3] = rhs * cx, rhs * cy, cx, cy
            m += 1
        bx, by, fail = _program_2d(proj, m, vmax, nx, ny, True)
        if fail == m:
            vx, vy = bx, by
        dist = (qx - vx) * nx + (qy - vy) * ny
    return vx, vy


@law
def new_velocity(lines, count, n_hard, vmax, tx, ty, proj):
    """ORCA's velocity: nearest (tx, ty) in {|v| <= vmax} and every half-plane of
    lines[:count]; the 3-D program when that set is empty. (v_x, v_y, feasible)."""
    vx, vy, fail = _program_2d(lines, count, vmax, tx, ty, False)
    if fail == count:
        return vx, vy, True
    hard = n_hard if fail >= n_hard else 0  # the obstacles alone leave nothing: relax all
    vx, vy = _program_3d(lines, count, hard, fail, vmax, vx, vy, proj)
    return vx, vy, False


# ----------------------------------------------------------------- the swarm
@law
def orca_velocities(x, v, pref, radii, vmax, centres, oradii, ovel, tau, tau_obstacle, dt,
                    margin, neighbor_dist, seed, step, srange, sigma, planes, counts, hard, new,
                    feasible):
    """Every UAV's ORCA velocity ``new`` (N, 2) [m/s] nearest its preferred ``pref``, and
    ``feasible`` (N,): whether the 2-D program had a solution. For UAV i: the obstacles
    within reach (surface distance <= tau_obstacle max(|v_i|, vmax_i) + r_i + margin, in
    index order; obstacle k moving at ovel_k), then the UAVs within ``neighbor_dist``
    (centre distance; <= 0: 2 tau max(max vmax, fastest speed) + 2 max r + margin), nearest
    first, at most planes.shape[1] - len(oradii); the half-planes that cut the speed disc
    go to planes[i, :counts[i]] (q_x, q_y, n_x, n_y), the obstacles' hard[i] first.
    Sensing (:mod:`testbed.core.sensing`; srange inf and sigma 0 without [sensing]): an
    obstacle or UAV beyond srange [m] (true surface / centre distance) is not a neighbour;
    the others are seen at their relative positions with the error of sd sigma [m] of
    control step ``step`` and ``seed`` (reach tests and planes on the seen vector)."""
    n, m = len(x), len(oradii)
    nb = np.empty(planes.shape[1] - m, np.int64)
    nd2 = np.empty(planes.shape[1] - m)
    proj = np.empty((planes.shape[1], 4))
    reach = neighbor_dist
    if reach <= 0.0:  # what two UAVs can close within tau, or touch
        fastest = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]).max()
        reach = tau * 2.0 * max(vmax.max(), fastest) + 2.0 * radii.max() + margin
    for i in range(n):
        line, k = planes[i], 0
        speed = math.sqrt(v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1])
        near = tau_obstacle * max(speed, vmax[i]) + radii[i] + margin
        for o in range(m):  # what UAV i can reach within tau_obstacle, or touches
            rx, ry = x[i, 0] - centres[o, 0], x[i, 1] - centres[o, 1]
            if beyond(rx * rx + ry * ry, oradii[o], srange):
                continue
            rx, ry = obstacle_seen(rx, ry, i, o, seed, step, sigma)
            if math.sqrt(rx * rx + ry * ry) - oradii[o] <= near:
                k += _plane(-rx, -ry, v[i, 0] - ovel[o, 0], v[i, 1] - ovel[o, 1], v[i, 0],
                            v[i, 1], oradii[o] + radii[i] + margin, tau_obstacle, dt, 1.0,
                            vmax[i], line[k])
        hard[i] = k
        for a in range(_nearest(x, i, reach * reach, srange, nb, nd2)):
            j = nb[a]
            rx, ry = pair_seen(x[i, 0] - x[j, 0], x[i, 1] - x[j, 1], i, j, seed, step, sigma)
            k += _plane(-rx, -ry, v[i, 0] - v[j, 0],
                        v[i, 1] - v[j, 1], v[i, 0], v[i, 1], radii[i] + radii[j] + margin,
                        tau, dt, 0.5, vmax[i], line[k])
        counts[i] = k
        new[i, 0], new[i, 1], feasible[i] = new_velocity(line, k, hard[i], vmax[i],
                                                         pref[i, 0], pref[i, 1], proj)


# ----------------------------------------------------------------- the filter
def _f64(a) -> np.ndarray:
    """``a`` as a C-ordered, writeable float64 array (the type the law is compiled for)."""
    return np.require(a, np.float64, ("C", "W"))


class ORCAFilter:
    """``filter(state, t, u_nominal) -> ControlOutput``: the ORCA velocity of each UAV with
    the preferred velocity zeta + u_nominal dt, as the acceleration (v_new - zeta) / dt.
    ``infeasible_steps``: steps where some UAV needed the 3-D program. Of the last step:
    ``velocities`` (N, 2) [m/s], ``feasible`` (N,) bool, ``last_planes`` per UAV
    (q (K, 2), n (K, 2), number of obstacle planes, which come first)."""

    def __init__(self, scenario, *, tau: float, tau_obstacle: float, margin: float,
                 max_neighbours: int = 10, neighbor_dist: float | None = None):
        self.tau, self.tau_obstacle, self.margin = tau, tau_obstacle, margin
        self.neighbor_dist, self.max_neighbours = neighbor_dist, max_neighbours
        self.dt, self.n = scenario.dt, scenario.n_uavs
        self.radii = _f64(scenario.radii)
        self.max_speed = np.array([u.max_speed for u in scenario.uavs], dtype=float)
        self.source = ObstacleSource(scenario.obstacle_centers, scenario.obstacle_radii)
        self.infeasible_steps = 0
        self.velocities, self.feasible = np.zeros((self.n, 2)), np.ones(self.n, dtype=bool)
        self.sensing = law_args(scenario)  # (seed, range [m], noise [m])
        self._planes = (np.zeros((self.n, 0, 4)), np.zeros(self.n, int), np.zeros(self.n, int))

    def summary(self) -> dict:
        return {"filter_infeasible_steps": self.infeasible_steps}

    @property
    def last_planes(self) -> list:
        planes, counts, hard = self._planes
        return [(planes[i, :c, :2], planes[i, :c, 2:], int(h))
                for i, (c, h) in enumerate(zip(counts, hard))]

    def __call__(self, state, t: float, u_nominal) -> ControlOutput:
        x, v = _f64(state.positions), _f64(state.velocities)
        u_nom = as_output(u_nominal, self.n, "the nominal controller").u
        obstacles = self.source.at(state)  # where the obstacles are now
        moving = self.source.velocities  # (a moving disc: the relative velocity)
        n, m = self.n, len(obstacles)
        planes = np.empty((n, m + (self.max_neighbours or max(n - 1, 0)), 4))
        counts, hard = np.empty(n, np.int64), np.empty(n, np.int64)
        self.velocities, self.feasible = np.empty((n, 2)), np.empty(n, dtype=np.bool_)
        orca_velocities(x, v, _f64(v + u_nom * self.dt), self.radii, self.max_speed,
                        _f64(obstacles.centers), _f64(obstacles.radii),
                        np.zeros((m, 2)) if moving is None else _f64(moving), self.tau,
                        self.tau_obstacle, self.dt, self.margin, self.neighbor_dist or 0.0,
                        self.sensing[0], step_of(t, self.dt), *self.sensing[1:], planes, counts,
                        hard, self.velocities, self.feasible)
        self._planes = (planes, counts, hard)
        if not self.feasible.all():
            self.infeasible_steps += 1
        u = (self.velocities - v) / self.dt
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
