"""The world as the controllers see it, and the run of a scenario's events and moving
obstacles (:mod:`testbed.core.events` has the event kinds as data).

:class:`StaticView` gives a run without events or moving obstacles its world in the
state (the scenario's obstacles, one read-only object for the whole run; the graph of its
schedule); :class:`EventRun` applies what is due between two control steps, moves the
obstacles and flies the controller on the UAVs still in the graph, each state carrying the
obstacles where they are now (:class:`testbed.core.state.SwarmState`).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..control.base import ControlOutput, EdgeSchedule, MetricHints, as_output
from ..core.events import NOISE_STREAM, graph_timeline, moving_indices, obstacle_velocity
from ..core.recorder import Recorder
from ..core.state import Obstacles, Received, SwarmState, built
from ..spec.model import Obstacle, Topology, TopologySwitch


class EventRun:
    """A run's events and moving obstacles, as the controller of the loop sees them:
    ``run.apply_due(state, t)`` applies what is due and moves the obstacles (the loop calls
    it before each control step, whichever way the step then runs); ``run(state, t)``
    returns the ControlOutput of the controller flown on the UAVs still in the graph
    (scattered back to all N rows; the rows of lost and frozen UAVs are zero).

    factory: ``factory(scenario) -> controller`` (the loop's controller factory); the
    controller is built again for the UAVs left after a loss or freeze.
    world: the :class:`testbed.core.world.World` (bodies removed, frozen, moved, gusts).
    recorder: the run's :class:`testbed.core.recorder.Recorder` or None (``log_event``,
    ``set_active``, ``log_obstacles``).

    The controller's state (its UAVs' rows only) carries the obstacles where they are now
    plus a disc per frozen UAV, the links in force among its UAVs and their leader;
    :meth:`view` is the state of all N rows (for a safety filter after it).
    """

    def __init__(self, scenario, world, factory, recorder: Recorder | None = None):
        self.sc, self.world, self.factory, self.recorder = scenario, world, factory, recorder
        self.n, self.dt = scenario.n_uavs, scenario.dt
        self.events = sorted(scenario.events, key=lambda e: e.at)
        self.next = 0
        self.active = np.ones(self.n, dtype=bool)  # in the graph (not lost, not frozen)
        self.lost = np.zeros(self.n, dtype=bool)
        self.frozen = np.zeros(self.n, dtype=bool)
        self.frozen_at: dict[int, np.ndarray] = {}
        self.applied: list[dict] = []
        self.noise_std = 0.0
        self.noise = np.random.default_rng([int(scenario.seed), NOISE_STREAM])
        self.gusts: list[tuple[float, np.ndarray]] = []
        self.moving = moving_indices(scenario)
        self._paths = {int(k): [0] for k in self.moving}
        self._velocities = np.zeros((len(scenario.obstacles), 2))  # [m/s], this step's
        self.obstacles = Obstacles.of(scenario.obstacle_centers, scenario.obstacle_radii)
        self._active_ro = self.active.copy()
        self._active_ro.flags.writeable = False
        for k in self.moving:
            world.make_obstacle_kinematic(int(k))
        self.disturbed = False  # a gust acted or an event applied over the last step
        self.min_clearance_sampled = None  # with moving obstacles: at their positions
        self._timeline = None
        self._build()

    # -- what events do
    def lose(self, i: int) -> None:
        if self.lost[i]:
            return
        if self.frozen[i]:
            self.frozen[i] = False
            self.frozen_at.pop(i, None)
        self.lost[i], self.active[i] = True, False
        self.world.remove_uav(i)
        self._rebuild = True

    def freeze(self, i: int) -> None:
        if not self.active[i]:
            return
        self.frozen[i], self.active[i] = True, False
        self.frozen_at[i] = self.world.freeze_uav(i)
        self._rebuild = True

    def graph_changed(self) -> None:
        """Nothing to do: the controller's schedule (:func:`graph_timeline`) has the change
        from the start."""

    # -- the controller of the UAVs left
    def _build(self) -> None:
        """The controller for the active UAVs: the scenario with the others taken out
        (frozen ones as obstacle discs), the links of :func:`graph_timeline`."""
        idx = np.flatnonzero(self.active)
        self.idx = idx
        self._rebuild = False
        sub = sub_scenario(self.sc, idx, self.frozen_at, self.world.obstacle_centres())
        self.sub = sub
        self.ctrl = self.factory(sub)
        self._sub_edges = EdgeSchedule(sub.topology)
        self._sub_active = np.ones(len(idx), dtype=bool)
        self._sub_active.flags.writeable = False
        self._sub_obstacles = Obstacles.of(*self._sub_obstacle_arrays(
            self.world.obstacle_centres()))
        self._active_ro = self.active.copy()
        self._active_ro.flags.writeable = False

    def apply_due(self, state: SwarmState, t: float) -> bool:
        """What is due at t applied, the moving obstacles' velocities for the step from t
        set (and where they are logged), the gusts in force over [t, t + dt) given to the
        world. True when the UAVs in the graph changed (a loss or a freeze)."""
        self.disturbed = False
        while self.next < len(self.events) and self.events[self.next].at <= t + 1e-9:
            e = self.events[self.next]
            self.next += 1
            text = e.apply(self)
            k = int(round(t / self.dt))
            self.applied.append({"at": e.at, "applied_at": t, "step": k, "kind": e.kind,
                                 "what": text})
            self.disturbed = True
            rec = self.recorder
            if rec is not None:
                rec.log_event(k, t, f"t={t:.2f} s: {text}")
                if e.kind in ("uav_lost", "leader_lost"):
                    rec.set_active(~self.lost, k, t)
        changed = self._rebuild
        if changed:
            self._build()
        # moving obstacles: their velocity for this step, and where the controller sees them
        if len(self.moving):
            centres = self.world.obstacle_centres()
            for k in self.moving.tolist():
                v = obstacle_velocity(self.sc.obstacles[k], centres[k], self._paths[k])
                self.world.set_obstacle_velocity(k, v)
                self._velocities[k] = v
            self.obstacles = Obstacles.of(centres, self.sc.obstacle_radii, self._velocities)
            self._sub_obstacles = Obstacles.of(*self._sub_obstacle_arrays(centres))
            rec = self.recorder
            if rec is not None:
                rec.log_obstacles(int(round(t / self.dt)), t, centres[self.moving],
                                  self.sc.obstacle_radii[self.moving])
        # gusts in force over [t, t + dt)
        force = np.zeros(2)
        self.gusts = [(until, f) for until, f in self.gusts if until > t + 1e-9]
        for _, f in self.gusts:
            force = force + f
        if self.gusts:
            self.disturbed = True
        if self.gusts or self.world.gusting:
            self.world.apply_gust(np.where(self.active[:, None], force[None, :], 0.0))
        if len(self.moving):
            self._note_clearance(state.positions, centres)
        return changed

    def seen(self, x: np.ndarray, v: np.ndarray, t: float) -> SwarmState:
        """The controller's state of the UAVs in the graph at positions x and velocities v
        (their rows): its obstacles, links and leader."""
        return built(SwarmState, positions=x, velocities=v, obstacles=self._sub_obstacles,
                     active=self._sub_active, edges=self._sub_edges.at(t),
                     leader=self.sub.formation.leader)

    @property
    def fusable(self) -> bool:
        """Whether the next step may run as the fused step of the controller built at the
        start: every UAV in the graph, true positions seen, no gust in force, no obstacle
        moving (its law's constants would be packed again every step: the world step after
        the law is the faster)."""
        return (bool(self.active.all()) and self.noise_std == 0.0 and not self.world.gusting
                and not len(self.moving))

    def quiet_steps(self, k: int, limit: int) -> int:
        """How many control steps from step k on (at most ``limit``) need nothing of this
        run between them (none disturbed, nothing due, no obstacle moving): 0 or more."""
        if self.disturbed or not self.fusable:
            return 0
        if self.next >= len(self.events):
            return limit
        at, j = self.events[self.next].at, 1
        while j < limit and at > (k + j) * self.dt + 1e-9:
            j += 1
        return j

    def at_rest(self, lim):
        """``lim`` (a :class:`testbed.core.limits.DynamicLimits`) with no speed floor for
        the UAVs out of the graph: with u = 0 at rest eq. (14) gives them a = 0 exactly."""
        if self.active.all():
            return lim
        return replace(lim, min_speed=np.where(self.active, lim.min_speed, 0.0))

    def held(self, u: np.ndarray) -> np.ndarray:
        """u (N, 2) with the rows of the UAVs out of the graph zero (nothing moves them)."""
        if self.active.all():
            return u
        return np.where(self.active[:, None], u, 0.0)

    def __call__(self, state: SwarmState, t: float):
        x = state.positions[self.idx]
        if self.noise_std > 0.0:
            x = x + self.noise.normal(0.0, self.noise_std, size=x.shape)
        seen = self.seen(x, state.velocities[self.idx], t)
        if state.received is not None:  # what the links delivered, among the UAVs left
            seen = built(SwarmState, **{**seen.__dict__, "received": sub_received(
                state.received, self.idx, self.n)})
        out = self.ctrl(seen, t)
        out = scatter_output(out, self.idx, self.n, self._edges_at(t))
        if self.noise_std > 0.0 or self.frozen_at:
            # the controller's hints measure what it saw (noisy positions, the frozen UAVs
            # as obstacle discs), not the world: the metrics then search the true state
            return replace(out, hints=None)
        return out

    def view(self, state: SwarmState, t: float) -> SwarmState:
        """``state`` (all N rows) with the world in force at t: the obstacles where they
        are (without the frozen UAVs' discs: those are rows of the state), the UAVs still
        in the graph, the links in force, the leader (None once lost)."""
        leader = self.sc.formation.leader
        if leader is not None and not self.active[leader]:
            leader = None
        return built(SwarmState, positions=state.positions, velocities=state.velocities,
                     obstacles=self.obstacles, active=self._active_ro,
                     edges=self._edges_at(t), leader=leader, received=state.received)

    def _edges_at(self, t: float) -> np.ndarray:
        """The links in force at t (:func:`graph_timeline`), original indices."""
        if self._timeline is None:
            self._timeline = [(at, np.array(e, dtype=np.intp).reshape(-1, 2))
                              for at, e, _ in graph_timeline(self.sc)]
        cur = self._timeline[0][1]
        for at, e in self._timeline:
            if at <= t + 1e-9:
                cur = e
        return cur

    def _note_clearance(self, x: np.ndarray, centres: np.ndarray) -> None:
        """The smallest clearance of the UAVs in the world to every obstacle where it is."""
        keep = ~self.lost
        rel = x[keep][:, None, :] - centres[None]
        c = (np.sqrt((rel ** 2).sum(axis=2)) - self.sc.obstacle_radii[None]
             - self.sc.radii[keep][:, None])
        low = float(c.min()) if c.size else math.inf
        m = self.min_clearance_sampled
        self.min_clearance_sampled = low if m is None else min(m, low)

    def _sub_obstacle_arrays(self, centres: np.ndarray):
        """(centres, radii, velocities) of the controller's obstacles: the scenario's at
        ``centres`` (M, 2) [m], then a still disc per frozen UAV (in order of index)."""
        frozen = sorted(self.frozen_at)
        c = np.concatenate([centres] + [self.frozen_at[i][None] for i in frozen]).reshape(-1, 2)
        r = np.concatenate([self.sc.obstacle_radii, self.sc.radii[frozen]])
        v = np.concatenate([self._velocities, np.zeros((len(frozen), 2))])
        return c, r, v

    def metrics_state(self, state: SwarmState) -> SwarmState:
        """``state`` for the formation metrics: the rows of UAVs out of the graph replaced by
        the active UAVs' mean (p = x - r and velocity), so that the formation centre, its
        errors and the goal distance are those of the UAVs still flying."""
        if self.active.all():
            return state
        out = ~self.active
        x, v = state.positions.copy(), state.velocities.copy()
        off = self.sc.offsets
        if self.active.any():
            p = (x[self.active] - off[self.active]).mean(axis=0)
            x[out] = p + off[out]
            v[out] = v[self.active].mean(axis=0)
        return SwarmState(x, v)

    def bodies(self, state: SwarmState):
        """(positions, mask) of the UAVs still in the world (frozen ones where they stopped;
        not the lost), for the metrics' separation and clearance when :meth:`metrics_state`
        stands in for some rows; None while every UAV is in the graph."""
        if self.active.all():
            return None
        return state.positions, ~self.lost

    def trajectory(self, state: SwarmState) -> tuple[np.ndarray, np.ndarray]:
        """``state``'s rows for the kept trajectory: nan for UAVs lost (no body any more)."""
        if not self.lost.any():
            return state.positions, state.velocities
        x, v = state.positions.copy(), state.velocities.copy()
        x[self.lost] = v[self.lost] = np.nan
        return x, v

    def summary(self) -> dict:
        return {"events": list(self.applied), "uavs_lost": int(self.lost.sum()),
                "uavs_frozen": int(self.frozen.sum())}


def sub_received(rx: Received, idx: np.ndarray, n: int) -> Received:
    """``rx`` (all n rows) for the rows ``idx`` (ascending) only: the links with both ends
    among them, in those rows' indices, in the same order."""
    if len(idx) == n:
        return rx
    pos = np.full(n, -1, dtype=np.intp)
    pos[idx] = np.arange(len(idx))
    keep = (pos[rx.receiver] >= 0) & (pos[rx.sender] >= 0)
    r = pos[rx.receiver[keep]]
    ptr = np.zeros(len(idx) + 1, dtype=np.int64)
    np.cumsum(np.bincount(r, minlength=len(idx)), out=ptr[1:])
    d = rx.linked
    d = pos[d[(pos[d[:, 0]] >= 0) & (pos[d[:, 1]] >= 0)]]
    return built(Received, receiver=r, sender=pos[rx.sender[keep]], ptr=ptr, has=rx.has[keep],
                 positions=rx.positions[keep], velocities=rx.velocities[keep],
                 age=rx.age[keep], fresh=rx.fresh[keep], linked=d)


def sub_scenario(sc, idx: np.ndarray, frozen_at: dict, centres: np.ndarray):
    """``sc`` for the UAVs ``idx`` only (re-indexed 0..len-1): their specs, offsets, the
    leader (None when it is not among them), the graph of :func:`graph_timeline`
    restricted to them, the obstacles at ``centres`` plus a disc per frozen UAV."""
    new = {int(i): j for j, i in enumerate(idx.tolist())}
    sched = []
    for t, edges, _ in graph_timeline(sc):
        e = tuple((new[a], new[b]) for a, b in edges if a in new and b in new)
        sched.append((t, e))
    topo = Topology(edges=sched[0][1], allow_disconnected=True,
                    switches=tuple(TopologySwitch(t, e) for t, e in sched[1:]))
    leader = sc.formation.leader
    form = replace(sc.formation, offsets=tuple(sc.formation.offsets[i] for i in idx),
                   leader=new.get(leader) if leader is not None else None)
    obstacles = [Obstacle((float(c[0]), float(c[1])), o.radius)
                 for c, o in zip(centres, sc.obstacles)]
    obstacles += [Obstacle((float(p[0]), float(p[1])), float(sc.radii[i]))
                  for i, p in sorted(frozen_at.items())]
    return replace(sc, uavs=tuple(sc.uavs[i] for i in idx), formation=form, topology=topo,
                   obstacles=tuple(obstacles), events=())


def scatter_output(out, idx: np.ndarray, n: int, edges=None):
    """A controller's output for the UAVs ``idx`` as the output of all n: zero rows (no
    weight) for the others, links and pairs in the original indices; ``edges`` (original
    indices) when the controller reports none."""
    out = as_output(out, len(idx), "the controller")
    full = len(idx) == n

    def rows(a, fill=0.0):
        if a is None or full:
            return a
        a = np.asarray(a)
        r = np.full((n,) + a.shape[1:], fill, dtype=a.dtype)
        r[idx] = a
        return r

    def ix(a):
        return a if a is None or full else idx[np.asarray(a, dtype=np.intp)]

    e = out.edges
    if e is None:
        e = edges
    elif not full:
        e = idx[np.asarray(e, dtype=np.intp).reshape(-1, 2)]
    h = out.hints
    if h is not None and not full:
        h = MetricHints(
            pair_i=ix(h.pair_i), pair_j=ix(h.pair_j), pair_d=h.pair_d,
            obstacle_i=ix(h.obstacle_i), obstacle_surf=h.obstacle_surf,
            obstacle_horizon=h.obstacle_horizon, pair_horizon=h.pair_horizon,
            speeds=rows(h.speeds), weight_count=h.weight_count, speed_min=h.speed_min,
            speed_max=h.speed_max, min_pair_distance=h.min_pair_distance,
            all_obstacle_i=ix(h.all_obstacle_i), all_obstacle_surf=h.all_obstacle_surf,
            obstacle_room=h.obstacle_room, obstacle_clearance=h.obstacle_clearance,
            all_obstacle_clearance=h.all_obstacle_clearance)
    return ControlOutput(
        u=rows(out.u), terms={k: rows(v) for k, v in out.terms.items()},
        weight_on=rows(out.weight_on, False), d0=rows(out.d0), edges=e, energy=out.energy,
        escaping=rows(out.escaping, False), hints=h)


class StaticView:
    """The world of a run without events or moving obstacles, in the state of every control
    step: the scenario's obstacles (one read-only :class:`Obstacles` for the whole run),
    every UAV active, the links of the topology's schedule (``edges_at(t)``, the same
    array object while they hold) and the scenario's leader."""

    def __init__(self, scenario, edges_at):
        self.obstacles = Obstacles.of(scenario.obstacle_centers, scenario.obstacle_radii)
        self.active = np.ones(scenario.n_uavs, dtype=bool)
        self.active.flags.writeable = False
        self.leader = scenario.formation.leader
        self.edges_at = edges_at

    def __call__(self, state: SwarmState, t: float) -> SwarmState:
        return built(SwarmState, positions=state.positions, velocities=state.velocities,
                     obstacles=self.obstacles, active=self.active, edges=self.edges_at(t),
                     leader=self.leader, received=state.received)
