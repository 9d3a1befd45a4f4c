"""The controller contract: what a controller and a safety filter are, and how names find them.

A **controller** is made once per run by a factory and called once per control step::

    controller = factory(scenario, **params)        # params: [controller.params]
    u = controller(state, t)                        # state: SwarmState, t [s]

It returns the desired acceleration, either as an ``(N, 2)`` array [m/s^2] or as a
:class:`ControlOutput` (``u`` plus, optionally, its named ``terms`` and diagnostics).

A **safety filter** is made the same way (``filter_factory(scenario, **filter_params)``)
and called after the controller, before the heading-rate and speed limits of eq. (14)::

    u = safety_filter(state, t, u_nominal)          # the same return rule

Both are declared as :class:`Controller` and :class:`Filter` (``typing.Protocol``: any
callable of that form is one, a plain function included; nothing to derive from). Either
may also report summary keys of its own at the end of a run: a ``summary() -> dict``
method (:class:`Summarizes`), merged into the run's ``summary.json``.

Bundled controllers and filters have short names (:data:`testbed.control.CONTROLLERS`,
:data:`testbed.control.FILTERS`); any other factory is named ``"package.module:factory"``
and imported from ``sys.path``. A scenario file chooses them in ``[controller]``.

Pure numpy: nothing here imports pymunk, rerun, matplotlib or numba.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import math
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from ..core.spatial import ObstacleIndex
from ..core.state import Obstacles, SwarmState, built


@dataclass(frozen=True)
class MetricHints:
    """What a controller already knows that spares the metrics a search of their own.

    Optional, and only for speed: the metrics compute the same numbers without it. pair_i,
    pair_j, pair_d: the UAV pairs (i < j) within ``pair_horizon`` [m] and their distances,
    complete below it. obstacle_i, obstacle_surf: UAV index and surface distance |xi - c| - R
    [m] of every UAV-obstacle pair within the UAV's reach, complete below
    ``obstacle_horizon`` [m]. speeds: (N,) |zeta_i| of the state [m/s] with its extremes
    speed_min, speed_max; weight_count: the number of UAVs whose obstacle weight is on.
    min_pair_distance: the smallest distance of all UAV pairs, when the controller's list
    proves it. all_obstacle_i, all_obstacle_surf: the UAV-obstacle pairs evaluated, holding
    every pair with a surface distance <= obstacle_room (inf: every pair).
    obstacle_clearance, all_obstacle_clearance: min(surf - r_i) over those two lists, when
    computed. Every value is the one the metrics' brute force gives, bit for bit.
    """

    pair_i: np.ndarray
    pair_j: np.ndarray
    pair_d: np.ndarray
    obstacle_i: np.ndarray
    obstacle_surf: np.ndarray
    obstacle_horizon: float = 0.0
    pair_horizon: float = 0.0
    speeds: np.ndarray | None = None
    weight_count: int | None = None
    speed_min: float | None = None
    speed_max: float | None = None
    min_pair_distance: float | None = None
    all_obstacle_i: np.ndarray | None = None
    all_obstacle_surf: np.ndarray | None = None
    obstacle_room: float = math.inf
    obstacle_clearance: float | None = None
    all_obstacle_clearance: float | None = None


@dataclass(frozen=True)
class ControlOutput:
    """What a controller returns for one control step; only ``u`` is required.

    u: (N, 2) desired acceleration [m/s^2]. terms: name -> (N, 2) contributions (recorded
    under ``world/terms/<name>``; u is their sum when given). The paper-family diagnostics,
    None where a controller has no such notion (the metrics built on them are then left
    out of the summary): weight_on (N,) bool, the obstacle weight of Remark 2; d0 (N,) the
    influence distance of eq. (7) [m]; edges (E, 2) the links in force; energy, V of
    eq. (20); escaping (N,) bool, the escape rule active. hints: a :class:`MetricHints`
    (speed only).
    """

    u: np.ndarray
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    weight_on: np.ndarray | None = None
    d0: np.ndarray | None = None
    edges: np.ndarray | None = None
    energy: float | None = None
    escaping: np.ndarray | None = None
    hints: MetricHints | None = None


class Controller(Protocol):
    """A controller: the desired acceleration [m/s^2] at the state, time t [s], as an
    (N, 2) array or a :class:`ControlOutput`."""

    def __call__(self, state: SwarmState, t: float) -> np.ndarray | ControlOutput: ...


class Filter(Protocol):
    """A safety filter: the acceleration [m/s^2] that replaces ``u_nominal`` (N, 2), the
    controller's, at the state and time t [s], as an (N, 2) array or a :class:`ControlOutput`."""

    def __call__(self, state: SwarmState, t: float,
                 u_nominal: np.ndarray) -> np.ndarray | ControlOutput: ...


@runtime_checkable
class Summarizes(Protocol):
    """A controller or filter with summary keys of its own: ``summary()`` at the end of the
    run, a dict merged into the run's summary. Structural (``isinstance`` tells): a
    controller is any callable by the contract, so the optional method is declared here
    rather than by a base class the controller would have to derive from."""

    def summary(self) -> dict: ...


def as_output(value, n: int, what: str) -> ControlOutput:
    """A controller's or filter's return value as a :class:`ControlOutput` (an (N, 2) array
    becomes ``ControlOutput(u=array)``); a wrong shape is a ``ValueError`` naming ``what``."""
    if isinstance(value, ControlOutput):
        u = value.u
        out = value
    else:
        u = value
        out = None
    if not isinstance(u, np.ndarray) or u.shape != (n, 2) or u.dtype.kind != "f":
        kind = (f"array of shape {u.shape}" if isinstance(u, np.ndarray)
                else type(u).__name__)
        raise ValueError(f"{what} returned {kind}; expected a float ({n}, 2) array of "
                         f"accelerations or a ControlOutput")
    return out if out is not None else built(
        ControlOutput, u=u, terms={}, weight_on=None, d0=None, edges=None, energy=None,
        escaping=None, hints=None)


# ------------------------------------------------------------------------------ the world
class ObstacleSource:
    """The obstacles a law flies against at each call: those of the state
    (``state.obstacles``, :class:`testbed.core.state.Obstacles`), as an
    :class:`testbed.core.spatial.ObstacleIndex` made again only when the state carries
    another Obstacles object with other centres or radii; before any (a bare
    ``SwarmState(x, v)``), the scenario's at their start, ``centres`` (M, 2) [m] and
    ``radii`` (M,) [m].

    ``at(state)`` -> the index; :attr:`velocities` (M, 2) [m/s] of the obstacles seen last
    (None while every one is static)."""

    def __init__(self, centres, radii):
        self.index = ObstacleIndex(centres, radii)
        self.velocities: np.ndarray | None = None
        self._seen: Obstacles | None = None

    def at(self, state: SwarmState) -> ObstacleIndex:
        obs = state.obstacles
        if obs is None or obs is self._seen:
            return self.index
        self._seen = obs
        ix = self.index
        if not (obs.radii.shape == ix.radii.shape and np.array_equal(obs.centres, ix.centers)
                and np.array_equal(obs.radii, ix.radii)):
            self.index = ObstacleIndex(obs.centres, obs.radii)
        self.velocities = obs.velocities if obs.velocities.any() else None
        return self.index


class EdgeSchedule:
    """A topology's links in force at t (``topology.edges`` before its first switch, then
    each switch's from its ``at`` [s] on), as (E, 2) int arrays: the same array object
    while they hold. ``topology`` None: no links."""

    def __init__(self, topology):
        if topology is None:
            self._at, self._edges = [-math.inf], [np.empty((0, 2), dtype=np.intp)]
            return
        self._at = [-math.inf] + [w.at for w in topology.switches]
        self._edges = [np.array(e, dtype=np.intp).reshape(-1, 2)
                       for e in (topology.edges, *(w.edges for w in topology.switches))]
        for e in self._edges:
            e.flags.writeable = False

    def at(self, t: float) -> np.ndarray:
        j = 0
        while j + 1 < len(self._at) and self._at[j + 1] <= t:
            j += 1
        return self._edges[j]


def edge_key(edges) -> tuple:
    """An (E, 2) edge array as a hashable key (tuple of (a, b) pairs)."""
    return tuple(map(tuple, np.asarray(edges, dtype=np.intp).reshape(-1, 2).tolist()))


# ------------------------------------------------------------------------------ names
class ChoiceError(LookupError):
    """A controller or filter name that names nothing, or params its factory does not take:
    ``field`` is the scenario's dotted key, ``message`` the one-line reason."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field, self.message = field, message


def resolve(name: str, bundled: dict[str, Callable], field: str) -> Callable:
    """The factory a name stands for: a bundled name, or ``"package.module:factory"``."""
    if name in bundled:
        return bundled[name]
    if ":" not in name:
        near = difflib.get_close_matches(name, list(bundled), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ChoiceError(field, f"unknown name {name!r}{hint}; bundled: "
                         f"{', '.join(sorted(bundled))}, or 'package.module:factory'")
    module_name, _, attr = name.partition(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - any import failure is the user's input error
        raise ChoiceError(field, f"cannot import module {module_name!r} of {name!r}: "
                         f"{type(exc).__name__}: {exc}") from None
    try:
        factory = getattr(module, attr)
    except AttributeError:
        factory = None
    if not callable(factory):
        raise ChoiceError(field, f"module {module_name!r} has no callable {attr!r}")
    return factory


def check_params(factory: Callable, params: dict, field: str) -> None:
    """Every key of ``params`` is a keyword parameter of ``factory(scenario, ...)``."""
    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):
        return  # a builtin or C callable: its own call reports bad keywords
    ps = list(sig.parameters.values())
    if any(p.kind is p.VAR_KEYWORD for p in ps):
        return
    names = [p.name for p in ps[1:] if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    for key in params:
        if key not in names:
            near = difflib.get_close_matches(key, names, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            takes = ", ".join(names) if names else "no parameters"
            raise ChoiceError(f"{field}.{key}", f"unknown parameter{hint}; the factory takes "
                             f"{takes}")
