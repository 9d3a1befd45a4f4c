"""The paper's law with its compiled forms, and what the fused stepper needs from it.

:class:`CompiledPaperProtocol` is :class:`testbed.control.paper.PaperProtocol` (the law as
numpy, its source of truth) with the same step computed by compiled kernels
(:mod:`testbed.fast.kernels`) for the options they cover, bit for bit: the whole step as
one kernel while the neighbour lists hold every pair (small swarms), else the numpy
preparation (speeds, lists) around a kernel of the law. It also packs the constants of the
fused control step (:meth:`step_kernel_args`) and turns the fused kernel's outputs back
into a ControlOutput (:meth:`step_output`), for :mod:`testbed.fast.stepper`.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.arrays import asum, row_norms2
from ..control.base import ControlOutput, MetricHints
from ..control.paper import PaperProtocol
from ..core.state import SwarmState, built
from . import kernels as _compiled
from .spatial import list_types

_NO_ROWS = np.zeros((1, 2))  # the placeholder of the kernel's unused precomputed product


def make_paper(scenario, compiled: bool | None = None) -> PaperProtocol:
    """The paper's law for one run of ``scenario``: compiled where numba is installed
    (compiled=None) or asked for (True), else the numpy law; the same values either way."""
    if _compiled.use(compiled):
        return CompiledPaperProtocol.from_scenario(scenario, compiled=compiled)
    return PaperProtocol.from_scenario(scenario)


class CompiledPaperProtocol(PaperProtocol):
    """:class:`PaperProtocol` whose step runs as compiled kernels where they cover its
    options (no detection range, escape or right-hand rule; n of 1 or 2), bit for bit."""

    def __init__(self, *, compiled: bool | None = None, **kwargs):
        super().__init__(list_types=list_types(compiled), **kwargs)
        p = self.p
        self._kernel = (_compiled.paper_kernel()
                        if _compiled.use(compiled) and self._kernel_covers() else None)
        self._fused = None if self._kernel is None else _compiled.paper_packed_kernel()
        self._fused_pack = None  # (constants, their pack) of _fused_call's last call
        self._speeds = self._energy = None  # compiled._speeds_step, _energy_step (loaded
        self._around = False  # on the first call that needs them), with the kernel
        if self._kernel is not None:
            self._prm = np.array([
                p.k2, p.eta, p.n, p.k_collision, p.d_safe, p.k4,
                -float(p.kv), -float(p.k1), -float(p.epsilon), p.k3,
                0.5 * p.epsilon, self.d0_cap if self.d0_cap != math.inf else 0.0,
            ], dtype=float)
            self._flg = np.array([self.goals is not None, self._att_all, 1,  # 1: L as CSR
                                  not self._d0_uncapped, p.gradients == "exact"],
                                 dtype=np.int64)
            self._goals_arg = self.goals if self.goals is not None else np.zeros((1, 2))
            # small swarms (complete neighbour lists): the whole step as one kernel
            self._dprm = np.array([float(p.d0_min), float(p.k0)])
            self._cut2 = float(p.d_safe) * float(p.d_safe)  # the pair list's cut2
            self._step_const = None  # the fused kernel's constants (_fused_args)
            self._csr: dict[int, tuple] = {}  # id(edges) -> the kernels' consensus arguments
            # the speeds, d0 and motion before the lists, V's sums after the law (larger
            # swarms: the step of __call__ around the kernel)
            self._around = True
            self._speeds_out, self._energy_out = np.empty(3), np.empty(4)
            self._energy_work = np.empty(self.n)


    def _kernel_covers(self) -> bool:
        """The options the compiled step does: every listed obstacle pair detected (no
        detection range), no escape or right-hand rule, n of 1 or 2 (d_G^n as a product,
        as numpy's power does for these two exponents)."""
        p = self.p
        return (p.detection_range is None and not p.escape and not p.right_hand_rule
                and float(p.n) in (1.0, 2.0) and p.k0 >= 0.0)


    def __call__(self, state: SwarmState, t: float) -> ControlOutput:
        x, v = state.positions, state.velocities
        self.see(state, t)
        if self._fused is not None and self._uav_pairs.complete_for(x) \
                and self._obstacle_pairs.complete_for(x):
            return self._fused_call(x, v, t)
        pre = self._prepare(x, v, t)
        if self._kernel is None:
            return self._law(x, v, t, *pre)
        speeds, d0, _, s_min, s_max, motion, edges, v0, _, r_lo, oi, _, surf, orel, odist = pre
        return self._compiled_call(x, v, edges, d0, speeds, s_min, s_max, r_lo, oi, surf, orel,
                                   odist, motion, v0)

    def _speeds_pass(self, x, v):
        """:meth:`PaperProtocol._speeds_pass` in one compiled pass (larger swarms)."""
        if self._around and self._speeds is None:  # (small swarms never need them)
            self._speeds, self._energy = _compiled.speeds_kernel(), _compiled.energy_kernel()
        if self._speeds is None:
            return super()._speeds_pass(x, v)
        n, xp, moved = self.n, self._x_prev, self._moved(x)
        speeds, d0, ext = np.empty(n), np.empty(n), self._speeds_out
        d0_eff = d0 if self._d0_uncapped else np.empty(n)
        self._speeds(x, v, xp if moved else x, self._dprm, self.d0_cap, moved, speeds, d0,
                     d0_eff, ext)
        s_min, s_max, motion = ext.tolist()
        if not n:
            s_min = s_max = math.nan
        if not moved:
            motion = None
        return speeds, d0, d0_eff, s_min, s_max, motion

    def _compiled_call(self, x, v, edges, d0, speeds, s_min, s_max, r_lo, oi, surf, orel, odist,
                       motion, v0) -> ControlOutput:
        """The rest of :meth:`__call__` as one compiled kernel (``testbed.fast.kernels``), for
        the options ``_kernel_covers``: the same values, bit for bit. The energy's sums are
        numpy's pairwise sums, replicated (``compiled._energy_step``), over the per-item
        terms the kernel writes."""
        n = self.n
        pi, pj, pair_d, prel = self._uav_pairs(x, geometry=True, motion=motion)
        ptr, idx, val, cons_in, e0, e1 = self._consensus_input(x, edges)
        cons, att, rep, coll, damp, u = (np.empty((n, 2)) for _ in range(6))
        weight_on = np.empty(n, dtype=bool)
        e_edges, u_att, u_rep, u_pair = (np.empty(len(e0)), np.empty(n), np.empty(len(oi)),
                                         np.empty(len(pi)))
        dv = np.empty((n, 2))
        self._kernel(x, v, self.offsets, self._goals_arg, self.att_mask, ptr, idx, val, cons_in,
                     e0, e1, d0, oi, surf, orel, odist, pi, pj, pair_d, prel,
                     v0 if self._v0 is not None else np.asarray(v0, dtype=float).reshape(1, 2),
                     self._prm, self._flg, cons, att, rep, coll, damp, u, weight_on, e_edges,
                     u_att, u_rep, u_pair, dv)
        ext = self._energy_out  # V's sums as _kernel_output's numpy does them
        self._energy(e_edges, u_att, self.att_mask, u_rep, u_pair, dv, weight_on, self._prm,
                     self._flg, self._energy_work, ext)
        return self._kernel_output(edges, d0, speeds, s_min, s_max, r_lo, oi, surf, pi, pj,
                                   pair_d, cons, att, rep, coll, damp, u, weight_on, e_edges,
                                   u_att, u_rep, u_pair, dv, summed=(float(ext[2]), int(ext[3])))

    def _consensus_input(self, x, edges):
        """L's CSR arrays (indices as int64, the kernel's signature), a placeholder for
        the kernel's unused precomputed product, and the edges' endpoints, once per edge
        set."""
        args = self._csr.get(id(edges))
        if args is None or args[6] is not edges:  # (the entry keeps the array: its id)
            if len(self._csr) > 64:
                self._csr.clear()
            lap, e0, e1 = self._edge_data(edges)
            m = lap.matrix
            args = self._csr[id(edges)] = (m.indptr.astype(np.int64), m.indices.astype(np.int64),
                                           m.data, _NO_ROWS, e0, e1, edges)
        return args[:6]

    def _fused_call(self, x, v, t) -> ControlOutput:
        """:meth:`__call__` with complete neighbour lists as one compiled kernel (speeds,
        d0, both lists' evaluation and the law: ``compiled._paper_complete_step``); the
        same values, bit for bit, and the lists left as their own call leaves them."""
        v0, const = self._fused_args(x, t)
        blocks = _compiled.step_blocks(self.n, len(const[2]), len(const[3]))
        last = self._fused_pack
        if last is None or last[0] is not const:  # packed again when the constants change
            arrays = [a for a in const[0] if isinstance(a, np.ndarray)]
            prev = None if last is None else (last[2], last[1])
            self._fused_pack = last = (const, _compiled.pack_arrays(
                arrays, prev, spec=_compiled.PAPER_PACKED), arrays)
        self._fused(x, v, v0, *blocks, last[1], self._cut2)
        return self.step_output(const, blocks)

    def step_kernel_args(self, state: SwarmState, t: float, lists: bool = False):
        """What a compiled kernel of the whole control step (``compiled._control_step``)
        needs from the protocol at this state and time: (v0, the constants: the
        protocol's constant and work arguments of ``compiled._paper_complete_step``
        after its outputs, then the edges and the lists' candidates they were made for,
        then the work arrays read back). The kernel's outputs become the ControlOutput by
        :meth:`step_output`. None when :meth:`__call__` would not take its fused path
        (compiled forms off, options the kernel does not cover, incomplete neighbour
        lists): then only :meth:`__call__` computes this step. lists=True: also with incomplete lists (larger swarms, with obstacles), which
        it brings up to date for this state as :meth:`__call__` would (their displacement
        checks and rebuilds); the kernel then evaluates their candidates."""
        x = state.positions
        if self._fused is None:
            return None
        self.see(state, t)
        obst, pairs = self._obstacle_pairs, self._uav_pairs
        if not (pairs.complete_for(x) and obst.complete_for(x)):
            if not (lists and self.n and len(self.obstacles)):
                return None
            _, _, d0_eff, _, s_max, motion = self._speeds_pass(x, state.velocities)
            obst.prepare(x, d0_eff, motion=motion, reach_max=self._reach_at(s_max))
            pairs.prepare(x, motion=motion)
        return self._fused_args(x, t)

    def _fused_args(self, x, t):
        """(v0, the constants of :meth:`step_kernel_args`, made again only when the edges
        or a candidate list changed)."""
        n = self.n
        edges = self.edges_in_force(t)
        v0 = self._v0 if self._v0 is not None else \
            np.asarray(self.p.v0.at(t), dtype=float).reshape(1, 2)
        self._x_prev = x.copy()
        oci, ock, occ, ocr = self._obstacle_pairs.candidates
        pci, pcj = self._uav_pairs.candidates
        const = self._step_const
        if const is None or const[1] is not edges or const[2] is not oci or const[3] is not pci:
            ptr, idx, val, cons_in, e0, e1 = self._consensus_input(x, edges)
            po, pp = len(oci), len(pci)
            reach, ext, ores, pres, ok, orel, odist, prel, u_att, u_rep, u_pair, dv, e_edges = (
                np.empty(n), np.empty(4), np.empty(2), np.empty(2), np.empty(po, dtype=np.intp),
                np.empty((po, 2)), np.empty(po), np.empty((pp, 2)), np.empty(n), np.empty(po),
                np.empty(pp), np.empty((n, 2)), np.empty(len(e0)))
            const = self._step_const = (
                (self._dprm, oci, ock, occ, ocr, pci, pcj, self._cut2, self.offsets,
                 self._goals_arg, self.att_mask, ptr, idx, val, cons_in, e0, e1, self._prm,
                 self._flg, reach, ext, ok, orel, odist, ores, prel, pres, e_edges, u_att,
                 u_rep, u_pair, dv),
                edges, oci, pci, ext, ores, pres)
        return v0, const

    def step_output(self, const, blocks, clearances=(None, None)) -> ControlOutput:
        """The ControlOutput of a fused kernel's run with :meth:`step_kernel_args`'
        constants and its outputs in ``blocks`` (``compiled.step_blocks``); the lists are
        told of the evaluation the kernel did for them. clearances: (obstacle_clearance,
        all_obstacle_clearance) when the kernel computed them."""
        p, n = self.p, self.n
        _, edges, oci, pci, ext, ores, pres = const
        best_d2, kp = pres.tolist()
        ko, kp = int(ores[1]), int(kp)
        speeds, d0, surf_all, oi, osurf, pi, pj, pd, f2, b2 = _compiled.step_outputs(
            blocks, n, len(oci), len(pci), ko, kp)
        obst, pairs = self._obstacle_pairs, self._uav_pairs
        obst.evaluated_elsewhere(surf_all)
        pairs.evaluated_elsewhere(best_d2, kp)
        s_min, s_max, energy, count = ext.tolist()
        # the ControlOutput of _kernel_output and _output (every field), built at once
        d2 = pairs.min_d2
        return built(
            ControlOutput, u=f2[5], terms=self.step_terms(f2, ko, kp),
            weight_on=b2[0] if ko else self._no_weight, d0=d0, edges=edges, energy=energy,
            escaping=self._not_escaping, hints=built(
                MetricHints, pair_i=pi, pair_j=pj, pair_d=pd, obstacle_i=oi,
                obstacle_surf=osurf, obstacle_horizon=self._reach_at(s_min) if n else math.inf,
                pair_horizon=p.d_safe, speeds=speeds, weight_count=int(count),
                speed_min=s_min, speed_max=s_max,
                min_pair_distance=None if d2 is None else math.sqrt(d2),
                all_obstacle_i=obst.all_i, all_obstacle_surf=obst.all_surf,
                obstacle_room=obst.room, obstacle_clearance=clearances[0],
                all_obstacle_clearance=clearances[1]))

    def step_terms(self, f2, ko: int = 1, kp: int = 1) -> dict[str, np.ndarray]:
        """The ControlOutput's terms from a fused kernel's (8, n, 2) block ``f2``, the
        shared zero array for those exactly zero: repulsion without kept obstacle pairs
        (ko = 0), collision without kept UAV pairs (kp = 0). The kernel writes zeros
        there, so the defaults give the same values without the counts."""
        zero = self._zero_term
        return {"consensus": f2[0], "attraction": f2[1] if self.goals is not None else zero,
                "repulsion": f2[2] if ko else zero, "escape": zero,
                "collision": f2[3] if kp else zero, "damping": f2[4]}

    def steady_steps(self, k: int, dt: float, limit: int) -> int:
        """How many control steps from step k on (time k dt; at most ``limit``) have the
        edges and v0 of step k: 0 when v0 turns with time."""
        if self._v0 is None:
            return 0
        t = k * dt
        nxt = next((at for at, _ in self.schedule[1:] if at > t), None)
        if nxt is None:
            return limit
        j = 1  # edges_at((k + i) dt) is step k's while (k + i) dt < nxt
        while j < limit and (k + j) * dt < nxt:
            j += 1
        return j

    def _kernel_output(self, edges, d0, speeds, s_min, s_max, r_lo, oi, surf, pi, pj, pair_d,
                       cons, att, rep, coll, damp, u, weight_on, e_edges, u_att, u_rep, u_pair,
                       dv, summed=None) -> ControlOutput:
        """The ControlOutput of a kernel's step: the energy summed by numpy from the
        per-item terms (or ``summed`` = (energy, weight count), the same sums done by the
        fused kernel), the terms that are exactly zero as the shared zero array."""
        p, n = self.p, self.n
        if summed is not None:
            energy, weight_count = summed
            if not len(oi):
                weight_on = self._no_weight
        else:
            energy = 0.0
            if len(e_edges):
                energy += 0.5 * p.k1 * float(asum(e_edges))
            if self.goals is not None:
                energy += p.k3 * float(asum(u_att if self._att_all else u_att[self.att_mask]))
            if len(oi):
                energy += float(asum(u_rep))
                weight_count = int(np.count_nonzero(weight_on))
            else:
                weight_on, weight_count = self._no_weight, 0
            if len(pi):
                energy += p.k4 * float(asum(u_pair))
            energy += 0.5 * float(asum(row_norms2(dv)))
        zero = self._zero_term
        terms = {
            "consensus": cons,
            "attraction": att if self.goals is not None else zero,
            "repulsion": rep if len(oi) else zero,
            "escape": zero,
            "collision": coll if len(pi) else zero,
            "damping": damp,
        }
        return self._output(
            u=u, terms=terms, weight_on=weight_on, d0=d0, edges=edges,
            pair_i=pi, pair_j=pj, pair_d=pair_d, energy=energy, escaping=self._not_escaping,
            obstacle_i=oi, obstacle_surf=surf, obstacle_horizon=r_lo if n else math.inf,
            speeds=speeds, weight_count=weight_count, speed_min=s_min, speed_max=s_max,
        )
