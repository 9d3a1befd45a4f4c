"""The metrics with their compiled parts, and their running values carried over a
compiled chunk's samples.

:func:`make_tracker` gives a :class:`testbed.core.metrics.MetricsTracker` given the compiled spreads
and, for large swarms, the compiled grid searches (the same values as its numpy forms).

``kernels._observe_rows`` runs :meth:`testbed.core.metrics.MetricsTracker.observe`'s updates of
the running values (``metrics.RUNNING``) over rows of samples that a compiled chunk of
control steps computed (``metrics.SERIES`` order), by the same operations. The tracker
then takes the rows and the values (``MetricsTracker.take_rows``).
"""

from __future__ import annotations

import math

import numpy as np

from ..core.metrics import (ENERGY_FLOOR, ENERGY_RISE_TOL, RUNNING, SERIES, TIME_TOL,
                            MetricsTracker)
from . import kernels as _compiled

_CONTACT = SERIES.index("contact")
_NONE_AS_NAN = ("_form_ok_from", "goal_time", "t_leave")
_INTEGERS = ("avoid_samples", "_orbit_n", "energy_increases", "energy_rises_broken", "samples")


def make_tracker(scenario, keep_series: bool = True, compiled: bool | None = None) -> MetricsTracker:
    """The metrics of one run: with the compiled spreads where the kernels run (``compiled``
    None: when numba is installed) and, above 400 UAVs, the compiled grid searches."""
    if not _compiled.use(compiled):
        return MetricsTracker(scenario, keep_series=keep_series)
    pair_grid = _compiled.grid_pairs_kernel() if scenario.n_uavs > 400 else None
    near_grid = (_compiled.grid_near_kernel()
                 if pair_grid is not None and len(scenario.obstacle_radii) else None)
    return MetricsTracker(scenario, keep_series=keep_series, spread=_compiled.spread_kernel(),
                          pair_grid=pair_grid, near_grid=near_grid)


def _config(tracker) -> np.ndarray:
    """``_observe_rows``' cfg for this tracker (see its docstring)."""
    sc, inf = tracker.sc, math.inf
    target, settle, orbit = tracker.target, tracker.settle_time, tracker.orbit_after
    return np.array([
        sc.formation.tolerance, target is not None,
        sc.target.tolerance if target is not None else inf,
        settle is not None, settle - TIME_TOL if settle is not None else inf,
        orbit is not None, orbit - TIME_TOL if orbit is not None else inf,
        *(map(float, target) if target is not None else (0.0, 0.0)),
        ENERGY_FLOOR, ENERGY_RISE_TOL], dtype=float)


def running_after(tracker, rows: np.ndarray) -> dict:
    """The tracker's running values after the samples ``rows`` (m, len(SERIES)), and
    ``last``, the last of them as a dict, computed without changing the tracker: what
    ``MetricsTracker.take_rows`` takes."""
    st = np.array([math.nan if v is None else float(v) for v in tracker.running().values()])
    if tracker.v0_varies:  # a rotating v0 breaks V's assumptions on every step (observe)
        rows = rows.copy()
        rows[:, _CONTACT] = 1.0  # (a copy for the kernel only)
    _compiled.observe_rows_kernel()(rows, st, _config(tracker))
    back = dict(zip(RUNNING, st.tolist()))
    for name in _NONE_AS_NAN:
        if math.isnan(back[name]):
            back[name] = None
    for name in _INTEGERS:
        back[name] = int(back[name])
    back["_prev_weight"], back["_prev_clamped"] = (bool(back["_prev_weight"]),
                                                   bool(back["_prev_clamped"]))
    back["last"] = dict(zip(SERIES, rows[-1].tolist()))
    return back


def observe_rows(tracker, rows: np.ndarray) -> None:
    """Record samples whose values were computed elsewhere, as ``tracker.observe`` would
    have recorded them one by one (numba needed): :func:`running_after`, then
    ``tracker.take_rows``."""
    if len(rows):
        tracker.take_rows(rows, running_after(tracker, rows))
