"""The paper's combined protocol, eqs. (15)-(17), with the corrections of protocol.md.

u_i = k1 sum_j a_ij(t) [(xi_j - r_j) - (xi_i - r_i)]              consensus
    + k2_i sum_k F_rep,ik                                          obstacles, eqs. (6)-(10)
    + k3 F_att,i                                                   target, eqs. (4)-(5)
    + k4 sum_{j: d_ij <= d_safe} F_ij                              other UAVs, eqs. (11)-(13)
    - kv (zeta_i - v0(t))                                          damping toward v0

with the dynamic influence distance d0_i = d0_min + k0 s_i (eq. 7), clamped to
min(d0_i, d1, d2) (``d0_clamp``), and the variable weight of Remark 2: k2_i = k2 while UAV i
detects an obstacle, else 0. Optional local rules ``escape`` and ``right_hand_rule``
(protocol.md, "Local rules"); the paper names none.

A controller is any object with ``__call__(state, t) -> ControlOutput``; this one is built
from a Scenario by :func:`PaperProtocol.from_scenario`. Its only state is the escape
rule's timers, so one instance belongs to one run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..core.state import SwarmState, built
from .base import ControlOutput, MetricHints
from . import potentials as pot
from .consensus import LaplacianOperator, edge_array
from ..core.arrays import amax, amin, asum, mul_rows, row_norms2, rows, sub_row
from ..core.spatial import ObstacleIndex, ObstaclePairList, PairList

_NO_ROWS = np.zeros((1, 2))  # the placeholder of the kernel's unused precomputed product
COMPLETE_MAX_PAIRS = 256  # up to this many pairs the neighbour lists hold all of them
TERMS = ("consensus", "repulsion", "attraction", "collision", "damping", "escape")
# the ControlOutput's own fields (the rest of a step's values are MetricHints)
_MEANING = ("u", "terms", "weight_on", "d0", "edges", "energy", "escaping")


@dataclass(frozen=True)
class V0:
    """Reference velocity v0(t): constant, or rotating V0 [-sin wt, cos wt], w = 2 pi / period."""

    constant: tuple[float, float] = (0.0, 0.0)
    speed: float | None = None  # rotating when set
    period: float | None = None

    @property
    def rotating(self) -> bool:
        return self.speed is not None

    def at(self, t: float) -> np.ndarray:
        if self.speed is None:
            return np.array(self.constant, dtype=float)
        w = 2.0 * math.pi / self.period
        return self.speed * np.array([-math.sin(w * t), math.cos(w * t)])


@dataclass(frozen=True)
class ProtocolParams:
    """Gains of the combined protocol eq. (15)-(17) (a scenario's ``[protocol]`` table);
    names as in scenario-format.md."""

    k1: float = 7.6
    k2: float = 18.0
    k3: float = 2.0
    k4: float = 1.0
    kv: float = 1.0
    epsilon: float = 0.03
    eta: float = 10.2
    n: float = 2.0
    k_collision: float = 3000.0
    d_safe: float = 10.0
    d0_min: float = 10.0
    k0: float = 1.0
    d0_clamp: bool = True
    detection_range: float | None = None  # None: each UAV's own d0
    attraction: str = "slots"  # "slots" | "common" | "leader"
    gradients: str = "exact"  # "exact" | "printed"
    escape: bool = False
    right_hand_rule: bool = False
    v0: V0 = field(default_factory=V0)
    # local-rule gains (project additions, documented in README)
    k_escape: float = 1.0
    kappa: float = 1.0


def influence_distance(speeds: np.ndarray, d0_min: float, k0: float) -> np.ndarray:
    """d0_i = d0_min + k0 s_i, eq. (7). (N,) [m]."""
    return d0_min + k0 * speeds


def placement_bound(centers: np.ndarray, radii: np.ndarray, target,
                    uav_diameter: float = 0.0) -> float:
    """min(d1, d2) of the paper's rule d0 <= min(d1, d2) (Section 3.2.2).

    d1: half the smallest surface gap between two obstacles; d2: the smallest surface
    distance from the target to an obstacle. inf where undefined (fewer than two
    obstacles, or no target). Gaps <= 0 (discs that touch or overlap: one obstacle built of
    several discs, a wall) are no passage and are left out, or the clamp would switch all
    avoidance off; so are gaps narrower than ``uav_diameter`` [m] (the smallest UAV's
    diameter: no UAV fits through, so a wall of discs a little apart is a wall too), and
    gaps with a third disc across the segment between the two centres (a closed pocket).
    """
    bound = math.inf
    m = len(radii)
    if m >= 2:
        rel = centers[:, None, :] - centers[None, :, :]
        gap = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel)) - radii[:, None] - radii[None, :]
        gap[np.diag_indices(m)] = np.inf
        gap[(gap <= 0.0) | (gap < uav_diameter)] = np.inf
        bound = min(bound, 0.5 * _open_gap(centers, radii, gap))
    if target is not None and m:
        d2 = np.sqrt(((centers - np.asarray(target)) ** 2).sum(axis=1)) - radii
        d2 = d2[d2 > 0.0]
        if len(d2):
            bound = min(bound, float(d2.min()))
    return bound


def _open_gap(centers: np.ndarray, radii: np.ndarray, gap: np.ndarray) -> float:
    """The smallest finite entry of the (M, M) surface-gap matrix ``gap`` whose passage is
    open: no third disc reaches across the segment between the two centres (discs that
    close the pocket between two others make that gap a dead end, not a passage). inf if
    none."""
    i, j = np.nonzero(np.triu(np.isfinite(gap), 1))
    for p in np.argsort(gap[i, j], kind="stable").tolist():
        a, b = centers[i[p]], centers[j[p]]
        d = b - a
        s = np.clip(((centers - a) @ d) / float(d @ d), 0.0, 1.0)
        dist = np.sqrt((((a + s[:, None] * d) - centers) ** 2).sum(axis=1))
        dist[[i[p], j[p]]] = np.inf
        if not np.any(dist < radii):
            return float(gap[i[p], j[p]])
    return math.inf


def slot_goals(target, offsets: np.ndarray, attraction: str) -> np.ndarray | None:
    """Goal g_i of each UAV: xi_G + r_i (slots, leader) or xi_G (common). None without target."""
    if target is None:
        return None
    g = np.asarray(target, dtype=float)
    if attraction == "common":
        return np.broadcast_to(g, offsets.shape).copy()
    return g + offsets


class PaperProtocol:
    """The combined protocol eq. (15)-(17) as a controller: ``ctrl(state, t) -> ControlOutput``."""

    def __init__(
        self,
        *,
        offsets: np.ndarray,
        params,
        target=None,
        obstacle_centers=np.empty((0, 2)),
        obstacle_radii=np.empty(0),
        topology=None,
        leader: int | None = None,
        dt: float = 0.01,
        uav_diameter: float = 0.0,
        list_types: tuple[type, type] = (PairList, ObstaclePairList),
    ):
        self.p = params
        self.offsets = np.asarray(offsets, dtype=float)
        self.n = len(self.offsets)
        self.target = None if target is None else np.asarray(target, dtype=float)
        self.obstacles = ObstacleIndex(obstacle_centers, obstacle_radii)
        skin = max(2.0, 0.4 * params.d_safe)  # Verlet skin of the neighbour lists [m]
        # small problems: every pair is a candidate (no displacement checks), and the
        # metrics get the exact minima from them
        pairs_type, obstacle_pairs_type = list_types  # (testbed.fast.spatial: compiled)
        self._obstacle_pairs = obstacle_pairs_type(self.obstacles, skin=skin,
                                                   complete_max=COMPLETE_MAX_PAIRS)
        self._uav_pairs = pairs_type(params.d_safe, skin=skin, complete_max=COMPLETE_MAX_PAIRS)
        self._x_prev: np.ndarray | None = None  # positions of the previous call
        self.goals = slot_goals(self.target, self.offsets, params.attraction)
        self.att_mask = np.ones(self.n, dtype=bool)
        if params.attraction == "leader":
            self.att_mask[:] = False
            if leader is not None:
                self.att_mask[leader] = True
        self.d0_cap = (
            placement_bound(self.obstacles.centers, self.obstacles.radii, self.target,
                            uav_diameter)
            if params.d0_clamp
            else math.inf
        )
        self.dt = dt
        self.schedule = _schedule(topology)  # [(from_time, edges)] in order
        self._given_edges = None  # the edges of the state of this call, when it has them
        self._edge_alias = (None, None, None)  # (a state's edges, the schedule's at t, the
        # array the law uses: the schedule's when the two are equal)
        self._seen_obstacles = None  # the state's Obstacles the lists were made for
        self._laplacians: dict[int, LaplacianOperator] = {}  # id(edges) of the schedule -> L
        # escape rule state (per UAV)
        self._slow_since = np.full(self.n, math.inf)
        self._clear_since = np.full(self.n, math.inf)
        self._escaping = np.zeros(self.n, dtype=bool)
        self._sigma = np.zeros(self.n)
        self._not_escaping = np.zeros(self.n, dtype=bool)  # escaping without the rule
        self._not_escaping.flags.writeable = False
        # the terms that are exactly zero (no target, no obstacle or UAV within reach) and
        # weight_on without detections: shared read-only arrays
        self._zero_term = np.zeros((self.n, 2))
        self._zero_term.flags.writeable = False
        self._no_weight = np.zeros(self.n, dtype=bool)
        self._no_weight.flags.writeable = False
        self._constants(params)

    def _constants(self, params) -> None:
        """The law's constants, computed once: v0 when constant, the gains as 0-d arrays."""
        self._d0_uncapped = self.d0_cap == math.inf  # min(d0, inf) is d0
        self._att_all = bool(self.att_mask.all())
        self._v0 = None if params.v0.rotating else params.v0.at(0.0)
        if self._v0 is not None:  # constant v0 as a full (N, 2) array: zeta - v0 row by row
            self._v0 = np.tile(self._v0, (self.n, 1))
            self._v0.flags.writeable = False
        # the gains as 0-d arrays: the same float64 products, without numpy's conversion of
        # a Python float operand on every call
        c = {name: np.array(float(getattr(params, name))) for name in
             ("d0_min", "k0", "k3", "epsilon")}
        self._c_d0_min, self._c_k0 = c["d0_min"], c["k0"]
        self._c_k3 = c["k3"]
        self._c_neg_k1 = np.array(-float(params.k1))
        self._c_neg_eps = np.array(-float(params.epsilon))
        self._c_half_eps = np.array(0.5 * params.epsilon)
        self._c_neg_kv = np.array(-float(params.kv))
        self._c_cap = np.array(float(self.d0_cap))
        self._c_zero = np.array(0.0)
        self._detect = (None if params.detection_range is None
                        else np.full(self.n, float(params.detection_range)))

    def _reach_at(self, speed: float) -> float:
        """min(d0_min + k0 speed, cap): the reach of a UAV at this speed (no detection
        range), by the operations of the per-UAV arrays."""
        r = self.p.d0_min + self.p.k0 * speed
        return r if self._d0_uncapped or not self.d0_cap < r else self.d0_cap

    @classmethod
    def from_scenario(cls, scenario, **kwargs) -> "PaperProtocol":
        """The law for ``scenario`` (``kwargs``: more of the class's own arguments)."""
        return cls(
            offsets=scenario.offsets,
            params=scenario.protocol,
            target=None if scenario.target is None else scenario.target.position,
            obstacle_centers=scenario.obstacle_centers,
            obstacle_radii=scenario.obstacle_radii,
            topology=scenario.topology,
            leader=scenario.formation.leader,
            dt=scenario.dt,
            uav_diameter=2.0 * float(scenario.radii.min()) if scenario.n_uavs else 0.0,
            **kwargs,
        )

    def edges_at(self, t: float) -> np.ndarray:
        if len(self.schedule) == 1:
            return self.schedule[0][1]
        current = self.schedule[0][1]
        for at, edges in self.schedule[1:]:
            if at <= t:
                current = edges
            else:
                break
        return current

    # ------------------------------------------------------------------ the law
    def _edge_data(self, edges: np.ndarray):
        """(Laplacian, first and second endpoints) of one edge array (the schedule's or a
        state's), made once per array object (the entry keeps it, so its id stays its)."""
        data = self._laplacians.get(id(edges))
        if data is None or data[3] is not edges:
            if len(self._laplacians) > 64:  # (a caller with new arrays every call)
                self._laplacians.clear()
            e = edge_array(edges)
            data = self._laplacians[id(edges)] = (
                LaplacianOperator(self.n, edges), np.ascontiguousarray(e[:, 0]),
                np.ascontiguousarray(e[:, 1]), edges)
        return data[:3]

    def see(self, state: SwarmState, t: float) -> None:
        """The world of ``state`` at t for this call: its edges in force (else the
        schedule's; the schedule's own array object at t where the two are equal, so
        that the output's edges are the same object whichever path computed a step) and
        its obstacles, whose index and candidate list are made again when the state
        carries other centres or radii than the ones they were made for (the d0 clamp
        keeps its value of the start)."""
        e = state.edges
        if e is not None:  # as the schedule's own array at t when they are equal
            own = self.edges_at(t)
            alias = self._edge_alias
            if alias[0] is not e or alias[1] is not own:
                same = own.shape == e.shape and np.array_equal(own, e)
                alias = self._edge_alias = (e, own, own if same else e)
            e = alias[2]
        self._given_edges = e
        obs = state.obstacles
        if obs is None or obs is self._seen_obstacles:
            return
        self._seen_obstacles = obs
        ix = self.obstacles
        if obs.radii.shape == ix.radii.shape and np.array_equal(obs.centres, ix.centers) \
                and np.array_equal(obs.radii, ix.radii):
            return
        old = self._obstacle_pairs
        self.obstacles = ObstacleIndex(obs.centres, obs.radii)
        self._obstacle_pairs = type(old)(self.obstacles, skin=old.skin,
                                         complete_max=COMPLETE_MAX_PAIRS)

    def edges_in_force(self, t: float) -> np.ndarray:
        """The state's edges of this call (:meth:`see`), else the schedule's at t."""
        e = self._given_edges
        return e if e is not None else self.edges_at(t)

    def __call__(self, state: SwarmState, t: float) -> ControlOutput:
        x, v = state.positions, state.velocities
        self.see(state, t)
        return self._law(x, v, t, *self._prepare(x, v, t))

    def _prepare(self, x, v, t):
        """The step's quantities before the law: the speeds, d0 (eq. 7) and its clamp, the
        edges and v0 in force, the reach and the UAV-obstacle pairs within it."""
        p = self.p
        n = self.n
        speeds, d0, d0_eff, s_min, s_max, motion = self._speeds_pass(x, v)
        edges = self.edges_in_force(t)
        v0 = self._v0 if self._v0 is not None else p.v0.at(t)
        # obstacles: variable weight + improved repulsion
        if p.detection_range is None:
            detect = reach = d0_eff
        else:
            detect = self._detect
            reach = np.maximum(d0_eff, detect)
        self._x_prev = x.copy()  # (a copy: the caller may reuse its arrays)
        if p.detection_range is None and p.k0 >= 0.0:
            # reach = min(d0_min + k0 s, cap) is monotone in s: its extremes are those of
            # the slowest and fastest UAV, by the same operations
            r_lo, r_hi = self._reach_at(s_min), self._reach_at(s_max)
        else:
            r_lo, r_hi = (float(reach.min()), float(reach.max())) if n else (math.inf, math.inf)
        oi, ok, surf, orel, odist = self._obstacle_pairs(x, reach, geometry=True, motion=motion,
                                                         reach_max=r_hi)
        return (speeds, d0, d0_eff, s_min, s_max, motion, edges, v0, detect, r_lo, oi, ok, surf,
                orel, odist)

    def _law(self, x, v, t, speeds, d0, d0_eff, s_min, s_max, motion, edges, v0, detect, r_lo,
             oi, ok, surf, orel, odist) -> ControlOutput:
        """Eqs. (15)-(17) from :meth:`_prepare`'s quantities."""
        # Every quantity below is computed by the same floating-point operations, in the
        # same order, as the term-by-term form of eq. (15)-(17) (kept in the functions of
        # potentials and consensus); shared intermediate values are computed once, and
        # terms that are exactly zero are not added (u never holds -0.0: it starts as
        # 0.0 + consensus, as a sum from zeros would). The energy V adds each term's part
        # in TERMS order, from 0.0.
        p = self.p
        n = self.n
        energy = 0.0
        cons, e_cons = self._consensus_term(x, edges)
        if e_cons is not None:
            energy += e_cons
        att, dg, sqg, e_att = self._attraction_term(x)
        if e_att is not None:
            energy += e_att
        rep, esc, weight_on, weight_count, e_rep = self._repulsion_term(
            x, speeds, t, d0_eff, detect, oi, ok, surf, orel, odist, dg, sqg)
        if e_rep is not None:
            energy += e_rep
        pi, pj, pair_d, prel = self._uav_pairs(x, geometry=True, motion=motion)
        coll, e_coll = self._collision_term(v, pi, pj, pair_d, prel)
        if e_coll is not None:
            energy += e_coll
        # damping toward v0
        dv = v - v0 if self._v0 is not None else sub_row(v, v0)
        damp = self._c_neg_kv * dv
        energy += 0.5 * float(asum(row_norms2(dv)))  # pairwise over |dv_i|^2, as compiled
        zero = self._zero_term
        terms = {"consensus": cons, "attraction": zero if att is None else att,
                 "repulsion": zero if rep is None else rep,
                 "escape": zero if esc is None else esc,
                 "collision": zero if coll is None else coll, "damping": damp}
        # u = the terms summed in TERMS order from zeros
        u = cons + rep if rep is not None else cons + self._c_zero  # rep (a bincount) is never -0.0
        if att is not None:
            u += att
        if coll is not None:
            u += coll
        u += damp
        if esc is not None:
            u += esc
        return self._output(
            u=u, terms=terms, weight_on=weight_on, d0=d0, edges=edges,
            pair_i=pi, pair_j=pj, pair_d=pair_d, energy=energy,
            escaping=self._escaping.copy() if p.escape else self._not_escaping,
            obstacle_i=oi, obstacle_surf=surf,
            obstacle_horizon=r_lo if n else math.inf,
            speeds=speeds, weight_count=weight_count, speed_min=s_min, speed_max=s_max,
        )

    def _consensus_term(self, x, edges):
        """(consensus k1 sum_j a_ij (p_j - p_i), its energy or None without edges).

        k1 sum_j a_ij (p_j - p_i) = k1 (-(L p)) = (L p) (-k1) bit for bit; the energy
        (k1/2) sum_edges |p_i - p_j|^2 (each edge once; from the differences, not as
        p^T L p, which cancels catastrophically near the formation)."""
        lap, e0, e1 = self._edge_data(edges)
        pf = x - self.offsets
        cons = lap.product(pf) * self._c_neg_k1
        if not len(e0):
            return cons, None
        diff = rows(pf, e0) - rows(pf, e1)
        return cons, 0.5 * self.p.k1 * float(asum(row_norms2(diff)))

    def _attraction_term(self, x):
        """(k3 F_att, xi - g, |xi - g|^2, its energy): all None without goals."""
        if self.goals is None:
            return None, None, None, None
        dg = x - self.goals
        f_att = self._c_neg_eps * dg  # -epsilon (xi - g)
        if not self._att_all:
            f_att[~self.att_mask] = 0.0
        att = self._c_k3 * f_att
        sqg = row_norms2(dg)
        u_att = self._c_half_eps * sqg
        return att, dg, sqg, self.p.k3 * float(asum(u_att if self._att_all
                                                     else u_att[self.att_mask]))

    def _repulsion_term(self, x, speeds, t, d0_eff, detect, oi, ok, surf, orel, odist, dg, sqg):
        """(the obstacles' k2_i sum_k F_rep,ik, the escape rule's term, weight_on, its count,
        the energy): the variable weight and the improved repulsion, eqs. (6)-(10), on the
        UAV-obstacle pairs within reach; None for a term that is exactly zero."""
        p = self.p
        n = self.n
        if not len(oi):
            if p.escape:
                self._escape_none(t)
            return None, None, self._no_weight, 0, None
        weight_on = np.zeros(n, dtype=bool)
        if p.detection_range is None:
            weight_on[oi] = True  # every pair within reach = detect is detected
        else:
            weight_on[oi[surf <= detect[oi]]] = True
        weight_count = int(np.count_nonzero(weight_on))
        d0_pair = d0_eff[oi]
        if dg is None:
            to_goal = d_goal = None
        else:
            to_goal = -rows(dg, oi)  # g - xi: -(xi - g), the same magnitude and direction
            d_goal = np.sqrt(sqg[oi])
        f, u_rep = pot.repulsion_from_geometry(orel, odist, surf, to_goal, d_goal, d0_pair,
                                               p.eta, p.n, p.gradients)
        esc = None
        if p.detection_range is None and not p.escape:
            # w = k2 on every pair: w f = k2 f, w u = k2 u elementwise
            rep = pot.scatter_sum(oi, p.k2 * f, n)
            e_rep = float(asum(p.k2 * u_rep))
        else:
            w = np.where(weight_on[oi], p.k2, 0.0)
            rep = pot.scatter_sum(oi, w[:, None] * f, n)
            e_rep = float(asum(w * u_rep))
            if p.escape:
                c, r = self.obstacles.centers[ok], self.obstacles.radii[ok]
                g = None if self.goals is None else self.goals[oi]
                esc = self._escape(x, speeds, t, oi, ok, c, r, d0_pair, g, w)
        return rep, esc, weight_on, weight_count, e_rep

    def _collision_term(self, v, pi, pj, pair_d, prel):
        """(k4 sum_{j: d_ij <= d_safe} F_ij, its energy) on the UAV pairs sensed within
        d_safe (not the communication graph), eqs. (11)-(13); (None, None) without pairs."""
        if not len(pi):
            return None, None
        p = self.p
        d, n_ij = pot.pair_geometry_from(prel, pair_d, pi, pj)
        mag, u_pair = pot.pair_terms(d, p.k_collision, p.d_safe, p.gradients)
        f_ij = mul_rows(n_ij, mag)
        if p.right_hand_rule:
            closing = np.einsum("ij,ij->i", v[pi] - v[pj], prel) < 0.0
            right = np.stack([n_ij[:, 1], -n_ij[:, 0]], axis=1)
            f_ij = f_ij + np.where(closing, p.kappa * mag, 0.0)[:, None] * right
            # for j, n_ji = -n_ij and perp_right(n_ji) = -right: both turn right
        coll = p.k4 * pot.scatter_difference(pi, pj, f_ij, self.n)
        return coll, p.k4 * float(asum(u_pair))

    def _speeds_pass(self, x, v):
        """(speeds, d0, min(d0, cap), their smallest and largest speed, how far any UAV
        moved since the previous call or None): the step's quantities before the lists.
        The motion lets the neighbour lists skip their displacement checks while the
        accumulated motion shows they hold."""
        n = self.n
        xp = self._x_prev
        moved = self._moved(x)
        speeds = np.sqrt(row_norms2(v))
        d0 = influence_distance(speeds, self._c_d0_min, self._c_k0)
        d0_eff = d0 if self._d0_uncapped else np.minimum(d0, self._c_cap)
        motion = math.sqrt(float(amax(row_norms2(x - xp)))) if moved else None
        s_min = float(amin(speeds)) if n else math.nan
        s_max = float(amax(speeds)) if n else math.nan
        return speeds, d0, d0_eff, s_min, s_max, motion

    def _moved(self, x) -> bool:
        """Whether the lists need the motion since the previous call (incomplete lists
        and a previous call of the same size)."""
        xp = self._x_prev
        return (not (self._obstacle_pairs.complete and self._uav_pairs.complete)
                and xp is not None and xp.shape == x.shape and self.n > 0)

    def _output(self, **values) -> ControlOutput:
        """The step's ControlOutput: ``values`` and what the neighbour lists know."""
        d2 = self._uav_pairs.min_d2
        obst = self._obstacle_pairs
        meaning = {k: values.pop(k) for k in _MEANING}
        return built(ControlOutput, **meaning, hints=built(
            MetricHints,
            **values, pair_horizon=self.p.d_safe,
            min_pair_distance=None if d2 is None else math.sqrt(d2),
            all_obstacle_i=obst.all_i, all_obstacle_surf=obst.all_surf, obstacle_room=obst.room,
            obstacle_clearance=None, all_obstacle_clearance=None,
        ))

    # ------------------------------------------------------------------ escape rule
    def _escape_none(self, t: float) -> None:
        clear = self._escaping & ~np.isfinite(self._clear_since)
        self._clear_since[clear] = t
        self._release(t)

    def _release(self, t: float) -> None:
        done = self._escaping & (t - self._clear_since >= 2.0)
        self._escaping[done] = False
        self._clear_since[done] = math.inf

    def _escape(self, x, speeds, t, oi, ok, c, r, d0_pair, g, w):
        """Escape rule (protocol.md "Local rules"): a UAV slower than 0.5 m/s for >= 2 s,
        > 2 m from its goal, with an obstacle ahead (-n_ov . n_vG > cos 75 deg), adds
        k_escape F1 sigma perp(n_ov); sigma is fixed when the rule starts; released 2 s
        after no obstacle is ahead."""
        n = self.n
        out = np.zeros((n, 2))
        if self.goals is None:
            return out
        rel = x[oi] - c
        dist = np.linalg.norm(rel, axis=1)
        n_ov = rel / np.maximum(dist, 1e-12)[:, None]
        to_goal = g - x[oi]
        d_goal = np.linalg.norm(to_goal, axis=1)
        n_vg = to_goal / np.maximum(d_goal, 1e-12)[:, None]
        ahead_pair = (-(n_ov * n_vg).sum(axis=1) > math.cos(math.radians(75.0))) & (w > 0)
        f1 = pot.repulsion_f1(x[oi], g, c, r, d0_pair, self.p.eta, self.p.n)
        # the obstacle of each UAV: the one ahead with the largest F1
        score = np.where(ahead_pair, f1, -1.0)
        best = np.full(n, -1)
        best_score = np.full(n, -1.0)
        order = np.argsort(score, kind="stable")
        best[oi[order]] = order  # last write wins: the largest score per UAV
        best_score[oi[order]] = score[order]
        ahead = best_score >= 0.0
        d_to_goal = np.linalg.norm(self.goals - x, axis=1)
        slow = (speeds < 0.5) & (d_to_goal > 2.0)
        self._slow_since[~slow] = math.inf
        newly = slow & ~np.isfinite(self._slow_since)
        self._slow_since[newly] = t
        start = ahead & ~self._escaping & (t - self._slow_since >= 2.0)
        if np.any(start):
            idx = np.nonzero(start)[0]
            b = best[idx]
            to_g = g[b] - c[b]
            cross = n_ov[b, 0] * to_g[:, 1] - n_ov[b, 1] * to_g[:, 0]
            self._sigma[idx] = np.where(cross < 0.0, -1.0, 1.0)
            self._escaping[idx] = True
        # release bookkeeping
        self._clear_since[self._escaping & ahead] = math.inf
        lost = self._escaping & ~ahead & ~np.isfinite(self._clear_since)
        self._clear_since[lost] = t
        self._release(t)
        act = self._escaping & ahead
        if np.any(act):
            idx = np.nonzero(act)[0]
            b = best[idx]
            perp = np.stack([-n_ov[b, 1], n_ov[b, 0]], axis=1)
            out[idx] = (self.p.k_escape * f1[b] * self._sigma[idx])[:, None] * perp
        return out


def _schedule(topology) -> list[tuple[float, np.ndarray]]:
    """The topology's schedule [(from_time, edges)] in order (no edges without one)."""
    if topology is None:
        return [(0.0, np.empty((0, 2), dtype=np.intp))]
    return [(-math.inf, edge_array(topology.edges))] + [
        (sw.at, edge_array(sw.edges)) for sw in topology.switches
    ]
