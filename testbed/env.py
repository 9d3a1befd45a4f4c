"""A PettingZoo ``ParallelEnv`` over the testbed's own world, limits, contact ledger and
recorder, and the adapter that flies a policy trained in it as a controller.

The only module that imports pettingzoo and gymnasium (the ``[env]`` extra).

One agent per UAV, ``"uav_0"`` ... ``"uav_{N-1}"``, in the scenario's order. A step of the
environment is one control step of ``testbed run``: the agents' actions are the desired
accelerations u_i [m/s^2]; the scenario's safety filter (``[controller] filter``, when it
names one), then eq. (14) and the speed bounds (:func:`testbed.core.limits.admissible`) make
them admissible, and the world (:class:`testbed.core.world.World`: Pymunk's substeps, the
contact ledger and the swept audit) flies them over dt. Nothing here integrates motion or
detects contacts of its own.

Actions: ``Box(-a_i, a_i, (2,), float64)`` per UAV with a_i = 2 max_speed_i / dt, the
largest acceleration eq. (14) can let act over one control step (|zeta+ - zeta| <=
2 max_speed). Actions outside the box are clipped to it (``clip_actions=True``, the
default) or passed to eq. (14) as given (``clip_actions=False``: the paper's law, whose
collision term can command thousands of m/s^2, is then flown exactly as ``testbed run``
flies it).

Observations (``observe``): "true" (the default), ``Box(-inf, inf, (4 + 8 k_uavs + 6
k_obstacles,), float64)`` per UAV i, the exact states of the nearest UAVs and obstacles
(:class:`Observer`); "received", ``Box(-inf, inf, (4 + 9 k_uavs + 6 k_obstacles,),
float64)``, what UAV i knows: its own exact state, what its links delivered of its
neighbours (a scenario's ``[comms]``) and the obstacles as it senses them (its
``[sensing]``), see :class:`ReceivedObserver`. With ``[comms]`` the world is stepped with
the links (:func:`testbed.loop.comms.link_view`, as ``testbed run`` steps it), so
``swarm_state.received`` holds what each UAV holds, in either observation.

Rewards: see :class:`Reward`. ``infos[agent]``: ``step`` (the control step just run),
``time`` (its end [s]) and ``contacts``, the contact episodes (ledger entries,
:class:`testbed.core.state.ContactEvent`) that began in that step and involve the UAV.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .control import make_filter
from .control.base import as_output
from .loop.comms import link_view
from .loop.events import StaticView
from .core.limits import DynamicLimits, admissible
from .core.metrics import RECORDED_SCALARS, tracker_for
from .core.state import Obstacles, StepFrame, SwarmState, built
from .core.world import all_finite

__all__ = [
    "OBSERVE", "Observer", "ReceivedObserver", "Reward", "SwarmEnv", "agent_names",
    "action_bounds", "make_observer", "parallel_env", "policy_controller", "resolve",
    "sensed_obstacles",
]

K_UAVS, K_OBSTACLES, SENSING_RANGE = 4, 2, 30.0  # observation defaults: counts, [m]
UAV_FEATURES = 8  # per neighbour: dx, dy, dvx, dvy, its slot error relative (2), radius, present
OBSTACLE_FEATURES = 6  # per obstacle: dx, dy, dvx, dvy, radius, present
RECEIVED_FEATURES = 9  # per neighbour heard: dx, dy, dvx, dvy, slot error (2), radius, age, held
OBSERVE = ("true", "received")  # the observations: exact states; what each UAV knows
_BLOCK = 1 << 20  # pair distances computed per block of rows, at most (memory bound)
_SORT_ALL = 64  # up to this many candidates per row a full sort, beyond a partition first


def resolve(scenario, overrides=()):
    """A Scenario from a Scenario, a path or the name of a bundled scenario, with
    ``overrides`` (``--set`` strings, ``"protocol.k2=0"``) applied."""
    from .spec.model import Scenario
    from .spec.scenario import load_scenario, parse_scenario

    if isinstance(scenario, Scenario):
        if not overrides:
            return scenario
        return parse_scenario(scenario.to_dict(), source=scenario.source or scenario.name,
                              overrides=overrides)
    from .spec.bundled import resolve_scenario

    return load_scenario(resolve_scenario(str(scenario)), overrides=overrides)


def agent_names(n: int) -> list[str]:
    return [f"uav_{i}" for i in range(n)]


def action_bounds(scenario) -> np.ndarray:
    """(N,) a_i = 2 max_speed_i / dt [m/s^2]: the bound of each UAV's action box."""
    return np.array([2.0 * u.max_speed / scenario.dt for u in scenario.uavs])


class Observer:
    """The observation of every UAV from the swarm's state: ``obs(positions, velocities)
    -> (N, size)`` float64, row i UAV i's, all relative quantities in the world frame:

    - [0:2] x_i - g_i, its position relative to its slot goal g_i = xi_G + r_i (the target
      plus its formation offset; without a target, the formation centre xi_0 = mean_j
      (x_j - r_j) plus r_i);
    - [2:4] zeta_i, its velocity;
    - then ``k_uavs`` slots of 8, the nearest other UAVs by surface gap |x_j - x_i| - r_j
      whose gap is <= ``sensing_range``, nearest first: x_j - x_i, zeta_j - zeta_i,
      (x_j - r_j) - (x_i - r_i) (where it is in the formation relative to UAV i: the
      consensus term's quantity), r_j, 1;
    - then ``k_obstacles`` slots of 6, the nearest obstacles the same way (gap |c - x_i| -
      R): c - x_i, -zeta_i (static obstacles), R, 1.
    Empty slots (fewer within range) are zeros, so their last entry tells them apart.
    """

    def __init__(self, scenario, k_uavs: int = K_UAVS, k_obstacles: int = K_OBSTACLES,
                 sensing_range: float = SENSING_RANGE):
        if k_uavs < 0 or k_obstacles < 0:
            raise ValueError(f"k_uavs, k_obstacles must be >= 0, got {k_uavs}, {k_obstacles}")
        if not sensing_range >= 0.0:
            raise ValueError(f"sensing_range must be >= 0 [m], got {sensing_range}")
        self.n = scenario.n_uavs
        self.k_uavs, self.k_obstacles = int(k_uavs), int(k_obstacles)
        self.sensing_range = float(sensing_range)
        self.offsets = scenario.offsets
        self.radii = scenario.radii
        self.centers = scenario.obstacle_centers
        self.obstacle_radii = scenario.obstacle_radii
        self.goals = (None if scenario.target is None
                      else np.asarray(scenario.target.position, dtype=float) + self.offsets)
        self.size = 4 + UAV_FEATURES * self.k_uavs + OBSTACLE_FEATURES * self.k_obstacles

    def slot_goals(self, positions: np.ndarray) -> np.ndarray:
        """(N, 2) g_i [m] (see the class)."""
        if self.goals is not None:
            return self.goals
        return (positions - self.offsets).mean(axis=0) + self.offsets

    def of(self, state: SwarmState, t: float = 0.0) -> np.ndarray:
        """The observation of ``state`` (at time t [s]): its exact positions and
        velocities."""
        return self(state.positions, state.velocities)

    def __call__(self, positions: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        n = self.n
        out = np.zeros((n, self.size))
        out[:, 0:2] = positions - self.slot_goals(positions)
        out[:, 2:4] = velocities
        col = 4
        if self.k_uavs and n > 1:
            self._nearest(out, col, self.k_uavs, positions, velocities, positions, self.radii,
                          velocities, same=True)
        col += UAV_FEATURES * self.k_uavs
        if self.k_obstacles and len(self.obstacle_radii):
            self._nearest(out, col, self.k_obstacles, positions, velocities, self.centers,
                          self.obstacle_radii, None, same=False)
        return out

    def _nearest(self, out, col, k, x, v, other, radii, other_v, same: bool) -> None:
        """Fill ``k`` slots from column ``col`` with the nearest of ``other`` (centres,
        radii, velocities or None for static) within range, for every row of x."""
        n, m = len(x), len(other)
        take = min(k, m - 1 if same else m)
        if take <= 0:
            return
        rows = max(1, _BLOCK // max(m, 1))
        for lo in range(0, n, rows):
            hi = min(n, lo + rows)
            b = hi - lo
            rel = other[None, :, :] - x[lo:hi, None, :]  # (B, M, 2)
            gap = np.sqrt(np.einsum("bmk,bmk->bm", rel, rel)) - radii[None, :]
            if same:
                gap[np.arange(b), np.arange(lo, hi)] = np.inf
            gap[~(gap <= self.sensing_range)] = np.inf  # out of range (and nan)
            ri = np.arange(b)[:, None]
            if take < m and m > _SORT_ALL:  # the nearest take, then in order
                idx = np.argpartition(gap, take - 1, axis=1)[:, :take]
                idx = idx[ri, np.argsort(gap[ri, idx], axis=1, kind="stable")]
            else:
                idx = np.argsort(gap, axis=1, kind="stable")[:, :take]
            seen = np.isfinite(gap[ri, idx])  # (B, take)
            f = UAV_FEATURES if same else OBSTACLE_FEATURES
            slots = np.empty((b, take, f))
            slots[:, :, 0:2] = r = rel[ri, idx]
            if other_v is None:
                slots[:, :, 2:4] = -v[lo:hi, None, :]
            else:
                slots[:, :, 2:4] = other_v[idx] - v[lo:hi, None, :]
            if same:  # (x_j - r_j) - (x_i - r_i)
                slots[:, :, 4:6] = r - (self.offsets[idx] - self.offsets[lo:hi, None, :])
            slots[:, :, f - 2] = radii[idx]
            slots[:, :, f - 1] = 1.0
            slots[~seen] = 0.0
            out[lo:hi, col : col + f * take] = slots.reshape(b, take * f)


def sensed_obstacles(positions: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                     sensing, seed: int = 0, step: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """What each UAV's sensors give of the obstacles at control step ``step``: (rel
    (N, M, 2) [m], seen (N, M) bool), as the laws' avoidance terms get them
    (``testbed.core.sensing``, its draws keyed by ``seed`` and ``step``).

    rel[i, m] = c_m - x_i, the obstacle's centre relative to UAV i as sensed (with the
    sensor's error where ``sensing.noise`` > 0); seen[i, m]: its surface is within the
    sensing range, |c_m - x_i| - R_m <= ``sensing.range`` [m] (true distance). Every
    obstacle, exactly, with ``sensing`` None."""
    rel = centres[None, :, :] - positions[:, None, :]
    if sensing is None:
        return rel, np.ones(rel.shape[:2], dtype=bool)
    from .core.sensing import sensed

    n, m = rel.shape[:2]
    oi, ok = np.repeat(np.arange(n), m), np.tile(np.arange(m), n)
    orel = -rel.reshape(-1, 2)  # the laws' x_i - c_k
    odist = np.sqrt(np.einsum("pk,pk->p", orel, orel))
    none_i, none_r = np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    si, sk, srel, _, _, _, _, _, _ = sensed(oi, ok, orel, odist, odist - radii[ok], radii,
                                            none_i, none_i, none_r, np.zeros(0), int(seed),
                                            int(step), float(sensing.range),
                                            float(sensing.noise))
    seen = np.zeros((n, m), dtype=bool)
    seen[si, sk] = True
    rel[si, sk] = -srel
    return rel, seen


class ReceivedObserver:
    """The observation of every UAV from what it knows: ``obs.of(state) -> (N, size)``
    float64, row i UAV i's, all relative quantities in the world frame, size = 4 + 9
    ``k_uavs`` + 6 ``k_obstacles``:

    - [0:4] its own exact state, as :class:`Observer`: x_i - g_i (its position relative
      to its slot goal) [m], zeta_i [m/s];
    - then ``k_uavs`` slots of 9, its neighbours on the links in force (``state.edges``)
      of which it holds a message, nearest first by the received surface gap |p_j - x_i|
      - r_j: p_j - x_i [m] and w_j - zeta_i [m/s], with (p_j, w_j) the sender's position
      and velocity when it sent the message held (``state.received``) and x_i, zeta_i the
      UAV's own now; (p_j - r_j) - (x_i - r_i) [m] (where the sender was in the formation
      relative to UAV i now); r_j [m]; the message's age [s] (now minus its send time);
      1 (held). A state without ``received`` (no ``[comms]``, or a perfect one) holds
      every neighbour's exact state now, age 0;
    - then ``k_obstacles`` slots of 6, the nearest obstacles the UAV senses
      (:func:`sensed_obstacles` with the scenario's ``[sensing]``) whose surface gap
      |c - x_i| - R is <= ``sensing_range`` [m], nearest first: c - x_i [m] (as sensed),
      v_c - zeta_i [m/s] (v_c the obstacle's velocity, zero for a static one), R [m], 1.
    Empty slots (fewer links holding a message, fewer obstacles seen) are zeros, so their
    last entry tells them apart. ``sensing_range`` does not limit the neighbours: the
    links do (``comms.range``)."""

    def __init__(self, scenario, k_uavs: int = K_UAVS, k_obstacles: int = K_OBSTACLES,
                 sensing_range: float = SENSING_RANGE):
        self.true = Observer(scenario, k_uavs, k_obstacles, sensing_range)
        self.n, self.k_uavs = self.true.n, self.true.k_uavs
        self.k_obstacles = self.true.k_obstacles
        self.sensing_range, self.sensing = self.true.sensing_range, scenario.sensing
        self.seed, self.dt = int(scenario.seed), float(scenario.dt)  # (the sensors' draws)
        self.offsets, self.radii = self.true.offsets, self.true.radii
        self.slot_goals = self.true.slot_goals
        self.edges = np.array(scenario.topology.edges, dtype=np.int64).reshape(-1, 2)
        self.obstacles = Obstacles.of(scenario.obstacle_centers, scenario.obstacle_radii)
        self._rows = (None,)  # (the edges they are of, receiver, sender, held, age)
        self.size = (4 + RECEIVED_FEATURES * self.k_uavs
                     + OBSTACLE_FEATURES * self.k_obstacles)

    def of(self, state: SwarmState, t: float = 0.0) -> np.ndarray:
        """The observation of ``state`` at time t [s] (the step of the sensors' draws)."""
        x, v = state.positions, state.velocities
        out = np.zeros((self.n, self.size))
        out[:, 0:2] = x - self.slot_goals(x)
        out[:, 2:4] = v
        if self.k_uavs:
            self._neighbours(out[:, 4 : 4 + RECEIVED_FEATURES * self.k_uavs], state)
        if self.k_obstacles:
            obs = self.obstacles if state.obstacles is None else state.obstacles
            self._obstacles(out[:, 4 + RECEIVED_FEATURES * self.k_uavs :], x, v, obs,
                            int(round(t / self.dt)))
        return out

    def _links(self, state: SwarmState):
        """(receiver, sender, held, positions, velocities, age) per directed link in
        force: the Received's rows, or every link's exact state now without one."""
        got = state.received
        if got is not None:
            return got.receiver, got.sender, got.has, got.positions, got.velocities, got.age
        edges = self.edges if state.edges is None else state.edges
        if self._rows[0] is not edges:  # (the same array object while the graph holds)
            e = np.asarray(edges).reshape(-1, 2)
            e = e[e[:, 0] != e[:, 1]]
            key = np.unique(np.concatenate([e[:, 0] * self.n + e[:, 1],
                                            e[:, 1] * self.n + e[:, 0]]))
            self._rows = (edges, key // self.n, key % self.n,
                          np.ones(len(key), dtype=bool), np.zeros(len(key)))
        _, rec, snd, held, age = self._rows
        return rec, snd, held, state.positions[snd], state.velocities[snd], age

    def _neighbours(self, block: np.ndarray, state: SwarmState) -> None:
        """Fill the neighbour slots (see the class) of ``block`` (N, 9 k_uavs)."""
        rec, snd, held, p, w, age = self._links(state)
        if not len(rec):
            return
        x, v, f = state.positions, state.velocities, RECEIVED_FEATURES
        rel = p - x[rec]
        gap = np.sqrt(np.einsum("lk,lk->l", rel, rel)) - self.radii[snd]
        gap[~held] = np.inf
        order = np.lexsort((snd, gap, rec))  # per receiver, nearest first (ties: sender)
        rec_o = rec[order]
        first = np.searchsorted(rec_o, np.arange(self.n))
        rank = np.arange(len(order)) - first[rec_o]
        keep = (rank < self.k_uavs) & held[order]
        o, r_i, col = order[keep], rec_o[keep], f * rank[keep]
        slots = np.empty((len(o), f))
        slots[:, 0:2] = rel[o]
        slots[:, 2:4] = w[o] - v[r_i]
        slots[:, 4:6] = rel[o] - (self.offsets[snd[o]] - self.offsets[r_i])
        slots[:, 6] = self.radii[snd[o]]
        slots[:, 7] = age[o]
        slots[:, 8] = 1.0
        for c in range(f):
            block[r_i, col + c] = slots[:, c]

    def _obstacles(self, block: np.ndarray, x, v, obs: Obstacles, step: int) -> None:
        """Fill the obstacle slots (see the class) of ``block`` (N, 6 k_obstacles) with what
        the sensors give at control step ``step``."""
        m = len(obs.radii)
        take = min(self.k_obstacles, m)
        if not take:
            return
        rel, seen = sensed_obstacles(x, obs.centres, obs.radii, self.sensing, self.seed, step)
        gap = np.sqrt(np.einsum("nmk,nmk->nm", rel, rel)) - obs.radii[None, :]
        gap[~(seen & (gap <= self.sensing_range))] = np.inf
        idx = np.argsort(gap, axis=1, kind="stable")[:, :take]
        ri = np.arange(self.n)[:, None]
        f = OBSTACLE_FEATURES
        slots = np.empty((self.n, take, f))
        slots[:, :, 0:2] = rel[ri, idx]
        slots[:, :, 2:4] = obs.velocities[idx] - v[:, None, :]
        slots[:, :, 4] = obs.radii[idx]
        slots[:, :, 5] = 1.0
        slots[~np.isfinite(gap[ri, idx])] = 0.0
        block[:, : f * take] = slots.reshape(self.n, f * take)


def make_observer(scenario, observe: str = "true", k_uavs: int = K_UAVS,
                  k_obstacles: int = K_OBSTACLES, sensing_range: float = SENSING_RANGE):
    """The observer of ``observe``: "true" an :class:`Observer`, "received" a
    :class:`ReceivedObserver` (each with ``of(state)`` and ``size``)."""
    if observe not in OBSERVE:
        raise ValueError(f"observe must be one of {', '.join(map(repr, OBSERVE))}; got "
                         f"{observe!r}")
    cls = Observer if observe == "true" else ReceivedObserver
    return cls(scenario, k_uavs, k_obstacles, sensing_range)



@dataclasses.dataclass(frozen=True)
class Reward:
    """r_i of one step from the state x before it to x+ after it:

        r_i = progress (|x_i - g_i| - |x+_i - g_i|)      [per m of approach to the slot]
              - formation |x+_i - r_i - xi_0(x+)|          [per m of formation error]
              - contact  c_i                                [per contact episode]

    with xi_0 = mean_j (x_j - r_j) the formation centre (the metrics' formation error
    e_f is the largest of these per-UAV errors) and c_i the number of contact episodes
    involving UAV i that began in the step: the world's ledger entries, from the engine or
    the swept audit. ``parallel_env(..., reward={"contact": 50.0})`` changes a weight.
    """

    progress: float = 1.0
    formation: float = 0.01
    contact: float = 100.0

    @classmethod
    def of(cls, spec) -> "Reward":
        if spec is None:
            return cls()
        if isinstance(spec, Reward):
            return spec
        names = {f.name for f in dataclasses.fields(cls)}
        bad = set(spec) - names
        if bad:
            raise ValueError(f"reward: unknown weight(s) {sorted(bad)}; known: {sorted(names)}")
        return cls(**{k: float(v) for k, v in spec.items()})


class SwarmEnv(ParallelEnv):
    """The environment (see the module). Build it with :func:`parallel_env`."""

    metadata = {"name": "testbed_swarm_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, scenario, *, k_uavs: int = K_UAVS, k_obstacles: int = K_OBSTACLES,
                 sensing_range: float = SENSING_RANGE, reward=None,
                 terminate_on_contact: bool = False, clip_actions: bool = True,
                 respond: bool = True, record=None, compiled: bool | None = None,
                 overrides=(), observe: str = "true"):
        sc = self.scenario = resolve(scenario, overrides)
        self.n, self.dt, self.substeps = sc.n_uavs, sc.dt, sc.resolved_substeps
        self.n_steps = sc.n_steps
        self.observe = observe
        self.observer = make_observer(sc, observe, k_uavs, k_obstacles, sensing_range)
        self.reward = Reward.of(reward)
        self.terminate_on_contact = bool(terminate_on_contact)
        self.clip_actions = bool(clip_actions)
        self.respond, self.compiled = respond, compiled
        self._admissible = admissible  # eq. (14)
        self.record = None if record is None else Path(record)
        self.render_mode = None
        self.possible_agents = agent_names(self.n)
        self.agents: list[str] = []
        self.bounds = action_bounds(sc)
        self._bound2 = np.repeat(self.bounds, 2).reshape(self.n, 2)
        self.action_spaces = {a: spaces.Box(-b, b, shape=(2,), dtype=np.float64)
                              for a, b in zip(self.possible_agents, self.bounds)}
        obs_box = spaces.Box(-np.inf, np.inf, shape=(self.observer.size,), dtype=np.float64)
        self.observation_spaces = {a: obs_box for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(4 * self.n,), dtype=np.float64)
        self.limits = DynamicLimits.from_uavs(sc.uavs)
        self._rng = None
        self.episodes = 0
        self.world = self._recorder = self._tracker = self._filter = None
        self._schedule = [(-math.inf, sc.topology.edges)] + [
            (s.at, s.edges) for s in sc.topology.switches]
        self._edges = [np.array(e, dtype=np.int64).reshape(-1, 2) for _, e in self._schedule]
        self._links = None  # the episode's loop.comms.LinkView (a scenario with [comms])

    # ------------------------------------------------------------------ PettingZoo API
    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def action_space(self, agent):
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        """A new episode: the world of ``testbed run`` with the scenario's jitter drawn from
        ``seed`` (the first reset without a seed: the scenario's own seed, as ``testbed
        run``; later ones go on with the generator of the last seeded reset). With
        ``[comms]`` the links start afresh, their draws keyed by the same seed (a later
        reset without a seed: by a seed drawn from that generator after the jitter), so
        ``reset(seed=s)`` flies as ``testbed run`` of the scenario with seed s."""
        from .loop.sim import make_world

        self.close()
        sc = self.scenario
        fresh = seed is not None or self._rng is None
        if fresh:
            self._rng = np.random.default_rng(sc.seed if seed is None else seed)
        self.world = make_world(sc, self._rng, respond=self.respond)
        self._filter = make_filter(sc)  # fresh per episode (a filter may keep state)
        self._k = 0
        if self.record is not None:
            self._start_recording()
        self._view = StaticView(sc, self._edges_at)  # the world a controller's state carries
        self._links = self._link_view(sc, fresh, seed)
        self._state = self._seen(self.world.read(), 0.0)
        self._began: list = []
        self._dist = self._slot_distance(self._state.positions)
        self.agents = list(self.possible_agents)
        self.episodes += 1
        obs = self._observations()
        return obs, {a: {"step": 0, "time": 0.0, "contacts": ()} for a in self.agents}

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("step() on an episode that has ended: call reset() first")
        u = self._actions(actions)
        k, dt, state = self._k, self.dt, self._state
        t = k * dt
        terms = None
        if self._filter is not None:  # the scenario's safety filter, as in `testbed run`
            f = as_output(self._filter(state, t, u), self.n, "the safety filter")
            terms, u = {**f.terms, "filter": f.u - u}, f.u
        adm = self._admissible(state.velocities, u, dt, self.limits)
        if self._recorder is not None:
            self._log(k, t, state, u, adm, terms)
        began = self.world.advance(adm.accel, dt, self.substeps, k, t)
        self._k = k = k + 1
        self._state = state = self._seen(self.world.read(), k * dt)
        self._began = began
        finite = self.world.state_finite()
        x = state.positions
        dist = self._slot_distance(x)
        contacts = self._per_uav(began)
        w = self.reward
        rew = w.progress * (self._dist - dist)
        if w.formation:
            rew -= w.formation * self._formation_errors(x)
        if w.contact:
            rew -= w.contact * np.array([len(c) for c in contacts], dtype=float)
        self._dist = dist
        done_term = (not finite) or (self.terminate_on_contact and bool(began))
        done_trunc = k >= self.n_steps
        agents = self.agents
        obs = self._observations()
        rewards = dict(zip(agents, rew.tolist()))
        terms = dict.fromkeys(agents, done_term)
        truncs = dict.fromkeys(agents, done_trunc and not done_term)
        tk = k * dt
        infos = {a: {"step": k - 1, "time": tk, "contacts": contacts[i]}
                 for i, a in enumerate(agents)}
        if not finite:
            for info in infos.values():
                info["failure"] = f"non-finite state after step {k - 1}"
        if done_term or done_trunc:
            if self._recorder is not None:
                self._log(k, tk, state, np.zeros((self.n, 2)), None)
                self._recorder.close()
                self._recorder = None
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        """The global state: [x_0, y_0, vx_0, vy_0, x_1, ...] (4 N,)."""
        s = self._state
        return np.concatenate((s.positions, s.velocities), axis=1).reshape(-1)

    def close(self):
        if self._recorder is not None:
            self._recorder.close()
            self._recorder = None

    # ------------------------------------------------------------------ for callers
    @property
    def swarm_state(self) -> SwarmState:
        """The world's state now, with the scenario's obstacles, the links in force, the
        leader and, under ``[comms]``, what the links delivered (``received``): what a
        controller of ``testbed run`` is given. Its ``received`` arrays are overwritten at
        the next step: copy what you keep."""
        return self._state

    @property
    def time(self) -> float:
        """The time [s] of the current state, k dt."""
        return self._k * self.dt

    @property
    def ledger(self):
        """The world's contact ledger of this episode (as ``RunResult.ledger``)."""
        return tuple(self.world.ledger) if self.world is not None else ()

    # ------------------------------------------------------------------ parts
    def _actions(self, actions: dict) -> np.ndarray:
        try:
            u = np.array([actions[a] for a in self.possible_agents], dtype=float)
        except KeyError as err:
            raise KeyError(f"step(): no action for agent {err.args[0]!r} (every UAV needs "
                           f"one)") from None
        if u.shape != (self.n, 2):
            raise ValueError(f"step(): each action must be 2 numbers (ax, ay) [m/s^2]; got "
                             f"shape {u.shape[1:]}")
        if not all_finite(u):
            i = int(np.argmax(~np.isfinite(u).all(axis=1)))
            raise ValueError(f"step(): the action of {self.possible_agents[i]} is not finite: "
                             f"{u[i].tolist()}")
        if self.clip_actions:
            np.clip(u, -self._bound2, self._bound2, out=u)
        return u

    def _observations(self) -> dict:
        return dict(zip(self.possible_agents, self.observer.of(self._state, self._k * self.dt)))

    def _link_view(self, sc, fresh: bool, seed):
        """The episode's LinkView (None without [comms] or with a perfect one), its draws
        keyed by the reset's seed (see :meth:`reset`)."""
        c = sc.comms
        if c is None or (c.perfect and not sc.topology.proximity):  # (link_view's None)
            return None
        key = (sc.seed if seed is None else int(seed)) if fresh else int(
            self._rng.integers(1 << 62))
        if key != sc.seed:
            sc = dataclasses.replace(sc, seed=key)
        return link_view(sc, [e.astype(np.intp) for e in self._edges], self._recorder)

    def _seen(self, state: SwarmState, t: float) -> SwarmState:
        """The state a controller gets at t: the world in force, and what the links
        delivered (as ``testbed run``'s loop composes them)."""
        seen = self._view(state, t)
        return seen if self._links is None else self._links(seen, t)

    def _slot_distance(self, x: np.ndarray) -> np.ndarray:
        d = x - self.observer.slot_goals(x)
        return np.sqrt(np.einsum("ij,ij->i", d, d))

    def _formation_errors(self, x: np.ndarray) -> np.ndarray:
        p = x - self.observer.offsets
        d = p - p.mean(axis=0)
        return np.sqrt(np.einsum("ij,ij->i", d, d))

    def _per_uav(self, began) -> list[tuple]:
        per = [[] for _ in range(self.n)]
        for ev in began:
            per[ev.a].append(ev)
            if ev.kind == "uav_uav":
                per[ev.b].append(ev)
        return [tuple(p) for p in per]

    def _start_recording(self) -> None:
        from .io.record import RerunRecorder

        e = self.episodes
        path = self.record if e == 0 else self.record.with_stem(f"{self.record.stem}-{e}")
        self._recorder = RerunRecorder(path)
        self._recorder.begin(self.scenario)
        self._tracker = tracker_for(self.scenario, keep_series=False)

    def _edges_at(self, t: float) -> np.ndarray:
        j = 0
        for i, (at, _) in enumerate(self._schedule):
            if at <= t:
                j = i
        return self._edges[j]

    def _log(self, k: int, t: float, state, u, adm, terms=None) -> None:
        """Sample k to the metrics and the recording, as ``testbed run`` logs it."""
        began = self._began
        flags = {"contact": int(bool(began) or self.world.open_contacts > 0)}
        if adm is not None:
            flags["heading_clamped"] = int(np.count_nonzero(adm.heading_clamped))
            flags["speed_clamped"] = int(np.count_nonzero(adm.speed_clamped))
        scalars = self._tracker.observe(k, t, state, None, flags)
        self._recorder.log_step(built(
            StepFrame, k=k, t=t, positions=state.positions, velocities=state.velocities, u=u,
            weight_on=None, d0=None, edges=self._edges_at(t),
            scalars={name: scalars[name] for name in RECORDED_SCALARS if name in scalars},
            contacts=tuple(began), owned=False, terms=terms))


def parallel_env(scenario, **options) -> SwarmEnv:
    """The PettingZoo ParallelEnv of ``scenario`` (a Scenario, a path or a bundled name).

    options: observe ("true": the exact states, :class:`Observer`; "received": what each
    UAV knows, :class:`ReceivedObserver`), k_uavs, k_obstacles, sensing_range [m] (the
    observation);
    reward (a dict of :class:`Reward` weights); terminate_on_contact (every agent is
    terminated at the end of a step in which a contact began); clip_actions (see the
    module); respond (False: contacts are counted, not resolved); record (a path: each
    episode's Rerun recording, the first there, the next ones as STEM-1.rrd, ...);
    compiled (the world's compiled loops, as ``simulate``); overrides (``--set``
    strings applied to the scenario)."""
    return SwarmEnv(scenario, **options)


def policy_controller(policy, *, k_uavs: int = K_UAVS, k_obstacles: int = K_OBSTACLES,
                      sensing_range: float = SENSING_RANGE, clip_actions: bool = True,
                      batched: bool = False, observe: str = "true"):
    """A controller factory (``factory(scenario, **params) -> controller(state, t)``,
    returning (N, 2) desired accelerations) that flies ``policy``: given the environment's
    observations, ``{"uav_0": obs, ...}``, it returns ``{"uav_0": (ax, ay), ...}``
    (``batched=True``: given the (N, size) array, it returns an (N, 2) array). The
    observation options (observe, k_uavs, k_obstacles, sensing_range) and clip_actions
    are the environment's (the factory's keyword
    parameters, ``[controller.params]``, override them), so a policy trained in
    :func:`parallel_env` sees what it saw there.

    In a module ``mypolicies.py``: ``factory = policy_controller(trained_policy)``, then in
    a scenario ``[controller] name = "mypolicies:factory"``."""
    def factory(scenario, *, k_uavs: int = k_uavs, k_obstacles: int = k_obstacles,
                sensing_range: float = sensing_range, clip_actions: bool = clip_actions,
                observe: str = observe):
        observer = make_observer(scenario, observe, k_uavs, k_obstacles, sensing_range)
        agents = agent_names(scenario.n_uavs)
        n = len(agents)
        bound = np.repeat(action_bounds(scenario), 2).reshape(-1, 2)
        clip = bool(clip_actions)

        def controller(state, t):
            obs = observer.of(state, t)
            if batched:
                u = np.array(policy(obs), dtype=float).reshape(n, 2)
            else:
                acts = policy(dict(zip(agents, obs)))
                u = np.array([acts[a] for a in agents], dtype=float).reshape(n, 2)
            if clip:
                np.clip(u, -bound, bound, out=u)
            return u

        return controller

    return factory
