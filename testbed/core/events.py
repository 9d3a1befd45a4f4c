"""Faults and disturbances during a run: the ``[[events]]`` of a scenario, and moving
obstacles (pure numpy; the world's bodies change through :class:`testbed.core.world.World`'s
methods, the recording through the recorder's).

Each event kind is a small frozen dataclass with ``at`` [s] and an ``apply(run)`` that
acts on an :class:`EventRun` between two control steps (the first control step at or
after ``at``):

- ``uav_lost``: the UAV's body leaves the Pymunk space, its links leave the graph; the
  others fly on as a swarm of N - 1 (the controller is rebuilt for the UAVs left).
- ``uav_frozen``: the UAV stops dead and stays as a static hazard (a crashed UAV): its body
  becomes static, its links leave the graph, and the controller of the others sees it as
  an obstacle disc of the UAV's radius (so they avoid it with the obstacle potential).
- ``link_down`` / ``link_up``: the edge leaves / joins the graph in force from ``at`` on,
  whatever the topology schedule says, until the opposite event for the same edge.
- ``leader_lost``: the leader (``formation.leader``) is lost as by ``uav_lost``. The law
  has no leader election: under ``attraction = "leader"`` nothing pulls the followers to
  the target any more; they keep their formation by consensus, avoid obstacles and each
  other, and relax to the reference velocity v0 (at rest for v0 = 0). The verdict then
  reports them stalled short of their slots (``trapped``). Under ``"slots"`` or
  ``"common"`` every follower keeps its own attraction and flies on.
- ``sensor_noise``: from ``at`` on, the positions the controller sees carry Gaussian
  noise of std ``std`` [m] (each UAV, each axis, each control step), drawn from a
  generator seeded by the scenario's seed (its own stream: the jitter of the start is
  unchanged); std = 0 switches it off. The physics and the metrics see the true state.
- ``gust``: a force ``force`` [N] (world frame) on every UAV still flying, for
  ``duration`` [s] from ``at``; it is added to the control force in the engine, after the
  limits of eq. (14) (it is the air, not a command).

Moving obstacles (``[[obstacles]] velocity = [vx, vy]``, optional ``path``) are Pymunk
kinematic bodies: the engine moves them and their contacts are real. Without ``path`` the
obstacle moves at ``velocity`` for the whole run; with ``path`` (waypoints [[x, y], ...])
it flies from its centre through the waypoints in order at the speed |velocity| and stops
at the last one. The controller sees their positions as the engine has them at each
control step.

Runs with events or moving obstacles take the plain stepper (the controller, then the
limits, then the world's substeps, each on its own), never the fused compiled step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .state import SwarmState

KINDS = ("uav_lost", "uav_frozen", "link_down", "link_up", "leader_lost", "sensor_noise",
         "gust")
# keys each kind takes besides `at` and `kind`: (required, allowed)
KIND_KEYS = {
    "uav_lost": ({"uav"}, {"uav"}),
    "uav_frozen": ({"uav"}, {"uav"}),
    "link_down": ({"edge"}, {"edge"}),
    "link_up": ({"edge"}, {"edge"}),
    "leader_lost": (set(), set()),
    "sensor_noise": ({"std"}, {"std"}),
    "gust": ({"force", "duration"}, {"force", "duration"}),
}
NOISE_STREAM = 0x5E4  # the sensor noise's generator: default_rng([seed, NOISE_STREAM])


@dataclass(frozen=True)
class UavLost:
    at: float
    uav: int
    kind: str = "uav_lost"

    def apply(self, run: "EventRun") -> str:
        run.lose(self.uav)
        return f"UAV{self.uav + 1} lost"


@dataclass(frozen=True)
class UavFrozen:
    at: float
    uav: int
    kind: str = "uav_frozen"

    def apply(self, run: "EventRun") -> str:
        run.freeze(self.uav)
        return f"UAV{self.uav + 1} frozen (a static hazard)"


@dataclass(frozen=True)
class LinkDown:
    at: float
    edge: tuple[int, int]
    kind: str = "link_down"

    def apply(self, run: "EventRun") -> str:
        run.graph_changed()
        return f"link {self.edge[0]}-{self.edge[1]} down"


@dataclass(frozen=True)
class LinkUp:
    at: float
    edge: tuple[int, int]
    kind: str = "link_up"

    def apply(self, run: "EventRun") -> str:
        run.graph_changed()
        return f"link {self.edge[0]}-{self.edge[1]} up"


@dataclass(frozen=True)
class LeaderLost:
    at: float
    leader: int  # formation.leader, filled in from the scenario
    kind: str = "leader_lost"

    def apply(self, run: "EventRun") -> str:
        run.lose(self.leader)
        return f"leader UAV{self.leader + 1} lost"


@dataclass(frozen=True)
class SensorNoise:
    at: float
    std: float
    kind: str = "sensor_noise"

    def apply(self, run: "EventRun") -> str:
        run.noise_std = self.std
        return f"sensor noise std {self.std:g} m on the positions the controller sees"


@dataclass(frozen=True)
class Gust:
    at: float
    force: tuple[float, float]
    duration: float
    kind: str = "gust"

    def apply(self, run: "EventRun") -> str:
        run.gusts.append((self.at + self.duration, np.array(self.force, dtype=float)))
        return (f"gust of ({self.force[0]:g}, {self.force[1]:g}) N for {self.duration:g} s")


Event = UavLost | UavFrozen | LinkDown | LinkUp | LeaderLost | SensorNoise | Gust


def make_event(d: dict, leader: int | None) -> Event:
    """An event from its validated file table (``testbed.spec.scenario`` checks the keys)."""
    kind, at = d["kind"], float(d["at"])
    if kind == "uav_lost":
        return UavLost(at, int(d["uav"]))
    if kind == "uav_frozen":
        return UavFrozen(at, int(d["uav"]))
    if kind in ("link_down", "link_up"):
        e = (int(min(d["edge"])), int(max(d["edge"])))
        return (LinkDown if kind == "link_down" else LinkUp)(at, e)
    if kind == "leader_lost":
        return LeaderLost(at, int(leader))
    if kind == "sensor_noise":
        return SensorNoise(at, float(d["std"]))
    return Gust(at, (float(d["force"][0]), float(d["force"][1])), float(d["duration"]))


def event_to_dict(e: Event) -> dict:
    """The file form of an event (``make_event``'s inverse)."""
    d = {"at": e.at, "kind": e.kind}
    if e.kind in ("uav_lost", "uav_frozen"):
        d["uav"] = e.uav
    elif e.kind in ("link_down", "link_up"):
        d["edge"] = list(e.edge)
    elif e.kind == "sensor_noise":
        d["std"] = e.std
    elif e.kind == "gust":
        d["force"], d["duration"] = list(e.force), e.duration
    return d


# ----------------------------------------------------------------------------- plans
def removed_at(scenario) -> dict[int, tuple[float, str]]:
    """UAV -> (time it leaves the graph, "lost" | "frozen"), the first such event each."""
    out: dict[int, tuple[float, str]] = {}
    for e in scenario.events:
        uav = getattr(e, "uav", getattr(e, "leader", None))
        if uav is not None and uav not in out:
            out[uav] = (e.at, "frozen" if e.kind == "uav_frozen" else "lost")
    return out


def graph_timeline(scenario) -> list[tuple[float, tuple[tuple[int, int], ...], np.ndarray]]:
    """The graph in force over the run: [(from time, edges (original indices), active
    UAVs (N,) bool)], one entry per change (topology switches, link and removal events),
    in time order; the first from t = 0."""
    n, topo = scenario.n_uavs, scenario.topology
    times = {0.0} | {sw.at for sw in topo.switches} | {e.at for e in scenario.events
                                                          if e.kind in _GRAPH_KINDS}
    gone = removed_at(scenario)
    out = []
    for t in sorted(times):
        base = {(min(e), max(e)) for e in topo.edges_at(t)}
        for e in scenario.events:  # link events in order of time, the last one wins
            if e.at <= t and e.kind == "link_down":
                base.discard(e.edge)
            elif e.at <= t and e.kind == "link_up":
                base.add(e.edge)
        active = np.ones(n, dtype=bool)
        for i, (at, _) in gone.items():
            if at <= t:
                active[i] = False
        edges = tuple(sorted(e for e in base if active[e[0]] and active[e[1]]))
        if out and out[-1][1] == edges and np.array_equal(out[-1][2], active):
            continue
        out.append((float(t), edges, active))
    return out


_GRAPH_KINDS = ("uav_lost", "uav_frozen", "link_down", "link_up", "leader_lost")


def needs_plain_stepper(scenario) -> bool:
    """Whether a run of ``scenario`` needs the plain stepper (events or moving obstacles)."""
    return bool(getattr(scenario, "events", ())) or any(
        o.velocity is not None for o in scenario.obstacles)


def moving_indices(scenario) -> np.ndarray:
    return np.array([k for k, o in enumerate(scenario.obstacles) if o.velocity is not None],
                    dtype=np.intp)


def obstacle_velocity(obstacle, position: np.ndarray, state: list) -> np.ndarray:
    """The velocity a moving obstacle flies at from ``position`` this control step:
    ``velocity``, or towards its next waypoint at |velocity| (``state`` = [index of the
    next waypoint], advanced here); 0 after the last."""
    v = np.array(obstacle.velocity, dtype=float)
    if not obstacle.path:
        return v
    speed = float(np.hypot(*v))
    while state[0] < len(obstacle.path):
        to = np.array(obstacle.path[state[0]], dtype=float) - position
        d = float(np.hypot(*to))
        if d > 1e-9:
            return to * (speed / d)
        state[0] += 1
    return np.zeros(2)


# ----------------------------------------------------------------------------- the run
class EventRun:
    """A run's events and moving obstacles, as the controller of the loop sees them:
    ``run(state, t)`` applies what is due, moves the obstacles, and returns the
    ControlOutput of the controller flown on the UAVs still in the graph (scattered back to
    all N rows; the rows of lost and frozen UAVs are zero).

    factory: ``factory(scenario) -> controller`` (the loop's controller factory); the
    controller is built again for the UAVs left after a loss or freeze.
    world: the :class:`testbed.core.world.World` (bodies removed, frozen, moved, gusts).
    recorder: the run's recorder or None (``log_event``, ``set_active``,
    ``log_obstacles`` when it has them).
    """

    def __init__(self, scenario, world, factory, recorder=None):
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
        world.use_object_io()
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
        sub = sub_scenario(self.sc, idx, self.frozen_at, self._obstacle_centres())
        self.sub = sub
        self.ctrl = self.factory(sub)

    def _obstacle_centres(self) -> np.ndarray:
        return self.world.obstacle_centres()

    def __call__(self, state: SwarmState, t: float):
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
            if rec is not None and hasattr(rec, "log_event"):
                rec.log_event(k, t, f"t={t:.2f} s: {text}")
                if e.kind in ("uav_lost", "leader_lost") and hasattr(rec, "set_active"):
                    rec.set_active(~self.lost, k, t)
        if self._rebuild:
            self._build()
        # moving obstacles: their velocity for this step, and where the controller sees them
        if len(self.moving):
            centres = self.world.obstacle_centres()
            for k in self.moving.tolist():
                v = obstacle_velocity(self.sc.obstacles[k], centres[k], self._paths[k])
                self.world.set_obstacle_velocity(k, v)
            set_controller_obstacles(self.ctrl, self._sub_obstacles(centres))
            rec = self.recorder
            if rec is not None and hasattr(rec, "log_obstacles"):
                rec.log_obstacles(int(round(t / self.dt)), t, centres[self.moving],
                                  self.sc.obstacle_radii[self.moving])
        # gusts in force over [t, t + dt)
        force = np.zeros(2)
        self.gusts = [(until, f) for until, f in self.gusts if until > t + 1e-9]
        for _, f in self.gusts:
            force = force + f
        if self.gusts:
            self.disturbed = True
        self.world.apply_gust(np.where(self.active[:, None], force[None, :], 0.0))
        if len(self.moving):
            self._note_clearance(state.positions, centres)
        x = state.positions[self.idx]
        if self.noise_std > 0.0:
            x = x + self.noise.normal(0.0, self.noise_std, size=x.shape)
        out = self.ctrl(SwarmState(x, state.velocities[self.idx]), t)
        return scatter_output(out, self.idx, self.n, self._edges_at(t))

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

    def hold(self, adm):
        """The admissible accelerations with the rows of UAVs out of the graph zero (a lost
        body is gone, a frozen one static: nothing may move their rows)."""
        if self.active.all():
            return adm
        acc = np.array(adm.accel, dtype=float)
        acc[~self.active] = 0.0
        return replace(adm, accel=acc)

    def _sub_obstacles(self, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        frozen = sorted(self.frozen_at)
        c = np.concatenate([centres] + [self.frozen_at[i][None] for i in frozen]).reshape(-1, 2)
        r = np.concatenate([self.sc.obstacle_radii, self.sc.radii[frozen]])
        return c, r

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


def sub_scenario(sc, idx: np.ndarray, frozen_at: dict, centres: np.ndarray):
    """``sc`` for the UAVs ``idx`` only (re-indexed 0..len-1): their specs, offsets, the
    leader (None when it is not among them), the graph of :func:`graph_timeline`
    restricted to them, the obstacles at ``centres`` plus a disc per frozen UAV."""
    from ..spec.model import Obstacle, Topology, TopologySwitch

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
    from ..control.base import ControlOutput, MetricHints, as_output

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


def set_controller_obstacles(ctrl, obstacles: tuple[np.ndarray, np.ndarray]) -> None:
    """HOOK (until the controller contract carries obstacle positions): tell a controller
    where the obstacles are now. For :class:`testbed.control.paper.PaperProtocol` (and
    its compiled form) its obstacle index and candidate list are made again from the
    current centres (its d0 clamp keeps the value of the start); other controllers keep
    the obstacles of the scenario they were built from (the start positions)."""
    centres, radii = obstacles
    from ..control.paper import COMPLETE_MAX_PAIRS, PaperProtocol
    from .spatial import ObstacleIndex

    if isinstance(ctrl, PaperProtocol):
        old = ctrl._obstacle_pairs
        ctrl.obstacles = ObstacleIndex(centres, radii)
        ctrl._obstacle_pairs = type(old)(ctrl.obstacles, skin=old.skin,
                                         complete_max=COMPLETE_MAX_PAIRS)  # (its form kept)
