"""The recorder interface: what the loop, the events and the verdict call on a recorder.

A recorder receives a run as it goes: ``begin`` before step 0, one :class:`StepFrame` per
sample (``log_step``) or, when it declares :attr:`Recorder.takes_columns`, samples of
steps in a row as one :class:`StepColumns` (``log_steps``), lines of text (warnings,
events, the verdict), scalars off the step timeline, and ``close`` after the last sample.
:class:`Recorder` has every method with a no-op default, so a recorder defines only what
it records and callers just call. ``testbed.io.record.RerunRecorder`` (the ``.rrd``
file and the viewer) and ``testbed.io.rundir.GuardedRecorder`` derive from it.

A recorder of one's own that does not derive from :class:`Recorder` is held to the four
methods the loop's contract names, ``begin``, ``log_step``, ``log_warning`` and
``close``: :func:`as_recorder` wraps it once, at the start of a run, in a
:class:`Recorder` that calls those four and no others.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .state import StepColumns, StepFrame


class Recorder:
    """A run's recorder, every method a no-op (see the module's text).

    takes_columns: whether ``log_steps`` takes the samples of steps in a row (the loop
    then gives it those, else one ``log_step`` per sample; the recording is the same).
    A subclass that defines ``log_steps`` takes columns; one that defines ``log_step``
    below the class that defines ``log_steps`` does not (it gets every sample through its
    own ``log_step``); a class may also set ``takes_columns`` itself.
    path: the file the recording is written to, or None.
    """

    takes_columns: bool = False
    path = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "takes_columns" in cls.__dict__:
            return
        if "log_steps" in cls.__dict__:
            cls.takes_columns = True
        elif "log_step" in cls.__dict__:
            cls.takes_columns = False

    def begin(self, scenario: Any) -> None:
        """Before step 0: the run's static part (``scenario``: the scenario flown)."""

    def log_step(self, frame: StepFrame) -> None:
        """Sample ``frame.k``: the state, the control, the metrics, the contacts begun."""

    def log_steps(self, steps: StepColumns) -> None:
        """Samples ``steps.k``, ``steps.k + 1``, ... at once (only when
        :attr:`takes_columns`; all or none of them taken)."""
        raise NotImplementedError(f"{type(self).__name__} does not take columns")

    def log_warning(self, text: str, k: int | None = None, t: float | None = None) -> None:
        """A warning line, at step k / time t [s] when given."""

    def log_event(self, k: int, t: float, text: str) -> None:
        """An event line at step k, time t [s] (a fault applied, the verdict)."""

    def set_active(self, active: np.ndarray, k: int, t: float) -> None:
        """From step k on only the UAVs with ``active`` (N,) bool still have bodies."""

    def log_obstacles(self, k: int, t: float, centres: np.ndarray, radii: np.ndarray) -> None:
        """Where the obstacles are at step k (moving obstacles): centres (M, 2), radii (M,) [m]."""

    def log_scalar(self, name: str, k: int, t: float, value: float) -> None:
        """``metrics/<name>`` = value at step k, time t [s], off the per-step samples."""

    def log_links(self, k: int, t: float, positions: np.ndarray, stale: np.ndarray) -> None:
        """From step k on (time t [s]), the links in force that are not delivering: stale
        (S, 2) int pairs of UAV rows, drawn between ``positions`` (N, 2) [m] (a run with
        [comms]: ``world/links`` draws those delivering); called when the set changes."""

    def log_series(self, name: str, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        """``metrics/<name>`` at steps k (m,), times t (m,) [s]: values (m,), at once."""

    def flush(self) -> None:
        """Send what is buffered."""

    def close(self) -> None:
        """After the last sample: everything sent; calling it again does nothing."""


class ForeignRecorder(Recorder):
    """A recorder that does not derive from :class:`Recorder` (``inner``), as one: its
    ``begin``, ``log_step``, ``log_warning`` and ``close`` are called, nothing else."""

    takes_columns = False

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def begin(self, scenario: Any) -> None:
        self.inner.begin(scenario)

    def log_step(self, frame: StepFrame) -> None:
        self.inner.log_step(frame)

    def log_warning(self, text: str, k: int | None = None, t: float | None = None) -> None:
        self.inner.log_warning(text, k, t)

    def close(self) -> None:
        self.inner.close()


def as_recorder(recorder: Any) -> Recorder | None:
    """``recorder`` as a :class:`Recorder` (a :class:`ForeignRecorder` around one that does
    not derive from it), or None."""
    if recorder is None or isinstance(recorder, Recorder):
        return recorder
    return ForeignRecorder(recorder)
