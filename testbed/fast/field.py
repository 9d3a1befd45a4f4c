"""The ``apf`` and ``orca`` laws on the chunked compiled step: control steps in a row, each
the law, the world's step and the metrics' sample, as one compiled call.

A step of :class:`FieldChunkStep` does what the loop does by the plain contract for the
scenario's own ``apf`` (:class:`testbed.control.apf.FieldLaw`: consensus, Khatib's
repulsion, attraction, the paper's inter-UAV term, damping) or ``orca`` (the same law with
k2 = k4 = 0, then :class:`testbed.control.orca.ORCAFilter`), with the same floating-point
operations in the same order, so the values are the same bit for bit:

1. the law's neighbours by brute force (:func:`field_law`): the UAV-obstacle pairs with
   surface distance <= d0, by UAV then obstacle (``ObstacleIndex.near``'s brute force),
   the UAV pairs i < j with |xi_i - xi_j|^2 <= d_safe^2, by i then j (``uav_pairs``'),
   then :func:`testbed.control.terms.paper_law` on them (eqs. (15)-(17), Khatib's field);
2. for orca, :func:`orca_step`: ORCA's velocities for the preferred velocity zeta + u dt
   (:func:`testbed.control.orca.orca_velocities`) and u = (v_new - zeta) / dt;
3. the metrics' sample of the state (:func:`sample_row`, ``MetricsTracker.observe``'s
   values for a law without hints: the compiled spreads, the goal distance, the
   brute-force smallest separation and clearance, the speed extremes), then the world's
   step (``kernels._world_packed``: eq. (14), the forces, the substeps, the audit, the
   next state's read) and the step's clamp counts.

:func:`field_chunk` runs these for up to ``chunk_steps`` steps and stops after a step
the loop must finish itself (a callback ran, a state or u not finite, the audit recorded a
touch), as ``kernels._control_chunk`` does for the paper's law. :func:`make` builds the
stepper for a run that it can take; :func:`take_chunk` hands a chunk's samples to the
loop with the recorded terms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..control.base import ControlOutput
from ..control.orca import orca_velocities
from ..control.terms import paper_law
from ..core.jit import law
from ..core.limits import Admissible, kernel_constants
from ..core.metrics import RECORDED_SCALARS, SERIES, MetricsTracker, spreads
from ..core.state import StepColumns, SwarmState, built
from . import kernels as _compiled
from .stepper import Chunk, ChunkedStep, WorldStep, chunk_target
from .stepper import take_chunk as _take_columns

# the term slots of a step's float block (kernels.step_blocks(n, 0, 0): speeds, d0, then
# eight (N, 2) arrays): the paper_law's five terms, u, eq. (14)'s velocity and acceleration
_SLOTS = {"consensus": 0, "attraction": 1, "repulsion": 2, "collision": 3, "damping": 4,
          "filter": 3}  # (orca's nominal law has no collision term: its filter takes slot 3)
_U = 5
_spread_i = _world_i = None  # the compiled spreads and world step, set by _kernel()


@law
def field_law(x, v, offsets, goals, att_mask, ptr, idx, val, cons_in, e0, e1, d0, centers,
              oradii, v0, prm, flg, on, dsafe, oi, osurf, orel, odist, pi, pj, pd, prel,
              f2, weight_on, e_edges, u_att, u_rep, u_pair, dv):
    """FieldLaw's law at the state (x, v) into f2 (consensus, attraction, repulsion,
    collision, damping, u): on[0] (k2 != 0 and obstacles) the UAV-obstacle pairs with
    |xi_i - c_k| - R_k <= d0_i, by UAV then obstacle; on[1] (k4 != 0 and N > 1) the pairs
    i < j with |xi_i - xi_j|^2 <= dsafe^2, by i then j; then ``terms.paper_law`` on them
    (Khatib's field, flag F_KHATIB, in prm and flg)."""
    n = x.shape[0]
    ko = 0
    if on[0]:
        for i in range(n):
            for k in range(centers.shape[0]):
                rx = x[i, 0] - centers[k, 0]
                ry = x[i, 1] - centers[k, 1]
                dist = math.sqrt(rx * rx + ry * ry)
                s = dist - oradii[k]
                if s <= d0[i]:
                    oi[ko], osurf[ko], odist[ko] = i, s, dist
                    orel[ko, 0], orel[ko, 1] = rx, ry
                    ko += 1
    kp = 0
    if on[1]:
        reach2 = dsafe * dsafe
        for i in range(n):
            for j in range(i + 1, n):
                rx = x[i, 0] - x[j, 0]
                ry = x[i, 1] - x[j, 1]
                d2 = rx * rx + ry * ry
                if d2 <= reach2:
                    pi[kp], pj[kp], pd[kp] = i, j, math.sqrt(d2)
                    prel[kp, 0], prel[kp, 1] = rx, ry
                    kp += 1
    paper_law(x, v, offsets, goals, att_mask, ptr, idx, val, cons_in, e0, e1, d0, d0, oi[:ko],
              osurf[:ko], orel[:ko], odist[:ko], pi[:kp], pj[:kp], pd[:kp], prel[:kp], v0, prm,
              flg, f2[0], f2[1], f2[2], f2[3], f2[4], f2[5], weight_on, e_edges, u_att,
              u_rep[:ko], u_pair[:kp], dv)


@law
def orca_step(x, v, dt, radii, vmax, centres, oradii, ovel, oprm, pref, planes, counts, hard,
              new, feasible, unom, u, filt) -> int:
    """ORCAFilter's step for the nominal u (in u on entry; kept in unom): the preferred
    velocity zeta + u dt, ORCA's velocities (``orca_velocities``; oprm = [tau,
    tau_obstacle, margin, neighbor_dist or 0]), then u = (v_new - zeta) / dt and the filter
    term u - u_nominal. Returns 1 when some UAV needed the 3-D program, else 0."""
    n = x.shape[0]
    for i in range(n):
        for c in range(2):
            unom[i, c] = u[i, c]
            pref[i, c] = v[i, c] + u[i, c] * dt
    orca_velocities(x, v, pref, radii, vmax, centres, oradii, ovel, oprm[0], oprm[1], dt,
                    oprm[2], oprm[3], 0, 0, math.inf, 0.0, planes, counts, hard, new,
                    feasible)  # (exact sensing: make() refuses [sensing] runs)
    bad = 0
    for i in range(n):
        if not feasible[i]:
            bad = 1
        for c in range(2):
            u[i, c] = (new[i, c] - v[i, c]) / dt
            filt[i, c] = u[i, c] - unom[i, c]
    return bad


@law(inline=True)
def _nanmin(lo, c):
    """min(lo, c) propagating nan, as numpy's minimum reduction."""
    if lo == lo and (c < lo or c != c):
        return c
    return lo


@law
def sample_row(x, v, offsets, radii, centers, oradii, mprm, pf, sp, r):
    """r[1:12] of the metrics' sample of the state (x, v) (``metrics.SERIES`` order), as
    ``MetricsTracker.observe`` takes them for a law without hints: the formation and
    velocity errors and the centre from the compiled spreads (``core.metrics.spreads`` of
    x - offsets and v; pf, sp work arrays), the goal distance (mprm = [has a target, its x,
    its y]), the smallest separation (``min_separation``: sqrt of the least |xi_i -
    xi_j|^2, i < j) and clearance (``min_clearance``: min_i (min_k (|xi_i - c_k| - R_k) -
    r_i)), nan-propagating; V and the weight count nan (no V, no weights); the speed
    extremes."""
    n = x.shape[0]
    for i in range(n):
        pf[i, 0] = x[i, 0] - offsets[i, 0]
        pf[i, 1] = x[i, 1] - offsets[i, 1]
    _spread_i(pf, v, sp)
    r[1], r[2], r[10], r[11] = math.sqrt(sp[2]), math.sqrt(sp[3]), sp[0], sp[1]
    r[3] = math.nan
    if mprm[0] != 0.0:
        dx, dy = sp[0] - mprm[1], sp[1] - mprm[2]
        r[3] = math.sqrt(dx * dx + dy * dy)
    lo = math.inf
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy = x[i, 0] - x[j, 0], x[i, 1] - x[j, 1]
            lo = _nanmin(lo, dx * dx + dy * dy)
    r[4] = math.sqrt(lo) if n > 1 else math.nan
    best = math.inf
    for i in range(n if oradii.shape[0] else 0):
        row = math.inf
        for k in range(oradii.shape[0]):
            dx, dy = x[i, 0] - centers[k, 0], x[i, 1] - centers[k, 1]
            row = _nanmin(row, math.sqrt(dx * dx + dy * dy) - oradii[k])
        best = _nanmin(best, row - radii[i])
    r[5] = best if oradii.shape[0] else math.nan
    r[6] = r[7] = math.nan
    s_lo, s_hi = math.inf, -math.inf
    for i in range(n):
        s = math.sqrt(v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1])
        s_lo = _nanmin(s_lo, s)
        s_hi = -_nanmin(-s_hi, -s)
    r[8], r[9] = s_lo, s_hi


@law
def field_chunk(xvs, lf, li, on, dsafe, orca, of, oi_, fbs, bbs, rows, world, bad, pk,
                dt, h, n_sub, r_max, audit, k0, mprm, tmax, res, mins):
    """Control steps k0, k0 + 1, ... in one call: step j from the state xvs[j] to xvs[j + 1]
    (:func:`field_law`, with ``orca`` :func:`orca_step`, then the world's step), its blocks
    fbs[j], bbs[j] (``kernels.step_blocks(n, 0, 0)``'s layout: the terms and u, eq. (14)'s
    velocity and acceleration, the clamp flags), its sample rows[j] (:func:`sample_row`,
    then the clamp counts; topology_switched, d0_changed, contact 0), its world row
    world[j] (the audit's largest travel, smallest clearance and separation, inf for none,
    and the next substep) and bad[j] (1: ORCA needed its 3-D program). lf, li, of, oi_:
    the law's and the filter's arrays (see :class:`FieldChunkStep`). Stops after a step
    the loop must finish itself (a callback ran, a state or u not finite, a touch);
    returns the steps run."""
    (offsets, goals, cons_in, val, prm, v0, centers, oradii, radii, d0f, osurf, odist, pd,
     e_edges, u_att, u_rep, u_pair, dv, orel, prel, pf, sp, va) = lf
    att_mask, weight_on, fl, flg, ptr, idx, e0, e1, oi, pi, pj, cnt = li
    vmax, ovel, oprm, pref, planes, new, unom = of
    counts, hard, feasible = oi_
    n = xvs.shape[2]
    for j in range(rows.shape[0]):
        x, v = xvs[j, 0], xvs[j, 1]
        fb = fbs[j]
        f2 = fb[2 * n : 18 * n].reshape((8, n, 2))
        b2 = bbs[j].reshape((3, n))
        field_law(x, v, offsets, goals, att_mask, ptr, idx, val, cons_in, e0, e1, d0f,
                  centers, oradii, v0, prm, flg, on, dsafe, oi, osurf, orel, odist, pi, pj,
                  pd, prel, f2, weight_on, e_edges, u_att, u_rep, u_pair, dv)
        bad[j] = 0
        if orca:
            bad[j] = orca_step(x, v, dt, radii, vmax, centers, oradii, ovel, oprm, pref,
                               planes, counts, hard, new, feasible, unom, f2[_U], f2[3])
        r = rows[j]
        r[0] = (k0 + j) * dt
        sample_row(x, v, offsets, radii, centers, oradii, mprm, pf, sp, r)
        s0 = _world_i(x, v, f2[_U], va, fl, xvs[j + 1], cnt, pk, dt, h, n_sub, r_max, audit)
        for i in range(n):  # eq. (14)'s outputs into the step's blocks
            b2[1, i], b2[2, i] = fl[0, i], fl[1, i]
            for c in range(2):
                f2[6, i, c], f2[7, i, c] = va[0, i, c], va[1, i, c]
        r[12], r[13], r[14], r[15], r[16] = cnt[0], cnt[1], 0.0, 0.0, 0.0
        w = world[j]
        w[0] = tmax[0]
        w[1] = mins[0] if res[0] > 0 else math.inf
        w[2] = mins[1] if res[1] > 0 else math.inf
        w[3] = s0
        if s0 != n_sub or cnt[2] == 0 or res[2] + res[3] > 0:
            return j + 1
    return rows.shape[0]


def _kernel():
    """:func:`field_chunk`, its compiled callees set first (the spreads, the world step)."""
    global _spread_i, _world_i
    if _world_i is None:
        _spread_i, _world_i = spreads, _compiled.world_step_kernel()
    return field_chunk


class _Terms:
    """The recorded terms of a step's (8, N, 2) block (``step_terms``, as the paper's
    protocol gives them to ``stepper.chunk_step_before``)."""

    def __init__(self, names: tuple):
        self.names = names

    def step_terms(self, f2) -> dict:
        return {name: f2[_SLOTS[name]] for name in self.names}


@dataclass(frozen=True)
class FieldChunk(Chunk):
    """What :meth:`FieldChunkStep.chunk` ran, a ``stepper.Chunk`` (the same fields and
    layouts, ``kernels.step_blocks(n, 0, 0)``'s) with ``terms``: name -> (done, N, 2), the
    recorded terms of steps k .. k + done - 1."""

    terms: dict | None = None


class FieldChunkStep(ChunkedStep):
    """The stepper of the scenario's own ``apf`` or ``orca`` law (flown unfiltered, no
    events or moving obstacles, N < ``MetricsTracker.SEPARATION_LIST_MIN`` and N M <
    ``CLEARANCE_LIST_MIN``: the metrics' brute force) with the interface the loop uses for
    ``stepper.FusedStep``: :meth:`chunk` runs steps in a row as one compiled call
    (:func:`field_chunk`); a single step (``__call__`` None) is the controller's by the
    contract, then :meth:`world_step` (``stepper.WorldStep``'s)."""

    def __init__(self, scenario, ctrl, world, lim, world_args: tuple, chunk_steps: int,
                 orca: bool):
        n, dt = world.n, scenario.dt
        self.world, self.n, self.dt, self.orca = world, n, dt, orca
        self.chunk_steps, self.chunked = chunk_steps, True
        self.pending: SwarmState | None = None
        self._world = WorldStep(world, lim, dt, world_args)
        law_ = self.law = ctrl.nominal if orca else ctrl
        self.filter = ctrl.filter if orca else None
        names = ("consensus", "attraction", "damping")
        names += ("filter",) if orca else (("repulsion",) * (law_.k2 != 0.0)
                                           + ("collision",) * (law_.k4 != 0.0))
        self.ctrl, self.sizes = _Terms(names), (n, 0, 0)  # for stepper.chunk_step_before
        top = scenario.topology
        self.switches = () if top is None else tuple(sw.at for sw in top.switches)
        self.rotating = scenario.protocol.v0.rotating
        self.mprm = chunk_target(scenario)
        values = kernel_constants(lim, dt) + world_args
        arrays = [a for a, sp in zip(values, _compiled._WORLD_CONSTANTS) if sp not in ("f", "i")]
        self._audit = tuple(arrays[j] for j in _compiled.WORLD_AUDIT)  # tmax, res, mins
        self._work(scenario)
        # compiled (or loaded from numba's cache) now, with the run's set-up: no steps
        self._run(np.empty((1, 2, self.n, 2)), 0, 0, 0.0, np.empty((0, len(SERIES))))

    def _work(self, scenario) -> None:
        """The kernel's constant and work arrays of the law and the filter (one signature
        for both laws: the filter's are empty for apf)."""
        law_, filt, n = self.law, self.filter, self.n
        ix = law_.obstacles
        m, p = len(ix.radii), n * (n - 1) // 2
        f64 = np.ascontiguousarray
        self.on = np.array([law_.k2 != 0.0 and m > 0, law_.k4 != 0.0 and n > 1], dtype=np.int64)
        self._lf = (f64(law_.offsets, dtype=float), law_._goals_arg, np.zeros((1, 2)),
                    law_._prm, f64(ix.centers, dtype=float), f64(ix.radii, dtype=float),
                    f64(scenario.radii, dtype=float), law_._d0, np.empty(n * m),
                    np.empty(n * m), np.empty(p), np.empty(n), np.empty(n * m), np.empty(p),
                    np.empty((n, 2)), np.empty((n * m, 2)), np.empty((p, 2)),
                    np.empty((n, 2)), np.empty(4), np.empty((2, n, 2)))
        self._li = (law_.att_mask, np.empty(n, dtype=bool), np.empty((2, n), dtype=bool),
                    law_._flg, np.empty(n * m, dtype=np.int64), np.empty(p, dtype=np.int64),
                    np.empty(p, dtype=np.int64), np.zeros(3, dtype=np.int64))
        if filt is None:
            self._of = (np.zeros(n), np.zeros((m, 2)), np.zeros(4), np.empty((n, 2)),
                        np.empty((n, 0, 4)), np.empty((n, 2)), np.empty((n, 2)))
        else:
            k = m + (filt.max_neighbours or max(n - 1, 0))
            self._of = (f64(filt.max_speed, dtype=float), np.zeros((m, 2)),
                        np.array([filt.tau, filt.tau_obstacle, filt.margin,
                                  filt.neighbor_dist or 0.0]), np.empty((n, 2)),
                        np.empty((n, k, 4)), np.empty((n, 2)), np.empty((n, 2)))
        self._oi = (np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64),
                    np.ones(n, dtype=bool))

    def steady_steps(self, k: int, limit: int) -> int:
        """How many control steps from step k on (at most ``limit`` and ``chunk_steps``)
        have the edges and v0 of step k: 0 when v0 turns with time."""
        if self.rotating:
            return 0
        t = k * self.dt
        nxt = next((at for at in self.switches if at > t), None)
        j = limit
        if nxt is not None:
            j = 1  # the topology's edges at (k + j) dt are step k's while (k + j) dt < nxt
            while j < limit and (k + j) * self.dt < nxt:
                j += 1
        return min(self.chunk_steps, j)

    def __call__(self, state, k: int, t: float):
        """None: a single step is the controller's, then :meth:`world_step`."""
        return None

    def chunk(self, state, k: int, t: float, steps: int) -> FieldChunk:
        """Control steps k, k + 1, ... (at most ``steps``) in one compiled call
        (:func:`field_chunk`), the same values as the controller and :meth:`world_step`
        step by step: the steps the loop need not see one by one, then the last one run,
        which the loop finishes (``last``, ``result``: as ``FusedStep.chunk``'s)."""
        law_, n, dt = self.law, self.n, self.dt
        edges = law_.edges_at(t)[0]
        xvs = np.empty((steps + 1, 2, n, 2))
        xvs[0, 0], xvs[0, 1] = state.positions, state.velocities
        self.world.begin_step(k, t)
        rows = np.empty((steps, len(SERIES)))
        m, fbs, bbs, world, bad = self._run(xvs, steps, k, t, rows)
        if not self.orca:
            fbs[:m, n : 2 * n] = law_.d0  # the recorded d0 (orca's law gives none: 0)
        else:
            self._filtered(bad[:m])
        k_last = k + m - 1
        last = built(SwarmState, positions=xvs[m - 1, 0], velocities=xvs[m - 1, 1])
        if m > 1:
            self.world.at_step(k_last, k_last * dt)
        f2s = fbs[:, 2 * n : 18 * n].reshape(steps, 8, n, 2)
        result = self._result(f2s[m - 1], bbs[m - 1].reshape(3, n), xvs[m],
                              int(world[m - 1, 3]), rows[m - 1], edges)
        terms = {name: f2s[: m - 1, _SLOTS[name]] for name in self.ctrl.names}
        return FieldChunk(k, m - 1, rows, fbs, bbs, xvs, world, edges, last, result, terms=terms)

    def _run(self, xvs, steps: int, k: int, t: float, rows) -> tuple:
        """:func:`field_chunk` from xvs[0] for up to ``steps`` steps from step k (time t
        [s]) into ``rows``: (the steps run, the float and bool blocks, the world rows, the
        filter's 3-D program flags)."""
        law_, n = self.law, self.n
        ptr, idx, val, _, e0, e1 = law_.edges_at(t)[1]
        v0 = np.asarray(law_.v0.at(t), dtype=float).reshape(1, 2)
        lf = self._lf[:3] + (val,) + self._lf[3:4] + (v0,) + self._lf[4:11] + (
            np.empty(len(e0)),) + self._lf[11:]
        li = self._li[:4] + (ptr, idx, e0, e1) + self._li[4:]
        fbs, bbs = np.zeros((steps, 18 * n + 6)), np.zeros((steps, 3 * n), dtype=bool)
        world, bad = np.empty((steps, 4)), np.zeros(steps, dtype=np.int64)
        m = _kernel()(xvs, lf, li, self.on, float(law_.d_safe), int(self.orca), self._of,
                      self._oi, fbs, bbs, rows, world, bad, self._world.pk,
                      *self._world.scalars, k, self.mprm, *self._audit)
        return m, fbs, bbs, world, bad

    def _filtered(self, bad) -> None:
        """The filter's counts and last velocities after the chunk's steps."""
        filt, of, oi_ = self.filter, self._of, self._oi
        filt.infeasible_steps += int(np.count_nonzero(bad))
        filt.velocities, filt.feasible = of[5].copy(), oi_[2].copy()

    def _result(self, f2, b2, xv, s0: int, row, edges) -> tuple:
        """``FusedStep.__call__``'s result for the chunk's last step."""
        out = ControlOutput(u=f2[_U], terms=self.ctrl.step_terms(f2), edges=edges,
                            d0=None if self.orca else np.full(self.n, self.law.d0))
        if s0 < 0:
            return out, None, s0, (0, 0), None
        if self._li[-1][2]:  # the kernel read the next state
            self.pending = built(SwarmState, positions=xv[0], velocities=xv[1])
            self.world.adopt(self.pending)
        return out, built(Admissible, velocity=f2[6], accel=f2[7], heading_clamped=b2[1],
                          speed_clamped=b2[2]), s0, (int(row[12]), int(row[13])), None


def make(scenario, ctrl, world, lim, recorder, chunk_steps: int) -> FieldChunkStep | None:
    """The chunked stepper of the scenario's own ``apf`` or ``orca`` law (the caller passes
    it only for the controller the scenario's ``[controller]`` built for this run, with no
    filter passed in), or None when it cannot take the run: another law, a filter on top,
    events or moving obstacles, a [sensing] table other than the perfect one (the law's
    sensed pairs: the world step after the controller takes the run), one step per call
    (chunk_steps <= 1), a recorder that does not take columns, a swarm beyond the metrics'
    brute force, a world without the compiled step or its audit."""
    from ..core.events import changes_mid_run

    spec, n, m = scenario.controller, scenario.n_uavs, len(scenario.obstacle_radii)
    if spec.name not in ("apf", "orca") or spec.filter != "none" or chunk_steps <= 1 \
            or changes_mid_run(scenario) \
            or (scenario.sensing is not None and not scenario.sensing.perfect) \
            or (recorder is not None and not recorder.takes_columns) \
            or n >= MetricsTracker.SEPARATION_LIST_MIN \
            or n * m >= MetricsTracker.CLEARANCE_LIST_MIN or not world.audits_in_kernel:
        return None
    w = world.step_kernel_args(scenario.dt, scenario.resolved_substeps)
    if w is None:
        return None
    return FieldChunkStep(scenario, ctrl, world, lim, w, chunk_steps, spec.name == "orca")


def take_chunk(ch, tracker, recorder, n: int, pos, vel, prev_edges, prev_d0):
    """``stepper.take_chunk``, with a :class:`FieldChunk`'s terms recorded as the plain
    steps' are (``stepper.PendingSteps``)."""
    if not isinstance(ch, FieldChunk):
        return _take_columns(ch, tracker, recorder, n, pos, vel, prev_edges, prev_d0)
    d0, observed = _take_columns(ch, tracker, None, n, pos, vel, prev_edges, prev_d0)
    if recorder is not None:
        m, rows = ch.done, ch.rows
        recorder.log_steps(built(
            StepColumns, k=ch.k, t=rows[:m, 0], positions=ch.xvs[:m, 0],
            velocities=ch.xvs[:m, 1], weight_on=ch.bbs[:m, :n],
            d0=ch.fbs[:m, n : 2 * n].astype(np.float32), edges=ch.edges,
            scalars={name: rows[:m, SERIES.index(name)] for name in RECORDED_SCALARS},
            owned=True, terms=ch.terms))
    return d0, observed
