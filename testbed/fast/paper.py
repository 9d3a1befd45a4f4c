"""The paper's law with its fused step, and what the fused stepper needs from it.

:class:`CompiledPaperProtocol` is :class:`testbed.control.paper.PaperProtocol` (whose law
is the compiled :mod:`testbed.control.terms`) with neighbour lists a fused kernel can
evaluate (:mod:`testbed.fast.spatial`) and, while the neighbour lists hold every pair (small swarms), the whole step as one
kernel (:func:`kernels.paper_packed_kernel`: the lists' evaluation and the same law). It
also packs the constants of the fused control step (:meth:`step_kernel_args`) and turns
the fused kernel's outputs back into a ControlOutput (:meth:`step_output`), for
:mod:`testbed.fast.stepper`.
"""

from __future__ import annotations

import math

import numpy as np

from ..control.base import ControlOutput, MetricHints
from ..control.paper import PaperProtocol
from ..core.state import SwarmState, built
from . import kernels as _compiled
from .spatial import FusedObstaclePairList, FusedPairList

def make_paper(scenario, compiled: bool | None = None) -> PaperProtocol:
    """The paper's law for one run of ``scenario``: with the fused step's hooks and lists
    (``compiled`` None or True), or the law alone (False: the loop's parts); the same
    values either way."""
    if compiled is not False:
        return CompiledPaperProtocol.from_scenario(scenario, compiled=compiled)
    return PaperProtocol.from_scenario(scenario)


class CompiledPaperProtocol(PaperProtocol):
    """:class:`PaperProtocol` with compiled lists and speeds pass, and its whole step as
    one kernel on small swarms where the kernel covers its options (:meth:`_fused_covers`)."""

    def __init__(self, *, compiled: bool | None = None, **kwargs):
        super().__init__(list_types=(FusedPairList, FusedObstaclePairList), **kwargs)
        p = self.p
        on = compiled is not False
        self._fused = _compiled.paper_packed_kernel() if on and self._fused_covers() else None
        self._fused_pack = None  # (constants, their pack) of _fused_call's last call
        self._cut2 = float(p.d_safe) * float(p.d_safe)  # the pair list's cut2
        self._step_const = None  # the fused kernel's constants (_fused_args)

    def _fused_covers(self) -> bool:
        """The options the fused step does: every listed obstacle pair detected (no
        detection range), no escape rule (its timers live here), k0 >= 0 (the reach's
        extremes are the slowest and fastest UAV's), exact sensing (no [sensing] pass: a
        run with one takes the world step after :meth:`__call__`)."""
        p = self.p
        return (p.detection_range is None and not p.escape and p.k0 >= 0.0
                and self._sense is None)

    def __call__(self, state: SwarmState, t: float) -> ControlOutput:
        x, v = state.positions, state.velocities
        self.see(state, t)
        if self._fused is not None and self._uav_pairs.complete_for(x) \
                and self._obstacle_pairs.complete_for(x):
            return self._fused_call(x, v, t)
        return self._law(x, v, t, *self._prepare(x, v, t))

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
        if self._received is not None:  # the product on what was received, every step
            self._consensus_input(x, edges)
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
