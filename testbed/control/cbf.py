"""A control-barrier-function QP safety filter for double integrators, and the ``cbf`` law.

Sources: A. D. Ames, X. Xu, J. W. Grizzle, P. Tabuada, "Control barrier function based
quadratic programs for safety critical systems", IEEE Trans. Automatic Control 62(8),
2017 (the minimally invasive QP); L. Wang, A. D. Ames, M. Egerstedt, "Safety barrier
certificates for collisions-free multirobot systems", IEEE Trans. Robotics 33(3), 2017
(pairwise barriers between double-integrator robots, solved jointly); Q. Nguyen,
K. Sreenath, "Exponential control barrier functions for enforcing high relative-degree
safety-critical constraints", ACC 2016 (the second-order condition used here).

Barriers. For each UAV pair (i, j), dp = xi_i - xi_j, dv = zeta_i - zeta_j, and each
UAV-obstacle pair (i, k), dp = xi_i - c_k, dv = zeta_i - v_k (c_k, v_k: the obstacle's
centre and velocity where the state has it now, ``state.obstacles``; v_k = 0 for a static
one, held over the step for a moving one):

    h = |dp|^2 - D^2,    D = r_i + r_j + margin   (obstacle: R_k + r_i + margin)
    h'  = 2 dp . dv
    h'' = 2 |dv|^2 + 2 dp . (u_i - u_j)             (obstacle: u_j = 0)

h has relative degree 2 in u. The exponential CBF condition with both poles at -lam,

    h'' + 2 lam h' + lam^2 h >= 0,

is linear in u:

    -2 dp . u_i + 2 dp . u_j <= 2 |dv|^2 + 4 lam dp . dv + lam^2 h,

and keeps h >= 0: psi = h' + lam h obeys psi' + lam psi >= 0, so psi(t) >= psi(0) e^(-lam t);
when psi(0) >= 0, h' + lam h >= 0 and h(t) >= h(0) e^(-lam t) >= 0. (A pair that starts
closing too fast for psi(0) >= 0 is still pushed back at the rate lam; the condition holds
in continuous time, the loop holds u for one control step dt: ``margin`` covers the
O(dt^2) gap.) Each row is divided by 2 |dp| (the same half-plane, better scaled).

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
parameter: the box bounds what the filter adds, never the nominal law itself. With the box,
a pair whose row cannot bind for any u in it (its right side/(2|dp|) >= sqrt(2)(A_i + A_j))
is left out exactly; the pair search uses the reach beyond which that holds for every
speed in the state.

Infeasible QPs (fast closing with the box and the turn cone): the barrier rows get slack
variables s >= 0 with cost ``slack_weight`` |s|^2 (the bound rows stay hard; u = 0 meets
them, so this QP is always feasible), and the step is counted in ``infeasible_steps``
(the run's ``filter_infeasible_steps``). Should the solver still fail, every UAV in the
problem brakes (u = -zeta / dt within its box), counted in ``braking_steps`` as well.

Which summary keys apply: all (contacts, separations, clearances, formation and goal
keys; ``filter_infeasible_steps`` for this filter), except those built on the paper's V
and switched weight when the nominal law is not the paper's. Pure numpy + daqp (MIT).
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..core.spatial import uav_pairs
from .base import ChoiceError, ControlOutput, ObstacleSource, as_output

try:
    import daqp as _daqp
except ImportError:  # pragma: no cover - exercised only without the extra
    _daqp = None

_INF = 1e30  # daqp's "no bound"
SQRT2 = math.sqrt(2.0)


def require_daqp():
    if _daqp is None:
        raise ImportError("the cbf filter needs the QP solver daqp: "
                          "pip install \"testbed[baselines]\"")
    return _daqp


class CBFFilter:
    """``filter(state, t, u_nominal) -> ControlOutput``: the barrier QP above.

    The output's terms hold ``filter`` = u - u_nominal. ``infeasible_steps``,
    ``braking_steps``: the steps that needed the slack QP and full braking;
    ``last_rows``: the barrier rows (A, b) of the last step, over all its UAVs (for tests).
    """

    def __init__(self, scenario, *, lam: float, margin: float, a_max: float,
                 slack_weight: float, obstacles: bool = True):
        require_daqp()
        self.lam, self.margin, self.slack_weight = lam, margin, slack_weight
        self.dt = scenario.dt
        self.n = scenario.n_uavs
        self.radii = scenario.radii
        self.use_obstacles = obstacles
        self.source = (ObstacleSource(scenario.obstacle_centers, scenario.obstacle_radii)
                       if obstacles else ObstacleSource(np.empty((0, 2)), np.empty(0)))
        self.obstacles = self.source.index
        uavs = scenario.uavs
        self.a_max = np.array([a_max if u.max_accel is None else u.max_accel for u in uavs],
                              dtype=float)
        self.max_speed = np.array([u.max_speed for u in uavs], dtype=float)
        self.min_speed = np.array([u.min_speed for u in uavs], dtype=float)
        self.hover = np.array([u.hover_speed for u in uavs], dtype=float)
        theta = np.array([math.inf if u.max_turn_rate is None else u.max_turn_rate * self.dt
                          for u in uavs])
        self.turn_tan = np.where(theta < 0.5 * math.pi, np.tan(np.where(
            np.isfinite(theta), theta, 0.0)), np.inf)
        self.infeasible_steps = 0
        self.braking_steps = 0
        self.last_rows = (np.zeros((0, 2 * self.n)), np.zeros(0))

    def summary(self) -> dict:
        """The filter's summary keys."""
        return {"filter_infeasible_steps": self.infeasible_steps,
                "filter_braking_steps": self.braking_steps}

    # ------------------------------------------------------------------ rows
    def barrier_rows(self, x, v, box):
        """The barrier rows that can bind within the box: (rows (M, 2N), right sides (M,)),
        each row the half-plane row . u <= b over the stacked u = [u_0x, u_0y, u_1x, ...]."""
        n, lam = self.n, self.lam
        rows, rhs = [], []
        if n > 1:
            # reach beyond which no pair row can bind: lam^2 (d^2 - D^2) / (2 d) >= K
            speed = np.sqrt((v * v).sum(axis=1))
            k = 2.0 * lam * 2.0 * float(speed.max()) + SQRT2 * 2.0 * float(box.max())
            dmax = 2.0 * float(self.radii.max()) + self.margin
            q = k / (lam * lam)
            reach = q + math.sqrt(q * q + dmax * dmax)
            pi, pj = uav_pairs(x, reach)
            if len(pi):
                dp = x[pi] - x[pj]
                dv = v[pi] - v[pj]
                big_d = self.radii[pi] + self.radii[pj] + self.margin
                b, nrm = self._rhs(dp, dv, big_d)
                keep = b < SQRT2 * (box[pi] + box[pj])
                m = int(keep.sum())
                a = np.zeros((m, 2 * n))
                r = np.arange(m)
                ki, kj, kn = pi[keep], pj[keep], nrm[keep]
                a[r, 2 * ki], a[r, 2 * ki + 1] = -kn[:, 0], -kn[:, 1]
                a[r, 2 * kj], a[r, 2 * kj + 1] = kn[:, 0], kn[:, 1]
                rows.append(a)
                rhs.append(b[keep])
        if len(self.obstacles):
            speed = np.sqrt((v * v).sum(axis=1))
            q = (2.0 * lam * speed + SQRT2 * box) / (lam * lam)
            # a row binds only if |dp| < q + sqrt(q^2 + D^2), D = R_k + r_i + margin: a
            # surface distance below q + sqrt(q^2 + (R_k + c)^2) - R_k, which decreases
            # with R_k, so q + sqrt(q^2 + (r_i + margin)^2) bounds it for every obstacle
            reach = q + np.sqrt(q * q + (self.radii + self.margin) ** 2)
            oi, ok = self.obstacles.near(x, reach)
            if len(oi):
                dp = x[oi] - self.obstacles.centers[ok]
                moving = self.source.velocities  # (a moving disc: the relative velocity)
                dv = v[oi] if moving is None else v[oi] - moving[ok]
                big_d = self.obstacles.radii[ok] + self.radii[oi] + self.margin
                b, nrm = self._rhs(dp, dv, big_d)
                keep = b < SQRT2 * box[oi]
                m = int(keep.sum())
                a = np.zeros((m, 2 * n))
                r = np.arange(m)
                ki, kn = oi[keep], nrm[keep]
                a[r, 2 * ki], a[r, 2 * ki + 1] = -kn[:, 0], -kn[:, 1]
                rows.append(a)
                rhs.append(b[keep])
        if not rows:
            return np.zeros((0, 2 * n)), np.zeros(0)
        return np.concatenate(rows), np.concatenate(rhs)

    def _rhs(self, dp, dv, big_d):
        """(right side / (2|dp|), unit dp) of each row: the ECBF condition divided by 2|dp|."""
        lam = self.lam
        d2 = (dp * dp).sum(axis=1)
        d = np.sqrt(np.maximum(d2, 1e-24))
        b = (2.0 * (dv * dv).sum(axis=1) + 4.0 * lam * (dp * dv).sum(axis=1)
             + lam * lam * (d2 - big_d * big_d)) / (2.0 * d)
        return b, dp / d[:, None]

    def bound_rows(self, idx, v):
        """The heading-cone and speed rows (row . u_sub <= b) of the UAVs idx, over the
        QP's variables (2 per UAV of idx, in idx order)."""
        m, dt = len(idx), self.dt
        vi = v[idx]
        s = np.sqrt((vi * vi).sum(axis=1))
        moving = s > 0.0
        e = np.zeros((m, 2))
        e[moving] = vi[moving] / s[moving, None]
        perp = np.stack([-e[:, 1], e[:, 0]], axis=1)
        tan = self.turn_tan[idx]
        cone = np.flatnonzero(moving & np.isfinite(tan) & (s >= self.hover[idx]))
        fixed = np.flatnonzero(moving & (self.min_speed[idx] > 0.0))
        mov = np.flatnonzero(moving)
        # per row: (UAV r, its 2 coefficients, right side)
        who = np.concatenate([cone, cone, mov, fixed])
        coef = np.concatenate([
            (perp[cone] - tan[cone, None] * e[cone]) * dt,  # e_perp.u dt - tan e.u dt <= tan|v|
            (-perp[cone] - tan[cone, None] * e[cone]) * dt,
            e[mov],  # e . u <= (max_speed - |v|)+ / dt
            -e[fixed],  # -e . u <= (|v| - min_speed)+ / dt
        ])
        rhs = np.concatenate([
            tan[cone] * s[cone], tan[cone] * s[cone],
            np.maximum(self.max_speed[idx[mov]] - s[mov], 0.0) / dt,
            np.maximum(s[fixed] - self.min_speed[idx[fixed]], 0.0) / dt,
        ])
        rows = np.zeros((len(who), 2 * m))
        r = np.arange(len(who))
        rows[r, 2 * who], rows[r, 2 * who + 1] = coef[:, 0], coef[:, 1]
        return rows, rhs

    # ------------------------------------------------------------------ the step
    def __call__(self, state, t: float, u_nominal) -> ControlOutput:
        x, v = state.positions, state.velocities
        u_nom = as_output(u_nominal, self.n, "the nominal controller").u
        box = np.maximum(self.a_max, np.abs(u_nom).max(axis=1))
        if self.use_obstacles:  # where the obstacles are now
            self.obstacles = self.source.at(state)
        a_all, b_all = self.barrier_rows(x, v, box)
        self.last_rows = (a_all, b_all)
        u = u_nom.copy()
        if len(b_all):
            flat = u_nom.ravel()
            bind = a_all @ flat > b_all  # rows u_nom breaks; none: u_nom is the optimum
            if bind.any():
                cols = np.flatnonzero(np.abs(a_all).sum(axis=0) > 0.0)
                idx = np.unique(cols // 2)  # the UAVs of the rows
                u[idx] = self._solve(idx, v, u_nom, box, a_all, b_all)
        return ControlOutput(u=u, terms={"filter": u - u_nom})

    def _solve(self, idx, v, u_nom, box, a_all, b_all):
        qp = require_daqp()
        m = len(idx)
        cols = np.stack([2 * idx, 2 * idx + 1], axis=1).ravel()
        a_bar = a_all[:, cols]
        a_bnd, b_bnd = self.bound_rows(idx, v)
        f = -u_nom[idx].ravel()
        hi = np.repeat(box[idx], 2)
        a = np.vstack([a_bar, a_bnd])
        bu = np.concatenate([hi, b_all, b_bnd])
        bl = np.concatenate([-hi, np.full(len(b_all) + len(b_bnd), -_INF)])
        sense = np.zeros(len(bu), dtype=np.intc)
        sol, _, flag, _ = qp.solve(np.eye(2 * m), f, a, bu, bl, sense)
        if flag >= 1:
            return sol.reshape(m, 2)
        self.infeasible_steps += 1
        # slack QP: variables [u (2m), s (M)], barrier rows a u - s <= b, s >= 0
        nb = len(b_all)
        h = np.diag(np.concatenate([np.ones(2 * m), np.full(nb, self.slack_weight)]))
        fs = np.concatenate([f, np.zeros(nb)])
        a_s = np.vstack([np.hstack([a_bar, -np.eye(nb)]),
                         np.hstack([a_bnd, np.zeros((len(b_bnd), nb))])])
        bu_s = np.concatenate([hi, np.full(nb, _INF), b_all, b_bnd])
        bl_s = np.concatenate([-hi, np.zeros(nb), np.full(nb + len(b_bnd), -_INF)])
        sol, _, flag, _ = qp.solve(h, fs, a_s, bu_s, bl_s, np.zeros(len(bu_s), dtype=np.intc))
        if flag >= 1:
            return sol[: 2 * m].reshape(m, 2)
        self.braking_steps += 1
        lim = box[idx, None]
        return np.clip(-v[idx] / self.dt, -lim, lim)


def make_filter(scenario, *, lam: float = 2.0, margin: float = 0.2, a_max: float = 20.0,
                slack_weight: float = 1e4, obstacles: bool = True) -> CBFFilter:
    """The ``cbf`` safety filter. Parameters ([controller.filter_params]): lam [1/s], the
    double pole of the exponential barrier condition (larger: later, harder avoidance);
    margin [m] added to the contact distance r_i + r_j (obstacles: R + r_i); a_max
    [m/s^2] the acceleration bound the filter may use per component, where the UAV sets no
    max_accel; slack_weight, the cost of a unit slack in the infeasible fallback;
    obstacles: barriers against the obstacles too (false: UAV-UAV only)."""
    return _make_filter(scenario, "controller.filter_params", lam, margin, a_max,
                        slack_weight, obstacles)


def _make_filter(scenario, field, lam, margin, a_max, slack_weight, obstacles) -> CBFFilter:
    """:func:`make_filter`, its refusals naming ``field``."""
    from .apf import checked

    if _daqp is None:
        raise ChoiceError("controller.filter" if "filter" in field else "controller.name",
                          "the cbf filter needs the QP solver daqp: "
                          "pip install \"testbed[baselines]\"")

    if not isinstance(obstacles, bool):
        raise ChoiceError(f"{field}.obstacles", f"must be true or false, got {obstacles!r}")
    return CBFFilter(scenario, lam=checked(f"{field}.lam", lam, 0.0, True),
                     margin=checked(f"{field}.margin", margin, 0.0),
                     a_max=checked(f"{field}.a_max", a_max, 0.0, True),
                     slack_weight=checked(f"{field}.slack_weight", slack_weight, 0.0, True),
                     obstacles=obstacles)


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
         kv: float | None = None, epsilon: float | None = None, lam: float = 2.0,
         margin: float = 0.2, a_max: float = 20.0, slack_weight: float = 1e4) -> FilteredLaw:
    """The ``cbf`` controller: the nominal law consensus + attraction + damping (the
    paper's terms with k2 = k4 = 0; k1, k3, kv, epsilon default to [protocol]'s) followed
    by the CBF filter (lam, margin, a_max, slack_weight as in :func:`make_filter`)."""
    from .apf import FieldLaw, gains

    nominal = FieldLaw(scenario, **gains(scenario, k1=k1, k3=k3, kv=kv, epsilon=epsilon,
                                         k2=0.0, k4=0.0))
    return FilteredLaw(nominal, _make_filter(scenario, "controller.params", lam, margin, a_max,
                                             slack_weight, True))
