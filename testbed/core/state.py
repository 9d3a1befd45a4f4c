"""Plain data that crosses module boundaries: frozen dataclasses of arrays.

Row per agent: positions ``(N, 2)`` in m, velocities ``(N, 2)`` in m/s, accelerations
``(N, 2)`` in m/s^2, time in s. Nothing here imports pymunk, rerun or matplotlib.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def built(cls, **values):
    """``cls(**values)`` for a frozen dataclass given every field: the same instance,
    without the generated ``__init__``'s ``object.__setattr__`` per field (for the objects
    made every control step)."""
    obj = object.__new__(cls)
    obj.__dict__.update(values)
    return obj


@dataclass(frozen=True)
class Obstacles:
    """The obstacles as they are at one instant (read-only arrays).

    centres: (M, 2) [m], where each is now (a moving one where the engine has moved it);
    radii: (M,) [m]; velocities: (M, 2) [m/s] over the control step from now (zero for the
    static ones). The loop hands every control step the same object while nothing moves, a
    new one when something did: a law may keep what it derived from them (a neighbour
    index) for as long as ``state.obstacles`` is the object it derived it from.
    """

    centres: np.ndarray
    radii: np.ndarray
    velocities: np.ndarray

    @classmethod
    def of(cls, centres, radii, velocities=None) -> "Obstacles":
        """Read-only float copies of the arrays (velocities default to zero)."""
        c = np.array(centres, dtype=float).reshape(-1, 2)
        r = np.array(radii, dtype=float).reshape(-1)
        v = (np.zeros_like(c) if velocities is None
             else np.array(velocities, dtype=float).reshape(-1, 2))
        for a in (c, r, v):
            a.flags.writeable = False
        return cls(c, r, v)


@dataclass(frozen=True)
class Received:
    """What each UAV knows of its neighbours: the last message it received on each
    directed link in force, one row per link (receiver i, sender j), sorted by receiver
    then sender.

    receiver, sender: (L,) int row indices; ptr: (N + 1,) int, the links of receiver i
    are rows ptr[i]:ptr[i + 1]. has: (L,) bool, a message is held (a link that has
    delivered nothing yet has none). positions (L, 2) [m], velocities (L, 2) [m/s]: the
    sender's state when it sent the held message (zero where none); age: (L,) [s], now
    minus its send time (inf where none); fresh: (L,) bool, the link delivered within its
    sending period plus the largest delay (not stale). linked: (D, 2) int, the
    undirected links (i < j) holding a message both ways (the graph of the consensus
    term's V, eq. (20)); the same array object while it holds.
    """

    receiver: np.ndarray
    sender: np.ndarray
    ptr: np.ndarray
    has: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    age: np.ndarray
    fresh: np.ndarray
    linked: np.ndarray | None = None


@dataclass(frozen=True)
class SwarmState:
    """The swarm, and the world it flies in as the loop knows it, at one instant.

    positions: (N, 2) [m]; velocities: (N, 2) [m/s], one row per UAV the controller flies.
    The world in force at that instant, as the loop gives it to every controller and
    safety filter (None in a state made without it, e.g. ``SwarmState(x, v)`` in a test:
    the bundled laws then take the obstacles and graph of the scenario they were built
    from):

    obstacles: :class:`Obstacles`, where they are now (moving ones included, and a disc per
    frozen UAV for a controller flying the UAVs left after a freeze).
    active: (N,) bool, the rows still in the graph (not lost, not frozen).
    edges: (E, 2) int, the links in force (topology switches and link events applied), in
    the rows' indices; the same array object while the graph holds.
    leader: the leader's row, None without one (or when it was lost).
    received: :class:`Received`, the neighbours' states as the links delivered them (a
    scenario with ``[comms]``); None: every UAV knows its neighbours' exact states now.
    """

    positions: np.ndarray
    velocities: np.ndarray
    obstacles: Obstacles | None = None
    active: np.ndarray | None = None
    edges: np.ndarray | None = None
    leader: int | None = None
    received: Received | None = None


@dataclass(frozen=True)
class ContactEvent:
    """One contact episode, from first touch to separation.

    kind: "uav_obstacle" (a = UAV index, b = obstacle index) or "uav_uav" (a < b, UAV
    indices). point: (x, y) [m] where it began; depth: penetration [m] at its deepest
    seen (>= 0). source: "engine" (Pymunk reported it) or "swept" (the swept audit found a
    touch the engine's discrete step missed). end_step: step of separation (None while
    the contact lasts or if the run ended in contact).
    """

    step: int
    time: float
    kind: str
    a: int
    b: int
    point: tuple[float, float]
    depth: float
    source: str = "engine"
    end_step: int | None = None

    def to_dict(self) -> dict:
        return {
            "step": self.step, "time": self.time, "kind": self.kind, "a": self.a,
            "b": self.b, "point": list(self.point), "depth": self.depth,
            "source": self.source, "end_step": self.end_step,
        }


@dataclass(frozen=True)
class StepFrame:
    """What the recorder receives after control step k (state at t = (k+1) dt... see sim).

    k: step index; t: sim time [s] of ``positions``/``velocities``.
    u: (N, 2) protocol acceleration [m/s^2] commanded this step (before limits).
    weight_on: (N,) bool, obstacle weight k2_i on (Remark 2).
    d0: (N,) influence distance [m] (eq. 7, before the clamp).
    edges: (E, 2) int, communication links in force.
    scalars: metric name -> value for this step (``formation_error`` [m], ...).
    contacts: contact episodes that began during this step.
    owned: positions, velocities and weight_on are arrays made for this frame that nobody
    writes afterwards (the recorder may keep them instead of copies).
    terms: control terms to record under ``world/terms/<name>`` (arrows at the UAVs), or None.
    """

    k: int
    t: float
    positions: np.ndarray
    velocities: np.ndarray
    u: np.ndarray
    weight_on: np.ndarray
    d0: np.ndarray
    edges: np.ndarray
    scalars: dict[str, float] = field(default_factory=dict)
    contacts: tuple[ContactEvent, ...] = ()
    owned: bool = False
    terms: dict[str, np.ndarray] | None = None  # name -> (N, 2) [m/s^2], recorded when given


@dataclass(frozen=True)
class StepColumns:
    """What the recorder receives for m consecutive control steps at once: the
    :class:`StepFrame` fields of steps k, k + 1, ..., k + m - 1 stacked along a first axis.

    k: the first step's index; t: (m,) sim times [s]; positions, velocities: (m, N, 2);
    weight_on: (m, N) bool; d0: (m, N) [m]; edges: (E, 2) int, the links in force for all
    m steps; scalars: metric name -> (m,) values. No contact began in any of these steps.
    owned: as :attr:`StepFrame.owned`, for every array here. terms: control term name ->
    (m, N, 2), as :attr:`StepFrame.terms`, or None.
    """

    k: int
    t: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    weight_on: np.ndarray
    d0: np.ndarray
    edges: np.ndarray
    scalars: dict[str, np.ndarray] = field(default_factory=dict)
    owned: bool = False
    terms: dict[str, np.ndarray] | None = None
