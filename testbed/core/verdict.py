"""A verdict on every run: did each UAV arrive, did some stall short of its goal, was the
graph connected, and the exact closest approaches (pure numpy).

:class:`Verdict` is an online observer: the loop feeds it every sample (``observe``, or
``observe_many`` for a block of samples) with the UAVs still flying, and it keeps O(N)
state plus one window of decimated samples. :meth:`Verdict.summary` turns it, the contact
ledger and the swept audit's minima into summary keys.

Arrival. UAV i's slot is xi_G + r_i (the target plus its formation offset); it has
arrived at a sample when |xi_i - slot_i| <= target tolerance. ``arrived_count``: UAVs
within tolerance at the last sample (of those still flying); ``all_arrived_time``: the
first sample at which every UAV still flying was within tolerance; ``goal_reached``:
every UAV still flying is within tolerance at the end (a formation whose centre sits on
the target while its UAVs are elsewhere has not reached its goal). The formation
centre's own first arrival is ``centre_goal_time`` (metrics).

Stalls ("trapped"). Over two consecutive windows of ``[metrics] trap_window`` seconds
each (default 10 s), sampled every window / 40 (at least dt), UAV i is stalled when

- it made no net progress: its best distance to its slot in the later window is not
  smaller than its best in the earlier window by ``trap_progress`` (default 0.5 m),
  however fast it moved inside them;
- it covered no new ground: the later window's positions lie inside the box (x and y
  ranges) of the earlier window's, grown by ``trap_speed`` x window on every side
  (default 0.2 m/s, 2 m). A UAV shuttling in front of an obstacle at full speed, bouncing
  in a U of discs or chattering in place is stalled; one going round an obstacle, or
  orbiting, moves on to new ground and is not;
- it is outside the target's tolerance now.

A stall begins at the start of the later window of the first pair that shows it
(``since``) and ends at the first pair that does not. A slow but steady approach (more
than ``trap_progress`` per window) is not stalled. ``trapped`` lists the UAVs stalled at
the end of the run, ``stalls`` every episode.

Topology. The graph in force (the topology schedule, link and removal events:
:func:`testbed.core.events.graph_timeline`) has its algebraic connectivity lambda_2 (on the
UAVs still in the graph) from each change on; the graph may be disconnected for at most
``[topology] disconnected_fraction`` of the run (default 0.5). With switching,
``joint_connectivity_window`` is the least window L such that every window of the run
longer than L sees a connected union of the graphs in force in it (:func:`joint_window`:
2 tau for three graphs cycled every tau, jointly connected over their period; None when
the whole run's union is disconnected). With ``[topology] window`` unset the schedule is
jointly connected when L is at most half the run (``window`` = L, no window fails);
otherwise, and with ``window`` set, every window of that length (half the run when
unset) opening just after a change, and the run's last, must see a connected union, and
``windows_not_jointly_connected`` counts those that do not (a long disconnected tail
fails). Warnings otherwise, in the summary and at validation.
"""

from __future__ import annotations

import bisect
import functools
import math

import numpy as np

from . import graph
from .events import graph_timeline
from .recorder import Recorder


# ----------------------------------------------------------------------------- topology
@functools.lru_cache(maxsize=4096)
def _connected(n: int, edges: frozenset) -> bool:
    """graph.is_connected, kept for the unions a periodic schedule repeats."""
    return n < 2 or graph.is_connected(n, sorted(edges))


@functools.lru_cache(maxsize=4096)
def _l2_connected(n: int, edges: tuple) -> tuple[float, bool]:
    """(lambda_2, connected) of a graph on n vertices, kept for the graphs a schedule
    repeats."""
    if n < 2:
        return 0.0, True
    return graph.algebraic_connectivity(n, edges), graph.is_connected(n, edges)


def _union_connected(line, first: int, last: int) -> bool:
    """Whether the union of the graphs ``line[first..last]`` connects the UAVs still in the
    graph at the last one that were in it in some of them (fewer than two: connected)."""
    active = np.logical_or.reduce([line[j][2] for j in range(first, last + 1)])
    idx = np.flatnonzero(line[last][2] & active)
    new = {int(i): j for j, i in enumerate(idx.tolist())}
    union = frozenset((new[a], new[b]) for j in range(first, last + 1) for a, b in line[j][1]
                      if a in new and b in new)
    return _connected(len(idx), union)


def joint_window(line, T: float) -> float | None:
    """The least window L [s] such that every window of the run longer than L sees a
    connected union of the graphs in force in it: the largest, over the graphs of the
    timeline, of the time from graph i's start to the start of the first graph j >= i
    with graphs i..j jointly connected, or to the run's end T when there is none. 0 for a
    graph connected throughout; None when the whole run's union is disconnected. The
    first such j of graph i + 1 is sought from graph i's on (fewer graphs connect no
    better; with UAVs removed in between this may find a later j: a larger L, the
    cautious side)."""
    starts = [t for t, _, _ in line]
    need, j = 0.0, 0
    for i in range(len(line)):
        j = max(j, i)
        while j < len(line) and not _union_connected(line, i, j):
            j += 1
        if j == len(line):  # none from graph i on (nor from any later one)
            return None if i == 0 else max(need, T - starts[i])
        need = max(need, starts[j] - starts[i])
    return need


def _bad_windows(line, T: float, w: float) -> list[tuple[float, float]]:
    """The windows of length w opening just after each change (those inside the run) and
    the run's last one whose graphs in force (at some instant of it) are not jointly
    connected."""
    starts = [t for t, _, _ in line]
    ends = starts[1:] + [T]
    opens = [c for c in starts if c + w < T - 1e-9]
    if not any(abs(T - w - c) <= 1e-9 for c in starts) and T - w > 0:
        opens.append(T - w)
    bad = []
    for s in sorted(opens):
        e = s + w
        first = bisect.bisect_right(ends, s + 1e-12)  # the graphs with end > s, start <= e
        last = bisect.bisect_right(starts, e + 1e-12) - 1
        if not _union_connected(line, first, last):
            bad.append((s, e))
    return bad


def _lambda2(line, T: float) -> tuple[list[float], float]:
    """lambda_2 of each graph of the timeline (on the UAVs still in it) and the time [s]
    the graph is disconnected."""
    ends = [t for t, _, _ in line][1:] + [T]
    lam, disc = [], 0.0
    for (t, edges, active), end in zip(line, ends):
        idx = np.flatnonzero(active)
        new = {int(i): j for j, i in enumerate(idx.tolist())}
        l2, connected = _l2_connected(len(idx), tuple((new[a], new[b]) for a, b in edges))
        lam.append(l2)
        if not connected:
            disc += end - t
    return lam, disc


def topology_report(scenario) -> tuple[dict, list[str]]:
    """(the summary's ``topology`` table, warnings) of the graph over the run. A proximity
    topology has no schedule to read: its table says so, and the graph the links formed
    is measured by the run (the summary's ``comms.lambda2_min``, the series
    ``comms_lambda2``)."""
    T = float(scenario.duration)
    if scenario.topology.proximity:
        return {"proximity": True, "range": float(scenario.comms.range)}, []
    line = graph_timeline(scenario)
    lam, disc = _lambda2(line, T)
    joint = joint_window(line, T)
    out = {
        "lambda2": [[t, l2] for (t, _, _), l2 in zip(line, lam)],
        "lambda2_min": min(lam),
        "disconnected_time": disc,
        "disconnected_fraction": disc / T if T > 0 else 0.0,
        "joint_connectivity_window": joint,
        "window": None,
        "windows_not_jointly_connected": 0,
    }
    warnings = []
    limit = scenario.topology.disconnected_fraction
    if disc > limit * T:
        warnings.append(f"topology: the graph is disconnected for {disc:.4g} s of the "
                        f"{T:.4g} s run ({100 * disc / T:.3g} % > {100 * limit:.3g} %)")
    if len(line) > 1:
        w = scenario.topology.window
        if w is None and joint is not None and joint <= T / 2:
            w, bad = joint, []  # the schedule's own window: every longer one is connected
        else:  # the window asked for, or half the run when the schedule needs more
            w = T / 2 if w is None else w
            bad = _bad_windows(line, T, w)
        out["window"] = w
        out["windows_not_jointly_connected"] = len(bad)
        if bad:
            s, e = bad[0]
            warnings.append(f"topology: not jointly connected over {len(bad)} window(s) of "
                            f"{w:.4g} s, the first [{s:.4g}, {e:.4g}] s ([topology] window)")
    return out, warnings


def log_topology(scenario, recorder: Recorder) -> None:
    """lambda_2 of the graph in force as ``metrics/lambda2`` at each change and at the end
    (``recorder.log_scalar``)."""
    report, _ = topology_report(scenario)
    if "lambda2" not in report:  # (proximity: the links' comms_lambda2, every step)
        return
    dt = float(scenario.dt)
    points = report["lambda2"] + [[float(scenario.duration), report["lambda2"][-1][1]]]
    for t, l2 in points:
        recorder.log_scalar("lambda2", int(round(t / dt)), t, l2)


def log_verdict(verdict: "Verdict", recorder: Recorder, k: int, t: float) -> None:
    """The verdict at the last sample as lines of the recording: ``log/events``
    (``recorder.log_event``) and, for UAVs trapped, ``log/warnings``."""
    s = verdict.summary()
    if s["goal_reached"] is None:
        return
    recorder.log_event(k, t, f"verdict: goal reached {s['goal_reached']}, "
                             f"{s['arrived_count']} arrived, {s['trapped_count']} trapped")
    w = trapped_warning(s)
    if w is not None:
        recorder.log_warning(w, k, t)


# ----------------------------------------------------------------------------- observer
class Verdict:
    """Arrival and stall detection, fed every sample (see the module's text)."""

    def __init__(self, scenario):
        self.sc = scenario
        self.n, self.dt = scenario.n_uavs, float(scenario.dt)
        m = scenario.metrics
        self.window, self.v_thr, self.p_thr = m.trap_window, m.trap_speed, m.trap_progress
        self.has_target = scenario.target is not None
        if self.has_target:
            self.slots = np.asarray(scenario.target.position, dtype=float) + scenario.offsets
            self.tol = float(scenario.target.tolerance)
        self.arrival = np.full(self.n, math.nan)  # first time within tolerance
        self._unarrived = np.ones(self.n, dtype=bool)
        self.within = np.zeros(self.n, dtype=bool)  # at the last sample
        self.all_arrived_time: float | None = None
        self.active = np.ones(self.n, dtype=bool)
        # decimated samples for the two stall windows: every `period` s, the last `span`
        # kept (each window `keep` samples, the later one starting at the earlier's end)
        self.period = max(self.dt, self.window / 40.0)
        self.every = max(1, int(round(self.period / self.dt)))
        self.keep = int(round(self.window / (self.every * self.dt))) + 1
        self.span = 2 * self.keep - 1
        self._dist = np.empty((self.span, self.n))
        self._pos = np.empty((self.span, self.n, 2))
        self._t = np.empty(self.span)
        self._count = 0  # decimated samples taken
        self._since = np.full(self.n, math.nan)  # start of the stall in progress
        self.stalls: list[dict] = []
        self.last_t = 0.0
        self._ts: list[float] = []  # samples kept by observe (times; positions in _xs)
        self._xs: np.ndarray | None = None
        self._k0 = 0

    BATCH = 256  # samples kept by observe before they are taken together

    def observe(self, k: int, t: float, positions, velocities, active=None) -> None:
        """Sample k (time t): as :meth:`observe_many` of that one sample, the same results;
        the samples are copied and taken together every :attr:`BATCH` samples (and before
        a change of ``active`` or a summary)."""
        if active is not None and not np.array_equal(active, self.active):
            self.flush()
            self.observe_many(k, (t,), positions[None], velocities[None], active)
            return
        j = len(self._ts)
        if j and k != self._k0 + j:  # not the next sample: the kept ones first
            self.flush()
            j = 0
        if j == 0:
            if self._xs is None or self._xs.shape[1:] != np.shape(positions):
                self._xs = np.empty((self.BATCH,) + np.shape(positions))
            self._k0 = k
        self._xs[j] = positions
        self._ts.append(t)
        if j + 1 == self.BATCH:
            self.flush()

    def flush(self) -> None:
        """Take the samples :meth:`observe` kept."""
        m = len(self._ts)
        if m:
            ts, self._ts = self._ts, []
            self.observe_many(self._k0, ts, self._xs[:m], None)

    def observe_many(self, k0: int, ts, X, V, active=None) -> None:
        """Samples k0, k0 + 1, ...: times ts (m,), positions X and velocities V (m, N, 2);
        active: (N,) bool, the UAVs still flying (None: all)."""
        if self._ts:
            self.flush()
        if active is not None and not np.array_equal(active, self.active):
            gone = self.active & ~np.asarray(active, dtype=bool)
            for i in np.flatnonzero(gone).tolist():  # a stall ends with the UAV's removal
                self._end(i, float(ts[0]))
            self.active = np.asarray(active, dtype=bool).copy()
        m = len(ts)
        if m == 0:
            return
        self.last_t = float(ts[-1])
        if not self.has_target:
            return
        rel = X - self.slots[None]
        d = np.sqrt(np.einsum("mij,mij->mi", rel, rel))  # (m, N)
        inside = d <= self.tol
        first = inside & self._unarrived[None]
        if first.any():
            self._unarrived &= ~inside.any(axis=0)
            j = np.argmax(first, axis=0)
            hit = first.any(axis=0)
            self.arrival[hit] = np.asarray(ts)[j[hit]]
        self.within = inside[-1] & self.active
        if self.all_arrived_time is None and inside.any():
            allin = inside[:, self.active].all(axis=1)
            if allin.any():
                self.all_arrived_time = float(ts[int(np.argmax(allin))])
        # decimated samples: k % every == 0
        first = (-k0) % self.every
        if first >= m:
            return
        for row in range(first, m, self.every):
            self._sample(float(ts[row]), d[row], X[row])

    def _sample(self, t: float, dist, x) -> None:
        slot = self._count % self.span
        self._dist[slot], self._pos[slot], self._t[slot] = dist, x, t
        self._count += 1
        if self._count < self.span:
            return
        order = (self._count + np.arange(self.span)) % self.span  # oldest first
        early, late = order[: self.keep], order[self.keep - 1:]
        pe, pl, margin = self._pos[early], self._pos[late], self.v_thr * self.window
        inside = ((pl.min(axis=0) >= pe.min(axis=0) - margin)
                  & (pl.max(axis=0) <= pe.max(axis=0) + margin)).all(axis=1)
        stalled = (self.active & (dist > self.tol) & inside
                   & (self._dist[early].min(axis=0) - self._dist[late].min(axis=0)
                      < self.p_thr))
        begin = stalled & np.isnan(self._since)
        self._since[begin] = self._t[late[0]]  # the later window's start
        for i in np.flatnonzero(begin).tolist():  # overlapping the last episode: continued
            last = next((e for e in reversed(self.stalls) if e["uav"] == i), None)
            if last is not None and last["until"] >= self._since[i]:
                self.stalls.remove(last)
                self._since[i] = last["since"]
        for i in np.flatnonzero(~stalled & ~np.isnan(self._since)).tolist():
            self._end(i, t)

    def _end(self, i: int, t: float) -> None:
        if not math.isnan(self._since[i]):
            self.stalls.append({"uav": i, "since": float(self._since[i]), "until": t})
            self._since[i] = math.nan

    # -- the summary
    def summary(self) -> dict:
        """The arrival and stall keys (None where there is no target)."""
        self.flush()
        if not self.has_target:
            return {"trapped": [], "trapped_count": 0, "stalls": [], "arrived_count": None,
                    "all_arrived_time": None, "goal_reached": None, "arrival_times": None}
        trapped = [{"uav": int(i), "since": float(self._since[i])}
                   for i in np.flatnonzero(~np.isnan(self._since)).tolist()]
        stalls = sorted(self.stalls + [dict(t, until=None) for t in trapped],
                        key=lambda s: (s["since"], s["uav"]))
        act = int(self.active.sum())
        arrived = int((self.within & self.active).sum())
        return {
            "trapped": trapped,
            "trapped_count": len(trapped),
            "stalls": stalls,
            "arrived_count": arrived,
            "all_arrived_time": self.all_arrived_time,
            "goal_reached": bool(act > 0 and arrived == act),
            "arrival_times": [None if math.isnan(a) else float(a) for a in self.arrival],
        }


def exact_minima(sampled_sep, sampled_clear, world, ledger, radii) -> dict:
    """``min_separation`` / ``min_clearance`` over the whole motion: the smaller of the
    samples' and the swept audit's (every substep's straight segment; the audit computes
    it for the pairs within its reach, the others are farther than the samples show),
    and never positive next to a contact: an engine contact's recorded depth bounds them
    (a contact of depth 0 is a touch: clearance 0)."""
    def low(a, b):
        vals = [v for v in (a, b) if v is not None and math.isfinite(v)]
        return min(vals) if vals else None

    sep = low(sampled_sep, world.min_swept_separation)
    clr = low(sampled_clear, world.min_swept_clearance)
    for e in ledger:
        if e.kind == "uav_obstacle":
            clr = -e.depth if clr is None else min(clr, -e.depth)
        else:
            touch = float(radii[e.a] + radii[e.b]) - e.depth
            sep = touch if sep is None else min(sep, touch)
    return {"min_separation": sep, "min_clearance": clr}


def trapped_warning(summary: dict) -> str | None:
    """The warning line of a run that ends with stalled UAVs, or None."""
    tr = summary.get("trapped") or []
    if not tr:
        return None
    who = ", ".join(f"UAV{t['uav'] + 1} (since {t['since']:.4g} s)" for t in tr)
    return (f"{len(tr)} UAV(s) trapped at the end: {who}; stalled short of their slots "
            "(see [metrics] trap_window, trap_speed, trap_progress)")


def success(summary: dict) -> bool:
    """The one definition of a successful run: it completed (no ``failure``), had no
    contact of any kind (``contacts.uav_uav`` and ``contacts.uav_obstacle``, which count
    the engine's contacts and those only the swept audit found), reached its goal
    (``goal_reached``; None, a scenario without a target, has no goal to miss) and ends
    with no UAV trapped (``trapped_count``). Takes a summary or a sweep's row (the same
    keys flattened with dots)."""
    s = summary
    if s.get("failure") or not s.get("completed", False):
        return False
    c = s.get("contacts")
    if isinstance(c, dict):
        uu, uo = c.get("uav_uav"), c.get("uav_obstacle")
    else:
        uu, uo = s.get("contacts.uav_uav"), s.get("contacts.uav_obstacle")
    return bool(uu == 0 and uo == 0 and s.get("goal_reached") is not False
                and not s.get("trapped_count"))


def finish(summary: dict, verdict: Verdict, world, ledger, scenario, run_events=None
           ) -> list[str]:
    """Put the verdict into ``summary`` (the loop's, with the metrics' keys): the exact
    minima (the sampled ones kept as ``*_sampled``), arrival and stalls, the topology
    table, events, and ``success`` (:func:`success`); returns the warnings to add."""
    warnings = []
    sep_s, clr_s = summary.get("min_separation"), summary.get("min_clearance")
    if run_events is not None and run_events.min_clearance_sampled is not None:
        clr_s = run_events.min_clearance_sampled  # (moving obstacles where they were)
    summary["min_separation_sampled"], summary["min_clearance_sampled"] = sep_s, clr_s
    summary.update(exact_minima(sep_s, clr_s, world, ledger, scenario.radii))
    summary.update(verdict.summary())
    topo, tw = topology_report(scenario)
    summary["topology"] = topo
    warnings += tw
    if run_events is not None:
        summary.update(run_events.summary())
    else:
        summary.update({"events": [], "uavs_lost": 0, "uavs_frozen": 0})
    w = trapped_warning(summary)
    if w is not None:
        warnings.append(w)
    summary["success"] = success(summary)
    return warnings
