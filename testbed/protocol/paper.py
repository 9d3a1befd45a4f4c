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

from ..state import SwarmState
from . import potentials as pot
from .consensus import LaplacianOperator, edge_array, formation_edge_energy
from ..spatial import ObstacleIndex, ObstaclePairList, PairList

TERMS = ("consensus", "repulsion", "attraction", "collision", "damping", "escape")


@dataclass(frozen=True)
class ControlOutput:
    """What a controller returns for one control step.

    u: (N, 2) desired acceleration [m/s^2]. terms: name -> (N, 2) contribution (u is their
    sum). weight_on: (N,) bool, obstacle weight on (Remark 2). d0: (N,) influence distance
    eq. (7) before the clamp [m]. edges: (E, 2) links in force. pair_i, pair_j: UAV pairs
    within d_safe (i < j). pair_d: their distances [m]. energy: V of eq. (20), corrected.
    escaping: (N,) bool, escape rule active. obstacle_i, obstacle_surf: UAV index and
    surface distance |xi - c| - R [m] of every UAV-obstacle pair within the UAV's reach;
    the list is complete below ``obstacle_horizon`` [m], as pair_d is below
    ``pair_horizon`` (= d_safe). Metrics use them to avoid a second search.
    """

    u: np.ndarray
    terms: dict[str, np.ndarray]
    weight_on: np.ndarray
    d0: np.ndarray
    edges: np.ndarray
    pair_i: np.ndarray
    pair_j: np.ndarray
    pair_d: np.ndarray
    energy: float
    escaping: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    obstacle_i: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    obstacle_surf: np.ndarray = field(default_factory=lambda: np.zeros(0))
    obstacle_horizon: float = 0.0
    pair_horizon: float = 0.0


def influence_distance(speeds: np.ndarray, d0_min: float, k0: float) -> np.ndarray:
    """d0_i = d0_min + k0 s_i, eq. (7). (N,) [m]."""
    return d0_min + k0 * speeds


def placement_bound(centers: np.ndarray, radii: np.ndarray, target) -> float:
    """min(d1, d2) of the paper's rule d0 <= min(d1, d2) (Section 3.2.2).

    d1: half the smallest surface gap between two obstacles; d2: the smallest surface
    distance from the target to an obstacle. inf where undefined (fewer than two
    obstacles, or no target). Gaps <= 0 (discs that touch or overlap: one obstacle built of
    several discs, a wall) are no passage and are left out, or the clamp would switch all
    avoidance off.
    """
    bound = math.inf
    m = len(radii)
    if m >= 2:
        rel = centers[:, None, :] - centers[None, :, :]
        gap = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel)) - radii[:, None] - radii[None, :]
        gap[np.diag_indices(m)] = np.inf
        gap[gap <= 0.0] = np.inf
        bound = min(bound, 0.5 * float(gap.min()))
    if target is not None and m:
        d2 = np.sqrt(((centers - np.asarray(target)) ** 2).sum(axis=1)) - radii
        d2 = d2[d2 > 0.0]
        if len(d2):
            bound = min(bound, float(d2.min()))
    return bound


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
    ):
        self.p = params
        self.offsets = np.asarray(offsets, dtype=float)
        self.n = len(self.offsets)
        self.target = None if target is None else np.asarray(target, dtype=float)
        self.obstacles = ObstacleIndex(obstacle_centers, obstacle_radii)
        skin = max(2.0, 0.4 * params.d_safe)  # Verlet skin of the neighbour lists [m]
        self._obstacle_pairs = ObstaclePairList(self.obstacles, skin=skin)
        self._uav_pairs = PairList(params.d_safe, skin=skin)
        self.goals = slot_goals(self.target, self.offsets, params.attraction)
        self.att_mask = np.ones(self.n, dtype=bool)
        if params.attraction == "leader":
            self.att_mask[:] = False
            if leader is not None:
                self.att_mask[leader] = True
        self.d0_cap = (
            placement_bound(self.obstacles.centers, self.obstacles.radii, self.target)
            if params.d0_clamp
            else math.inf
        )
        self.dt = dt
        # topology schedule: [(from_time, edges)] in order
        if topology is None:
            self.schedule = [(0.0, np.empty((0, 2), dtype=np.intp))]
        else:
            self.schedule = [(-math.inf, edge_array(topology.edges))] + [
                (sw.at, edge_array(sw.edges)) for sw in topology.switches
            ]
        self._laplacians: dict[int, LaplacianOperator] = {}  # id(edges) of the schedule -> L
        # escape rule state (per UAV)
        self._slow_since = np.full(self.n, math.inf)
        self._clear_since = np.full(self.n, math.inf)
        self._escaping = np.zeros(self.n, dtype=bool)
        self._sigma = np.zeros(self.n)

    @classmethod
    def from_scenario(cls, scenario) -> "PaperProtocol":
        return cls(
            offsets=scenario.offsets,
            params=scenario.protocol,
            target=None if scenario.target is None else scenario.target.position,
            obstacle_centers=scenario.obstacle_centers,
            obstacle_radii=scenario.obstacle_radii,
            topology=scenario.topology,
            leader=scenario.formation.leader,
            dt=scenario.dt,
        )

    def edges_at(self, t: float) -> np.ndarray:
        current = self.schedule[0][1]
        for at, edges in self.schedule[1:]:
            if at <= t:
                current = edges
            else:
                break
        return current

    # ------------------------------------------------------------------ the law
    def __call__(self, state: SwarmState, t: float) -> ControlOutput:
        p = self.p
        x, v = state.positions, state.velocities
        n = self.n
        speeds = np.sqrt(np.einsum("ij,ij->i", v, v))
        d0 = influence_distance(speeds, p.d0_min, p.k0)
        d0_eff = np.minimum(d0, self.d0_cap)
        edges = self.edges_at(t)
        v0 = p.v0.at(t)
        terms: dict[str, np.ndarray] = {}
        energy = 0.0

        # consensus, and its energy (k1/2) sum_edges |p_i - p_j|^2 (each edge once; from the
        # differences, not as p^T L p, which cancels catastrophically near the formation)
        lap = self._laplacians.get(id(edges))
        if lap is None:
            lap = self._laplacians[id(edges)] = LaplacianOperator(n, edges)
        terms["consensus"] = p.k1 * lap.action(x - self.offsets)
        energy += formation_edge_energy(x, self.offsets, edges, p.k1)

        # attraction
        if self.goals is not None:
            f_att = pot.attraction_force(x, self.goals, p.epsilon)
            f_att[~self.att_mask] = 0.0
            terms["attraction"] = p.k3 * f_att
            u_att = pot.attraction_potential(x, self.goals, p.epsilon)
            energy += p.k3 * float(u_att[self.att_mask].sum())
        else:
            terms["attraction"] = np.zeros((n, 2))

        # obstacles: variable weight + improved repulsion
        detect = d0_eff if p.detection_range is None else np.full(n, p.detection_range)
        reach = np.maximum(d0_eff, detect)
        oi, ok, surf = self._obstacle_pairs(x, reach)
        weight_on = np.zeros(n, dtype=bool)
        rep = np.zeros((n, 2))
        escape = np.zeros((n, 2))
        if len(oi):
            c, r = self.obstacles.centers[ok], self.obstacles.radii[ok]
            detected = surf <= detect[oi]
            weight_on[oi[detected]] = True
            g = None if self.goals is None else self.goals[oi]
            d0_pair = d0_eff[oi]
            f, u_rep = pot.repulsion(x[oi], g, c, r, d0_pair, p.eta, p.n, p.gradients)
            w = np.where(weight_on[oi], p.k2, 0.0)
            rep = pot.scatter_sum(oi, w[:, None] * f, n)
            energy += float((w * u_rep).sum())
            if p.escape:
                escape = self._escape(x, speeds, t, oi, ok, c, r, d0_pair, g, w)
        elif p.escape:
            self._escape_none(t)
        terms["repulsion"] = rep
        terms["escape"] = escape

        # other UAVs (sensed within d_safe, not the communication graph)
        pi, pj, pair_d = self._uav_pairs(x)
        coll = np.zeros((n, 2))
        if len(pi):
            d, n_ij = pot.pair_geometry(x, pi, pj)
            mag = pot.pair_force_magnitude(d, p.k_collision, p.d_safe, p.gradients)
            f_ij = mag[:, None] * n_ij
            if p.right_hand_rule:
                closing = np.einsum("ij,ij->i", v[pi] - v[pj], x[pi] - x[pj]) < 0.0
                right = np.stack([n_ij[:, 1], -n_ij[:, 0]], axis=1)
                f_ij = f_ij + np.where(closing, p.kappa * mag, 0.0)[:, None] * right
                # for j, n_ji = -n_ij and perp_right(n_ji) = -right: both turn right
            coll = p.k4 * (pot.scatter_sum(pi, f_ij, n) - pot.scatter_sum(pj, f_ij, n))
            energy += p.k4 * float(pot.pair_potential(d, p.k_collision, p.d_safe).sum())
        terms["collision"] = coll

        # damping toward v0
        dv = v - v0
        terms["damping"] = -p.kv * dv
        energy += 0.5 * float(np.einsum("ij,ij->", dv, dv))

        u = np.zeros((n, 2))
        for name in TERMS:
            u += terms[name]
        return ControlOutput(
            u=u, terms=terms, weight_on=weight_on, d0=d0, edges=edges,
            pair_i=pi, pair_j=pj, pair_d=pair_d, energy=energy,
            escaping=self._escaping.copy(), obstacle_i=oi, obstacle_surf=surf,
            obstacle_horizon=float(reach.min()) if n else math.inf, pair_horizon=p.d_safe,
        )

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

