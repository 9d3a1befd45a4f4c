"""A control-barrier-function QP safety filter for double integrators, and the ``cbf`` law.

Sources: A. D. Ames, X. Xu, J. W. Grizzle, P. Tabuada, "Control barrier function based
quadratic programs for safety critical systems", IEEE Trans. Automatic Control 62(8),
2017 (the minimally invasive QP); L. Wang, A. D. Ames, M. Egerstedt, "Safety barrier
certificates for collisions-free multirobot systems", IEEE Trans. Robotics 33(3), 2017
(the braking-distance barrier between double-integrator robots with bounded
acceleration, solved jointly); Q. Nguyen, K. Sreenath, "Exponential control barrier
functions for enforcing high relative-degree safety-critical constraints", ACC 2016 (the
second-order ``ecbf`` barrier).

Pairs. For each UAV pair (i, j), dp = xi_i - xi_j, dv = zeta_i - zeta_j, and each
UAV-obstacle pair (i, k), dp = xi_i - c_k, dv = zeta_i - v_k (c_k, v_k: the obstacle's
centre and velocity where the state has it now, ``state.obstacles``; v_k = 0 for a static
one, held over the step for a moving one); D = r_i + r_j + margin (obstacle:
R_k + r_i + margin), n = dp / |dp|, c = dp . dv / |dp| = d|dp|/dt.

The braking barrier (``barrier = "braking"``, the default; Wang et al. 2017). With a_i =
brake * a_max,i the deceleration UAV i is assumed to have, a = a_i + a_j for a pair (a_i
against an obstacle, which does not brake):

    h = sqrt(2 a (|dp| - D)) + c                                          (B1)

h >= 0 says the pair can still cancel its closing speed -c within |dp| - D by braking at
a: no contact. Its derivative is linear in u,

    h' = n . (u_i - u_j) + (|dv|^2 - c^2) / |dp| + a c / sqrt(2 a (|dp| - D)),   (B2)

and the condition h' >= -gamma h^3 is the row

    -n . u_i + n . u_j <= gamma h^3 + (|dv|^2 - c^2) / |dp| + a c / sqrt(2 a (|dp| - D)). (B3)

Under the double integrator with exact, continuous control, |u_i| <= a_max,i and a
feasible QP at every instant, h >= 0 is forward invariant (h cannot cross 0 while
h' >= -gamma h^3): no pair that starts with h >= 0 reaches |dp| = D. It does not cover:
the loop holds u for one control step dt (the headroom 1 - brake of the box and
``margin`` absorb that gap, not proven); the heading-rate and speed limits of eq. (14)
applied after the filter (the QP holds their linear form, below, but a UAV with
min_speed > 0 cannot brake to a stop); UAVs that do not run this filter (the pair's
barrier assumes both brake); obstacles that move (v_k is held over the step, the
obstacle does not brake, and one that accelerates breaks the assumption). A pair with
|dp| <= D gets the row n . (u_i - u_j) >= a (pushed apart).

The ecbf barrier (``barrier = "ecbf"``): h = |dp|^2 - D^2, h'' = 2 |dv|^2 +
2 dp . (u_i - u_j); the exponential condition with both poles at -lam,
h'' + 2 lam h' + lam^2 h >= 0, is the row

    -2 dp . u_i + 2 dp . u_j <= 2 |dv|^2 + 4 lam dp . dv + lam^2 h,                 (E1)

divided by 2 |dp|. It keeps h >= 0 only from states with h' + lam h >= 0 (E2) and does not
account for the acceleration bound: the 2 |dv|^2 term keeps a fast closing pair's row
true with u = 0 until braking within the bound is no longer possible.

With [sensing] (``testbed.core.sensing``): a pair beyond the range (true centre or
surface distance) has no row; the others' dp is the sensed relative position (one
measurement per UAV pair and step, the pair's one row), dv exact.

When u_nom meets every row, the filter returns u_nom itself. Otherwise it solves the QP
over the UAVs that appear in a row (the others keep u_nom: their part of the problem is
decoupled from the rows and its optimum is u_nom, whose bounds the limits enforce after):

    min |u - u_nom|^2
    s.t. the barrier rows; the acceleration box |u_i,x|, |u_i,y| <= A_i;
         the heading-rate cone of eq. (14): |e_perp . u| dt <= tan(theta) (|v| + e . u dt)
         (UAVs at or above their hover speed with a turn limit: exactly the limits' test
         "turn <= theta" for theta < 90 deg, linear in u); the speed bounds along the
         current heading e: e . (v + u dt) <= max_speed and >= min_speed, relaxed to hold
         at u = 0 (a UAV already beyond a bound is asked only not to go farther).

A_i = max(a_max, the larger component of |u_nom,i|), a_max = the UAV's max_accel or the ``a_max``
parameter: the box bounds what the filter adds, never the nominal law itself; it holds
the disc of radius a_max, so the braking a_i <= a_max is available along any n. A pair
whose row cannot bind for any u in the box (its right side >= sqrt(2)(A_i + A_j)) is left
out exactly; the pair search uses the reach beyond which that holds for every speed in
the state.

Infeasible QPs (fast closing with the box and the turn cone): the barrier rows get slack
variables s >= 0 with cost ``slack_weight`` |s|^2 (the bound rows stay hard; u = 0 meets
them, so this QP is always feasible), and the step is counted in ``infeasible_steps``
(the run's ``filter_infeasible_steps``). Should the solver still fail, every UAV in the
problem brakes (u = -zeta / dt within its box), counted in ``braking_steps`` as well.
A step where no admissible control keeps the barrier (some pair in reach with h < 0, or
the QP infeasible) is counted in ``unsafe_steps`` (the run's ``filter_unsafe_steps``,
which the run warns about once, at its end); filter_unsafe_steps >= filter_infeasible_steps.

Which summary keys apply: all (contacts, separations, clearances, formation and goal
keys; ``filter_infeasible_steps``, ``filter_braking_steps``, ``filter_unsafe_steps`` for
this filter), except those built on the paper's V and switched weight when the nominal
law is not the paper's. The rows and the QP's matrices are compiled laws
(:func:`barrier_rows`, :func:`bound_rows`, :func:`qp_matrices`); daqp (MIT) solves the QP.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..core.jit import law
from ..core.sensing import beyond, law_args, obstacle_seen, pair_seen, step_of
from .base import ChoiceError, ControlOutput, ObstacleSource, as_output

try:
    import daqp as _daqp
except ImportError:  # pragma: no cover - exercised only without the extra
    _daqp = None

_INF = 1e30  # daqp's "no bound"
SQRT2 = math.sqrt(2.0)


# ---------------------------------------------------------------------- the rows (compiled)
@law(inline=True)
def _row(dp0, dp1, dv0, dv1, big_d, a, ecbf, lam, gamma):
    """One pair's row -n . u_i + n . u_j <= b, n = dp / |dp| [1]: (n_x, n_y, b [m/s^2], h).
    ecbf: (E1) divided by 2 |dp|, h = |dp|^2 - D^2. Braking (a [m/s^2] the pair's braking
    rate): (B3) with h of (B1); within D (|dp| <= D), h = -1 and the row n . (u_i - u_j)
    >= a (pushed apart at the braking rate)."""
    d2 = dp0 * dp0 + dp1 * dp1
    d = math.sqrt(max(d2, 1e-24))
    n0, n1 = dp0 / d, dp1 / d
    if ecbf:  # (E1) / (2 |dp|)
        h = d2 - big_d * big_d
        return n0, n1, (2.0 * (dv0 * dv0 + dv1 * dv1) + 4.0 * lam * (dp0 * dv0 + dp1 * dv1)
                        + lam * lam * h) / (2.0 * d), h
    if d <= big_d:
        return n0, n1, -a, -1.0
    closing = (dp0 * dv0 + dp1 * dv1) / d  # c = d|dp|/dt
    s = math.sqrt(2.0 * a * (d - big_d))
    h = s + closing  # (B1)
    tangential = max(dv0 * dv0 + dv1 * dv1 - closing * closing, 0.0) / d
    return n0, n1, gamma * (h * h * h) + tangential + a * closing / s, h  # (B3)


@law(inline=True)
def _braking_reach(w, k, a_lo, a_hi, gamma):
    """|dp| - D [m] beyond which the braking row's right side (B3) is >= k [m/s^2] for
    closing speeds up to w [m/s]: there s = sqrt(2 a (|dp| - D)) >= w + c, c^3 = (k + a_hi)
    / gamma, so gamma h^3 >= k + a_hi and the term a c / s >= -a_hi."""
    s = w + ((k + a_hi) / gamma) ** (1.0 / 3.0)
    return s * s / (2.0 * a_lo)


@law(inline=True)
def _ecbf_reach(w, k, lam, big_d):
    """The distance [m] beyond which the ecbf row (E1) / (2 |dp|) is >= k [m/s^2] for
    closing speeds up to w [m/s]: lam^2 (|dp|^2 - D^2) / (2 |dp|) - 2 lam w >= k there."""
    q = (k + 2.0 * lam * w) / (lam * lam)
    return q + math.sqrt(q * q + big_d * big_d)


@law
def barrier_rows(x, v, u_nom, a_max, radii, brake, centres, oradii, ovel, margin, ecbf, lam,
                 gamma, seed, step, srange, sigma):
    """The barrier rows that can bind within the box A (above): (A (N,) [m/s^2], who (M, 2),
    nrm (M, 2), b (M,), unsafe), row m -n . u_i + n . u_j <= b[m], (i, j) = who[m] (j = -1:
    an obstacle), n = nrm[m]; the pairs' rows, then the obstacles', each by i, then j (k).
    ``unsafe``: some pair in reach has h < 0. Obstacle k: centres[k], oradii[k] [m],
    velocity ovel[k] [m/s]; brake: a_i [m/s^2]. Sensing (:mod:`testbed.core.sensing`;
    srange inf, sigma 0 without [sensing]): a pair beyond srange [m] (true centre or
    surface distance) has no row; the others' dp is the seen one (control step ``step``,
    ``seed``, error sd sigma [m]; a UAV pair's one measurement serves its one row)."""
    n, n_obs = len(x), len(oradii)
    box, speed = np.empty(n), np.empty(n)
    for i in range(n):
        box[i] = max(a_max[i], max(abs(u_nom[i, 0]), abs(u_nom[i, 1])))
        speed[i] = math.sqrt(v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1])
    who = np.empty((n * (n - 1) // 2 + n * n_obs, 2), dtype=np.int64)
    nrm, b, m, unsafe = np.empty((len(who), 2)), np.empty(len(who)), 0, False
    # pairs: K = sqrt(2) (A_i + A_j) <= 2 sqrt(2) max A, closing speed <= 2 max |v|
    k, w, big = SQRT2 * 2.0 * box.max(), 2.0 * speed.max(), 2.0 * radii.max() + margin
    reach = (_ecbf_reach(w, k, lam, big) if ecbf else
             big + _braking_reach(w, k, 2.0 * brake.min(), 2.0 * brake.max(), gamma))
    for i in range(n):
        for j in range(i + 1, n):
            dp0, dp1 = x[i, 0] - x[j, 0], x[i, 1] - x[j, 1]
            if beyond(dp0 * dp0 + dp1 * dp1, 0.0, srange):
                continue
            dp0, dp1 = pair_seen(dp0, dp1, i, j, seed, step, sigma)
            if not dp0 * dp0 + dp1 * dp1 <= reach * reach:
                continue
            n0, n1, bm, h = _row(dp0, dp1, v[i, 0] - v[j, 0], v[i, 1] - v[j, 1],
                                 radii[i] + radii[j] + margin, brake[i] + brake[j], ecbf, lam,
                                 gamma)
            unsafe |= h < 0.0
            if bm < SQRT2 * (box[i] + box[j]):
                who[m, 0], who[m, 1], nrm[m, 0], nrm[m, 1], b[m] = i, j, n0, n1, bm
                m += 1
    # obstacles: K = sqrt(2) A_i, closing speed <= |v_i| + the fastest obstacle's
    v_obs, r_obs = (np.sqrt((ovel * ovel).sum(axis=1)).max(), oradii.max()) if n_obs else (0.0, 0.0)
    for i in range(n):
        w, k = speed[i] + v_obs, SQRT2 * box[i]
        # the reach over the surface distance |dp| - R_q: the ecbf's decreases with R_q
        reach = (_ecbf_reach(w, k, lam, radii[i] + margin) if ecbf else
                 radii[i] + margin + r_obs + _braking_reach(w, k, brake[i], brake[i], gamma))
        for q in range(n_obs):
            dp0, dp1 = x[i, 0] - centres[q, 0], x[i, 1] - centres[q, 1]
            if beyond(dp0 * dp0 + dp1 * dp1, oradii[q], srange):
                continue
            dp0, dp1 = obstacle_seen(dp0, dp1, i, q, seed, step, sigma)
            if not math.sqrt(dp0 * dp0 + dp1 * dp1) - oradii[q] <= reach:
                continue
            n0, n1, bm, h = _row(dp0, dp1, v[i, 0] - ovel[q, 0], v[i, 1] - ovel[q, 1],
                                 oradii[q] + radii[i] + margin, brake[i], ecbf, lam, gamma)
            unsafe |= h < 0.0
            if bm < k:
                who[m, 0], who[m, 1], nrm[m, 0], nrm[m, 1], b[m] = i, -1, n0, n1, bm
                m += 1
    return box, who[:m], nrm[:m], b[:m], unsafe


@law
def bound_rows(idx, v, dt, turn_tan, hover, max_speed, min_speed):
    """The heading-cone and speed rows (row . u_sub <= b) of the UAVs idx, over the QP's
    variables (2 per UAV of idx, in idx order), for each moving UAV with heading e and
    e_perp = (-e_y, e_x): the cone of eq. (14), +-e_perp . u dt - tan(theta) e . u dt <=
    tan(theta) |v| (UAVs at or above their hover speed with a finite tan(theta)); then
    e . u <= (max_speed - |v|)+ / dt; then -e . u <= (|v| - min_speed)+ / dt (min_speed > 0)."""
    m = len(idx)
    rows, rhs = np.zeros((4 * m, 2 * m)), np.empty(4 * m)
    r = 0
    for part in range(4):  # the cone's two sides, the top speed, the bottom speed
        for c in range(m):
            i = idx[c]
            s = math.sqrt(v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1])
            if s == 0.0:  # at rest: no heading, no row
                continue
            e0, e1, tan, side = v[i, 0] / s, v[i, 1] / s, turn_tan[i], 1.0 - 2.0 * part
            if part < 2 and math.isfinite(tan) and s >= hover[i]:
                coef = ((side * -e1 - tan * e0) * dt, (side * e0 - tan * e1) * dt)
                rhs[r] = tan * s
            elif part == 2:
                coef, rhs[r] = (e0, e1), max(max_speed[i] - s, 0.0) / dt
            elif part == 3 and min_speed[i] > 0.0:
                coef, rhs[r] = (-e0, -e1), max(s - min_speed[i], 0.0) / dt
            else:
                continue
            rows[r, 2 * c], rows[r, 2 * c + 1] = coef
            r += 1
    return rows[:r], rhs[:r]


@law
def qp_matrices(who, nrm, b, u_nom, v, box, dt, turn_tan, hover, max_speed, min_speed,
                slack_weight):
    """The QP min |u - u_nom|^2 over the UAVs idx of the rows, in daqp's form: (idx, H, f,
    A, bu, bl) with bl <= u <= bu for the first 2 |idx| entries (the box) and bl <= A u <= bu
    for the rest (the barrier rows, then :func:`bound_rows`). slack_weight > 0: a slack
    s_m >= 0 per barrier row, row . u - s_m <= b_m, cost slack_weight |s|^2. idx is empty
    when u_nom meets every row (it is then the optimum)."""
    n, nb = len(u_nom), len(b)
    col = np.full(n, -1)
    breaks = False
    for r in range(nb):
        i, j = who[r, 0], who[r, 1]
        lhs = -nrm[r, 0] * u_nom[i, 0] - nrm[r, 1] * u_nom[i, 1]
        if j >= 0:
            lhs = lhs + nrm[r, 0] * u_nom[j, 0] + nrm[r, 1] * u_nom[j, 1]
        breaks |= lhs > b[r]
        if nrm[r, 0] != 0.0 or nrm[r, 1] != 0.0:  # the UAVs with a coefficient in a row
            col[i] = 0
            col[j] = 0 if j >= 0 else col[j]
    idx = np.flatnonzero(col >= 0) if breaks else np.empty(0, dtype=np.int64)
    col[idx] = np.arange(len(idx))
    a_bnd, b_bnd = bound_rows(idx, v, dt, turn_tan, hover, max_speed, min_speed)
    mu, ns = 2 * len(idx), nb if slack_weight > 0.0 else 0
    h, f = np.eye(mu + ns), np.zeros(mu + ns)
    bu, bl = np.full(mu + ns + nb + len(b_bnd), _INF), np.full(mu + ns + nb + len(b_bnd), -_INF)
    for c in range(2 * len(idx)):
        f[c], bu[c], bl[c] = -u_nom[idx[c // 2], c % 2], box[idx[c // 2]], -box[idx[c // 2]]
    a = np.zeros((nb + len(b_bnd), mu + ns))
    for r in range(nb):
        i, j = col[who[r, 0]], col[who[r, 1]] if who[r, 1] >= 0 else -1
        if i >= 0:  # (a row with n = 0, coincident centres, has no coefficient)
            a[r, 2 * i], a[r, 2 * i + 1] = -nrm[r, 0], -nrm[r, 1]
        if j >= 0:
            a[r, 2 * j], a[r, 2 * j + 1] = nrm[r, 0], nrm[r, 1]
        if ns:
            h[mu + r, mu + r], a[r, mu + r], bl[mu + r] = slack_weight, -1.0, 0.0
        bu[mu + ns + r] = b[r]
    a[nb:, :mu] = a_bnd
    bu[mu + ns + nb:] = b_bnd
    return idx, h, f, a, bu, bl


# ---------------------------------------------------------------------------- the filter
def _f64(a):
    """``a`` as a C-ordered, writeable float64 array: the one type the laws are compiled for."""
    f = a.flags
    return a if f.writeable and f.c_contiguous and a.dtype == np.float64 else np.array(a, float)


class CBFFilter:
    """``filter(state, t, u_nominal) -> ControlOutput``: the barrier QP above.

    The output's terms hold ``filter`` = u - u_nominal. ``infeasible_steps``,
    ``braking_steps``: the steps that needed the slack QP and full braking;
    ``unsafe_steps``: the steps with some h < 0 or an infeasible QP;
    ``last_rows``: the barrier rows (A, b) of the last step, over all its UAVs (for tests).
    """

    def __init__(self, scenario, *, lam: float, margin: float, a_max: float,
                 slack_weight: float, obstacles: bool = True, barrier: str = "braking",
                 gamma: float = 1.0, brake: float = 0.8):
        if _daqp is None:
            raise ImportError('the cbf filter needs daqp: pip install "testbed[baselines]"')
        self.slack_weight, self.dt, self.n = float(slack_weight), scenario.dt, scenario.n_uavs
        self.use_obstacles = obstacles
        self.source = (ObstacleSource(scenario.obstacle_centers, scenario.obstacle_radii)
                       if obstacles else ObstacleSource(np.empty((0, 2)), np.empty(0)))
        uavs = scenario.uavs
        self.a_max = np.array([a_max if u.max_accel is None else u.max_accel for u in uavs],
                              dtype=float)
        # (radii, a_i: what the braking barrier assumes), (margin, ecbf, lam, gamma)
        self.uav = (np.asarray(scenario.radii, dtype=float), brake * self.a_max)
        self.barrier = (float(margin), barrier == "ecbf", float(lam), float(gamma))
        theta = np.array([math.inf if u.max_turn_rate is None else u.max_turn_rate * self.dt
                          for u in uavs])
        turn_tan = np.where(theta < 0.5 * math.pi, np.tan(np.where(
            np.isfinite(theta), theta, 0.0)), np.inf)
        hover, top, bottom = (np.array(c, dtype=float) for c in zip(
            *[(u.hover_speed, u.max_speed, u.min_speed) for u in uavs]))
        self.bounds = (float(self.dt), turn_tan, hover, top, bottom)
        self.sensing = law_args(scenario)  # (seed, range [m], noise [m])
        self.infeasible_steps = self.braking_steps = self.unsafe_steps = 0
        self._rows = (np.zeros((0, 2), dtype=np.int64), np.zeros((0, 2)), np.zeros(0))

    def summary(self) -> dict:
        """The filter's summary keys."""
        return {"filter_infeasible_steps": self.infeasible_steps,
                "filter_braking_steps": self.braking_steps,
                "filter_unsafe_steps": self.unsafe_steps}

    @property
    def last_rows(self):
        """The last step's barrier rows as (A (M, 2N), b (M,)): row . u <= b over the
        stacked u = [u_0x, u_0y, u_1x, ...]."""
        who, nrm, b = self._rows
        a = np.zeros((len(b), 2 * self.n))
        r = np.arange(len(b))
        a[r, 2 * who[:, 0]], a[r, 2 * who[:, 0] + 1] = -nrm[:, 0], -nrm[:, 1]
        pair = who[:, 1] >= 0
        a[r[pair], 2 * who[pair, 1]], a[r[pair], 2 * who[pair, 1] + 1] = nrm[pair].T
        return a, b

    def __call__(self, state, t: float, u_nominal) -> ControlOutput:
        x, v = _f64(state.positions), _f64(state.velocities)
        u_nom = _f64(as_output(u_nominal, self.n, "the nominal controller").u)
        obs = self.source.at(state) if self.use_obstacles else self.source.index
        ovel = self.source.velocities
        box, *rows, unsafe = barrier_rows(
            x, v, u_nom, self.a_max, *self.uav, _f64(obs.centers), _f64(obs.radii),
            np.zeros_like(obs.centers) if ovel is None else _f64(ovel), *self.barrier,
            self.sensing[0], step_of(t, self.dt), *self.sensing[1:])
        self._rows = rows
        u = u_nom.copy()
        idx, *qp = (qp_matrices(*rows, u_nom, v, box, *self.bounds, 0.0) if len(rows[2])
                    else (rows[0][:, 0],))  # idx empty: u_nom meets every row, the optimum
        if len(idx):
            before = self.infeasible_steps
            u[idx] = self._solve(rows, idx, qp, u_nom, v, box)
            unsafe = unsafe or self.infeasible_steps > before
        self.unsafe_steps += bool(unsafe)
        return ControlOutput(u=u, terms={"filter": u - u_nom})

    def _solve(self, rows, idx, qp, u_nom, v, box):
        """The QP's optimum over the UAVs idx ((|idx|, 2)); infeasible: the slack QP's
        (counted); should that fail too, full braking (counted)."""
        solve, m = _daqp.solve, len(idx)
        sol, _, flag, _ = solve(*qp, np.zeros(len(qp[3]), dtype=np.intc))
        if flag >= 1:
            return sol.reshape(m, 2)
        self.infeasible_steps += 1
        _, *qp = qp_matrices(*rows, u_nom, v, box, *self.bounds, self.slack_weight)
        sol, _, flag, _ = solve(*qp, np.zeros(len(qp[3]), dtype=np.intc))
        if flag >= 1:
            return sol[: 2 * m].reshape(m, 2)
        self.braking_steps += 1
        lim = box[idx, None]
        return np.clip(-v[idx] / self.dt, -lim, lim)


def make_filter(scenario, *, barrier: str = "braking", gamma: float = 1.0,
                brake: float = 0.8, lam: float = 2.0, margin: float = 0.2,
                a_max: float = 20.0, slack_weight: float = 1e4,
                obstacles: bool = True) -> CBFFilter:
    """The ``cbf`` safety filter. Parameters ([controller.filter_params]): barrier,
    ``"braking"`` (eqs. B1-B3 above) or ``"ecbf"`` (eqs. E1-E2); gamma [s/m^2], the gain of
    the braking condition h' >= -gamma h^3; brake, the share of a_max each UAV's braking
    barrier assumes (0 < brake <= 1; the rest is headroom for the control step); lam
    [1/s], the ecbf's double pole (larger: later, harder avoidance); margin [m] added to
    the contact distance r_i + r_j (obstacles: R + r_i); a_max [m/s^2] the acceleration
    bound the filter may use per component, where the UAV sets no max_accel;
    slack_weight, the cost of a unit slack in the infeasible fallback; obstacles:
    barriers against the obstacles too (false: UAV-UAV only)."""
    return _make_filter(scenario, "controller.filter_params", lam, margin, a_max,
                        slack_weight, obstacles, (barrier, gamma, brake))


def _make_filter(scenario, field, lam, margin, a_max, slack_weight, obstacles,
                 braking=("braking", 1.0, 0.8)) -> CBFFilter:
    """:func:`make_filter`, its refusals naming ``field``; ``braking``: (barrier, gamma,
    brake)."""
    from .apf import checked

    if _daqp is None:
        raise ChoiceError("controller.filter" if "filter" in field else "controller.name",
                          "cbf needs the QP solver daqp: "
                          "pip install \"testbed[baselines]\"")

    if not isinstance(obstacles, bool):
        raise ChoiceError(f"{field}.obstacles", f"must be true or false, got {obstacles!r}")
    barrier, gamma, brake = braking
    if barrier not in ("braking", "ecbf"):
        raise ChoiceError(f"{field}.barrier", f'must be "braking" or "ecbf", got {barrier!r}')
    brake = checked(f"{field}.brake", brake, 0.0, True)
    if brake > 1.0:
        raise ChoiceError(f"{field}.brake", f"must be <= 1, got {brake!r}")
    return CBFFilter(scenario, lam=checked(f"{field}.lam", lam, 0.0, True),
                     margin=checked(f"{field}.margin", margin, 0.0),
                     a_max=checked(f"{field}.a_max", a_max, 0.0, True),
                     slack_weight=checked(f"{field}.slack_weight", slack_weight, 0.0, True),
                     obstacles=obstacles, barrier=barrier, brake=brake,
                     gamma=checked(f"{field}.gamma", gamma, 0.0, True))


class FilteredLaw:
    """A nominal law followed by a safety filter, as one controller: terms are the
    nominal's plus the filter's ``filter`` term. Its summary keys: the filter's, and
    ``filter_time_per_step`` [s], the part of each call spent in the filter."""

    def __init__(self, nominal, safety_filter):
        self.nominal, self.filter = nominal, safety_filter
        self._filter_time = 0.0
        self._calls = 0

    def summary(self) -> dict:
        out = dict(self.filter.summary())
        out["filter_time_per_step"] = self._filter_time / self._calls if self._calls else None
        return out

    def __call__(self, state, t: float) -> ControlOutput:
        nom = self.nominal(state, t)
        t0 = time.perf_counter()
        out = self.filter(state, t, nom.u)
        self._filter_time += time.perf_counter() - t0
        self._calls += 1
        terms = dict(nom.terms)
        terms.update(out.terms)
        return ControlOutput(u=out.u, terms=terms, edges=nom.edges)


def make(scenario, *, k1: float | None = None, k3: float | None = None,
         kv: float | None = None, epsilon: float | None = None, barrier: str = "braking",
         gamma: float = 1.0, brake: float = 0.8, lam: float = 2.0, margin: float = 0.2,
         a_max: float = 20.0, slack_weight: float = 1e4) -> FilteredLaw:
    """The ``cbf`` controller: the nominal law consensus + attraction + damping (the
    paper's terms with k2 = k4 = 0; k1, k3, kv, epsilon default to [protocol]'s) followed
    by the CBF filter (barrier, gamma, brake, lam, margin, a_max, slack_weight as in
    :func:`make_filter`)."""
    from .apf import FieldLaw, gains

    nominal = FieldLaw(scenario, **gains(scenario, k1=k1, k3=k3, kv=kv, epsilon=epsilon,
                                         k2=0.0, k4=0.0))
    return FilteredLaw(nominal, _make_filter(scenario, "controller.params", lam, margin, a_max,
                                             slack_weight, True, (barrier, gamma, brake)))
