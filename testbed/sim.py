"""The control loop of DESIGN.md: scenario -> world -> controller -> limits -> physics.

For the paper protocol on a small swarm with obstacles the controller, the limits and the
world's step run as one compiled kernel (:class:`_FusedStep`), with the same values; while
nothing needs the loop between steps, up to ``chunk_steps`` of them run in one call
(:meth:`_FusedStep.chunk`) and the loop takes their samples at once.

Sample k is the state at t = k dt (k = 0..K, K = duration / dt); after sample k < K the
control step k acts over [t_k, t_{k+1}] in ``substeps`` Pymunk steps. Every sample is
observed by the metrics and logged by the recorder, so a recording has K + 1 frames on
the ``step`` timeline. ``t = k * dt``, never accumulated. One ``np.random.Generator`` from
the scenario's seed; no global state.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import math
import operator
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from . import compiled as _compiled
from . import events as _events
from . import verdict as _verdict
from .limits import Admissible, DynamicLimits, admissible, kernel_constants
from .metrics import RECORDED_SCALARS, SERIES, MetricsTracker
from .control import make_controller, make_filter
from .control.base import ControlOutput, as_output
from .control.paper import TERMS
from .state import ContactEvent, StepColumns, StepFrame, SwarmState, built
from .world import World, all_finite

TRAJECTORY_BYTES_MAX = 2 * 1024**3  # keep the full trajectory only below this
# summary keys that are wall-clock measurements (they differ between identical runs)
TIMING_KEYS = ("wall_time", "setup_time", "realtime_factor", "controller_time_per_step",
               "filter_time_per_step")


class RunInterrupted(Exception):
    """Raised (by a signal handler) to stop a run cleanly; the run keeps what it has."""

    def __init__(self, signum: int = 2):
        super().__init__(f"interrupted by signal {signum}")
        self.signum = signum


class ControlError(Exception):
    """A controller or safety filter raised, or returned something that is not an
    acceleration: the run stops there and says so in its summary's ``failure``."""


class StopRequest:
    """A stop asked for from outside (a signal handler): ``stop(signum, frame)`` only
    records the signal; the run checks it between control steps and stops cleanly there.
    (Raising from a signal handler instead can land inside a Pymunk callback, where the
    exception is swallowed, or between writing a sample's outputs.)"""

    def __init__(self):
        self.signum = 0

    def __call__(self, signum, frame=None) -> None:
        self.signum = int(signum)


@dataclass(frozen=True)
class RunResult:
    """A finished (or stopped) run.

    summary: the summary.json dict. ledger: contact episodes in order of beginning.
    positions, velocities: (K'+1, N, 2) samples actually reached (None when not kept).
    series: per-sample metric arrays (see metrics.SERIES), empty when not kept.
    """

    scenario: object
    summary: dict
    ledger: tuple[ContactEvent, ...]
    positions: np.ndarray | None
    velocities: np.ndarray | None
    series: dict[str, np.ndarray] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def completed(self) -> bool:
        return bool(self.summary["completed"])

    @property
    def failure(self) -> str | None:
        return self.summary.get("failure")


def initial_positions(scenario, rng: np.random.Generator) -> np.ndarray:
    """Initial positions with the scenario's jitter (Gaussian, std ``jitter`` m) drawn from rng."""
    x0 = scenario.positions0
    if scenario.jitter > 0.0:
        x0 = x0 + rng.normal(0.0, scenario.jitter, size=x0.shape)
    return x0


def substep_warnings(scenario) -> list[str]:
    """Warn when a fixed substep count lets a UAV move more than its radius per substep."""
    if scenario.substeps == "auto":
        return []
    s = scenario.resolved_substeps
    out = []
    for i, u in enumerate(scenario.uavs):
        move = u.max_speed * scenario.dt / s
        if move > u.radius:
            need = u.max_speed * scenario.dt / u.radius
            fix = f'substeps = "auto" or >= {math.ceil(need)}' if need < 1e6 else "a smaller dt"
            out.append(
                f"substeps = {s}: UAV{i + 1} may move {move:.3g} m per substep at max_speed, "
                f"more than its radius {u.radius:g} m; contacts rely on the swept audit "
                f"(use {fix})"
            )
            break
    return out


def _blowup_message(k: int, t: float, out, state, prev=None, masses=None) -> str:
    """Name the step, the UAV and the term that went non-finite.

    prev: (ControlOutput, admissible acceleration) of the step before, to say what drove a
    state that went non-finite inside the physics step.
    """
    bad_state = ~np.isfinite(state.positions).all(axis=1) | ~np.isfinite(state.velocities).all(axis=1)
    if bad_state.any():
        i = int(np.argmax(bad_state))
        msg = f"step {k} (t = {t:.6g} s): UAV{i + 1} state is non-finite"
        if prev is not None:
            p_out, p_acc = prev
            mags = {name: float(np.abs(term[i]).max()) for name, term in p_out.terms.items()}
            big = max(mags, key=mags.get)
            force = masses[i] * p_acc[i] if masses is not None else p_acc[i]
            cause = ("force = mass * acceleration overflowed" if not np.isfinite(force).all()
                     else f"physics step from a force of {float(np.abs(force).max()):.3g} N")
            msg += (f" after step {k - 1}: {cause}; largest control term there: '{big}' "
                    f"({mags[big]:.3g} m/s^2)")
        return msg
    for name in (*TERMS, *(k for k in out.terms if k not in TERMS)):
        term = out.terms.get(name)
        if term is None:
            continue
        bad = ~np.isfinite(term).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            return f"step {k} (t = {t:.6g} s): UAV{i + 1} term '{name}' is non-finite"
    bad = ~np.isfinite(out.u).all(axis=1)
    i = int(np.argmax(bad))
    return f"step {k} (t = {t:.6g} s): UAV{i + 1} control is non-finite"


def simulate(
    scenario,
    recorder=None,
    *,
    controller=None,
    safety_filter=None,
    keep_trajectory: bool = True,
    keep_series: bool = True,
    respond: bool = True,
    progress=None,
    progress_every: int = 200,
    stop: StopRequest | None = None,
    stage_times: dict[str, float] | None = None,
    compiled: bool | None = None,
    chunk_steps: int = 256,
) -> RunResult:
    """Fly ``scenario`` to its end (or until it fails or is interrupted).

    recorder: an object with begin/log_step/log_warning/close (``record.RerunRecorder``),
    or None. controller: a controller by the contract of :mod:`testbed.control.base`,
    ``(state, t) -> (N, 2) array | ControlOutput`` (default: the one the scenario's
    ``[controller]`` names). safety_filter: ``(state, t, u_nominal) -> u`` after it (default:
    the scenario's ``[controller] filter``). respond=False counts contacts without the engine pushing bodies apart.
    progress: optional callable ``(k, K)`` called every ``progress_every`` steps.
    stop: a :class:`StopRequest` (set by a signal handler) checked between control steps.
    stage_times: a dict that receives the wall time [s] spent in each part of the step over
    the run (``STAGES``; for benchmarks: each part is timed with two clock reads).
    compiled: the compiled forms of the protocol, the limits, the metrics' spreads and the
    world's array passes (``testbed.compiled``; the same results bit for bit) when numba
    is installed (None), always (True) or never (False).
    chunk_steps: with the compiled control step, up to this many control steps in a row run
    as one compiled call while nothing needs the loop between them (``_FusedStep.chunk``;
    the same results); 0 or 1: one call per step.
    Raises nothing for a failing run: failure and interruption are in the summary.
    """
    wall0 = time.perf_counter()
    rng = np.random.default_rng(scenario.seed)
    n, K, dt = scenario.n_uavs, scenario.n_steps, scenario.dt
    S = scenario.resolved_substeps
    world = World(
        initial_positions(scenario, rng), scenario.velocities0, scenario.radii, scenario.masses,
        scenario.obstacle_centers, scenario.obstacle_radii, respond=respond, compiled=compiled,
    )
    ctrl = controller if controller is not None else make_controller(scenario, compiled=compiled)
    run_events = None  # events and moving obstacles (testbed.events): the plain stepper
    if _events.needs_plain_stepper(scenario):
        if controller is not None:
            raise ValueError("a scenario with events or moving obstacles flies the "
                             "scenario's own controller (controller=None)")
        run_events = ctrl = _events.EventRun(
            scenario, world, lambda sc: make_controller(sc, compiled=compiled), recorder)
    filt = safety_filter if safety_filter is not None else make_filter(scenario)
    # the paper's own law, built here from the scenario and unfiltered, may take the fused
    # compiled step; every other controller takes the plain step (and has its terms recorded)
    paper_own = controller is None and filt is None and scenario.controller.is_paper
    lim = DynamicLimits.from_uavs(scenario.uavs)
    tracker = MetricsTracker(scenario, keep_series=keep_series, compiled=compiled)
    verdict = _verdict.Verdict(scenario)  # arrival and stalls, every sample
    limit = admissible if compiled is None else functools.partial(admissible, compiled=compiled)
    if stage_times is not None:
        world, ctrl, tracker, recorder, limit = _timed_stages(
            stage_times, world, ctrl, tracker, recorder, limit)
    control = _PlainControl(ctrl, filt, n, scenario.topology)
    warnings = substep_warnings(scenario)
    if keep_trajectory and (K + 1) * n * 2 * 8 * 2 > TRAJECTORY_BYTES_MAX:
        keep_trajectory = False
        warnings.append("trajectory not kept in memory: it would exceed 2 GiB")
    pos = np.empty((K + 1, n, 2)) if keep_trajectory else None
    vel = np.empty((K + 1, n, 2)) if keep_trajectory else None
    if recorder is not None:
        recorder.begin(scenario)
        for w in warnings:
            recorder.log_warning(w, 0, 0.0)
        _verdict.log_topology(scenario, recorder)
    # the paper protocol on a small swarm: each control step but the last as one compiled
    # kernel (the same values as the parts below). Not with stage_times, which times the parts.
    fused = None
    if paper_own and stage_times is None and _compiled.use(compiled) and run_events is None:
        fused = _FusedStep.make(ctrl, world, lim, dt, S)

    count = np.count_nonzero
    recorded = operator.itemgetter(*RECORDED_SCALARS)
    completed, failure, signum = False, None, None
    reached = -1  # last sample index observed
    prev_edges, prev_d0 = None, None
    began: list[ContactEvent] = []
    prev = None  # (ControlOutput, accel) of the last control step, for blow-up messages
    # overflow is reported by the run itself (the first non-finite step), not as warnings
    errstate = np.errstate(over="ignore", invalid="ignore", divide="ignore")
    errstate.__enter__()
    setup = time.perf_counter() - wall0  # world, controller, kernels loaded, recorder begun
    # steps in a row as one compiled call (_FusedStep.chunk) while nothing needs the loop
    # between them: no contact open or begun, the protocol's edges and v0 the same
    chunked = (fused is not None and chunk_steps > 1 and world.audits_in_kernel and (recorder is None or _takes_columns(recorder)))
    mprm = _chunk_target(scenario)
    try:
        k = -1
        while k < K:
            k += 1
            if stop is not None and stop.signum:
                raise RunInterrupted(stop.signum)
            t = k * dt
            if fused is not None and fused.pending is not None:  # read by the last step
                state, fused.pending = fused.pending, None
            else:
                state = world.read()
            step = None
            if fused is not None and k < K:
                span = (min(chunk_steps, ctrl.steady_steps(k, dt, K - k))
                        if chunked and not began and world.open_contacts == 0 else 0)
                ch = fused.chunk(state, k, t, span, mprm) if span > 1 else None
                if ch is not None:
                    if ch.done:  # as the loop below does for each of these steps
                        prev_d0, observed = _take_chunk(ch, tracker, recorder, world.n, pos,
                                                        vel, prev_edges, prev_d0)
                        tracker.take_rows(ch.rows[: ch.done], observed)
                        verdict.observe_many(ch.k, ch.rows[: ch.done, 0], ch.xvs[: ch.done, 0],
                                             ch.xvs[: ch.done, 1])
                        reached = ch.k + ch.done - 1  # these samples are in every output
                        world.steps_done(ch.world[: ch.done], S)
                        prev_edges = ch.edges
                        if progress is not None:  # once, for the last step due
                            j = reached - reached % progress_every
                            if j >= ch.k:
                                progress(j, K)
                        if ch.result[1] is None:  # for the blow-up message
                            prev = _chunk_step_before(fused, ch)
                    k, state, step = ch.k + ch.done, ch.last, ch.result
                    t = k * dt
                else:
                    step = fused(state, k, t)
            if step is None:
                out = control(state, t)
                finite = all_finite(out.u) and world.state_finite()
            else:  # the protocol, eq. (14) and the engine's substeps have run
                out, fused_adm, s0, clamps, spread = step
                finite = s0 >= 0
            edges, d0, hints = out.edges, out.d0, out.hints
            if edges is None:  # a controller that does not say: the scenario's graph
                edges = control.edges_at(t)
            # what broke V's assumptions over the transition (k-1 -> k): see metrics
            flags = {
                "topology_switched": int(prev_edges is not None and edges is not prev_edges),
                "d0_changed": (int(count(out.weight_on & (d0 != prev_d0)))
                               if prev_d0 is not None and out.weight_on is not None
                               and (hints is None or hints.weight_count != 0)
                               else 0),
                "contact": int(bool(began) or world.open_contacts > 0
                               or (run_events is not None and run_events.disturbed)),
            }
            if k < K and finite:
                if step is not None:
                    adm = fused_adm
                    flags["heading_clamped"], flags["speed_clamped"] = clamps
                else:
                    adm = limit(state.velocities, out.u, dt, lim,
                                None if hints is None else hints.speeds,
                                None if hints is None else hints.speed_min)
                    flags["heading_clamped"] = int(count(adm.heading_clamped))
                    flags["speed_clamped"] = int(count(adm.speed_clamped))
            else:
                adm = None
            if run_events is not None and adm is not None:
                adm = run_events.hold(adm)
            prev_edges, prev_d0 = edges, d0
            scalars = tracker.observe(
                k, t, state if run_events is None else run_events.metrics_state(state), out,
                flags, None if step is None else spread)
            verdict.observe(k, t, state.positions, state.velocities,
                            None if run_events is None else run_events.active)
            if pos is not None:
                pos[k], vel[k] = (state.positions, state.velocities) if run_events is None \
                    else run_events.trajectory(state)  # (nan rows: UAVs lost)
            if recorder is not None:
                recorder.log_step(built(
                    StepFrame, k=k, t=t, positions=state.positions,
                    velocities=state.velocities, u=out.u, weight_on=out.weight_on, d0=d0,
                    edges=edges, scalars=dict(zip(RECORDED_SCALARS, recorded(scalars))),
                    contacts=tuple(began), owned=step is not None,
                    terms=None if paper_own else out.terms,
                ))
            reached = k  # sample k is in every output
            if not finite:
                failure = "non-finite state: " + _blowup_message(
                    k, t, out, state, prev, scenario.masses)
                break
            if k == K:
                completed = True
                break
            if step is None:
                began = world.advance(adm.accel, dt, S, k, t)
            else:  # the rest of the step (from a callback's substep on) and the ledger
                began = world.end_step(s0, state.positions, state.velocities, adm.accel, dt, S)
            prev = (out, adm.accel)
            if progress is not None and k % progress_every == 0:
                progress(k, K)
    except ControlError as exc:
        failure = f"step {reached + 1} (t = {(reached + 1) * dt:.6g} s): {exc}"
    except (KeyboardInterrupt, RunInterrupted) as exc:
        # RunInterrupted comes between steps; a bare KeyboardInterrupt (library use with
        # Python's default SIGINT handler) can land mid-sample: keep samples 0..reached
        signum = getattr(exc, "signum", 2)
        tracker.truncate(reached + 1)
    finally:
        errstate.__exit__(None, None, None)
        if recorder is not None:
            recorder.close()

    wall = time.perf_counter() - wall0
    ledger = tuple(world.ledger)
    steps = max(reached, 0)
    summary = {
        "scenario": scenario.name,
        "completed": completed,
        "steps": steps,
        "sim_time": steps * dt,
        "contacts": {
            "uav_obstacle": sum(1 for e in ledger if e.kind == "uav_obstacle"),
            "uav_uav": sum(1 for e in ledger if e.kind == "uav_uav"),
            "missed_by_engine": sum(1 for e in ledger if e.source == "swept"),
        },
        **tracker.summary(),
        **control.summary(),
        "substeps": S,
        "seed": scenario.seed,
        "wall_time": wall,
        "setup_time": setup,
        "realtime_factor": (steps * dt / wall) if wall > 0 else None,
    }
    if failure is not None:
        summary["failure"] = failure
    if signum is not None:
        summary["failure"] = f"interrupted by signal {signum} after step {steps}"
        summary["interrupted"] = signum
    warnings += _verdict.finish(summary, verdict, world, ledger, scenario, run_events)
    if warnings:
        summary["warnings"] = list(warnings)
    m = reached + 1
    return RunResult(
        scenario=scenario, summary=summary, ledger=ledger,
        positions=None if pos is None else pos[:m], velocities=None if vel is None else vel[:m],
        series=tracker.series_arrays() if keep_series else {}, warnings=tuple(warnings),
    )


class _PlainControl:
    """A control step by the contract (:mod:`testbed.control.base`): the controller, then
    the safety filter when there is one, as one :class:`ControlOutput` whose ``u`` is the
    filter's and whose terms gain ``filter`` = u - u_nominal. Times both calls, and gives
    the edges in force of the scenario's graph to controllers that report none."""

    def __init__(self, ctrl, filt, n: int, topology):
        self.ctrl, self.filt, self.n = ctrl, filt, n
        self.ctrl_time = self.filt_time = 0.0
        self.calls = 0
        self._at = [-math.inf] + [w.at for w in topology.switches]
        self._edges = [np.array(e, dtype=np.intp).reshape(-1, 2)
                       for e in (topology.edges, *(w.edges for w in topology.switches))]

    def __call__(self, state, t: float) -> ControlOutput:
        clock = time.perf_counter
        t0 = clock()
        out = _called(self.ctrl, "the controller", self.n, state, t)
        t1 = clock()
        self.ctrl_time += t1 - t0
        self.calls += 1
        if self.filt is None:
            return out
        f = _called(self.filt, "the safety filter", self.n, state, t, out.u)
        self.filt_time += clock() - t1
        terms = {**out.terms, **f.terms, "filter": f.u - out.u}
        return dataclasses.replace(out, u=f.u, terms=terms)

    def edges_at(self, t: float) -> np.ndarray:
        """The scenario's links in force at t (the same array object while they hold)."""
        j = 0
        while j + 1 < len(self._at) and self._at[j + 1] <= t:
            j += 1
        return self._edges[j]

    def summary(self) -> dict:
        """The controller's and filter's own summary keys (their optional ``summary()``) and
        their mean compute time per control step [s] (None when the fused step ran them)."""
        out = {}
        for part in (self.ctrl, self.filt):
            report = getattr(part, "summary", None)
            if callable(report):
                out.update(report())
        out["controller_time_per_step"] = self.ctrl_time / self.calls if self.calls else None
        if self.filt is not None:
            out["filter_time_per_step"] = self.filt_time / self.calls if self.calls else None
        return out


def _called(fn, what: str, n: int, *args) -> ControlOutput:
    """``fn(*args)`` as a ControlOutput; whatever it raises becomes a :class:`ControlError`."""
    try:
        return as_output(fn(*args), n, what)
    except Exception as exc:  # noqa: BLE001 - a user's law may raise anything
        raise ControlError(f"{what} raised {type(exc).__name__}: {exc}") from exc


def _takes_columns(recorder) -> bool:
    """Whether ``recorder`` has ``log_steps`` defined where its ``log_step`` is or below (a
    subclass that overrides only ``log_step`` gets every step through it)."""
    def owner(name):
        return next((c for c in type(recorder).__mro__ if name in c.__dict__), None)

    columns, frames = owner("log_steps"), owner("log_step")
    return columns is not None and (frames is None or issubclass(columns, frames))


def _chunk_target(scenario) -> np.ndarray:
    """``compiled._control_chunk``'s mprm: [has a target, its x, its y]."""
    if scenario.target is None:
        return np.array([0.0, 0.0, 0.0])
    x, y = map(float, scenario.target.position)
    return np.array([1.0, x, y])


def _take_chunk(ch, tracker, recorder, n: int, pos, vel, prev_edges, prev_d0):
    """The loop's work for the samples of the steps of a :class:`_Chunk` it did not see
    one by one (their flags, trajectory rows and recording), as it does it step by step.
    Returns the last one's d0 and the tracker's running values after them
    (``MetricsTracker.rows_state``), for the caller to take with the samples once they
    are recorded (so that an interrupt here leaves every output at the sample before)."""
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
    observed = tracker.rows_state(rows)  # taken by the caller once they are recorded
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


def _chunk_step_before(fused, ch):
    """(an object with the ControlOutput's ``terms``, the admissible acceleration) of the
    step before a chunk's last, for :func:`_blowup_message`."""
    j, n = ch.done - 1, fused.n
    f2 = _compiled.step_outputs((ch.fbs[j], np.zeros(0, dtype=np.int64), ch.bbs[j]), n,
                                *fused.sizes[1:], 0, 0)[8]
    accel = _compiled.step_admissible((ch.fbs[j], None, ch.bbs[j]), n)[1]
    return SimpleNamespace(terms=fused.ctrl.step_terms(f2)), accel


class _FusedStep:
    """A control step of the paper protocol on a small swarm as one compiled kernel
    (``compiled._control_packed``: the protocol, eq. (14), the force write, the engine's
    substeps up to the first callback record, the closed-form path and the audit), the
    same values as the loop's parts. ``step(state, k, t)`` runs control step k from
    ``state`` (the world's last read) and returns (ControlOutput, Admissible or None when
    the state or u is not finite, the next substep for ``World.end_step``, the counts of
    heading and speed clamps, the metrics' spreads of the state), or None when the protocol
    cannot take this step in the kernel (then the parts run it). When every substep ran in the kernel, it also read the
    next state: ``pending`` (the world has adopted it), else None."""

    def __init__(self, ctrl, world, lim, dt: float, world_args: tuple):
        self.ctrl, self.world, self.kernel = ctrl, world, _compiled.control_step_kernel()
        self.chunk_kernel, self.dt = _compiled.control_chunk_kernel(), dt
        self.rest = kernel_constants(lim, dt) + world_args  # eq. (14)'s and the world's
        self.n, self.const, self.pack, self.sizes = world.n, None, None, None
        self.pending: SwarmState | None = None
        # larger swarms too (PaperProtocol.step_kernel_args(..., lists=True)), unless a
        # subclass keeps the method's older two-argument form
        self.lists = {"lists": True} if "lists" in inspect.signature(
            ctrl.step_kernel_args).parameters else {}

    @classmethod
    def make(cls, ctrl, world, lim, dt: float, substeps: int) -> _FusedStep | None:
        """The step for this run, or None when the world cannot take it."""
        w = world.step_kernel_args(dt, substeps)
        return None if w is None else cls(ctrl, world, lim, dt, w)

    def __call__(self, state, k: int, t: float):
        parts = self.ctrl.step_kernel_args(state, t, **self.lists)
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

    def chunk(self, state, k: int, t: float, steps: int, mprm: np.ndarray):
        """Control steps k, k + 1, ... (at most ``steps``) in one compiled call
        (``compiled._control_chunk``), the same values as :meth:`__call__` step by step.
        None when the protocol cannot take step k in the kernel. Else a :class:`_Chunk`:
        the steps the loop need not see one by one (their samples, blocks and states),
        then the last step run, which the loop finishes as a step of :meth:`__call__`
        (``last``: the state it ran from and :meth:`__call__`'s result)."""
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
        self.world.begin_step(k, t)
        pk, scalars = self.pack[:2]
        m = self.chunk_kernel(v0, fbs, ibs, bbs, xvs, pk, *scalars, k, mprm, rows, world)
        k_last = k + m - 1
        t_last = k_last * self.dt
        last = built(SwarmState, positions=xvs[m - 1, 0], velocities=xvs[m - 1, 1])
        if m > 1:  # the protocol's state as after its step k_last's arguments
            self.ctrl.step_kernel_args(last, t_last)
            self.world.at_step(k_last, t_last)
        result = self._result(const, (fbs[m - 1], ibs[m - 1], bbs[m - 1]), xvs[m],
                              int(world[m - 1, 3]))
        return _Chunk(k, m - 1, rows, fbs, bbs, xvs, world, const[1], last, result)


@dataclass(frozen=True)
class _Chunk:
    """What :meth:`_FusedStep.chunk` ran: steps k .. k + done - 1, their metrics samples
    rows[:done] (``metrics.SERIES`` order), blocks (fbs, bbs: ``compiled.step_blocks``'
    float and bool blocks), states xvs[:done] (positions, velocities) and world rows
    (travel, swept minima, next substep), the edges in force; then step k + done from
    the state ``last`` with ``_FusedStep.__call__``'s ``result``."""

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


# the parts of a control step that ``simulate(stage_times=...)`` times, and what each is
STAGES = {
    "read": "World.read: batch read of the state",
    "protocol": "the controller: ctrl(state, t)",
    "limits": "limits.admissible: eq. (14)",
    "metrics": "MetricsTracker.observe",
    "recording": "recorder.log_step and close (with their flushes)",
    "world": "World.advance: substeps (engine), contact ledger and swept audit",
}


class _Timed:
    """``target`` with the named methods timed into ``times[stage]``; everything else is
    the target's own attribute."""

    def __init__(self, target, times: dict[str, float], methods: dict[str, str]):
        self._target = target
        for name, stage in methods.items():
            setattr(self, name, _timed(getattr(target, name), times, stage))

    def __getattr__(self, name):
        return getattr(self._target, name)


def _timed(fn, times: dict[str, float], stage: str):
    clock = time.perf_counter
    times.setdefault(stage, 0.0)

    def call(*args, **kwargs):
        t0 = clock()
        try:
            return fn(*args, **kwargs)
        finally:
            times[stage] += clock() - t0

    return call


def _timed_stages(times, world, ctrl, tracker, recorder, limit):
    world = _Timed(world, times, {"read": "read", "advance": "world"})
    tracker = _Timed(tracker, times, {"observe": "metrics"})
    if recorder is not None:
        recorder = _Timed(recorder, times, {"log_step": "recording", "close": "recording"})
    return world, _timed(ctrl, times, "protocol"), tracker, recorder, _timed(limit, times, "limits")


def write_outputs(result: RunResult, out_dir: str | os.PathLike) -> Path:
    """Write summary.json, scenario.json (the scenario as run, file format), contacts.json
    (the ledger) and, when kept, series.npz (``positions``, ``velocities`` (K+1, N, 2) and
    ``series_<name>`` (K+1,) per metric) into out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(_jsonable(result.summary), indent=2) + "\n")
    (out / "scenario.json").write_text(json.dumps(result.scenario.to_dict(), indent=1) + "\n")
    (out / "contacts.json").write_text(
        json.dumps([e.to_dict() for e in result.ledger], indent=1) + "\n")
    arrays = {f"series_{k}": v for k, v in result.series.items()}
    if result.positions is not None:
        arrays["positions"] = result.positions
        arrays["velocities"] = result.velocities
    if arrays:
        np.savez_compressed(out / "series.npz", **arrays)
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return x.item()
    return x
