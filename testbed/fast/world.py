"""The world's compiled parts, and the API the compiled control steps use.

:class:`CompiledWorld` is :class:`testbed.core.world.World` with its array passes (the split of
the read buffer, the closed-form substep path, the audit's travel and narrow phase, the
brute-force audit of small swarms) and its substep loop compiled
(:mod:`testbed.fast.kernels`), the same values bit for bit, plus what the compiled steps
of :mod:`testbed.fast.stepper` need from a world: its arguments of the kernels
(:meth:`CompiledWorld.step_kernel_args`) and the phases of a step that a kernel ran
(:meth:`~CompiledWorld.begin_step`, :meth:`~CompiledWorld.end_step`, ...). It reaches
Pymunk only through the addresses the world hands out (``World.engine_addresses``,
``World.reader_addresses``): ``testbed/core/world.py`` stays the only module that touches
it. It uses only the interface :class:`World` documents for a compiled world.
"""

from __future__ import annotations

import numpy as np

from ..core.state import ContactEvent, SwarmState, built
from ..core.world import World
from . import kernels as _compiled
from .spatial import CompiledObstaclePairList, CompiledPairList

AUDIT_BRUTE_MAX = 256  # up to this many UAV-obstacle and UAV-UAV pairs each: the compiled
# audit checks every pair (no lists)


class CompiledWorld(World):
    """:class:`World` with its compiled parts (see the module's text): the same values."""

    list_types = (CompiledPairList, CompiledObstaclePairList)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # the closed-form path, the audit's travel, the split of the read buffer, the audit
        self._kernels = _compiled.world_kernels()
        # small swarms: the audit by the compiled brute force over every pair (its work
        # arrays: candidates, hits, counts, minima), else through the lists
        n, m = self.n, len(self.obstacles)
        pairs = n * (n - 1) // 2
        self._audit_work = None
        if n >= 2 and n * m <= AUDIT_BRUTE_MAX and pairs <= AUDIT_BRUTE_MAX:
            self._audit_work = (np.empty(n * m + pairs, dtype=np.int64),
                                np.empty(n * m, dtype=np.int64),
                                np.empty(pairs, dtype=np.int64), np.empty((0, 3), np.int64),
                                np.empty((0, 3)), np.empty(4, dtype=np.int64), np.empty(2))
        # the substep loop compiled: the same C calls without the interpreter between them
        # (None: the Python loop)
        self._engine = None
        calls = self.engine_addresses()
        if calls is not None:  # (the third item keeps the addressed record alive)
            self._engine = (_compiled.substeps_kernel(),) + calls
        self._kernel_args: dict = {}  # (dt, substeps) -> step_kernel_args

    def use_object_io(self) -> None:
        super().use_object_io()
        self._engine = None  # bodies one by one: the Python substep loop

    # ------------------------------------------------------------------ World's parts, compiled
    def split(self, arr: np.ndarray) -> SwarmState:
        xv = np.empty((2, self.n, 2))
        x, v = xv[0], xv[1]
        self._kernels[2](arr, x, v)
        return built(SwarmState, positions=x, velocities=v)

    def first_substeps(self, h: float, substeps: int) -> int:
        if self._engine is None:
            return 0
        kernel, calls, num, _ = self._engine
        return kernel(calls, num, h, 0, substeps, self.flag, True)

    def floor_substeps(self, h: float, substeps: int) -> None:
        if self._engine is None:
            return super().floor_substeps(h, substeps)
        kernel, calls, num, _ = self._engine
        kernel(calls, num, h, 0, substeps, self.flag, False)

    def closed_form_path(self, x0, v0, accel, path, first_event: int, h: float) -> None:
        _, _, mh_flat, c2_flat = self.closed_form_coefficients(first_event, h)
        self._kernels[0](x0, v0, accel, mh_flat, c2_flat, path, first_event)

    def audit(self, path: np.ndarray) -> list[tuple]:
        if self.n < 2:  # (one UAV: numpy's 1-D summation)
            return super().audit(path)
        S = len(path) - 1
        _, seg, travel, tmax = self.step_arrays(S)
        self._kernels[1](path, seg, travel, tmax)
        travel_max = float(tmax[0])
        if self._audit_work is not None:  # small swarm: every pair, compiled
            self.note_motion(travel_max, S)
            self._audit_brute(path, seg, travel, travel_max)
            return self._audit_records()
        return self.audit_lists(path, seg, travel, travel_max)

    def _audit_brute(self, path, seg, travel, travel_max) -> None:
        """:meth:`audit`'s pairs and segment distances by the compiled brute force
        (``compiled._audit_step``): the pairs the lists give (their criteria, their order),
        the same distances, minima and records (:meth:`_audit_records`)."""
        ci, ck, cj, hits, depth, res, mins = self._audit_arrays(len(seg))
        reach = 2.0 * self.r_max + 2.0 * travel_max
        self._kernels[3](path, seg, travel, self.radii, self.obstacles.centers,
                         self.obstacles.radii, reach, ci, ck, cj, hits, depth, res, mins)

    def narrow_phase(self, path, seg, io, ko, ip, jp) -> list[tuple]:
        """:meth:`audit_lists`' narrow phase by ``compiled._audit_narrow_step`` on the
        lists' UAV-obstacle pairs (io, ko) and UAV pairs (ip, jp): the same distances,
        minima and records."""
        po, pp = len(io), len(ip)
        ci = np.concatenate((io, ip)).astype(np.int64, copy=False)
        cap = len(seg) * (po + pp)
        hits, depth = np.empty((cap, 3), dtype=np.int64), np.empty((cap, 3))
        res, mins = np.empty(4, dtype=np.int64), np.empty(2)
        self._kernels[4](path, seg, self.radii, self.obstacles.centers, self.obstacles.radii,
                         ci, ko.astype(np.int64, copy=False), jp.astype(np.int64, copy=False),
                         po, pp, hits, depth, res, mins)
        return self._narrow_records(hits, depth, res, mins)

    def _audit_arrays(self, substeps: int) -> tuple:
        """The compiled audit's work arrays, with room for the hits of ``substeps``
        substeps (made larger when needed, then kept)."""
        ci, ck, cj, hits, depth, res, mins = self._audit_work
        if len(hits) < substeps * len(ci):
            hits = np.empty((substeps * len(ci), 3), dtype=np.int64)
            depth = np.empty((substeps * len(ci), 3))
            self._audit_work = (ci, ck, cj, hits, depth, res, mins)
        return self._audit_work

    def _audit_records(self) -> list[tuple]:
        """The compiled audit's results (its work arrays): the minima noted, the records."""
        return self._narrow_records(*self._audit_work[3:])

    def _narrow_records(self, hits, depth, res, mins) -> list[tuple]:
        """A compiled narrow phase's results: the minima noted, the records."""
        po, pp, ho, hp = res.tolist()
        if po:
            self.min_swept_clearance = min(self.min_swept_clearance, float(mins[0]))
        if pp:
            self.min_swept_separation = min(self.min_swept_separation, float(mins[1]))
        if not ho + hp:
            return []
        out = []
        for h, (sub, a, b) in enumerate(hits[: ho + hp].tolist()):
            x, y, d = depth[h].tolist()
            out.append(("swept", "uav_obstacle" if h < ho else "uav_uav", a, b, sub, ((x, y), d)))
        return out


    # ------------------------------------------------------------------ the compiled steps' API
    def step_kernel_args(self, dt: float, substeps: int) -> tuple | None:
        """The world's arguments of ``compiled._control_step`` (its part of a control step:
        the force write, the substeps, the closed-form path, the travel, the audit by brute
        force when the swarm is small (:attr:`audits_in_kernel`; else :meth:`end_step`
        audits through the lists) and the next state's read) for this (dt, substeps), once;
        None when the world has no compiled substep loop and array passes."""
        if self._engine is None or not self.reads_batched or self.n < 2:
            return None
        key = (dt, substeps)
        args = self._kernel_args.get(key)
        if args is None:
            if self.audits_in_kernel:
                ci, ck, cj, hits, depth, res, mins = self._audit_arrays(substeps)
            else:  # unused by the kernel
                ci = ck = cj = res = np.empty(0, dtype=np.int64)
                hits, depth, mins = np.empty((0, 3), np.int64), np.empty((0, 3)), np.empty(0)
            _, calls, num, _ = self._engine
            path, seg, travel, tmax = self.step_arrays(substeps)
            _, _, mh, c2 = self.closed_form_coefficients(substeps, dt / substeps)
            reader = self.reader_addresses()
            if reader is None:  # pragma: no cover - other pymunk builds
                return None
            args = self._kernel_args[key] = (
                self.mass2, self.force_rows, calls, num, dt / substeps, substeps, self.flag,
                path, mh, c2, seg, travel, tmax, self.radii, self.obstacles.centers,
                self.obstacles.radii, self.r_max, int(self.audits_in_kernel), ci, ck, cj, hits,
                depth, res, mins) + reader
        return args

    @property
    def audits_in_kernel(self) -> bool:
        """Whether ``compiled._control_step`` runs the swept audit (by brute force over
        every pair: small swarms); else :meth:`end_step` runs it through the lists."""
        return self._audit_work is not None

    def adopt(self, state: SwarmState) -> None:
        """``state``, read by ``compiled._control_step`` at the end of a control step, is
        the world's current state (as :meth:`read` would return it)."""
        self.note_state(state)

    def begin_step(self, step: int, time: float) -> None:
        """Before ``compiled._control_step`` runs control step ``step`` (start ``time``)."""
        self.set_step(step, time)
        self.clear_records()

    def at_step(self, step: int, time: float) -> None:
        """``compiled._control_chunk`` ran control steps from :meth:`begin_step`'s on, and
        its last one, which :meth:`end_step` finishes, is ``step`` (start ``time``): no
        record came before it."""
        self.set_step(step, time)

    def steps_done(self, rows: np.ndarray, substeps: int) -> None:
        """What :meth:`end_step` notes for control steps the compiled chunk ran to their
        end without a record, one row per step: [the audit's largest travel, its smallest
        clearance, separation (inf for none), the next substep]."""
        for travel_max in rows[:, 0].tolist():
            self.note_motion(travel_max, substeps)
        # the smallest of the steps' minima, a nan skipped as min(current, nan) skips it
        c, s = (float(np.fmin.reduce(rows[:, j])) for j in (1, 2))
        self.min_swept_clearance = min(self.min_swept_clearance, c)
        self.min_swept_separation = min(self.min_swept_separation, s)

    def end_step(self, s0: int, x0, v0, accel, dt: float, substeps: int) -> list[ContactEvent]:
        """After ``compiled._control_step`` ran control step :meth:`begin_step` from the
        state (x0, v0) with ``accel`` up to substep s0: what :meth:`advance` does after its
        compiled loop (the rest of the substeps when a callback ran, else the audit's
        results). Returns the contact episodes that began."""
        path, seg, travel, tmax = self.step_arrays(substeps)
        if self.flag[1]:
            return self.finish_step(x0, v0, accel, path, s0, substeps, dt / substeps)
        self.note_state(None)
        if not self.audits_in_kernel:  # the kernel left the audit to the lists
            return self.merge_records(self.audit_lists(path, seg, travel, float(tmax[0])),
                               dt / substeps)
        self.note_motion(float(tmax[0]), substeps)
        return self.merge_records(self._audit_records(), dt / substeps)

