"""The links of a run with ``[comms]``: what each UAV knows of its neighbours at each step.

:class:`LinkView` turns the state with the world in force (its ``edges``: the links the
topology, its switches and the link events put in force) into the state a controller
gets: with ``received``, the last message each UAV holds from each neighbour
(:class:`testbed.core.state.Received`, from :class:`testbed.core.comms.Links`), and with
the links of a proximity topology as its ``edges``. It also keeps the links' series
(``comms_age_mean``, ``comms_stale``, ``comms_lambda2``), sends the stale links to the
recorder when they change, and gives the links' summary keys.

A scenario without ``[comms]``, or with a perfect one (no delay, no loss, every step, any
range), has no LinkView: its controllers get the exact states (``received`` None), bit
for bit as without the table.
"""

from __future__ import annotations

import numpy as np

from ..core.recorder import Recorder
from ..core.state import Received, SwarmState, built


def link_view(scenario, edge_sets, recorder: Recorder | None = None) -> "LinkView | None":
    """The run's :class:`LinkView`, or None when its links are exact and instant."""
    c = scenario.comms
    if c is None or (c.perfect and not scenario.topology.proximity):
        return None
    return LinkView(scenario, edge_sets, recorder)


class LinkView:
    """``view(state, t) -> state`` with what the links delivered up to step round(t / dt).

    edge_sets: every (E, 2) edge array the run may put in force (the schedule's), for the
    links' buffers. The links step once per control step: a second call at the same t
    gives the same state."""

    def __init__(self, scenario, edge_sets, recorder: Recorder | None = None):
        from ..core.comms import Links  # (compiled: loaded with the first run that has links)

        self.dt = scenario.dt
        self.proximity = scenario.topology.proximity
        self.links = Links(scenario.comms, scenario.n_uavs, scenario.dt, int(scenario.seed),
                           edge_sets, self.proximity)
        self.recorder = recorder
        self.series: dict[str, list[float]] = {"comms_age_mean": [], "comms_stale": [],
                                               "comms_lambda2": []}
        self._last = (None, None, None)  # (k, the state given, the state made)
        self._stale = None  # the stale links sent to the recorder last

    def __call__(self, state: SwarmState, t: float) -> SwarmState:
        k = int(round(t / self.dt))
        if self._last[0] == k and self._last[1] is state:
            return self._last[2]
        links = self.links
        got = links.step(k, state.positions, state.velocities, state.edges)
        seen = built(SwarmState, **{**state.__dict__, "received": got,
                                    "edges": links.edges if self.proximity else state.edges})
        if self._last[0] != k:
            self._sampled(k, t, state.positions, got)
        self._last = (k, state, seen)
        return seen

    def _sampled(self, k: int, t: float, x: np.ndarray, got: Received) -> None:
        """Step k's series values, and the stale links to the recorder when they changed."""
        for name, value in self.links.scalars().items():
            if name in self.series:
                self.series[name].append(float(value))
        rec = self.recorder
        if rec is None:
            return
        stale = _stale_pairs(got)
        if self._stale is None or not np.array_equal(stale, self._stale):
            self._stale = stale
            rec.log_links(k, t, x, stale)

    def summary(self) -> dict:
        return self.links.summary()

    def series_arrays(self, samples: int) -> dict[str, np.ndarray]:
        """The links' series over samples 0..samples - 1."""
        return {name: np.asarray(v[:samples], dtype=float) for name, v in self.series.items()}


def _stale_pairs(got: Received) -> np.ndarray:
    """The undirected links (i < j) in force with a direction not fresh, (S, 2)."""
    i, j, off = got.receiver, got.sender, ~got.fresh
    m = int(max(i.max(initial=0), j.max(initial=0))) + 1
    key = np.unique(np.minimum(i, j)[off] * m + np.maximum(i, j)[off])
    return np.stack([key // m, key % m], axis=1).astype(np.intp)
