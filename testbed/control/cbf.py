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
law is not the paper's. Pure numpy + daqp (MIT).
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
    ``unsafe_steps``: the steps with some h < 0 or an infeasible QP;
    ``last_rows``: the barrier rows (A, b) of the last step, over all its UAVs (for tests).
    """

    def __init__(self, scenario, *, lam: float, margin: float, a_max: float,
                 slack_weight: float, obstacles: bool = True, barrier: str = "braking",
                 gamma: float = 1.0, brake: float = 0.8):
        require_daqp()
        self.lam, self.margin, self.slack_weight = lam, margin, slack_weight
        self.barrier, self.gamma = barrier, gamma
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
        self.brake_accel = brake * self.a_max  # a_i: what the braking barrier assumes
        self.max_speed = np.array([u.max_speed for u in uavs], dtype=float)
        self.min_speed = np.array([u.min_speed for u in uavs], dtype=float)
        self.hover = np.array([u.hover_speed for u in uavs], dtype=float)
        theta = np.array([math.inf if u.max_turn_rate is None else u.max_turn_rate * self.dt
                          for u in uavs])
        self.turn_tan = np.where(theta < 0.5 * math.pi, np.tan(np.where(
            np.isfinite(theta), theta, 0.0)), np.inf)
        self.infeasible_steps = 0
        self.braking_steps = 0
        self.unsafe_steps = 0
        self.unsafe_now = False
        self.last_rows = (np.zeros((0, 2 * self.n)), np.zeros(0))

    def summary(self) -> dict:
        """The filter's summary keys."""
        return {"filter_infeasible_steps": self.infeasible_steps,
                "filter_braking_steps": self.braking_steps,
                "filter_unsafe_steps": self.unsafe_steps}

    # ------------------------------------------------------------------ rows
    def barrier_rows(self, x, v, box):
        """The barrier rows that can bind within the box: (rows (M, 2N), right sides (M,)),
        each row the half-plane row . u <= b over the stacked u = [u_0x, u_0y, u_1x, ...].
        Sets ``self.unsafe_now``: some pair in reach has h < 0 (or |dp| <= D)."""
        n = self.n
        rows, rhs = [], []
        self.unsafe_now = False
        speed = np.sqrt((v * v).sum(axis=1))
        if n > 1:
            pi, pj = uav_pairs(x, self._pair_reach(speed, box))
            if len(pi):
                a_pair = self.brake_accel[pi] + self.brake_accel[pj]
                big_d = self.radii[pi] + self.radii[pj] + self.margin
                b, nrm = self._rhs(x[pi] - x[pj], v[pi] - v[pj], big_d, a_pair)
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
            moving = self.source.velocities  # (a moving disc: the relative velocity)
            oi, ok = self.obstacles.near(x, self._obstacle_reach(speed, box, moving))
            if len(oi):
                dp = x[oi] - self.obstacles.centers[ok]
                dv = v[oi] if moving is None else v[oi] - moving[ok]
                big_d = self.obstacles.radii[ok] + self.radii[oi] + self.margin
                b, nrm = self._rhs(dp, dv, big_d, self.brake_accel[oi])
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

    def _pair_reach(self, speed, box) -> float:
        """The UAV-UAV distance [m] beyond which no pair row can bind for any speed in the
        state (right side / |dp| >= K = sqrt(2) (A_i + A_j) there)."""
        k = SQRT2 * 2.0 * float(box.max())
        dmax = 2.0 * float(self.radii.max()) + self.margin
        w = 2.0 * float(speed.max())  # the largest closing speed
        if self.barrier == "ecbf":  # lam^2 (d^2 - D^2) / (2 d) - 2 lam w >= K
            q = (k + 2.0 * self.lam * w) / (self.lam * self.lam)
            return q + math.sqrt(q * q + dmax * dmax)
        return dmax + self._braking_reach(w, k, 2.0 * float(self.brake_accel.min()),
                                          2.0 * float(self.brake_accel.max()))

    def _obstacle_reach(self, speed, box, moving):
        """Per UAV, the centre distance [m] to any obstacle beyond which no obstacle row
        can bind (as :meth:`_pair_reach`, K = sqrt(2) A_i)."""
        w = speed + (0.0 if moving is None or not len(moving)
                     else float(np.sqrt((moving * moving).sum(axis=1)).max()))
        if self.barrier == "ecbf":
            lam = self.lam
            q = (2.0 * lam * w + SQRT2 * box) / (lam * lam)
            # a row binds only if |dp| < q + sqrt(q^2 + D^2), D = R_k + r_i + margin: a
            # surface distance below q + sqrt(q^2 + (R_k + c)^2) - R_k, which decreases
            # with R_k, so q + sqrt(q^2 + (r_i + margin)^2) bounds it for every obstacle
            return q + np.sqrt(q * q + (self.radii + self.margin) ** 2)
        a = self.brake_accel
        # a surface distance beyond r_i + margin + the braking reach (obstacle radius added)
        return (self.radii + self.margin + float(self.obstacles.radii.max())
                + self._braking_reach(w, SQRT2 * box, a, a))

    def _braking_reach(self, w, k, a_lo, a_hi):
        """|dp| - D [m] beyond which the braking row's right side is >= k for closing
        speeds up to w: there s = sqrt(2 a (|dp| - D)) >= w + c, c^3 = (k + a_hi)/gamma,
        so gamma h^3 >= k + a_hi and the term a dp.dv / (|dp| s) >= -a_hi."""
        s = w + np.cbrt((k + a_hi) / self.gamma)
        return s * s / (2.0 * a_lo)

    def _rhs(self, dp, dv, big_d, a_pair):
        """(right side b, unit dp n) of each row -n . (u_i - u_j) <= b: the barrier
        condition divided by |dp| (ecbf: by 2 |dp|); sets ``unsafe_now`` when some h < 0."""
        d2 = (dp * dp).sum(axis=1)
        d = np.sqrt(np.maximum(d2, 1e-24))
        nrm = dp / d[:, None]
        if self.barrier == "ecbf":
            lam = self.lam
            h = d2 - big_d * big_d
            b = (2.0 * (dv * dv).sum(axis=1) + 4.0 * lam * (dp * dv).sum(axis=1)
                 + lam * lam * h) / (2.0 * d)
        else:
            closing = (dp * dv).sum(axis=1) / d  # d|dp|/dt
            inside = d <= big_d
            s = np.sqrt(2.0 * a_pair * np.where(inside, 1.0, d - big_d))
            h = np.where(inside, -1.0, s + closing)
            # h' = n . (u_i - u_j) + (|dv|^2 - closing^2)/|dp| + a closing / s >= -gamma h^3
            tangential = np.maximum((dv * dv).sum(axis=1) - closing * closing, 0.0) / d
            b = self.gamma * h ** 3 + tangential + a_pair * closing / s
            b = np.where(inside, -a_pair, b)  # within D: push apart at the braking rate
        if (h < 0.0).any():
            self.unsafe_now = True
        return b, nrm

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
        unsafe = self.unsafe_now
        if len(b_all):
            flat = u_nom.ravel()
            bind = a_all @ flat > b_all  # rows u_nom breaks; none: u_nom is the optimum
            if bind.any():
                cols = np.flatnonzero(np.abs(a_all).sum(axis=0) > 0.0)
                idx = np.unique(cols // 2)  # the UAVs of the rows
                before = self.infeasible_steps
                u[idx] = self._solve(idx, v, u_nom, box, a_all, b_all)
                unsafe = unsafe or self.infeasible_steps > before
        self.unsafe_steps += bool(unsafe)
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
