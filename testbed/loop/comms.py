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

import math

import numpy as np

from ..core.graph import algebraic_connectivity
from ..core.recorder import Recorder
from ..core.state import SwarmState, built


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
        # the links' series: per name, pieces (a step's value, or a chunk's array) in order
        self.series: dict[str, list] = {"comms_age_mean": [], "comms_stale": [],
                                        "comms_lambda2": []}
        self._last = (None, None, None)  # (k, the state given, the state made)
        self._stale = None  # the stale links sent to the recorder last
        self.chunked = not self.proximity  # compiled chunks may step these links
        self._lambda2: dict[bytes, float] = {}  # the fresh pairs' flags -> lambda_2

    def __call__(self, state: SwarmState, t: float) -> SwarmState:
        k = int(round(t / self.dt))
        if self._last[0] == k and self._last[1] is state:
            return self._last[2]
        links = self.links
        got = links.step(k, state.positions, state.velocities, state.edges)
        seen = built(SwarmState, **{**state.__dict__, "received": got,
                                    "edges": links.edges if self.proximity else state.edges})
        if self._last[0] != k:
            self._sampled(k, t, state.positions)
        self._last = (k, state, seen)
        return seen

    def _sampled(self, k: int, t: float, x: np.ndarray) -> None:
        """Step k's series values, and the stale links to the recorder when they changed."""
        for name, value in self.links.scalars().items():
            if name in self.series:
                self.series[name].append(float(value))
        if self.recorder is not None:
            self._draw(k, t, x, self.links.stale_pairs)

    def take_rows(self, k0: int, rows: np.ndarray, xvs: np.ndarray) -> None:
        """The series and stale links of steps k0, k0 + 1, ... that a compiled chunk
        stepped (``fast.kernels._links_row``'s notes: [1, age sum, held count, stale
        count, links in force, then per pair 1 when fresh both ways]), positions xvs[j, 0]."""
        pairs, n, series = self.links.pairs, self.links.n, self.series
        fresh = rows[:, 5:5 + len(pairs)] != 0.0
        if len(pairs) <= 62:  # each step's set of fresh pairs as the bits of one integer
            codes = fresh @ (np.int64(1) << np.arange(len(pairs), dtype=np.int64))
            _, first, which = np.unique(codes, return_index=True, return_inverse=True)
        else:
            _, first, which = np.unique(fresh, axis=0, return_index=True,
                                        return_inverse=True)
        lam = np.empty(len(first))
        for q, j in enumerate(first):  # lambda_2 once per set of fresh pairs
            key = fresh[j].tobytes()
            if key not in self._lambda2:
                self._lambda2[key] = algebraic_connectivity(n, pairs[fresh[j]])
            lam[q] = self._lambda2[key]
        with np.errstate(invalid="ignore", divide="ignore"):
            series["comms_age_mean"].append(np.where(rows[:, 2] > 0, rows[:, 1] / rows[:, 2],
                                                     math.nan))
            series["comms_stale"].append(np.where(rows[:, 4] > 0, rows[:, 3] / rows[:, 4],
                                                  math.nan))
        series["comms_lambda2"].append(lam[which.reshape(-1)])
        if self.recorder is not None:
            for j in range(len(rows)):
                self._draw(k0 + j, (k0 + j) * self.dt, xvs[j, 0], pairs[~fresh[j]])

    def _draw(self, k: int, t: float, x: np.ndarray, stale: np.ndarray) -> None:
        """The stale links to the recorder when they changed."""
        if self._stale is None or not np.array_equal(stale, self._stale):
            self._stale = stale
            self.recorder.log_links(k, t, x, stale)

    def summary(self) -> dict:
        """The links' counts, ages and stale fractions (:meth:`Links.summary`), and the
        graph of the links fresh both ways over the run: its smallest lambda_2 and the
        fraction of the samples it was disconnected (lambda_2 <= 1e-9)."""
        lam = _joined(self.series["comms_lambda2"])
        return {**self.links.summary(),
                "comms.lambda2_min": float(lam.min()) if len(lam) else None,
                "comms.disconnected_fraction": (float(np.mean(lam <= 1e-9)) if len(lam)
                                                else None)}

    def series_arrays(self, samples: int) -> dict[str, np.ndarray]:
        """The links' series over samples 0..samples - 1."""
        return {name: _joined(v)[:samples] for name, v in self.series.items()}


def _joined(pieces: list) -> np.ndarray:
    """A series' pieces (floats and arrays, in order) as one float array."""
    if not pieces:
        return np.zeros(0)
    return np.concatenate([np.atleast_1d(np.asarray(p, dtype=float)) for p in pieces])
