"""A scenario as frozen dataclasses: the swarm, its formation, graph, target, obstacles,
events, the law's gains (:class:`testbed.control.paper.ProtocolParams`) and the controller.

Files use degrees for angles; these dataclasses hold radians (``max_turn_rate`` is rad/s).
Everything here is plain data (tuples of floats), so a scenario pickles and serialises
(:meth:`Scenario.to_dict`, the file format back); arrays are derived on demand by
properties. Scenarios are built from files by :mod:`testbed.spec.scenario`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from ..control.paper import V0, ProtocolParams
from ..core import events as events_mod

__all__ = ["Comms", "ControllerSpec", "Drop", "Formation", "Sensing", "Limits", "MetricsParams", "Obstacle", "Scenario",
           "Target", "Topology", "TopologySwitch", "UAVSpec", "UAV_KEYS"]

Vec2 = tuple[float, float]


@dataclass(frozen=True)
class UAVSpec:
    """One UAV. Units: m, m/s, kg, rad/s, m/s^2."""

    position: Vec2
    velocity: Vec2 = (0.0, 0.0)
    radius: float = 0.5
    mass: float = 1.0
    min_speed: float = 0.0
    max_speed: float = 15.0
    max_turn_rate: float | None = None  # rad/s; None = no heading limit
    hover_speed: float = 0.5
    max_accel: float | None = None

    def __repr__(self) -> str:
        """Each field with its unit; ``max_turn_rate`` in rad/s (held) and deg/s (the file's)."""
        parts = []
        for f in fields(self):
            v = getattr(self, f.name)
            text = f"{f.name}={v!r}" + (f" {_UAV_UNITS[f.name]}" if v is not None else "")
            if f.name == "max_turn_rate" and v is not None:
                text += f" ({math.degrees(v):.6g} deg/s in the file)"
            parts.append(text)
        return f"UAVSpec({', '.join(parts)})"


_UAV_UNITS = {"position": "m", "velocity": "m/s", "radius": "m", "mass": "kg",
              "min_speed": "m/s", "max_speed": "m/s", "max_turn_rate": "rad/s",
              "hover_speed": "m/s", "max_accel": "m/s^2"}


@dataclass(frozen=True)
class Formation:
    offsets: tuple[Vec2, ...]  # r_i [m], one per UAV
    leader: int | None = None
    tolerance: float = 0.5  # [m]


@dataclass(frozen=True)
class TopologySwitch:
    at: float  # [s]: this edge set is in force from `at` on
    edges: tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class Topology:
    edges: tuple[tuple[int, int], ...]
    allow_disconnected: bool = False
    proximity: bool = False  # ``topology = "proximity"``: the links are the pairs within
    # comms.range, changing as the swarm moves (edges and switches are then empty)
    switches: tuple[TopologySwitch, ...] = ()
    window: float | None = None  # [s] joint-connectivity window (None: the longest gap)
    disconnected_fraction: float = 0.5  # warn when disconnected longer than this of the run
    # the warnings of edges listed twice in one set (dropped; not part of the file format)
    duplicates: tuple[str, ...] = field(default=(), compare=False, repr=False)

    def edges_at(self, t: float) -> tuple[tuple[int, int], ...]:
        """The edge set in force at time t (the last switch with at <= t)."""
        current = self.edges
        for sw in self.switches:
            if sw.at <= t:
                current = sw.edges
            else:
                break
        return current


@dataclass(frozen=True)
class Drop:
    """How a link loses messages (``comms.drop``), drawn per directed link and send.

    model "bernoulli": each message is lost with probability ``p``. "gilbert": the
    Gilbert-Elliott channel, a two-state Markov chain per directed link stepped once per
    send (good -> bad with ``good_to_bad``, bad -> good with ``bad_to_good``), then a loss
    with ``loss_good`` or ``loss_bad`` in the state reached. "distance": lost with
    probability 1 - 2^(-(d / half_loss_range)^2) at the ends' distance d [m] when sent
    (half of them at ``half_loss_range``)."""

    model: str = "bernoulli"
    p: float = 0.0
    good_to_bad: float = 0.0
    bad_to_good: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0
    half_loss_range: float = math.inf  # [m]

    @property
    def lossless(self) -> bool:
        """No message can be lost (a chain that starts good and cannot lose in the states
        it can reach is lossless too)."""
        if self.model == "gilbert":
            return self.loss_good == 0.0 and (self.loss_bad == 0.0 or self.good_to_bad == 0.0)
        return (self.model == "bernoulli" and self.p == 0.0) or (
            self.model == "distance" and self.half_loss_range == math.inf)


@dataclass(frozen=True)
class Comms:
    """Optional ``[comms]`` table: what a link between two UAVs carries, and when.

    Each UAV sends its position and velocity ``rate`` times a second [Hz] (inf: every
    control step) to each neighbour in force; a message arrives after a delay [s] drawn
    per message uniformly in [delay_min, delay_max] (equal: fixed), unless ``drop`` loses
    it or the ends are farther apart than ``range`` [m] when it is sent. A receiver holds
    the newest message it has received from each neighbour."""

    delay_min: float = 0.0  # [s]
    delay_max: float = 0.0  # [s]
    drop: Drop = field(default_factory=Drop)
    rate: float = math.inf  # [Hz]
    range: float = math.inf  # [m]

    @property
    def perfect(self) -> bool:
        """No delay, no loss, every step, any range: the exact, instant exchange."""
        return (self.delay_max == 0.0 and self.drop.lossless and self.rate == math.inf
                and self.range == math.inf)


@dataclass(frozen=True)
class Sensing:
    """Optional ``[sensing]`` table: what each UAV's own sensors give its avoidance terms.

    range [m]: an obstacle (by its surface) or another UAV farther than this does not exist
    for the UAV; noise [m]: the standard deviation of a Gaussian error on each sensed
    relative position, drawn per pair and control step."""

    range: float = math.inf  # [m]
    noise: float = 0.0  # [m]

    @property
    def perfect(self) -> bool:
        return self.range == math.inf and self.noise == 0.0


@dataclass(frozen=True)
class Target:
    position: Vec2
    tolerance: float = 2.0


@dataclass(frozen=True)
class Obstacle:
    center: Vec2
    radius: float
    velocity: Vec2 | None = None  # [m/s]: a moving (kinematic) obstacle (testbed.core.events)
    path: tuple[Vec2, ...] = ()  # waypoints flown at |velocity| after the centre



@dataclass(frozen=True)
class MetricsParams:
    """Optional `[metrics]` table (project addition): windows for summary checks."""

    settle_time: float | None = None  # formation_error_max_after / speed_spread_max_after from here
    orbit_after: float | None = None  # centre_orbit_radius fitted over t >= this
    # the stall ("trapped") classifier of testbed.core.verdict: over two consecutive
    # windows of trap_window [s], the best distance to the slot improved by
    # < trap_progress [m], the later window inside the earlier's box grown by
    # trap_speed x trap_window [m], outside the target's tolerance
    trap_window: float = 10.0
    trap_speed: float = 0.2
    trap_progress: float = 0.5


@dataclass(frozen=True)
class ControllerSpec:
    """Optional `[controller]` table: the controller and safety filter a run flies.

    name: a bundled controller (``testbed.control.registry.CONTROLLERS``) or
    "package.module:factory"; filter: "none", a bundled filter
    (``testbed.control.registry.FILTERS``) or "package.module:factory"; params,
    filter_params: keyword arguments of their factories."""

    name: str = "paper"
    filter: str = "none"
    params: dict = field(default_factory=dict)
    filter_params: dict = field(default_factory=dict)

    @property
    def is_paper(self) -> bool:
        """The paper's own law, unfiltered."""
        return self.name == "paper" and self.filter == "none"


@dataclass(frozen=True)
class Scenario:
    name: str
    duration: float  # [s]
    dt: float  # control period [s]
    uavs: tuple[UAVSpec, ...]
    formation: Formation
    topology: Topology
    protocol: ProtocolParams = field(default_factory=ProtocolParams)
    target: Target | None = None
    obstacles: tuple[Obstacle, ...] = ()
    substeps: int | str = 1  # integer >= 1 or "auto"
    seed: int = 0
    jitter: float = 0.0  # [m]
    description: str = ""
    metrics: MetricsParams = field(default_factory=MetricsParams)
    controller: ControllerSpec = field(default_factory=ControllerSpec)
    source: str = ""  # file it came from ("" when built in code)
    events: tuple = ()  # testbed.core.events dataclasses, in order of `at`
    comms: Comms | None = None  # [comms]; None: the exact, instant exchange
    sensing: Sensing | None = None  # [sensing]; None: exact sensing at any range

    def to_dict(self) -> dict:
        """This scenario as a plain dict in file format (degrees, lists);
        ``parse_scenario(s.to_dict(), source=s.source) == s``."""
        return _scenario_to_dict(self)

    # ---- derived values (never stored)
    @property
    def n_uavs(self) -> int:
        return len(self.uavs)

    @property
    def n_steps(self) -> int:
        """Number of control steps K = round(duration / dt)."""
        return int(round(self.duration / self.dt))

    @property
    def positions0(self) -> np.ndarray:
        """(N, 2) initial positions [m], before jitter."""
        return np.array([u.position for u in self.uavs], dtype=float).reshape(-1, 2)

    @property
    def velocities0(self) -> np.ndarray:
        return np.array([u.velocity for u in self.uavs], dtype=float).reshape(-1, 2)

    @property
    def offsets(self) -> np.ndarray:
        return np.array(self.formation.offsets, dtype=float).reshape(-1, 2)

    @property
    def radii(self) -> np.ndarray:
        return np.array([u.radius for u in self.uavs], dtype=float)

    @property
    def masses(self) -> np.ndarray:
        return np.array([u.mass for u in self.uavs], dtype=float)

    @property
    def obstacle_centers(self) -> np.ndarray:
        return np.array([o.center for o in self.obstacles], dtype=float).reshape(-1, 2)

    @property
    def obstacle_radii(self) -> np.ndarray:
        return np.array([o.radius for o in self.obstacles], dtype=float)

    @property
    def resolved_substeps(self) -> int:
        """Substeps per control step; "auto" = smallest S with max_speed*dt/S <= r_min/4."""
        if self.substeps != "auto":
            return int(self.substeps)
        vmax = max(u.max_speed for u in self.uavs)
        rmin = min(u.radius for u in self.uavs)
        return max(1, math.ceil(vmax * self.dt / (0.25 * rmin) - 1e-12))


@dataclass(frozen=True)
class Limits:
    """Sizes refused before anything large is built; the CLI flags named in messages raise them."""

    max_uavs: int = 20_000
    max_steps: int = 20_000_000  # control steps, duration / dt
    max_obstacles: int = 100_000
    max_agent_steps: float = 5e10  # N * n_steps * substeps
    # the input itself, checked before it is parsed (testbed.spec.bounds; docs/limits.md)
    max_file_bytes: int = 2 << 20  # a scenario file's size [bytes]
    max_nesting: int = 32  # arrays / tables open at once
    max_key_segments: int = 32  # parts of one dotted key
    max_key_length: int = 256  # characters of one key (segment)
    max_number_digits: int = 100  # digits of one number
    max_coordinate: float = 1e9  # |coordinate| and lengths [m]: positions, centres, radii


# keys of [uav] and of every [[uavs]] entry besides position and velocity: UAVSpec fields
UAV_KEYS = tuple(f.name for f in fields(UAVSpec) if f.name not in ("position", "velocity"))


# ----------------------------------------------------------------------------- to_dict
def _degrees_exact(rad: float) -> float:
    """Degrees d with math.radians(d) == rad where one exists (so file round-trips are exact)."""
    d = math.degrees(rad)
    for toward in (math.inf, -math.inf):
        x = d
        for _ in range(4):
            if math.radians(x) == rad:
                return x
            x = math.nextafter(x, toward)
    return d


def _scenario_to_dict(s: Scenario) -> dict:
    """Scenario -> plain dict in file format (see Scenario.to_dict)."""

    def vec(v) -> list[float]:
        return [float(v[0]), float(v[1])]

    def file_value(key: str, v):
        return _degrees_exact(v) if key == "max_turn_rate" else v

    d = {"name": s.name}
    if s.description:
        d["description"] = s.description
    d |= {"duration": s.duration, "dt": s.dt, "substeps": s.substeps, "seed": s.seed,
          "jitter": s.jitter}
    common: dict = {}
    entries = [{"position": vec(u.position)} for u in s.uavs]
    for e, u in zip(entries, s.uavs, strict=True):
        if tuple(u.velocity) != (0.0, 0.0):
            e["velocity"] = vec(u.velocity)
    for key in UAV_KEYS:  # shared values go to [uav], differing ones to each entry
        values = [getattr(u, key) for u in s.uavs]
        if all(v == values[0] for v in values):
            if values and values[0] is not None:
                common[key] = file_value(key, values[0])
        else:
            for e, v in zip(entries, values, strict=True):
                if v is not None:
                    e[key] = file_value(key, v)
    d["uav"], d["uavs"] = common, entries

    f = s.formation
    d["formation"] = {"offsets": [vec(o) for o in f.offsets], "tolerance": f.tolerance}
    if f.leader is not None:
        d["formation"]["leader"] = f.leader
    d["topology"] = _topology_to_dict(s.topology)
    if s.target is not None:
        d["target"] = {"position": vec(s.target.position), "tolerance": s.target.tolerance}
    if s.obstacles:
        d["obstacles"] = [{"center": vec(o.center), "radius": o.radius} for o in s.obstacles]
        for o, e in zip(s.obstacles, d["obstacles"]):
            if o.velocity is not None:
                e["velocity"] = vec(o.velocity)
            if o.path:
                e["path"] = [vec(p) for p in o.path]
    if s.events:
        d["events"] = [events_mod.event_to_dict(e) for e in s.events]
    protocol = {}
    for fld in fields(ProtocolParams):
        v = getattr(s.protocol, fld.name)
        if isinstance(v, V0):
            v = {"speed": v.speed, "period": v.period} if v.rotating else vec(v.constant)
        if v is not None:
            protocol[fld.name] = v
    d["protocol"] = protocol
    metrics = {fld.name: getattr(s.metrics, fld.name) for fld in fields(MetricsParams)
               if getattr(s.metrics, fld.name) != fld.default}
    if metrics:
        d["metrics"] = metrics
    if s.comms is not None:
        d["comms"] = _comms_to_dict(s.comms)
    if s.sensing is not None:
        d["sensing"] = {k: getattr(s.sensing, k) for k in ("range", "noise")
                        if getattr(s.sensing, k) != getattr(Sensing, k)}
    if s.controller != ControllerSpec():
        c = s.controller
        d["controller"] = {"name": c.name, "filter": c.filter, "params": dict(c.params),
                           "filter_params": dict(c.filter_params)}
    return d



def _comms_to_dict(c: Comms) -> dict:
    """[comms] in file form: only the keys away from their defaults (``{}``: all defaults)."""
    d: dict = {}
    if c.delay_max != 0.0:
        d["delay"] = (c.delay_min if c.delay_min == c.delay_max
                      else {"min": c.delay_min, "max": c.delay_max})
    drop = c.drop
    if drop.model == "bernoulli" and drop != Drop():
        d["drop"] = drop.p
    elif drop.model == "gilbert":
        d["drop"] = {"model": "gilbert", "good_to_bad": drop.good_to_bad,
                     "bad_to_good": drop.bad_to_good, "loss_good": drop.loss_good,
                     "loss_bad": drop.loss_bad}
    elif drop.model == "distance":
        d["drop"] = {"model": "distance", "half_loss_range": drop.half_loss_range}
    for key in ("rate", "range"):
        if getattr(c, key) != math.inf:
            d[key] = getattr(c, key)
    return d


def _topology_to_dict(t: Topology) -> dict | str:
    """[topology] in file form; a proximity topology with no other key: "proximity" (a
    file's proximity topology always allows disconnection, so that is not written)."""
    if t.proximity:
        d = {"proximity": True}
    else:
        d = {"edges": [list(e) for e in t.edges], "allow_disconnected": t.allow_disconnected}
    if t.window is not None:
        d["window"] = t.window
    if t.disconnected_fraction != Topology.disconnected_fraction:
        d["disconnected_fraction"] = t.disconnected_fraction
    if t.switches:
        d["switch"] = [{"at": w.at, "edges": [list(e) for e in w.edges]} for w in t.switches]
    return "proximity" if d == {"proximity": True} else d
