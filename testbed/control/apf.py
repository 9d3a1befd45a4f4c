"""The classic artificial potential field of Khatib, the method the paper improves on.

O. Khatib, "Real-time obstacle avoidance for manipulators and mobile robots", The
International Journal of Robotics Research 5(1), 1986, pp. 90-98: a goal attracts, each
obstacle repels within a constant influence distance d0 with the potential

    U_rep = 0.5 eta (1/rho - 1/d0)^2   for rho < d0, else 0       (rho: surface clearance)
    F_rep = -grad U_rep = eta (1/rho - 1/d0) / rho^2 n_ov          (n_ov: outward normal)

and no goal factor: near an obstacle that stands close to the goal, the repulsion does not
vanish at the goal, so the UAV settles where attraction and repulsion balance, short of
its slot (the "goal non-reachable with obstacles nearby" problem that the paper's d_G^n
factor, eq. (6), removes). The rest is the paper's law, eqs. (15)-(17), unchanged, so the
comparison isolates the obstacle field:

u_i = k1 sum_j a_ij [(xi_j - r_j) - (xi_i - r_i)]            consensus (the paper's)
    + k2 sum_k F_rep,ik                                       Khatib repulsion, constant d0
    + k3 (-epsilon (xi_i - g_i))                              attraction to the slot goal
    + k4 sum_{j: d_ij < d_safe} F_ij                          the paper's inter-UAV term
    - kv (zeta_i - v0(t))                                     damping toward v0

The weight k2 is constant (Remark 2's switched weight changes nothing here: the field is
zero outside d0). The gain eta is not the paper's: the paper's field carries the factor
d_G^n (d_G ~ 10^2 m, n = 2 make it ~10^4 times Khatib's at the same eta), so ``apf``'s eta
is matched to it (:func:`matched_eta`): at the reference clearance rho_ref = d0 / 2 and
the scenario's goal distance d_G,ref, |F_rep| of Khatib's field equals |F_rep| of the
paper's, eqs. (8)-(10), with the paper's eta and the same d0. A given ``eta`` is used
as it is. The terms are the paper's law's, :func:`terms.paper_law`, with its repulsion
without the goal factor (flag F_KHATIB, n = 1) and a constant d0.

Summary keys: every key of a paper run applies except ``energy``-based ones (V of eq. (20)
is the paper's Lyapunov function; this law reports none) and the variable-weight counts
(no switched weight).
"""

from __future__ import annotations

import math

import numpy as np

from ..core.spatial import uav_pairs
from .base import ChoiceError, ControlOutput, ObstacleSource, edge_key
from .consensus import LaplacianOperator, ReceivedConsensus, edge_array
from ..core.arrays import row_norms2
from .paper import _sense_of, _terms, slot_goals

TERMS = ("consensus", "repulsion", "attraction", "collision", "damping")


class FieldLaw:
    """A potential-field law of the paper's family: consensus + attraction + damping, with
    Khatib's obstacle repulsion (weight k2) and the paper's inter-UAV term (weight k4);
    k2 = k4 = 0 gives the nominal law of the safety-filter baselines.

    ``law(state, t) -> ControlOutput`` with terms consensus, repulsion, attraction,
    collision, damping (u is their sum). Gains as in :class:`ProtocolParams`; ``d0``
    [m] is the constant influence distance. With [sensing], the pairs within d0 and
    d_safe are those the UAVs sense (:func:`core.sensing.sense_pairs`).
    """

    def __init__(self, scenario, *, k1: float, k2: float, k3: float, k4: float, kv: float,
                 epsilon: float, eta: float, d0: float, k_collision: float, d_safe: float):
        self.k1, self.k2, self.k3, self.k4, self.kv = k1, k2, k3, k4, kv
        self.epsilon, self.eta, self.d0 = epsilon, eta, d0
        self.k_collision, self.d_safe = k_collision, d_safe
        self.n = scenario.n_uavs
        self.offsets = scenario.offsets
        p = scenario.protocol
        target = None if scenario.target is None else scenario.target.position
        self.goals = slot_goals(target, self.offsets, p.attraction)
        self.att_mask = np.ones(self.n, dtype=bool)
        if p.attraction == "leader":
            self.att_mask[:] = False
            if scenario.formation.leader is not None:
                self.att_mask[scenario.formation.leader] = True
        self.v0 = p.v0
        self.source = ObstacleSource(scenario.obstacle_centers, scenario.obstacle_radii)
        self.obstacles = self.source.index
        self.topology = scenario.topology
        self._laplacians: dict[tuple, tuple] = {}
        self._given: tuple = (None, None)  # (the state's edges seen last, their entry)
        # terms.paper_law's parameters and flags: Khatib's field (no goal factor, n = 1,
        # constant d0), constant weight k2, exact gradients
        self._prm = np.array([k2, eta, 1.0, k_collision, d_safe, k4, -kv, -k1, -epsilon, k3,
                              0.5 * epsilon, 0.0, 0.0])
        self._flg = np.array([self.goals is not None, bool(self.att_mask.all()), 1, 0, 1, 0, 0,
                              1], dtype=np.int64)
        self._goals_arg = self.goals if self.goals is not None else np.zeros((1, 2))
        self._d0 = np.full(self.n, float(d0))
        self._rx = ReceivedConsensus(self.n)
        self._terms = _terms()
        self.dt = scenario.dt
        self._sense = _sense_of(scenario.sensing, scenario.seed)  # [sensing], or None

    def edges_at(self, t: float, given=None) -> tuple:
        """The links in force at t and the law's consensus arguments (CSR rows of L as
        int64, the edges' endpoints; made once per edge set): the state's ``given``
        (E, 2) when it carries them, else the scenario's schedule."""
        if given is not None:
            if given is self._given[0]:
                return self._given[1]
            key = edge_key(given)
        else:
            key = self.topology.edges_at(t) if self.topology is not None else ()
        found = self._laplacians.get(key)
        if found is None:
            edges = edge_array(key)
            m = LaplacianOperator(self.n, edges).matrix
            found = self._laplacians[key] = (edges, (
                m.indptr.astype(np.int64), m.indices.astype(np.int64), m.data, np.zeros((1, 2)),
                np.ascontiguousarray(edges[:, 0]), np.ascontiguousarray(edges[:, 1])))
        if given is not None:
            self._given = (given, found)
        return found

    def __call__(self, state, t: float) -> ControlOutput:
        x, v, n = state.positions, state.velocities, self.n
        edges, csr = self.edges_at(t, state.edges)
        rx = state.received
        self._flg[self._terms.F_USE_CSR] = rx is None
        if rx is not None:  # the consensus term on what the links delivered
            csr, edges = self._rx.args(self._terms, rx, x, self.offsets)
        self.obstacles = self.source.at(state)
        ix = self.obstacles
        oi = ok = pi = pj = np.empty(0, dtype=np.intp)
        if self.k2 != 0.0 and len(ix):
            oi, ok = ix.near(x, self.d0)
        if self.k4 != 0.0 and n > 1:
            pi, pj = uav_pairs(x, self.d_safe)
        orel, prel = x[oi] - ix.centers[ok], x[pi] - x[pj]  # the pairs' geometry
        odist, pair_d = np.sqrt(row_norms2(orel)), np.sqrt(row_norms2(prel))
        osurf = odist - ix.radii[ok]
        if self._sense is not None:  # the pairs the UAVs sense (core.sensing)
            seed, reach, sigma, sensing = self._sense
            oi, ok, orel, odist, osurf, pi, pj, prel, pair_d = sensing.sensed(
                oi, ok, orel, odist, osurf, ix.radii, pi, pj, prel, pair_d, seed,
                sensing.step_of(t, self.dt), reach, sigma)
        cons, att, rep, coll, damp, u, dv = (np.zeros((n, 2)) for _ in range(7))
        self._terms.paper_law(
            x, v, self.offsets, self._goals_arg, self.att_mask, *csr, self._d0, self._d0, oi,
            osurf, orel, odist, pi, pj, pair_d, prel,
            np.asarray(self.v0.at(t), dtype=float).reshape(1, 2), self._prm, self._flg, cons,
            att, rep, coll, damp, u, np.empty(n, dtype=bool), np.empty(len(csr[4])),
            np.empty(n), np.empty(len(oi)), np.empty(len(pi)), dv)
        terms = {"consensus": cons, "attraction": att, "damping": damp}
        if self.k2 != 0.0:  # (the nominal law of the filters has neither)
            terms["repulsion"] = rep
        if self.k4 != 0.0:
            terms["collision"] = coll
        return ControlOutput(u=u, terms=terms, edges=edges, d0=np.full(n, self.d0))


def checked(field: str, value, low: float = -math.inf, strict: bool = False) -> float:
    """``value`` as a float, finite and >= low (> low when strict), else a
    :class:`ChoiceError` naming ``field`` (an input error: exit 2, one line)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) \
        and math.isfinite(value) and (value > low if strict else value >= low)
    if not ok:
        bound = "" if low == -math.inf else f" {'>' if strict else '>='} {low:g}"
        raise ChoiceError(field, f"must be a finite number{bound}, got {value!r}")
    return float(value)


def gains(scenario, field: str = "controller.params", **given) -> dict:
    """The law's keyword arguments: ``given`` where not None, else [protocol]'s values
    (``d0`` defaults to ``d0_min``); refused (:class:`ChoiceError`) unless finite, and
    d0 and d_safe > 0."""
    p = scenario.protocol
    out = {name: getattr(p, name) for name in
           ("k1", "k2", "k3", "k4", "kv", "epsilon", "eta", "k_collision", "d_safe")}
    out["d0"] = p.d0_min
    out.update({k: v for k, v in given.items() if v is not None})
    return {k: checked(f"{field}.{k}", v, 0.0 if k in ("d0", "d_safe") else -math.inf,
                       strict=k in ("d0", "d_safe"))
            for k, v in out.items()}


def reference_goal_distance(scenario) -> float | None:
    """d_G,ref [m]: the mean over slot goals g_i and obstacle centres c_k of |g_i - c_k|, the
    goal distance a UAV has while it passes an obstacle (to within R_k + d0). None without
    a target or without obstacles (then there is no d_G^n to match)."""
    p = scenario.protocol
    target = None if scenario.target is None else scenario.target.position
    goals = slot_goals(target, scenario.offsets, p.attraction)
    centers = np.asarray(scenario.obstacle_centers, dtype=float).reshape(-1, 2)
    if goals is None or not len(goals) or not len(centers):
        return None
    rel = goals[:, None, :] - centers[None, :, :]
    return float(np.sqrt((rel * rel).sum(axis=2)).mean())


def matched_eta(eta: float, d0: float, d_goal: float, n: float, gradients: str = "exact"):
    """Khatib's eta [m^3/s^2] whose |F_rep| equals the paper's improved |F_rep| (eqs. (8)-(10),
    gain ``eta``, exponent ``n``, the same d0 [m]) at the clearance rho_ref = d0 / 2 [m],
    the UAV at goal distance ``d_goal`` [m] with its goal perpendicular to the obstacle's
    normal (|F| = sqrt(F1^2 + F2^2)). Both fields are linear in eta, so the ratio of the
    two magnitudes at one eta is the factor; each is :func:`terms.repulsion_pair`."""
    rho_ref = 0.5 * d0  # the obstacle: the unit disc at the origin, the UAV on its x axis
    at = (1.0 + rho_ref, 0.0, 1.0 + rho_ref, rho_ref, 0.0, -float(d_goal), float(d0))
    law = _terms()
    px, py, _, _ = law.repulsion_pair(*at, True, gradients == "exact", 1.0, float(n))
    kx, ky, _, _ = law.repulsion_pair(*at, False, True, 1.0, 1.0)
    return eta * math.sqrt(px * px + py * py) / math.sqrt(kx * kx + ky * ky)


def make(scenario, *, k1: float | None = None, k2: float | None = None,
         k3: float | None = None, k4: float | None = None, kv: float | None = None,
         epsilon: float | None = None, eta: float | None = None, d0: float | None = None,
         k_collision: float | None = None, d_safe: float | None = None) -> FieldLaw:
    """The ``apf`` controller. Parameters ([controller.params]; each defaults to the
    scenario's [protocol] value): k1 consensus gain [1/s^2]; k2 repulsion weight; k3
    attraction weight; k4 inter-UAV weight; kv damping [1/s]; epsilon attraction gain
    [1/s^2]; eta repulsion gain [m^3/s^2]; d0 the constant influence distance [m]
    (default d0_min); k_collision, d_safe the inter-UAV term's gain [m^4/s^2] and range [m].
    Without a given eta: :func:`matched_eta` of [protocol]'s eta at the scenario's
    :func:`reference_goal_distance` (the protocol's eta without target or obstacles).
    """
    g = gains(scenario, k1=k1, k2=k2, k3=k3, k4=k4, kv=kv, epsilon=epsilon, eta=eta, d0=d0,
              k_collision=k_collision, d_safe=d_safe)
    d_goal = reference_goal_distance(scenario)
    if eta is None and d_goal is not None:
        p = scenario.protocol
        g["eta"] = matched_eta(g["eta"], g["d0"], d_goal, p.n, p.gradients)
    return FieldLaw(scenario, **g)
