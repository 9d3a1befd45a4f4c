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
import math
import operator
import time
from dataclasses import dataclass, field

import numpy as np

from ..fast import make_controller, make_stepper, world_type
from ..fast.stepper import PendingSteps, chunk_step_before, take_chunk, takes_columns
from ..fast.limits import admissible_for
from ..fast.metrics import make_tracker
from ..core.limits import DynamicLimits
from ..core.metrics import RECORDED_SCALARS
from ..core import events as _events
from ..core import verdict as _verdict
from ..control import make_filter
from ..control.base import ControlOutput, as_output
from ..control.paper import TERMS
from ..spec.plausibility import scenario_warnings
from ..core.state import ContactEvent, StepFrame, built
from ..core.world import World, all_finite

TRAJECTORY_BYTES_MAX = 2 * 1024**3  # keep the full trajectory only below this
# summary keys that are wall-clock measurements (they differ between identical runs)
TIMING_KEYS = ("wall_time", "setup_time", "realtime_factor", "realtime_factor_wall",
               "controller_time_per_step", "filter_time_per_step")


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


def make_world(scenario, rng: np.random.Generator, *, respond: bool = True,
               compiled: bool | None = None) -> World:
    """The world of one run of ``scenario``: its UAVs at :func:`initial_positions` (the
    jitter drawn from rng) and its obstacles (``testbed run`` and ``testbed.env``)."""
    return world_type(compiled)(
        initial_positions(scenario, rng), scenario.velocities0, scenario.radii, scenario.masses,
        scenario.obstacle_centers, scenario.obstacle_radii, respond=respond,
    )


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
    world's array passes (``testbed.fast.kernels``; the same results bit for bit) when numba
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
    world = make_world(scenario, rng, respond=respond, compiled=compiled)
    ctrl = controller if controller is not None else make_controller(scenario, compiled=compiled)
    run_events = None  # events and moving obstacles (testbed.core.events): the plain stepper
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
    tracker = make_tracker(scenario, keep_series=keep_series, compiled=compiled)
    verdict = _verdict.Verdict(scenario)  # arrival and stalls, every sample
    limit = admissible_for(compiled)  # eq. (14), for the steps the stepper does not take
    if stage_times is not None:
        world, ctrl, tracker, recorder, limit = _timed_stages(
            stage_times, world, ctrl, tracker, recorder, limit)
    control = _PlainControl(ctrl, filt, n, scenario.topology)
    warnings = scenario_warnings(scenario)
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
    # the one choice of how this run is stepped (testbed.fast): the fused compiled step
    # for the paper's own law, else the world step after the controller, else the parts
    stepper = make_stepper(scenario, ctrl, world, lim, recorder, paper_own=paper_own,
                           compiled=compiled, chunk_steps=chunk_steps,
                           timed=stage_times is not None)
    fused = stepper if stepper is not None and stepper.fused else None
    # the world step's samples go to a recorder that takes columns in steps in a row
    pending = (PendingSteps(n) if stepper is not None and not stepper.fused
               and recorder is not None and takes_columns(recorder) and run_events is None
               else None)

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
    chunked = fused is not None and fused.chunked
    try:
        k = -1
        while k < K:
            k += 1
            if stop is not None and stop.signum and k > 0:  # sample 0 is always recorded
                raise RunInterrupted(stop.signum)
            t = k * dt
            if stepper is not None and stepper.pending is not None:  # read by the last step
                state, stepper.pending = stepper.pending, None
            else:
                state = world.read()
            step = None
            if fused is not None and k < K:
                span = (fused.steady_steps(k, K - k)
                        if chunked and not began and world.open_contacts == 0 else 0)
                ch = fused.chunk(state, k, t, span) if span > 1 else None
                if ch is not None:
                    if ch.done:  # as the loop below does for each of these steps
                        prev_d0, observed = take_chunk(ch, tracker, recorder, world.n, pos,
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
                            prev = chunk_step_before(fused, ch)
                    k, state, step = ch.k + ch.done, ch.last, ch.result
                    t = k * dt
                else:
                    step = fused(state, k, t)
            if step is None:
                out = control(state, t)
                if stepper is not None and k < K:  # eq. (14) and the world's step, compiled
                    step = stepper.world_step(state, out, k, t)
                else:
                    finite = all_finite(out.u) and world.state_finite()
            if step is not None:  # eq. (14) and the engine's substeps have run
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
            if pending is not None and not began and step is not None \
                    and pending.add(k, t, state, out, d0, edges, recorded(scalars)):
                if pending.full:
                    pending.send(recorder)
            elif recorder is not None:
                if pending is not None:  # the steps kept before this one, first
                    pending.send(recorder)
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
        if pending is not None:  # the samples every output holds
            pending.send(recorder, upto=reached)
        if recorder is not None:
            _verdict.log_verdict(verdict, recorder, max(reached, 0), max(reached, 0) * dt)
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
        # simulated time per second of the steps (set-up, e.g. the kernels' compilation or
        # loading, left out) and per second of the whole wall time
        "realtime_factor": (steps * dt / (wall - setup)) if wall > setup else None,
        "realtime_factor_wall": (steps * dt / wall) if wall > 0 else None,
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


# the run directory's writing lives in testbed.io.rundir (atomic files, summary last)
from ..io.rundir import _jsonable, write_outputs  # noqa: E402,F401
