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

With a scenario's [sensing] (range, noise: ``testbed.core.sensing``), the obstacle and
UAV pairs the neighbour lists give are those each UAV senses, at the relative positions
it senses them (:func:`testbed.core.sensing.sense_pairs`), before the law (the escape
rule takes the sensed obstacles at their centres); the output then carries no metric
hints (the metrics search the true state).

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
from .consensus import LaplacianOperator, ReceivedConsensus, edge_array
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
        sensing=None,
        seed: int = 0,
    ):
        self.p = params
        # [sensing] (spec.model.Sensing): (seed, range [m], noise [m], core.sensing) of
        # the pass core.sensing.sense_pairs over the step's pairs; None: exact sensing
        self._sense = _sense_of(sensing, seed)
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
        self._received = None  # what the links delivered, in the state of this call
        self._rx = ReceivedConsensus(self.n)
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
        self._terms = _terms()  # compiled here, not in the first step

    def _constants(self, params) -> None:
        """The law's constants, computed once: v0 when constant, the parameters and flags
        of :func:`terms.paper_law` (prm, flg), the work arrays of V and the escape rule."""
        self._d0_uncapped = self.d0_cap == math.inf  # min(d0, inf) is d0
        self._att_all = bool(self.att_mask.all())
        self._v0 = None if params.v0.rotating else params.v0.at(0.0)
        if self._v0 is not None:  # constant v0 as a full (N, 2) array: zeta - v0 row by row
            self._v0 = np.tile(self._v0, (self.n, 1))
            self._v0.flags.writeable = False
        self._dprm = np.array([float(params.d0_min), float(params.k0)])
        self._speeds_out = np.empty(3)
        self._detect = (None if params.detection_range is None
                        else np.full(self.n, float(params.detection_range)))
        p = params
        self._prm = np.array([
            p.k2, p.eta, p.n, p.k_collision, p.d_safe, p.k4, -float(p.kv), -float(p.k1),
            -float(p.epsilon), p.k3, 0.5 * p.epsilon,
            self.d0_cap if self.d0_cap != math.inf else 0.0, p.kappa], dtype=float)
        self._flg = np.array([self.goals is not None, self._att_all, 1,  # 1: L as CSR
                              not self._d0_uncapped, p.gradients == "exact",
                              p.detection_range is not None, p.right_hand_rule, 0],
                             dtype=np.int64)
        self._goals_arg = self.goals if self.goals is not None else np.zeros((1, 2))
        self._csr: dict[int, tuple] = {}  # id(edges) -> the law's consensus arguments
        self._energy_out, self._energy_work = np.empty(4), np.empty(self.n)
        self._best, self._best_f1 = np.empty(self.n, dtype=np.int64), np.empty(self.n)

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
            sensing=scenario.sensing, seed=scenario.seed,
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
        self._received = state.received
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
        """The links the law runs on in this call (:meth:`see`): those holding a message
        both ways when the state carries what the links delivered, else the state's edges,
        else the schedule's at t."""
        if self._received is not None:
            return self._received.linked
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
        """Eqs. (15)-(17) from :meth:`_prepare`'s quantities: :func:`terms.paper_law`, V
        by :func:`terms.energy`, then the escape rule's push (:func:`terms.escape`). With
        [sensing], the pairs within reach are those the UAVs sense
        (:func:`core.sensing.sense_pairs`)."""
        p, n, law = self.p, self.n, self._terms
        pi, pj, pair_d, prel = self._uav_pairs(x, geometry=True, motion=motion)
        if self._sense is not None:
            seed, reach, sigma, sensing = self._sense
            oi, ok, orel, odist, surf, pi, pj, prel, pair_d = sensing.sensed(
                oi, ok, orel, odist, surf, self.obstacles.radii, pi, pj, prel, pair_d, seed,
                sensing.step_of(t, self.dt), reach, sigma)
        ptr, idx, val, cons_in, e0, e1 = self._consensus_input(x, edges)
        cons, att, rep, coll, damp, u, dv = (np.empty((n, 2)) for _ in range(7))
        weight_on = np.empty(n, dtype=bool)
        e_edges, u_att, u_rep, u_pair = (np.empty(len(e0)), np.empty(n), np.empty(len(oi)),
                                         np.empty(len(pi)))
        law.paper_law(x, v, self.offsets, self._goals_arg, self.att_mask, ptr, idx, val,
                      cons_in, e0, e1, d0, detect, oi, surf, orel, odist, pi, pj, pair_d, prel,
                      v0 if self._v0 is not None else np.asarray(v0, dtype=float).reshape(1, 2),
                      self._prm, self._flg, cons, att, rep, coll, damp, u, weight_on, e_edges,
                      u_att, u_rep, u_pair, dv)
        ext = self._energy_out
        law.energy(e_edges, u_att, self.att_mask, u_rep, u_pair, dv, weight_on, self._prm,
                   self._flg, self._energy_work, ext)
        zero = self._zero_term
        esc = zero
        if p.escape:
            esc = np.empty((n, 2))
            law.escape(x, speeds, t, oi, ok, self.obstacles.centers, self.obstacles.radii, d0,
                       self._goals_arg, weight_on, int(self.goals is not None),
                       int(not self._d0_uncapped), self._prm, p.k_escape, self._slow_since,
                       self._clear_since, self._escaping, self._sigma, self._best,
                       self._best_f1, esc)
            if len(oi) and self.goals is not None:
                u += esc
            else:
                esc = zero
        terms = {"consensus": cons, "attraction": att if self.goals is not None else zero,
                 "repulsion": rep if len(oi) else zero, "escape": esc,
                 "collision": coll if len(pi) else zero, "damping": damp}
        return self._output(
            u=u, terms=terms, weight_on=weight_on if len(oi) else self._no_weight, d0=d0,
            edges=edges, pair_i=pi, pair_j=pj, pair_d=pair_d, energy=float(ext[2]),
            escaping=self._escaping.copy() if p.escape else self._not_escaping,
            obstacle_i=oi, obstacle_surf=surf, obstacle_horizon=r_lo if n else math.inf,
            speeds=speeds, weight_count=int(ext[3]), speed_min=s_min, speed_max=s_max,
        )

    def _consensus_input(self, x, edges):
        """L's CSR arrays (indices as int64), a placeholder for the law's unused
        precomputed product, and the edges' endpoints, once per edge set; with what the
        links delivered, the product on the received positions instead
        (:class:`ReceivedConsensus`, flag F_USE_CSR off), computed every call."""
        rx = self._received
        self._flg[self._terms.F_USE_CSR] = rx is None
        if rx is not None:
            return self._rx.args(self._terms, rx, x, self.offsets)[0]
        args = self._csr.get(id(edges))
        if args is None or args[6] is not edges:  # (the entry keeps the array: its id)
            if len(self._csr) > 64:
                self._csr.clear()
            lap, e0, e1 = self._edge_data(edges)
            m = lap.matrix
            args = self._csr[id(edges)] = (m.indptr.astype(np.int64), m.indices.astype(np.int64),
                                           m.data, _NO_ROWS, e0, e1, edges)
        return args[:6]

    def _speeds_pass(self, x, v):
        """(speeds, d0 (eq. 7), min(d0, cap), the smallest and largest speed, how far any
        UAV moved since the previous call or None) by :func:`terms.speeds`: the step's
        quantities before the lists. The motion lets the neighbour lists skip their
        displacement checks while the accumulated motion shows they hold."""
        n, xp, moved, law = self.n, self._x_prev, self._moved(x), self._terms
        speeds, d0, ext = np.empty(n), np.empty(n), self._speeds_out
        d0_eff = d0 if self._d0_uncapped else np.empty(n)
        law.speeds(x, v, xp if moved else x, self._dprm, self.d0_cap, moved, speeds, d0, d0_eff,
                   ext)
        s_min, s_max, motion = ext.tolist()
        if not n:
            s_min = s_max = math.nan
        return speeds, d0, d0_eff, s_min, s_max, motion if moved else None

    def _moved(self, x) -> bool:
        """Whether the lists need the motion since the previous call (incomplete lists
        and a previous call of the same size)."""
        xp = self._x_prev
        return (not (self._obstacle_pairs.complete and self._uav_pairs.complete)
                and xp is not None and xp.shape == x.shape and self.n > 0)

    def _output(self, **values) -> ControlOutput:
        """The step's ControlOutput: ``values`` and what the neighbour lists know; no
        hints with [sensing] (the pairs are the sensed ones, not the world's: the metrics
        search the true state themselves)."""
        d2 = self._uav_pairs.min_d2
        obst = self._obstacle_pairs
        meaning = {k: values.pop(k) for k in _MEANING}
        if self._sense is not None:
            return built(ControlOutput, **meaning, hints=None)
        return built(ControlOutput, **meaning, hints=built(
            MetricHints,
            **values, pair_horizon=self.p.d_safe,
            min_pair_distance=None if d2 is None else math.sqrt(d2),
            all_obstacle_i=obst.all_i, all_obstacle_surf=obst.all_surf, obstacle_room=obst.room,
            obstacle_clearance=None, all_obstacle_clearance=None,
        ))


def _sense_of(sensing, seed: int):
    """(seed, range [m], noise [m], :mod:`core.sensing`) of a [sensing] table, imported
    with the first law that senses; None without one or with a perfect one."""
    if sensing is None or sensing.perfect:
        return None
    from ..core import sensing as module

    return int(seed), float(sensing.range), float(sensing.noise), module


def _terms():
    """:mod:`terms`, its laws compiled (:func:`terms.typed`): imported with the first law
    made, not with this module (reading a scenario does not load the compiler)."""
    from . import terms

    terms.typed()
    return terms


def _schedule(topology) -> list[tuple[float, np.ndarray]]:
    """The topology's schedule [(from_time, edges)] in order (no edges without one)."""
    if topology is None:
        return [(0.0, np.empty((0, 2), dtype=np.intp))]
    return [(-math.inf, edge_array(topology.edges))] + [
        (sw.at, edge_array(sw.edges)) for sw in topology.switches
    ]
