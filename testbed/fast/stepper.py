"""The fused stepper: control steps of the paper's own law as compiled calls.

For the paper's law flown unfiltered, with numba installed, a control step (the protocol,
eq. (14), the force write, the engine's substeps up to the first callback record, the
closed-form path and the audit) runs as one compiled kernel (:class:`FusedStep`), with the
same values as the loop's parts; while nothing needs the loop between steps, up to
``chunk_steps`` of them run in one call (:meth:`FusedStep.chunk`) and the loop takes their
samples at once (:func:`take_chunk`). :func:`testbed.fast.make_stepper` chooses it.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from ..core.limits import Admissible, kernel_constants
from ..core.metrics import RECORDED_SCALARS, SERIES, running_after
from ..core.state import StepColumns, SwarmState, built
from . import kernels as _compiled


def chunk_target(scenario) -> np.ndarray:
    """``compiled._control_chunk``'s mprm: [has a target, its x, its y]."""
    if scenario.target is None:
        return np.array([0.0, 0.0, 0.0])
    x, y = map(float, scenario.target.position)
    return np.array([1.0, x, y])


def take_chunk(ch, tracker, recorder, n: int, pos, vel, prev_edges, prev_d0):
    """The loop's work for the samples of the steps of a :class:`Chunk` it did not see
    one by one (their flags, trajectory rows and recording), as it does it step by step.
    Returns the last one's d0 and the tracker's running values after them
    (:func:`testbed.core.metrics.running_after`), for the caller to take with the samples
    once they are recorded (so that an interrupt here leaves every output at the sample before)."""
    m, k0 = ch.done, ch.k
    rows, d0, w = ch.rows[:m], ch.fbs[:m, n : 2 * n], ch.bbs[:m, :n]
    # the flags the loop sets: the edges' switch before the first, d0 changed under a weight
    rows[0, _SWITCHED] = int(prev_edges is not None and ch.edges is not prev_edges)
    changed = np.zeros(m)
    if m > 1:
        changed[1:] = np.count_nonzero(w[1:] & (d0[1:] != d0[:-1]), axis=1)
    if prev_d0 is not None:
        changed[0] = np.count_nonzero(w[0] & (d0[0] != prev_d0))
    changed[rows[:, _WEIGHTS] == 0.0] = 0.0
    rows[:, _D0_CHANGED] = changed
    observed = running_after(tracker, rows)  # taken once they are recorded
    xv = ch.xvs[:m]
    if pos is not None:
        pos[k0 : k0 + m], vel[k0 : k0 + m] = xv[:, 0], xv[:, 1]
    if recorder is not None:
        recorder.log_steps(built(
            StepColumns, k=k0, t=rows[:, 0], positions=xv[:, 0], velocities=xv[:, 1],
            weight_on=w, d0=d0, edges=ch.edges,
            scalars={name: rows[:, j] for name, j in _RECORDED_COLUMNS}, owned=True))
    return d0[m - 1], observed


_SWITCHED, _D0_CHANGED, _WEIGHTS = (SERIES.index(name) for name in (
    "topology_switched", "d0_changed", "weight_on_count"))
_RECORDED_COLUMNS = tuple((name, SERIES.index(name)) for name in RECORDED_SCALARS)


def chunk_step_before(fused, ch):
    """(an object with the ControlOutput's ``terms``, the admissible acceleration) of the
    step before a chunk's last, for :func:`_blowup_message`."""
    j, n = ch.done - 1, fused.n
    f2 = _compiled.step_outputs((ch.fbs[j], np.zeros(0, dtype=np.int64), ch.bbs[j]), n,
                                *fused.sizes[1:], 0, 0)[8]
    accel = _compiled.step_admissible((ch.fbs[j], None, ch.bbs[j]), n)[1]
    return SimpleNamespace(terms=fused.ctrl.step_terms(f2)), accel


class PendingSteps:
    """The samples of plain steps (the world step's) kept for the recorder and given to it
    as columns (``log_steps``, the same recording as ``log_step`` frame by frame): up to
    ``cap`` steps in a row with the same edges and term names, no contact begun, the
    weights, d0 and terms the controller gave. ``add`` returns False for a step it does not
    keep (then :meth:`send` the kept ones, and log that one as a frame)."""

    def __init__(self, n: int, cap: int = 256):
        self.n, self.cap, self.m, self.k0 = n, cap, 0, 0
        self.edges = self.names = None
        self._arrays = None

    def add(self, k: int, t: float, state, out, d0, edges, scalars: tuple) -> bool:
        n, m = self.n, self.m
        w, terms = out.weight_on, out.terms
        names = tuple(terms) if terms else ()
        if m and (edges is not self.edges or names != self.names or k != self.k0 + m):
            return False
        if self._arrays is None or self._arrays[-1] != (len(scalars), names):
            if m:
                return False
            cap = self.cap
            self._arrays = (np.empty(cap), np.empty((cap, n, 2)), np.empty((cap, n, 2)),
                            np.empty((cap, n), dtype=bool), np.empty((cap, n)),
                            np.empty((cap, len(scalars))),
                            np.empty((cap, len(names), n, 2)) if names else None,
                            (len(scalars), names))
        ts, xs, vs, ws, d0s, ss, tm, _ = self._arrays
        if m == 0:
            self.k0, self.edges, self.names = k, edges, names
        ts[m] = t
        xs[m], vs[m] = state.positions, state.velocities
        ws[m] = False if w is None else w
        d0s[m] = 0.0 if d0 is None else d0
        ss[m] = scalars
        if names:
            for j, term in enumerate(terms.values()):
                tm[m, j] = term
        self.m = m + 1
        return True

    @property
    def full(self) -> bool:
        return self.m >= self.cap

    def send(self, recorder, upto: int | None = None) -> None:
        """The kept steps (those up to step ``upto`` only, when given) to ``recorder``; kept
        until it has taken them (``log_steps`` takes all or none: an interrupt there leaves
        them here, for the run's end to send)."""
        m = self.m if upto is None else max(0, min(self.m, upto - self.k0 + 1))
        if not m:
            self.m = 0
            return
        ts, xs, vs, ws, d0s, ss, tm, (_, names) = self._arrays
        recorder.log_steps(built(
            StepColumns, k=self.k0, t=ts[:m].copy(), positions=xs[:m].copy(),
            velocities=vs[:m].copy(), weight_on=ws[:m].copy(),
            d0=d0s[:m].astype(np.float32), edges=self.edges,
            scalars={name: ss[:m, j].copy() for j, name in enumerate(RECORDED_SCALARS)},
            owned=True,
            terms={name: tm[:m, j].copy() for j, name in enumerate(names)} if names else None))
        self.m = 0


class WorldStep:
    """The part of a control step after the controller, for any controller, as one
    compiled call (``kernels._world_packed``): eq. (14), the force write, the engine's
    substeps up to the first callback record, the closed-form path, the audit and the next
    state's read, the same values as ``limits.admissible`` and ``World.advance``.
    ``world_step(state, out, k, t)`` runs control step k from ``state`` (the world's last
    read) with the controller's output ``out`` and returns what :meth:`FusedStep.__call__`
    returns (the spreads None: the metrics take them from the state). When every substep
    ran in the kernel it also read the next state: ``pending`` (the world has adopted it)."""

    fused = False

    def __init__(self, world, lim, dt: float, world_args: tuple):
        self.world, self.n, self.kernel = world, world.n, _compiled.world_step_kernel()
        self.dt, self.world_args = dt, world_args
        self.use_limits(lim)
        self.pending: SwarmState | None = None

    def use_limits(self, lim) -> None:
        """The limits of eq. (14) in force from the next step on (packed again)."""
        values = kernel_constants(lim, self.dt) + self.world_args
        spec = _compiled._WORLD_CONSTANTS
        self._arrays = [a for a, sp in zip(values, spec) if sp not in ("f", "i")]  # alive
        self.pk = _compiled.pack_arrays(self._arrays, spec=_compiled.WORLD_PACKED)
        dt_f, h, n_sub, r_max, audit = (a for a, sp in zip(values, spec) if sp in ("f", "i"))
        self.scalars = (float(dt_f), float(h), int(n_sub), float(r_max), int(audit))

    @classmethod
    def make(cls, scenario, world, lim) -> WorldStep | None:
        """The step for this run, or None when the world has no compiled substeps."""
        w = world.step_kernel_args(scenario.dt, scenario.resolved_substeps)
        return None if w is None else cls(world, lim, scenario.dt, w)

    def world_step(self, state, out, k: int, t: float):
        n = self.n
        va, flags = np.empty((2, n, 2)), np.empty((2, n), dtype=bool)
        xv, cnt = np.empty((2, n, 2)), np.zeros(3, dtype=np.int64)
        u = out.u if out.u.dtype == np.float64 else out.u.astype(np.float64)
        self.world.begin_step(k, t)
        s0 = self.kernel(state.positions, state.velocities, u, va, flags, xv, cnt, self.pk,
                         *self.scalars)
        if s0 < 0:
            return out, None, s0, (0, 0), None
        hc_n, sc_n, read = cnt.tolist()
        if read:
            self.pending = built(SwarmState, positions=xv[0], velocities=xv[1])
            self.world.adopt(self.pending)
        return out, built(Admissible, velocity=va[0], accel=va[1], heading_clamped=flags[0],
                          speed_clamped=flags[1]), s0, (hc_n, sc_n), None


class ChunkedStep:
    """What the chunked steppers share (:class:`FusedStep`, ``field.FieldChunkStep``): the
    world step (``self._world``, a :class:`WorldStep`) for the steps their kernel does not
    take, whose next state becomes ``pending``."""

    fused = True

    def world_step(self, state, out, k: int, t: float):
        """:meth:`WorldStep.world_step`, for a step whose protocol ran outside the kernel."""
        step = self._world.world_step(state, out, k, t)
        self.pending, self._world.pending = self._world.pending, None
        return step


class FusedStep(ChunkedStep):
    """A control step of the paper protocol on a small swarm as one compiled kernel
    (``compiled._control_packed``: the protocol, eq. (14), the force write, the engine's
    substeps up to the first callback record, the closed-form path and the audit), the
    same values as the loop's parts. ``step(state, k, t)`` runs control step k from
    ``state`` (the world's last read) and returns (ControlOutput, Admissible or None when
    the state or u is not finite, the next substep for ``World.end_step``, the counts of
    heading and speed clamps, the metrics' spreads of the state), or None when the protocol
    cannot take this step in the kernel (then the parts run it). When every substep ran in
    the kernel, it also read the next state: ``pending`` (the world has adopted it), else
    None."""

    def __init__(self, ctrl, world, lim, dt: float, world_args: tuple, chunk_steps: int,
                 chunked: bool, mprm: np.ndarray):
        self.ctrl, self.world, self.kernel = ctrl, world, _compiled.control_step_kernel()
        self.chunk_kernel, self.dt = _compiled.control_chunk_kernel(), dt
        self.rest = kernel_constants(lim, dt) + world_args  # eq. (14)'s and the world's
        self.n, self.const, self.pack, self.sizes = world.n, None, None, None
        self.pending: SwarmState | None = None
        self.chunk_steps, self.chunked, self.mprm = chunk_steps, chunked, mprm
        self._world = WorldStep(world, lim, dt, world_args)  # the steps the kernel cannot take
        self._links_pack = (None, None)  # (a run's links' chunk arrays, their pack)

    @classmethod
    def make(cls, scenario, ctrl, world, lim, recorder, chunk_steps: int) -> FusedStep | None:
        """The step for this run, or None when the world cannot take it. Steps in a row
        (:meth:`chunk`) while nothing needs the loop between them, for small swarms (the
        world audits in the kernel) and a recorder that takes columns
        (:attr:`testbed.core.recorder.Recorder.takes_columns`)."""
        dt = scenario.dt
        w = world.step_kernel_args(dt, scenario.resolved_substeps)
        if w is None:
            return None
        chunked = (chunk_steps > 1 and world.audits_in_kernel
                   and (recorder is None or recorder.takes_columns))
        return cls(ctrl, world, lim, dt, w, chunk_steps, chunked, chunk_target(scenario))

    def use_limits(self, lim) -> None:
        """The limits of eq. (14) in force from the next step on (the constants packed
        again at the next step)."""
        self.rest = kernel_constants(lim, self.dt) + self._world.world_args
        self.const = None
        self._world.use_limits(lim)

    def steady_steps(self, k: int, limit: int) -> int:
        """How many control steps from step k on (at most ``limit`` and ``chunk_steps``)
        have the edges and v0 of step k: 0 when v0 turns with time."""
        return min(self.chunk_steps, self.ctrl.steady_steps(k, self.dt, limit))

    def __call__(self, state, k: int, t: float):
        parts = self.ctrl.step_kernel_args(state, t, lists=True)
        if parts is None:
            return None
        v0, const = parts
        self._packed(const)
        blocks, xv = _compiled.step_blocks(*self.sizes), np.empty((2, self.n, 2))
        self.world.begin_step(k, t)
        pk, scalars = self.pack[:2]
        s0 = self.kernel(state.positions, state.velocities, v0, *blocks, xv, pk, *scalars)
        return self._result(const, blocks, xv, s0)

    def _packed(self, const) -> None:
        if const is not self.const:  # packed again when the protocol's constants change
            self.const, self.pack = const, _compiled.pack_constants(const[0] + self.rest,
                                                                    self.pack)
            self.sizes = (self.n, len(const[2]), len(const[3]))

    def _result(self, const, blocks, xv, s0: int):
        """:meth:`__call__`'s result for the kernel's outputs ``blocks`` and ``xv``."""
        m = _compiled.step_metrics(blocks)
        out = self.ctrl.step_output(const, blocks, (m[0], m[1]))
        spread = (m[2], m[3], m[4], m[5])
        if s0 < 0:
            return out, None, s0, (0, 0), spread
        hc_n, sc_n, read = blocks[1][-3:].tolist()
        if read:
            self.pending = built(SwarmState, positions=xv[0], velocities=xv[1])
            self.world.adopt(self.pending)
        vel, acc, hc, sc = _compiled.step_admissible(blocks, self.n)
        return out, built(Admissible, velocity=vel, accel=acc, heading_clamped=hc,
                          speed_clamped=sc), s0, (hc_n, sc_n), spread

    def chunk(self, state, k: int, t: float, steps: int, links=None):
        """Control steps k, k + 1, ... (at most ``steps``) in one compiled call
        (``compiled._control_chunk``), the same values as :meth:`__call__` step by step.
        None when the protocol cannot take step k in the kernel. Else a :class:`Chunk`:
        the steps the loop need not see one by one (their samples, blocks and states),
        then the last step run, which the loop finishes as a step of :meth:`__call__`
        (``last``: the state it ran from and :meth:`__call__`'s result).

        links: the run's :class:`testbed.core.comms.Links`, stepped to step k (``state``
        carries its Received), or None: the kernel steps them before each later step, and
        stops before one whose pairs holding messages both ways change."""
        parts = self.ctrl.step_kernel_args(state, t)
        if parts is None:
            return None
        v0, const = parts
        self._packed(const)
        lf, li, lb = (len(b) for b in _compiled.step_blocks(*self.sizes))
        n = self.n
        fbs, ibs, bbs = (np.empty((steps, lf)), np.empty((steps, li), dtype=np.int64),
                         np.empty((steps, lb), dtype=bool))
        xvs = np.empty((steps + 1, 2, n, 2))
        xvs[0, 0], xvs[0, 1] = state.positions, state.velocities
        rows, world = np.empty((steps, len(SERIES))), np.empty((steps, 4))
        lk, lrows = _NO_LINKS, _NO_LINK_ROWS
        if links is not None:  # (packed again when one of the links' arrays changed)
            arrays = links.chunk_arrays()
            if self._links_pack[0] is not arrays:
                self._links_pack = (arrays, _compiled.pack_arrays(
                    arrays, spec=_compiled.LINKS_PACKED))
            lk = self._links_pack[1]
            lrows = np.zeros((steps, 5 + len(links.pairs)))
        self.world.begin_step(k, t)
        pk, scalars = self.pack[:2]
        m = self.chunk_kernel(v0, fbs, ibs, bbs, xvs, pk, *scalars, k, self.mprm, rows, world,
                              lk, lrows)
        k_last = k + m - 1
        t_last = k_last * self.dt
        received = None
        if links is not None:  # stepped to k_last, or to k_last + 1 where the kernel stopped
            received = links.stepped(k_last + int(m < steps and lrows[m, 0] != 0.0))
        last = built(SwarmState, positions=xvs[m - 1, 0], velocities=xvs[m - 1, 1],
                     received=received)
        if m > 1:  # the protocol's state as after its step k_last's arguments
            self.ctrl.step_kernel_args(last, t_last)
            self.world.at_step(k_last, t_last)
        result = self._result(const, (fbs[m - 1], ibs[m - 1], bbs[m - 1]), xvs[m],
                              int(world[m - 1, 3]))
        return Chunk(k, m - 1, rows, fbs, bbs, xvs, world, const[1], last, result,
                     None if links is None else lrows[:m])


@dataclass(frozen=True)
class Chunk:
    """What :meth:`FusedStep.chunk` ran: steps k .. k + done - 1, their metrics samples
    rows[:done] (``metrics.SERIES`` order), blocks (fbs, bbs: ``compiled.step_blocks``'
    float and bool blocks), states xvs[:done] (positions, velocities) and world rows
    (travel, swept minima, next substep), the edges in force; then step k + done from
    the state ``last`` with ``FusedStep.__call__``'s ``result``. links: with the run's
    links, their notes of steps k .. k + done (``compiled._links_row``), else None."""

    k: int
    done: int
    rows: np.ndarray
    fbs: np.ndarray
    bbs: np.ndarray
    xvs: np.ndarray
    world: np.ndarray
    edges: np.ndarray
    last: SwarmState
    result: tuple
    links: np.ndarray | None = None


_NO_LINKS = np.zeros(0, dtype=np.int64)  # the chunk kernel's lk without links
_NO_LINK_ROWS = np.zeros((1, 1))
