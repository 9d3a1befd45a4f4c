"""The control loop: scenario -> world -> controller -> limits -> physics.

:func:`simulate` is a short run of named phases (:class:`_Run`): the run's parts built,
its samples flown, the recording flushed and closed, its result collected.
For the paper protocol on a small swarm with obstacles the controller, the limits and the
world's step run as one compiled kernel (:class:`testbed.fast.stepper.FusedStep`), with
the same values; while nothing needs the loop between steps, up to ``chunk_steps`` of
them run in one call (:meth:`testbed.fast.stepper.FusedStep.chunk`) and the loop takes
their samples at once. :func:`simulate_timed` is the same run with each part of the step
timed (for benchmarks).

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
import logging
import math
import operator
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.events import changes_mid_run, graph_timeline
from ..core.limits import DynamicLimits, admissible
from ..core.metrics import RECORDED_SCALARS, tracker_for
from ..core.recorder import Recorder, as_recorder
from ..core.verdict import Verdict, finish, log_topology, log_verdict
from ..control import make_filter
from ..control.base import ControlOutput, EdgeSchedule, Summarizes, as_output
from ..control.registry import CONTROLLERS, FILTERS
from ..control.paper import TERMS
from ..spec.plausibility import scenario_warnings
from ..core.state import ContactEvent, StepFrame, built
from ..core.world import World, all_finite
from . import watchdog
from .comms import link_view
from .events import EventRun, StaticView
from .wiring import (PendingSteps, chunk_step_before, make_controller, make_stepper,
                     take_chunk)

_log = logging.getLogger("testbed")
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
        watchdog.interrupt(signum)  # a user call that blocks is stopped in it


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


def make_world(scenario, rng: np.random.Generator, *, respond: bool = True) -> World:
    """The world of one run of ``scenario``: its UAVs at :func:`initial_positions` (the
    jitter drawn from rng) and its obstacles (``testbed run`` and ``testbed.env``)."""
    return World(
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


def _escape_message(k: int, t: float, positions: np.ndarray, far: float) -> str:
    """Name the step and the first UAV with a coordinate beyond ``far`` [m]."""
    i = int(np.argmax(np.abs(positions).max(axis=1) > far))
    return (f"state beyond the coordinate limit: step {k} (t = {t:.6g} s): UAV{i + 1} at "
            f"({positions[i, 0]:.6g}, {positions[i, 1]:.6g}) m, beyond {far:g} m "
            "(--max-coordinate)")


# the final metrics every run has a value of (goal_distance_final: with a target)
FINAL_METRICS = ("formation_error_final", "velocity_error_final", "goal_distance_final")


def unusable_metrics(summary: dict, has_target: bool) -> list[str]:
    """A warning per top-level summary metric that is infinite or NaN, or a final metric
    (:data:`FINAL_METRICS`) that is null, in a run that did not fail: each says why."""
    out = []
    for key, v in summary.items():
        if key in TIMING_KEYS:
            continue
        if isinstance(v, float) and not math.isfinite(v):
            out.append(f"summary {key} = {v}: a non-finite value (a state or sensor noise "
                       "too large for float64 arithmetic)")
        elif v is None and key in FINAL_METRICS and (
                has_target or key != "goal_distance_final"):
            out.append(f"summary {key} is null: the last sample gives no finite value (a "
                       "state or sensor noise too large for float64 arithmetic)")
    return out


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
    compiled: bool | None = None,
    chunk_steps: int = 256,
    step_timeout: float | None = watchdog.STEP_TIMEOUT,
    build_timeout: float | None = watchdog.BUILD_TIMEOUT,
    max_coordinate: float | None = 1e9,
) -> RunResult:
    """Fly ``scenario`` to its end (or until it fails or is interrupted).

    recorder: a :class:`testbed.core.recorder.Recorder` (``testbed.io.record.RerunRecorder``),
    any other object with begin/log_step/log_warning/close (only those four are called), or
    None. controller: a controller by the contract of :mod:`testbed.control.base`,
    ``(state, t) -> (N, 2) array | ControlOutput`` (default: the one the scenario's
    ``[controller]`` names). safety_filter: ``(state, t, u_nominal) -> u`` after it (default:
    the scenario's ``[controller] filter``). respond=False counts contacts without the
    engine pushing bodies apart.
    progress: optional callable ``(k, K)`` called every ``progress_every`` steps.
    stop: a :class:`StopRequest` (set by a signal handler) checked between control steps.
    compiled: the compiled forms of the protocol, the limits, the metrics' spreads and the
    world's array passes (``testbed.fast.kernels``; the same results bit for bit) when numba
    is installed (None), always (True) or never (False).
    chunk_steps: with the compiled control step, up to this many control steps in a row run
    as one compiled call while nothing needs the loop between them
    (``testbed.fast.stepper.FusedStep.chunk``; the same results); 0 or 1: one call per step.
    step_timeout, build_timeout: the time limits [s] on user code (:mod:`.watchdog`; None:
    none): a call of a controller or filter that is not bundled (or passed in), and its
    ``summary()``; the factory of one named ``"package.module:factory"``.
    max_coordinate: a state with a coordinate beyond it [m] stops the run as a failure
    (None: only a non-finite one does).
    Raises nothing for a failing run: failure and interruption are in the summary. A
    factory that raises, exits or does not return is a :class:`.watchdog.UserCodeError`.
    """
    return _simulate(_Options(scenario, recorder, controller, safety_filter, keep_trajectory,
                              keep_series, respond, progress, progress_every, stop, compiled,
                              chunk_steps, step_timeout, build_timeout, max_coordinate), None)


def simulate_timed(scenario, times: dict[str, float], recorder=None, **options) -> RunResult:
    """:func:`simulate` (the same ``recorder`` and keyword options, the same run) with the
    wall time [s] spent in each part of the control step over the run added into
    ``times[stage]`` (:data:`STAGES`; for benchmarks: each part is timed with two clock
    reads, so the parts run one by one, never as a compiled stepper)."""
    bound = inspect.signature(simulate).bind(scenario, recorder, **options)
    bound.apply_defaults()
    return _simulate(_Options(**bound.arguments), Timing(times))


@dataclass(frozen=True)
class _Options:
    """:func:`simulate`'s arguments, as it names them."""

    scenario: object
    recorder: object
    controller: object
    safety_filter: object
    keep_trajectory: bool
    keep_series: bool
    respond: bool
    progress: object
    progress_every: int
    stop: StopRequest | None
    compiled: bool | None
    chunk_steps: int
    step_timeout: float | None
    build_timeout: float | None
    max_coordinate: float | None


def _simulate(o: _Options, timing: Timing | None) -> RunResult:
    """A run's phases: its parts built (the recording begun), its samples flown (the
    recording flushed and closed), its result collected."""
    run = _Run(o, timing)
    run.fly()
    return run.result()


count = np.count_nonzero
_recorded = operator.itemgetter(*RECORDED_SCALARS)  # the recorded scalars, in that order


class _Run:
    """One run of :func:`simulate`: its parts, built here (the world, the control step and
    its stepper, the metrics, the verdict, the recording begun), the loop's state between
    samples, and its phases :meth:`fly` and :meth:`result`.

    The loop calls the world's ``read`` and ``advance``, the metrics' ``observe`` and the
    limits by these names (``self.read``, ...): :func:`simulate_timed` times them there.
    """

    def __init__(self, o: _Options, timing: Timing | None):
        self.wall0 = time.perf_counter()
        self.o = o
        sc = self.sc = o.scenario
        self.n, self.K, self.dt, self.S = sc.n_uavs, sc.n_steps, sc.dt, sc.resolved_substeps
        rng = np.random.default_rng(sc.seed)
        world = self.world = make_world(sc, rng, respond=o.respond)
        recorder = as_recorder(o.recorder)
        ctrl, self.events = self._controller(recorder)
        filt = o.safety_filter if o.safety_filter is not None else self._build(
            "controller.filter", sc.controller.filter, FILTERS, lambda: make_filter(sc))
        # the paper's own law, built here from the scenario and unfiltered, may take the fused
        # compiled step; every other controller takes the plain step (and has its terms recorded)
        self.paper_own = o.controller is None and filt is None and sc.controller.is_paper
        self.lim = self.lim0 = DynamicLimits.from_uavs(sc.uavs)  # (in force, of the fleet)
        self.tracker = tracker_for(sc, keep_series=o.keep_series)
        self.verdict = Verdict(sc)  # arrival and stalls, every sample
        self.read, self.advance, self.observe = world.read, world.advance, self.tracker.observe
        self.limit = admissible  # eq. (14), for the steps the stepper does not take
        call = ctrl
        if timing is not None:
            self.read, self.advance = timing.wrap(world.read, "read"), timing.wrap(
                world.advance, "world")
            self.observe = timing.wrap(self.tracker.observe, "metrics")
            if recorder is not None:
                recorder = _TimedRecorder(recorder, timing)
            call, self.limit = timing.wrap(ctrl, "protocol"), timing.wrap(self.limit, "limits")
        self.links = link_view(sc, [np.array(e, dtype=np.intp).reshape(-1, 2)
                                    for _, e, _ in graph_timeline(sc)], recorder)
        self.control = _PlainControl(ctrl, filt, sc, call, self.events, self._guards(),
                                     self.links)
        self.recorder = recorder
        self._begin(o.keep_trajectory)
        self._stepper(ctrl, timed=timing is not None)
        # the loop's state between samples
        self.completed, self.failure, self.signum = False, None, None
        self.reached = -1  # last sample index observed
        self.prev_edges = self.prev_d0 = None
        self.began: list[ContactEvent] = []  # the contacts begun by the last control step
        self.prev = None  # (ControlOutput, accel) of the last control step, for blow-up messages
        self.far = o.max_coordinate  # [m] a coordinate beyond it stops the run
        # each coordinate of xi_i = c + (p_i - c) + r_i is at most max(|c_x|, |c_y|) + e_f +
        # max |r_i| in size (c the formation centre, e_f = max |p_i - c| the formation error,
        # r_i the offsets): while that bound is well inside ``far`` no coordinate is beyond
        self.off_max = float(np.abs(sc.offsets).max(initial=0.0))

    def _controller(self, recorder: Recorder | None):
        """(the controller the loop calls, the run of the events or None): with events or
        moving obstacles (:mod:`testbed.loop.events`) the loop calls the :class:`EventRun`,
        which flies the scenario's own controller on the UAVs left."""
        o, sc = self.o, self.sc
        name = sc.controller.name
        if not changes_mid_run(sc):
            ctrl = o.controller if o.controller is not None else self._build(
                "controller.name", name, CONTROLLERS,
                lambda: make_controller(sc, compiled=o.compiled))
            return ctrl, None
        if o.controller is not None:
            raise ValueError("a scenario with events or moving obstacles flies the "
                             "scenario's own controller (controller=None)")
        events = self._build("controller.name", name, CONTROLLERS, lambda: EventRun(
            sc, self.world, lambda s: make_controller(s, compiled=o.compiled), recorder))
        return events, events

    def _build(self, field: str, name: str, bundled: dict, make):
        """``make()``: a bundled controller's or filter's factory called as it is, a plug-in's
        (``name`` not in ``bundled``) under the build time limit (:func:`.watchdog.build`)."""
        if name in bundled:
            return make()
        return watchdog.build(self.o.build_timeout, field, name, make)

    def _guards(self) -> tuple:
        """((limit [s], name) of the controller's calls, of the filter's): the step time
        limit for a plug-in's or a passed-in one, None for a bundled one (trusted, called
        directly: no timer on its hot path)."""
        o, spec = self.o, self.sc.controller
        ctrl = (o.step_timeout, "" if o.controller is not None else f" {spec.name!r}") \
            if o.controller is not None or spec.name not in CONTROLLERS else (None, "")
        filt = (o.step_timeout, "" if o.safety_filter is not None else f" {spec.filter!r}") \
            if o.safety_filter is not None or spec.filter not in FILTERS else (None, "")
        return ctrl, filt

    def _begin(self, keep_trajectory: bool) -> None:
        """The run's warnings, the trajectory's arrays (when kept), the recording begun."""
        sc, n, K = self.sc, self.n, self.K
        self.warnings = scenario_warnings(sc)
        if keep_trajectory and (K + 1) * n * 2 * 8 * 2 > TRAJECTORY_BYTES_MAX:
            keep_trajectory = False
            self.warnings.append("trajectory not kept in memory: it would exceed 2 GiB")
        self.pos = np.empty((K + 1, n, 2)) if keep_trajectory else None
        self.vel = np.empty((K + 1, n, 2)) if keep_trajectory else None
        rec = self.recorder
        if rec is not None:
            rec.begin(sc)
            for w in self.warnings:
                rec.log_warning(w, 0, 0.0)
            log_topology(sc, rec)

    def _stepper(self, ctrl, timed: bool) -> None:
        """The one choice of how this run is stepped (testbed.fast): the fused compiled step
        for the paper's own law, else the world step after the controller, else the parts
        (``stepper`` None); and the samples kept for a recorder that takes columns."""
        rec, ev = self.recorder, self.events
        st = self.stepper = make_stepper(  # (with events: the controller the run built)
            self.sc, ctrl if ev is None else ev.ctrl, self.world, self.lim, rec,
            paper_own=self.paper_own, compiled=self.o.compiled,
            own=self.o.controller is None and self.o.safety_filter is None
            and self.links is None,
            chunk_steps=self.o.chunk_steps, timed=timed)
        self.fused = st if st is not None and st.fused else None
        # the world step's samples go to a recorder that takes columns in steps in a row
        self.pending = (PendingSteps(self.n) if st is not None and not st.fused
                        and rec is not None and rec.takes_columns and self.events is None
                        else None)

    # -- the phases
    def fly(self) -> None:
        """Samples 0..K (:meth:`_steps`), until the end, a failure or a stop; then the
        samples kept for the recorder sent, the verdict logged and the recording closed."""
        # overflow is reported by the run itself (the first non-finite step), not as warnings
        errstate = np.errstate(over="ignore", invalid="ignore", divide="ignore")
        errstate.__enter__()
        self.setup = time.perf_counter() - self.wall0  # world, controller, kernels, recorder
        control = self.control
        held = watchdog.Held() if control.climit or control.flimit else None
        try:
            if held is not None:  # the plug-in's calls: the timer's handler, once
                held.__enter__()
            self._steps()
        except ControlError as exc:
            r = self.reached + 1
            self.failure = f"step {r} (t = {r * self.dt:.6g} s): {exc}"
        except (KeyboardInterrupt, RunInterrupted, watchdog.UserCodeStopped) as exc:
            # RunInterrupted comes between steps, UserCodeStopped inside a user call; a bare
            # KeyboardInterrupt (library use with Python's default SIGINT handler) can land
            # mid-sample: keep samples 0..reached
            self.signum = 2 if isinstance(exc, KeyboardInterrupt) else exc.signum
            self.tracker.truncate(self.reached + 1)
        finally:
            if held is not None:
                held.__exit__(None, None, None)
            errstate.__exit__(None, None, None)
            self._close()

    def _close(self) -> None:
        rec, r = self.recorder, self.reached
        if self.pending is not None:  # the samples every output holds
            self.pending.send(rec, upto=r)
        if rec is not None and self.links is not None and r >= 0:
            k = np.arange(r + 1)
            for name, values in self.links.series_arrays(r + 1).items():
                rec.log_series(name, k, k * self.dt, values)
        if rec is not None:
            log_verdict(self.verdict, rec, max(r, 0), max(r, 0) * self.dt)
            rec.close()

    def _steps(self) -> None:
        """Sample k = 0..K: the state read (or kept by the last step), the controller (and
        eq. (14) and the world's step when a stepper takes them), then :meth:`_sample`."""
        K, dt, stop = self.K, self.dt, self.o.stop
        stepper, fused, world, control = self.stepper, self.fused, self.world, self.control
        ev, links = self.events, self.links
        k = -1
        while k < K:
            k += 1
            if stop is not None and stop.signum and k > 0:  # sample 0 is always recorded
                raise RunInterrupted(stop.signum)
            t = k * dt
            if stepper is not None and stepper.pending is not None:  # read by the last step
                state, stepper.pending = stepper.pending, None
            else:
                state = self.read()
            step = None
            if ev is not None:
                self._apply_events(state, t)
            if fused is not None and k < K and (ev is None or ev.fusable and links is None):
                k, t, state, step = self._fused(state, k, t)
            if step is None:
                out = control(state, t)
                # eq. (14) and the world's step, compiled (a gust: by the loop's parts)
                if stepper is not None and k < K and not (ev is not None and world.gusting):
                    step = stepper.world_step(state, out, k, t)
                else:
                    finite = all_finite(out.u) and world.state_finite()
            if step is not None:  # eq. (14) and the engine's substeps have run
                out, finite = step[0], step[2] >= 0
            if self._sample(k, t, state, out, step, finite):
                return

    def _apply_events(self, state, t: float) -> None:
        """The run's events and moving obstacles before the step at t
        (:meth:`EventRun.apply_due`); when UAVs left the graph, the limits in force (theirs at
        rest) given to the stepper too."""
        ev = self.events
        if ev.apply_due(state, t):
            self.lim = ev.at_rest(self.lim0)
            if self.stepper is not None:
                self.stepper.use_limits(self.lim)

    def _fused(self, state, k: int, t: float):
        """Control step k by the fused stepper, or steps k, k + 1, ... as one call while
        nothing needs the loop between them (no event due, :meth:`EventRun.quiet_steps`;
        their samples taken by :meth:`_take`): (k, t, state, the stepper's result) of the
        step the loop finishes."""
        fused, ev = self.fused, self.events
        if self.links is not None:  # (no events: their runs take the world step)
            seen = self.control.view(state, t)
        else:
            seen = state if ev is None else ev.seen(state.positions, state.velocities, t)
        links = self.links
        span = (fused.steady_steps(k, self.K - k) if fused.chunked and not self.began
                and self.world.open_contacts == 0 and (links is None or links.chunked)
                else 0)
        if ev is not None and span > 1:
            span = ev.quiet_steps(k, span)
        ch = None
        if span > 1:
            ch = (fused.chunk(seen, k, t, span) if links is None
                  else fused.chunk(seen, k, t, span, links.links))
        if ch is None:
            return k, t, state, fused(seen, k, t)
        if ch.links is not None:  # the links' notes of every step run, the last one's too
            links.take_rows(ch.k, ch.links, ch.xvs)
        if ch.done:
            self._take(ch)
        k = ch.k + ch.done
        return k, k * self.dt, ch.last, ch.result

    def _take(self, ch) -> None:
        """The samples of a chunk's steps ch.k .. ch.k + ch.done - 1, as :meth:`_sample`
        takes each."""
        m, world, tracker = ch.done, self.world, self.tracker
        self.prev_d0, observed = take_chunk(ch, tracker, self.recorder, world.n, self.pos,
                                            self.vel, self.prev_edges, self.prev_d0)
        tracker.take_rows(ch.rows[:m], observed)
        self.verdict.observe_many(ch.k, ch.rows[:m, 0], ch.xvs[:m, 0], ch.xvs[:m, 1])
        self.reached = ch.k + m - 1  # these samples are in every output
        world.steps_done(ch.world[:m], self.S)
        self.prev_edges = ch.edges
        progress = self.o.progress
        if progress is not None:  # once, for the last step due
            j = self.reached - self.reached % self.o.progress_every
            if j >= ch.k:
                progress(j, self.K)
        if ch.result[1] is None:  # for the blow-up message
            self.prev = chunk_step_before(self.fused, ch)

    def _sample(self, k: int, t: float, state, out: ControlOutput, step, finite) -> bool:
        """Sample k (time t): observed, kept and recorded; then, before K and while finite,
        the rest of control step k (eq. (14) and the world's substeps, or the end of the
        stepper's). ``step``: the stepper's result, or None. True when the run ends here."""
        edges, d0 = out.edges, out.d0
        if edges is None:  # a controller that does not say: the scenario's graph
            edges = self.control.edges_at(t)
        flags = self._flags(out, edges, d0)
        adm = self._admissible(k, state, out, step, finite, flags)
        self.prev_edges, self.prev_d0 = edges, d0
        ev = self.events
        scalars = self.observe(k, t, state if ev is None else ev.metrics_state(state), out,
                               flags, None if step is None else step[4],
                               None if ev is None or out.hints is not None
                               else ev.bodies(state))
        self.verdict.observe(k, t, state.positions, state.velocities,
                             None if ev is None else ev.active)
        if self.pos is not None:
            self.pos[k], self.vel[k] = (state.positions, state.velocities) if ev is None \
                else ev.trajectory(state)  # (nan rows: UAVs lost)
        self._record(k, t, state, out, d0, edges, scalars, step)
        self.reached = k  # sample k is in every output
        if not finite:
            self.failure = "non-finite state: " + _blowup_message(
                k, t, out, state, self.prev, self.sc.masses)
            return True
        far = self.far
        if far is not None and not (ev is None and self._well_inside(scalars, far)) and (
                state.positions.max() > far or state.positions.min() < -far):
            self.failure = _escape_message(k, t, state.positions, far)
            return True
        if k == self.K:
            self.completed = True
            return True
        if step is None:
            self.began = self.advance(adm.accel, self.dt, self.S, k, t)
        else:  # the rest of the step (from a callback's substep on) and the ledger
            self.began = self.world.end_step(step[2], state.positions, state.velocities,
                                             adm.accel, self.dt, self.S)
        self.prev = (out, adm.accel)
        progress = self.o.progress
        if progress is not None and k % self.o.progress_every == 0:
            progress(k, self.K)
        return False

    def _well_inside(self, scalars: dict, far: float) -> bool:
        """Whether the sample's formation centre and error (its metrics, ``scalars``) bound
        every coordinate of the state well inside ``far`` [m] (the bound of ``off_max``,
        with room for their rounding); False when they are not finite."""
        bound = (max(abs(scalars["centre_x"]), abs(scalars["centre_y"]))
                 + scalars["formation_error"] + self.off_max)
        return bound * (1.0 + 1e-6) + 1.0 < far

    def _flags(self, out: ControlOutput, edges, d0) -> dict:
        """What broke V's assumptions over the transition (k-1 -> k): see metrics."""
        prev_edges, prev_d0, hints, ev = self.prev_edges, self.prev_d0, out.hints, self.events
        return {
            "topology_switched": int(prev_edges is not None and edges is not prev_edges),
            "d0_changed": (int(count(out.weight_on & (d0 != prev_d0)))
                           if prev_d0 is not None and out.weight_on is not None
                           and (hints is None or hints.weight_count != 0)
                           else 0),
            "contact": int(bool(self.began) or self.world.open_contacts > 0
                           or (ev is not None and ev.disturbed)),
        }

    def _admissible(self, k: int, state, out: ControlOutput, step, finite, flags: dict):
        """The admissible acceleration of eq. (14) for control step k (the stepper's, or
        the limits' here), its clamp counts put into ``flags``; None at K or not finite."""
        if not (k < self.K and finite):
            return None
        if step is not None:
            adm = step[1]
            flags["heading_clamped"], flags["speed_clamped"] = step[3]
        else:
            hints = out.hints
            adm = self.limit(state.velocities, out.u, self.dt, self.lim,
                             None if hints is None else hints.speeds,
                             None if hints is None else hints.speed_min)
            flags["heading_clamped"] = int(count(adm.heading_clamped))
            flags["speed_clamped"] = int(count(adm.speed_clamped))
        return adm

    def _record(self, k: int, t: float, state, out: ControlOutput, d0, edges, scalars,
                step) -> None:
        """Sample k to the recorder: kept for ``log_steps`` with the world step's samples in a
        row before it (no contact begun), else as one :class:`StepFrame`."""
        rec, pending = self.recorder, self.pending
        if pending is not None and not self.began and step is not None \
                and pending.add(k, t, state, out, d0, edges, _recorded(scalars)):
            if pending.full:
                pending.send(rec)
        elif rec is not None:
            if pending is not None:  # the steps kept before this one, first
                pending.send(rec)
            rec.log_step(built(
                StepFrame, k=k, t=t, positions=state.positions,
                velocities=state.velocities, u=out.u, weight_on=out.weight_on, d0=d0,
                edges=edges, scalars=dict(zip(RECORDED_SCALARS, _recorded(scalars))),
                contacts=tuple(self.began), owned=step is not None,
                terms=None if self.paper_own else out.terms,
            ))

    def result(self) -> RunResult:
        """The run's summary and what it kept, over samples 0..reached (numpy's floating
        warnings kept off stderr: a value they would flag is named in the summary)."""
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return self._result()

    def _result(self) -> RunResult:
        wall = time.perf_counter() - self.wall0
        ledger = tuple(self.world.ledger)
        steps, dt, setup = max(self.reached, 0), self.dt, self.setup
        summary = {
            "scenario": self.sc.name,
            "completed": self.completed,
            "steps": steps,
            "sim_time": steps * dt,
            "contacts": {
                "uav_obstacle": sum(1 for e in ledger if e.kind == "uav_obstacle"),
                "uav_uav": sum(1 for e in ledger if e.kind == "uav_uav"),
                "missed_by_engine": sum(1 for e in ledger if e.source == "swept"),
            },
            **self.tracker.summary(),
            **self.control.summary(measured=self.fused is None),
            **(self.links.summary() if self.links is not None else {}),
            "substeps": self.S,
            "seed": self.sc.seed,
            "wall_time": wall,
            "setup_time": setup,
            # simulated time per second of the steps (set-up, e.g. the kernels' compilation or
            # loading, left out) and per second of the whole wall time
            "realtime_factor": (steps * dt / (wall - setup)) if wall > setup else None,
            "realtime_factor_wall": (steps * dt / wall) if wall > 0 else None,
        }
        if self.failure is None and self.control.problem is not None:
            self.failure, self.completed = self.control.problem, False
            summary["completed"] = False
        if self.failure is not None:
            summary["failure"] = self.failure
        if self.signum is not None:
            summary["failure"] = f"interrupted by signal {self.signum} after step {steps}"
            summary["interrupted"] = self.signum
        warnings = self.warnings
        warnings += finish(summary, self.verdict, self.world, ledger, self.sc, self.events)
        if summary.get("filter_unsafe_steps"):
            warnings.append(f"the safety filter met {summary['filter_unsafe_steps']} control "
                            "steps where no admissible control kept its barrier (h < 0 or its "
                            "QP infeasible within the bounds): filter_unsafe_steps")
        if "failure" not in summary:
            warnings += unusable_metrics(summary, self.sc.target is not None)
        if warnings:
            summary["warnings"] = list(warnings)
        m = self.reached + 1
        pos, vel = self.pos, self.vel
        return RunResult(
            scenario=self.sc, summary=summary, ledger=ledger,
            positions=None if pos is None else pos[:m], velocities=None if vel is None else vel[:m],
            series=({**self.tracker.series_arrays(), **(
                {} if self.links is None else self.links.series_arrays(m))}
                if self.o.keep_series else {}),
            warnings=tuple(warnings),
        )


class _PlainControl:
    """A control step by the contract (:mod:`testbed.control.base`): the controller, then
    the safety filter when there is one, as one :class:`ControlOutput` whose ``u`` is the
    filter's and whose terms gain ``filter`` = u - u_nominal. Both get the state with the
    world in force (:class:`testbed.core.state.SwarmState`: obstacles, active UAVs, links,
    leader). Times both calls, and gives the edges in force of the scenario's graph to
    controllers that report none.

    call: what is called for the controller (default ``ctrl``; a timed ``ctrl`` for
    :func:`simulate_timed`). events: the run's :class:`EventRun` (the controller itself,
    whose :meth:`EventRun.view` is the world of both, what was due applied), or
    None (the scenario's world, :class:`StaticView`). guards: ((limit [s] or None, name)
    of the controller, of the filter): a limit puts their calls and their ``summary()``
    under :func:`.watchdog.call`. ``problem``: what a ``summary()`` did instead of
    returning a dict, or None."""

    def __init__(self, ctrl, filt, scenario, call=None, events=None,
                 guards=((None, ""), (None, "")), links=None):
        self.ctrl, self.filt, self.n = ctrl, filt, scenario.n_uavs
        call = ctrl if call is None else call
        (self.climit, cname), (self.flimit, fname) = guards
        self.what = (f"the controller{cname}", f"the safety filter{fname}")
        self.call = call if self.climit is None else functools.partial(
            watchdog.call, self.climit, call)
        self.fcall = filt if self.flimit is None or filt is None else functools.partial(
            watchdog.call, self.flimit, filt)
        self.problem = None
        self.ctrl_time = self.filt_time = 0.0
        self.calls = 0
        self._schedule = EdgeSchedule(scenario.topology)
        self.edges_at = self._schedule.at  # the scenario's links in force at t
        self.events = events
        self._view = events.view if events is not None else StaticView(
            scenario, self.edges_at)
        self.links = links

    def view(self, state, t: float):
        """The state both get: the world in force at t, and what the links delivered when
        the run has [comms] (:class:`.comms.LinkView`)."""
        seen = self._view(state, t)
        return seen if self.links is None else self.links(seen, t)

    def __call__(self, state, t: float) -> ControlOutput:
        clock = time.perf_counter
        t0 = clock()
        seen = self.view(state, t)
        out = _called(self.call, self.what[0], self.n, seen, t)
        t1 = clock()
        self.ctrl_time += t1 - t0
        self.calls += 1
        if self.filt is None:
            return out
        f = _called(self.fcall, self.what[1], self.n, seen, t, out.u)
        self.filt_time += clock() - t1
        u = f.u if self.events is None else self.events.held(f.u)  # (UAVs out: u = 0)
        terms = {**out.terms, **f.terms, "filter": u - out.u}
        return dataclasses.replace(out, u=u, terms=terms)

    def _summary_of(self, part, limit: float | None, what: str) -> dict:
        """``part.summary()`` (under ``limit`` [s] when set); {} with ``problem`` set when it
        raises, exits, does not return in time, is stopped or returns no dict."""
        try:
            keys = watchdog.call(limit, part.summary)
        except (Exception, SystemExit, watchdog.UserCodeTimeout,  # noqa: BLE001 - user code
                watchdog.UserCodeStopped) as exc:
            self.problem = f"the summary() of {what} {watchdog.describe(exc)}"
            return {}
        if not isinstance(keys, dict):
            self.problem = (f"the summary() of {what} returned {type(keys).__name__}, "
                            "not a dict")
            return {}
        return keys

    def summary(self, measured: bool = True) -> dict:
        """The controller's and filter's own summary keys (their optional ``summary()``,
        :class:`testbed.control.base.Summarizes`) and their mean compute time per control
        step [s], measured around their calls only. ``measured`` False (the fused compiled
        step ran the law inside itself, called here only at the last sample):
        ``controller_time_per_step`` is None, not measured."""
        out = {}
        for part, limit, what in ((self.ctrl, self.climit, self.what[0]),
                                  (self.filt, self.flimit, self.what[1])):
            if isinstance(part, Summarizes):
                out.update(self._summary_of(part, limit, what))
        out["controller_time_per_step"] = (self.ctrl_time / self.calls
                                           if self.calls and measured else None)
        if self.filt is not None:
            out["filter_time_per_step"] = self.filt_time / self.calls if self.calls else None
        return out


def _called(fn, what: str, n: int, *args) -> ControlOutput:
    """``fn(*args)`` as a ControlOutput; whatever it raises, a ``sys.exit`` in it and a
    call past its time limit become a :class:`ControlError` naming ``what``, where it
    raised and the error (:func:`.watchdog.describe`)."""
    try:
        value = fn(*args)
    except (Exception, SystemExit, watchdog.UserCodeTimeout) as exc:  # noqa: BLE001 - a user's law
        _log.debug("%s:", what, exc_info=exc)  # the traceback, for --debug
        raise ControlError(f"{what} {watchdog.describe(exc)}") from None
    try:
        return as_output(value, n, what)
    except ValueError as exc:
        raise ControlError(str(exc)) from None


# the parts of a control step that :func:`simulate_timed` times, and what each is
STAGES = {
    "read": "World.read: batch read of the state",
    "protocol": "the controller: ctrl(state, t)",
    "limits": "limits.admissible: eq. (14)",
    "metrics": "MetricsTracker.observe",
    "recording": "recorder.log_step and close (with their flushes)",
    "world": "World.advance: substeps (engine), contact ledger and swept audit",
}


class Timing:
    """Wall time [s] per part of the control step (:data:`STAGES`), added into ``times``:
    :meth:`wrap` gives a function timed into ``times[stage]`` (two clock reads a call)."""

    def __init__(self, times: dict[str, float]):
        self.times = times

    def wrap(self, fn, stage: str):
        times, clock = self.times, time.perf_counter
        times.setdefault(stage, 0.0)

        def call(*args, **kwargs):
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                times[stage] += clock() - t0

        return call


class _TimedRecorder(Recorder):
    """``inner`` with its ``log_step`` and ``close`` timed as ``"recording"``; every other
    call goes to it as it is."""

    def __init__(self, inner: Recorder, timing: Timing):
        self.inner, self.path, self.takes_columns = inner, inner.path, inner.takes_columns
        self._log_step = timing.wrap(inner.log_step, "recording")
        self._close = timing.wrap(inner.close, "recording")

    def begin(self, scenario) -> None:
        self.inner.begin(scenario)

    def log_step(self, frame) -> None:
        self._log_step(frame)

    def log_steps(self, steps) -> None:
        self.inner.log_steps(steps)

    def log_warning(self, text, k=None, t=None) -> None:
        self.inner.log_warning(text, k, t)

    def log_event(self, k, t, text) -> None:
        self.inner.log_event(k, t, text)

    def set_active(self, active, k, t) -> None:
        self.inner.set_active(active, k, t)

    def log_obstacles(self, k, t, centres, radii) -> None:
        self.inner.log_obstacles(k, t, centres, radii)

    def log_scalar(self, name, k, t, value) -> None:
        self.inner.log_scalar(name, k, t, value)

    def log_series(self, name, k, t, values) -> None:
        self.inner.log_series(name, k, t, values)

    def log_links(self, k, t, positions, stale) -> None:
        self.inner.log_links(k, t, positions, stale)

    def flush(self) -> None:
        self.inner.flush()

    def close(self) -> None:
        self._close()


# the run directory's writing lives in testbed.io.rundir (atomic files, summary last)
from ..io.rundir import _jsonable, write_outputs  # noqa: E402,F401
