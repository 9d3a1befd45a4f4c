"""Rerun recording of a run: entity layout, blueprint, buffered columnar logging.

This is the only module of the package that imports ``rerun`` (rerun-sdk 0.41). The
simulator hands it plain arrays (:class:`testbed.core.state.StepFrame`); it never sees pymunk
or the control law.

Entity schema (stable; users script against it)
------------------------------------------------
Timelines: ``step`` (sequence, = ``StepFrame.k``) and ``sim_time`` (duration [s], =
``StepFrame.t``). Every temporal row carries both. Lengths in metres, world frame, y up.
Display labels are 1-based (``UAV1`` is index 0), like the paper; indices in data are
0-based.

=====================  ==========================  =========================================
entity                 archetype                   content
=====================  ==========================  =========================================
``world``              Transform3D (static)        ``scale = (1, -1, 1)``: Rerun's 2-D view
                                                   draws y down; this flips the *view* so the
                                                   picture is y up like the paper's figures.
                                                   Data below ``world/`` is untouched world
                                                   coordinates.
``world/uavs``         Points2D                    exactly one row per step: N positions in
                                                   UAV index order. Static: radii = body
                                                   radius, labels ``UAV1..UAVn``, colours
                                                   (leader orange, others blue).
``world/labels``       Points2D                    the same positions as ``world/uavs``,
                                                   with the labels shown (``world/uavs``'s
                                                   are hidden: its 10 s trails would draw
                                                   one label per trail point).
``world/velocity``     Arrows2D                    one row per step: origins = positions,
                                                   vectors = velocity x 1 s.
``world/links``        LineStrips2D                one row per step: the communication
                                                   links in force (``StepFrame.edges``) as
                                                   polylines, each pair of consecutive
                                                   points one link, every link once
                                                   (``edge_trails``); may be empty.
``world/links_stale``  LineStrips2D                a run with ``[comms]``: the links in
                                                   force delivering nothing fresh (red), a
                                                   row when that set changes; ``world/links``
                                                   then draws the links delivering both ways.
``world/influence``    Ellipses2D                  one row per step: circle of radius
                                                   ``d0_i`` around every UAV whose obstacle
                                                   weight is on; empty rows clear old ones.
``world/obstacles``    Points2D + Ellipses2D       static: filled disc and outline of the
                                                   true radius, labels ``obstacle1..``.
``world/target``       Points2D + Ellipses2D       static (only if the scenario has one):
                                                   point labelled ``target`` and the
                                                   tolerance circle.
``world/contacts``     Points2D                    rows only on steps where contact
                                                   episodes began: the contact points,
                                                   labelled e.g. ``UAV2-obstacle1``.
``log/contacts``       TextLog (level WARN)        one row per contact episode, e.g.
                                                   ``step 412 t=4.12 s uav_obstacle
                                                   UAV2-obstacle1 depth 0.013 m (engine)``.
``log/warnings``       TextLog (level WARN)        :meth:`RerunRecorder.log_warning`.
``metrics/<name>``     Scalars (+ static           one row per step for every key of the
                       SeriesLines name)           first frame's ``scalars``; a key missing
                                                   later is logged as NaN (a gap in the
                                                   plot). Keys that first appear later are
                                                   not recorded (one warning).
``/__properties``      recording properties        recording name = scenario name; property
                                                   ``scenario`` (n_uavs, dt, duration, ...).
=====================  ==========================  =========================================

The blueprint (stored in the file) is a horizontal split: a 2-D view of ``world/**``
(trails of the last 10 s on ``world/uavs``, every contact so far on ``world/contacts``)
and a column of time-series views of ``metrics/**`` above a text-log view of ``log/**``.

Buffering: :meth:`RerunRecorder.log_step` copies the frame's arrays (float32) into one
tuple and appends it to a list (one append, so an interrupt never leaves a step half
buffered); :meth:`RerunRecorder.log_steps` appends the m steps it is given as one block
(their arrays copied into the flush's staging rows in one assignment each); every
``flush_every`` steps, or sooner when the buffer holds ``flush_bytes`` of step data
(large swarms), the buffer goes out as one ``send_columns`` call per entity, with
per-step lengths as partitions. :meth:`RerunRecorder.close` flushes and
disconnects, which writes the file footer; it is idempotent, and safe after a
KeyboardInterrupt/SIGTERM anywhere in logging or flushing, or from inside a signal handler:
the file then holds every step buffered before, each exactly once (a flush's pending sends
are queued; each is sent and marked done with Python signal handlers held back).

Read back without a viewer with :func:`read_recording` and :func:`read_positions`.
"""

from __future__ import annotations

import _signal
import os
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Self

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from ..core.recorder import Recorder
from ..core.state import StepColumns, StepFrame
from .viewer import grpc_url as _grpc_url
from .viewer import rerun_executable

__all__ = ["ENTITIES", "NullRecorder", "RerunRecorder", "read_positions", "read_recording",
           "read_steps"]

# ----------------------------------------------------------------------------- schema
ENTITIES = {
    "uavs": "world/uavs",
    "labels": "world/labels",
    "velocity": "world/velocity",
    "links": "world/links",
    "stale_links": "world/links_stale",
    "influence": "world/influence",
    "obstacles": "world/obstacles",
    "target": "world/target",
    "contacts": "world/contacts",
    "contact_log": "log/contacts",
    "warnings": "log/warnings",
    "metrics": "metrics",
    "events": "log/events",
    "moving_obstacles": "world/moving_obstacles",
    "terms": "world/terms",
}
TRAIL_SECONDS = 10.0
DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"

# colours (tab10), RGBA
_BLUE = (31, 119, 180, 255)
_ORANGE = (255, 127, 14, 255)
_GREY = (127, 127, 127, 255)
_DARK = (70, 70, 70, 255)
_GREEN = (44, 160, 44, 255)
_RED = (214, 39, 40, 255)
_PURPLE = (148, 103, 189, 160)
_LINK = (140, 140, 140, 200)
_VEL = (23, 190, 207, 255)

# draw order (higher on top)
_Z_TARGET, _Z_OBST, _Z_INFL, _Z_LINKS, _Z_VEL, _Z_UAV, _Z_CONTACT = 5, 10, 15, 20, 25, 30, 40

# metrics grouped into one plot each (units alike); any other name gets the "other" plot
_METRIC_GROUPS = (
    ("errors [m, m/s]", ("formation_error", "velocity_error")),
    ("distances [m]", ("min_separation", "min_clearance", "goal_distance")),
    ("energy", ("energy",)),
)

# arrow types of the components built by hand below (taken from rerun, not hard-coded)
_VEC2_TYPE = rr.components.Position2DBatch(np.zeros((0, 2), dtype=np.float32)).as_arrow_array().type
_LINE_STRIP_TYPE = rr.components.LineStrip2DBatch([]).as_arrow_array().type


class _Arrow:
    """A ready arrow array posing as a component batch for ``rr.ComponentColumn``."""

    __slots__ = ("array",)

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _vec2(xy: np.ndarray) -> pa.Array:
    """(M, 2) -> arrow fixed_size_list<float32, 2> (zero-copy for contiguous float32)."""
    flat = np.ascontiguousarray(xy, dtype=np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), type=_VEC2_TYPE)


def _strips(points: np.ndarray, lengths: np.ndarray) -> pa.Array:
    """(P, 2) float32 points cut into strips of ``lengths`` points -> arrow LineStrip2D array.

    Built directly: rerun's own converter loops over strips in Python (~1 us a strip).
    """
    offsets = np.zeros(len(lengths) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    return pa.ListArray.from_arrays(pa.array(offsets), _vec2(points), type=_LINE_STRIP_TYPE)


def edge_trails(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cover every link once with few polylines: (UAV index sequence (P,), points per strip
    (T,)); consecutive indices within a strip are one link, and P = E + T.

    A walk starts from each UAV with an odd number of links left, in index order, and takes
    each UAV's links in edge order until it is stuck (at another odd UAV); what is left has
    only even degrees and is walked the same way into closed strips. Every link is one
    2-point strip's worth of data less: a 4-neighbour grid of 1,000 UAVs needs about 62
    strips and 2,000 points instead of 1,936 strips and 3,872 points. Deterministic; runs
    once per topology (a Python loop over links, not per step).
    """
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(e) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    adj: dict[int, list[tuple[int, int]]] = {}
    for idx, (a, b) in enumerate(e.tolist()):
        adj.setdefault(a, []).append((b, idx))
        adj.setdefault(b, []).append((a, idx))
    used = [False] * len(e)
    left = {v: len(nb) for v, nb in adj.items()}
    nxt = dict.fromkeys(adj, 0)
    order: list[int] = []
    lengths: list[int] = []

    def walk(v: int) -> None:
        start = len(order)
        order.append(v)
        while left[v]:
            nb = adj[v]
            k = nxt[v]
            while used[nb[k][1]]:
                k += 1
            w, idx = nb[k]
            nxt[v] = k + 1
            used[idx] = True
            left[v] -= 1
            left[w] -= 1
            order.append(w)
            v = w
        lengths.append(len(order) - start)

    verts = sorted(adj)
    for v in verts:
        if left[v] % 2:
            walk(v)
    for v in verts:
        while left[v]:
            walk(v)
    return np.array(order, dtype=np.int64), np.array(lengths, dtype=np.int64)


def _column(descriptor: Any, array: pa.Array, lengths: np.ndarray) -> rr.ComponentColumn:
    """One component column: ``array`` cut into consecutive rows of ``lengths`` instances."""
    offsets = np.zeros(len(lengths) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    return rr.ComponentColumn(descriptor, _Arrow(array), offsets=offsets)


def _nanos(seconds: np.ndarray) -> np.ndarray:
    """Seconds -> timedelta64[ns], rounded.

    rerun's own float conversion truncates: 2.05 s would become 2.049999999 s.
    """
    return np.round(seconds * 1e9).astype(np.int64).astype("timedelta64[ns]")


_UNSET = object()
_SCALARS = rr.Scalars.descriptor_scalars()
_Send = tuple[str, list, list]  # (entity path, index columns, component columns)


class _Job:
    """One pending ``send_columns`` call of a flush: ``build()`` returns its arguments."""

    __slots__ = ("build", "done")

    def __init__(self, build: Callable[[], _Send]) -> None:
        self.build = build
        self.done = False


# the signals of this platform among these (SIGHUP, SIGQUIT, ... are POSIX only)
_DEFERRED_SIGNALS = frozenset(
    sig for sig in (getattr(signal, name, None) for name in (
        "SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGALRM", "SIGUSR1", "SIGUSR2"))
    if sig is not None
)


# signal.signal and signal.getsignal without their enum conversions of every number (the
# same C functions, of the C module signal wraps; a flush swaps handlers around each of
# its sends)
_setsignal = _signal.signal
_getsignal = _signal.getsignal


class _DeferSignals:
    """Hold back Python-level signal handlers (SIGINT's KeyboardInterrupt, a SIGTERM handler)
    for the block; a signal that arrives meanwhile is handled right after it.

    Blocking the signal with ``pthread_sigmask`` is not enough: a process-directed signal
    is then delivered to one of rerun's threads and Python still raises in the main thread
    at its next bytecode. So the handlers themselves are swapped for a recorder.
    """

    __slots__ = ("pending", "saved")

    def __enter__(self) -> None:
        self.saved: dict[int, Any] = {}
        self.pending: list[int] = []
        if threading.current_thread() is not threading.main_thread():
            return  # handlers run in the main thread only: nothing can interrupt us here
        for sig in _DEFERRED_SIGNALS:
            handler = _getsignal(sig)
            if callable(handler):
                self.saved[sig] = handler
                _setsignal(sig, self._record)

    def _record(self, signum: int, frame: Any) -> None:
        self.pending.append(signum)

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self.saved.items():
            _setsignal(sig, handler)
        for sig in self.pending:
            self.saved[sig](sig, None)  # may raise (KeyboardInterrupt), now that we are done


def _float32(a: np.ndarray) -> np.ndarray:
    """a as float32 (itself when it is: owned frames' float64 rows are converted here, the
    others' were when logged; the same values either way)."""
    return a if a.dtype == np.float32 else a.astype(np.float32)


def _float32_rows(a: Any) -> np.ndarray:
    """np.array(a, dtype=np.float32).reshape(-1, 2): a fresh float32 copy of (N, 2) rows
    (astype for the usual float64 (N, 2) array, the same values)."""
    if type(a) is np.ndarray and a.ndim == 2 and a.shape[1] == 2:
        return a.astype(np.float32)
    return np.array(a, dtype=np.float32).reshape(-1, 2)


def _contact_label(kind: str, a: int, b: int) -> str:
    if kind == "uav_obstacle":
        return f"UAV{a + 1}-obstacle{b + 1}"
    if kind == "uav_uav":
        return f"UAV{a + 1}-UAV{b + 1}"
    return f"{kind} {a + 1}-{b + 1}"


class _Block(tuple):
    """m consecutive steps buffered at once (``log_steps``), laid out as ``log_step``'s
    tuple of one step with each field stacked: (ks (m,) int64, ts (m,) [s], positions
    (m N, 2), velocities (m N, 2), the links' trails (all m steps), weights (m N,) bool,
    d0 (m N,) float32, metric values (m, M) float64 (nan: not given), no contacts)."""

    __slots__ = ()


def _steps_in(buf: list[tuple]) -> int:
    """The number of steps of buffer entries ``buf`` (a step's tuple or a :class:`_Block`)."""
    return sum(len(b[0]) if type(b) is _Block else 1 for b in buf)


def _parts(buf: list[tuple], at: int) -> list[tuple[list[tuple], int]]:
    """buf cut into parts of ``at`` steps at most (a block cut where a part ends): (the
    part's entries, the number of steps before it)."""
    out: list[tuple[list[tuple], int]] = []
    part: list[tuple] = []
    room, done = at, 0
    for b in buf:
        while type(b) is _Block and len(b[0]) > room:
            r, n = room, len(b[2]) // len(b[0])  # (rows of a step: n UAVs)
            part.append(_Block((b[0][:r], b[1][:r], b[2][: r * n], b[3][: r * n], b[4],
                                b[5][: r * n], b[6][: r * n], b[7][:r], ())))
            b = _Block((b[0][r:], b[1][r:], b[2][r * n :], b[3][r * n :], b[4],
                        b[5][r * n :], b[6][r * n :], b[7][r:], ()))
            out.append((part, done))
            part, room, done = [], at, done + at
        part.append(b)
        room -= len(b[0]) if type(b) is _Block else 1
        if room == 0:
            out.append((part, done))
            part, room, done = [], at, done + at
    if part:
        out.append((part, done))
    return out


class _FlushColumns:
    """The columns of one flush of buffered steps ``buf`` (entries as ``log_step`` buffers
    a step: k, t, positions, velocities, links' trails, weights, d0, metric values,
    contacts; or as ``log_steps`` buffers m of them, a :class:`_Block`), one method per
    ``send_columns`` job; stage: (the staging arrays, the row of buf's first step) when
    every step of buf is staged there.

    The steps' indices, times and positions (shared by uavs, labels, velocity, links and
    influence) are gathered once, here, as are the index columns; every other column is
    built by its job when it is sent.
    """

    def __init__(self, buf: list[tuple], stage: tuple | None) -> None:
        self.buf = buf
        self.blocks = any(type(b) is _Block for b in buf)
        self.ks = self._per_step(0, np.int64, lambda b: b[0])
        self.m = m = len(self.ks)
        self.ts = _nanos(self._per_step(1, np.float64, lambda b: b[1]))
        self.n_pts = self._per_step(2, np.int64, lambda b: len(b[2]))
        self.first = np.zeros(m, dtype=np.int64)
        np.cumsum(self.n_pts[:-1], out=self.first[1:])
        self.rows = (None if stage is None
                     else tuple(a[stage[1] : stage[1] + m] for a in stage[0]))
        if self.rows is not None:  # the steps' rows as they are: (sum n, 2) float32 views
            self.pos = self.rows[0].reshape(-1, 2)
        else:
            self.pos = _float32(np.concatenate([b[2] for b in buf]))  # (sum n, 2)
        self.pos_arrow = _vec2(self.pos)
        self._index = _index(self.ks, self.ts)

    def _per_step(self, j: int, dtype: Any, one: Callable[[tuple], Any]) -> np.ndarray:
        """A value per step: ``one(b)`` of each step's tuple b; field j of a block holds
        its steps' (ks, ts), or its points (positions: n per step)."""
        buf = self.buf
        if not self.blocks:
            return np.fromiter(map(one, buf), dtype=dtype, count=len(buf))
        if j < 2:
            return np.concatenate([b[j] if type(b) is _Block else np.array([one(b)], dtype)
                                   for b in buf]).astype(dtype)
        return np.concatenate([np.full(len(b[0]), len(b[2]) // len(b[0]), dtype)
                               if type(b) is _Block else np.array([one(b)], dtype)
                               for b in buf])

    def index(self) -> list[rr.TimeColumn]:
        """The step and sim_time columns of every step of the flush."""
        return self._index

    def uavs(self) -> _Send:
        return (ENTITIES["uavs"], self.index(),
                [_column(rr.Points2D.descriptor_positions(), self.pos_arrow, self.n_pts)])

    def labels(self) -> _Send:  # the same positions, for the labels without trails
        return (ENTITIES["labels"], self.index(),
                [_column(rr.Points2D.descriptor_positions(), self.pos_arrow, self.n_pts)])

    def velocity(self) -> _Send:
        rows, buf = self.rows, self.buf
        vel = _vec2(rows[1].reshape(-1, 2) if rows is not None
                    else _float32(np.concatenate([b[3] for b in buf])))
        return (
            ENTITIES["velocity"],
            self.index(),
            [
                _column(rr.Arrows2D.descriptor_origins(), self.pos_arrow, self.n_pts),
                _column(rr.Arrows2D.descriptor_vectors(), vel, self.n_pts),
            ],
        )

    def links(self) -> _Send:
        """Each step's strips: the trail's UAV positions, an (x, y) pair moved as one
        8-byte item: (sum P,) int64 -> (sum P, 2) float32."""
        buf, m, n_pts = self.buf, self.m, self.n_pts
        xy = self.pos.view(np.int64).reshape(-1)
        l0 = buf[0][4]
        if all(b[4] is l0 for b in buf) and bool(np.all(n_pts == n_pts[0])):
            # one topology and swarm size throughout: one gather for all the steps
            n_strips = np.full(m, len(l0[1]), dtype=np.int64)
            ends = np.take(xy.reshape(m, int(n_pts[0])), l0[0], axis=1).reshape(-1)
            lengths = np.tile(l0[1], m)
        else:
            n_strips = np.concatenate([np.full(self._steps(b), len(b[4][1]), np.int64)
                                       for b in buf])
            ends = self._trail_ends(xy)
            lengths = np.concatenate([np.tile(b[4][1], self._steps(b)) for b in buf])
        points = ends.view(np.float32).reshape(-1, 2)
        return (
            ENTITIES["links"],
            self.index(),
            [_column(rr.LineStrips2D.descriptor_strips(), _strips(points, lengths), n_strips)],
        )

    def _trail_ends(self, xy: np.ndarray) -> np.ndarray:
        """The trails' points step by step (topologies or swarm sizes that differ within
        the flush), as (sum P,) int64 (x, y) pairs."""
        first, n_pts = self.first, self.n_pts
        orders = [b[4][0] for b in self.buf for _ in range(self._steps(b))]  # one a step
        ends = np.empty(sum(map(len, orders)), dtype=np.int64)
        row = 0
        for i, order in enumerate(orders):
            if len(order):
                start = first[i]
                np.take(xy[start : start + n_pts[i]], order, out=ends[row : row + len(order)])
                row += len(order)
        return ends

    @staticmethod
    def _steps(b: tuple) -> int:
        return len(b[0]) if type(b) is _Block else 1

    def influence(self) -> _Send:
        rows, buf, m = self.rows, self.buf, self.m
        if rows is not None:
            mask = rows[2].reshape(-1)
            d0 = rows[3].reshape(-1)[mask]
        else:
            mask = np.concatenate([b[5] for b in buf])
            d0 = np.concatenate([b[6] for b in buf])[mask]
        counts = np.add.reduceat(mask, self.first) if len(mask) else np.zeros(m, dtype=np.int64)
        counts[self.n_pts == 0] = 0
        return (
            ENTITIES["influence"],
            self.index(),
            [
                _column(rr.Ellipses2D.descriptor_centers(), _vec2(self.pos[mask]), counts),
                _column(
                    rr.Ellipses2D.descriptor_half_sizes(),
                    _vec2(np.stack([d0, d0], axis=1)),
                    counts,
                ),
            ],
        )

    def metrics(self, names: tuple[str, ...]) -> list[Callable[[], _Send]]:
        """One job per metric name: ``metrics/<name>``, one scalar a step (None: nan)."""
        if not names:
            return []
        m = self.m
        if self.blocks:
            vals = np.concatenate([b[7] if type(b) is _Block else np.array(
                [b[7]], dtype=np.float64).reshape(1, len(names)) for b in self.buf])
        else:
            vals = np.array([b[7] for b in self.buf], dtype=np.float64).reshape(m, len(names))
        ones = np.ones(m, dtype=np.int64)  # one scalar a step (rr.Scalars.columns' rows)
        jobs: list[Callable[[], _Send]] = []
        for j, name in enumerate(names):

            def metric(j: int = j, name: str = name) -> _Send:
                return (
                    f"{ENTITIES['metrics']}/{name}",
                    self.index(),
                    [_column(_SCALARS, pa.array(np.ascontiguousarray(vals[:, j])), ones)],
                )

            jobs.append(metric)
        return jobs

    def contacts(self) -> list[Callable[[], _Send]]:
        """The jobs of ``world/contacts`` and ``log/contacts`` (none when no contact
        episode began in the flush's steps)."""
        with_contacts = [b for b in self.buf if b[8]]
        if not with_contacts:
            return []

        def contacts() -> _Send:
            ck = np.array([b[0] for b in with_contacts], dtype=np.int64)
            ct = _nanos(np.array([b[1] for b in with_contacts], dtype=np.float64))
            counts = np.array([len(b[8]) for b in with_contacts], dtype=np.int64)
            evs = [c for b in with_contacts for c in b[8]]
            pts = np.array([c.point for c in evs], dtype=np.float32).reshape(-1, 2)
            labels = [_contact_label(c.kind, c.a, c.b) for c in evs]
            return (
                ENTITIES["contacts"],
                _index(ck, ct),
                rr.Points2D.columns(positions=pts, labels=labels).partition(counts),
            )

        def contact_log() -> _Send:
            ck = np.array([b[0] for b in with_contacts for _ in b[8]], dtype=np.int64)
            ct = _nanos(np.array([b[1] for b in with_contacts for _ in b[8]], dtype=np.float64))
            texts = [
                f"step {c.step} t={c.time:.2f} s {c.kind} {_contact_label(c.kind, c.a, c.b)} "
                f"depth {c.depth:.3f} m ({c.source})"
                for b in with_contacts
                for c in b[8]
            ]
            return (
                ENTITIES["contact_log"],
                _index(ck, ct),
                rr.TextLog.columns(text=texts, level=["WARN"] * len(texts)),
            )

        return [contacts, contact_log]


def _index(k: np.ndarray, t: np.ndarray) -> list[rr.TimeColumn]:
    """The two timelines' columns: steps k and sim times t (timedelta64[ns])."""
    return [rr.TimeColumn("step", sequence=k), rr.TimeColumn("sim_time", duration=t)]


# ----------------------------------------------------------------------------- recorder
class RerunRecorder(Recorder):
    """Writes a run to an ``.rrd`` file and/or a live viewer, in the schema above.

    path: ``.rrd`` file to write (parent directories are created), or None.
    spawn: start a local viewer (default port 9876) and stream to it.
    connect: stream to a running viewer: ``host:port`` or ``rerun+http://host:port/proxy``.
    ``path``, ``spawn`` and ``connect`` combine (one sink each); at least one is needed.
    flush_every: steps buffered between ``send_columns`` flushes, at most (default 2,000:
    each flush costs a fixed ~0.4 ms per entity, ~3 us a step for a small swarm at this
    default; a live viewer gets a flush every ~0.2-0.5 s of wall time in Case 2).
    flush_bytes: bytes of step data buffered between flushes, at most (default 8 MiB):
    for large swarms it flushes sooner than ``flush_every`` (N = 1,000: every ~220 steps,
    N = 10,000: every ~22),
    so the buffer's memory is bounded whatever N, and Rerun's writer threads encode one
    flush while the run goes on.
    strict: ``rr.set_strict_mode(True)``. Rerun's strict mode is *process-global*: bad data
    then raises instead of warning, for every recording in the process. It stays on.
    """

    def __init__(
        self,
        path: str | os.PathLike | None,
        *,
        spawn: bool = False,
        connect: str | None = None,
        flush_every: int = 2000,
        flush_bytes: int = 8 << 20,
        strict: bool = False,
        application_id: str = "testbed",
    ) -> None:
        if flush_every < 1:
            raise ValueError(f"flush_every must be >= 1, got {flush_every}")
        if flush_bytes < 1:
            raise ValueError(f"flush_bytes must be >= 1, got {flush_bytes}")
        if path is None and not spawn and not connect:
            raise ValueError(
                "RerunRecorder needs a path, spawn=True or connect=ADDR (or use NullRecorder)"
            )
        if strict:
            rr.set_strict_mode(True)
        self.path = None if path is None else Path(path)
        self.flush_every = int(flush_every)
        self.flush_bytes = int(flush_bytes)
        self._flush_at = self.flush_every  # steps per flush for this swarm and topology
        self._owned = False  # whether an owned frame (float64 rows kept) was logged
        self._rec = rr.RecordingStream(application_id)
        self._closed = False
        self._disconnected = False

        urls: list[str] = []
        if spawn:
            rr.spawn(connect=False, recording=self._rec, executable_path=rerun_executable())
            urls.append(DEFAULT_GRPC_URL)
        if connect:
            url = _grpc_url(connect)
            if url not in urls:
                urls.append(url)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path is not None and not urls:
            self._rec.save(self.path)
        else:
            sinks: list[Any] = [rr.GrpcSink(u) for u in urls]
            if self.path is not None:
                sinks.append(rr.FileSink(self.path))
            self._rec.set_sinks(*sinks)

        # per-run layout, fixed by begin() / the first frame
        self._n: int | None = None
        self._dt: float | None = None
        self._metric_names: tuple[str, ...] | None = None
        self._metric_set: frozenset[str] = frozenset()
        self._ignored_metrics: set[str] = set()
        # buffer: one tuple per step; pending send jobs of an interrupted flush
        self._buf: list[tuple] = []
        # the buffer's first steps' rows, float32 and stacked as a flush sends them
        # (positions, velocities, weights, d0: (flush_at, N, ...) each), so that a flush
        # takes them as they are: _staged steps are there, each buffered step's arrays
        # being its rows' views; handed to the flush's jobs with the buffer
        self._stage: tuple[np.ndarray, ...] | None = None
        self._staged = 0
        self._buffered = 0  # steps in _buf
        self._jobs: list[_Job] = []
        self._edges_src: Any = _UNSET  # (None is a frame's 'no links')
        self._terms: tuple = ()  # staged terms: (names, steps, times, origins, vectors)
        self._links: tuple[np.ndarray, np.ndarray] = edge_trails(np.zeros((0, 2)))
        self.steps_logged = 0
        self._scenario: Any = None  # (begin)
        self._active: np.ndarray | None = None  # the UAVs drawn (set_active); None: all

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ static part
    def begin(self, scenario: Any) -> None:
        """Static entities, blueprint and recording properties for ``scenario``."""
        if self._closed:
            return
        self._n = scenario.n_uavs
        self._dt = float(scenario.dt)
        self._send_properties(scenario)
        self._rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        self._scenario = scenario
        self._active = None  # UAVs drawn (set_active); None: all
        self._log_uav_styles(scenario)
        self._log_step_styles()
        self._log_still_obstacles(scenario)
        self._log_target(scenario)
        self._rec.send_blueprint(self._blueprint(scenario))

    def _send_properties(self, scenario: Any) -> None:
        """The recording's name and its ``scenario`` property (n_uavs, dt, duration, ...)."""
        self._rec.send_recording_name(scenario.name)
        props: dict[str, Any] = {
            "name": scenario.name,
            "n_uavs": scenario.n_uavs,
            "n_obstacles": len(scenario.obstacles),
            "dt": float(scenario.dt),
            "duration": float(scenario.duration),
            "n_steps": int(scenario.n_steps),
            "substeps": str(scenario.substeps),
            "seed": int(scenario.seed),
        }
        leader = scenario.formation.leader
        if leader is not None:
            props["leader"] = int(leader)
        if scenario.description:
            props["description"] = scenario.description
        if scenario.source:
            props["source"] = str(scenario.source)
        self._rec.send_property("scenario", rr.AnyValues(**props))

    def _log_uav_styles(self, scenario: Any) -> None:
        """``world/uavs`` and ``world/labels``' styles: static, or temporal from step 0 when
        an event can change the UAVs drawn (set_active)."""
        n = scenario.n_uavs
        leaving = any(e.kind in ("uav_lost", "leader_lost") for e in scenario.events)
        if leaving:
            self._log_uav_style(np.ones(n, dtype=bool), 0, 0.0)
        else:
            uavs, labels = self._uav_style(np.ones(n, dtype=bool))
            self._rec.log(ENTITIES["uavs"], uavs, static=True)
            self._rec.log(ENTITIES["labels"], labels, static=True)

    def _log_step_styles(self) -> None:
        """The static styles of the entities with a row per step (velocity, links,
        influence) and of the contacts."""
        rec = self._rec
        rec.log(
            ENTITIES["velocity"],
            rr.Arrows2D.from_fields(
                colors=[_VEL], radii=rr.components.Radius.ui_points(1.0), draw_order=_Z_VEL
            ),
            static=True,
        )
        rec.log(
            ENTITIES["links"],
            rr.LineStrips2D.from_fields(
                colors=[_LINK], radii=rr.components.Radius.ui_points(0.75), draw_order=_Z_LINKS
            ),
            static=True,
        )
        rec.log(
            ENTITIES["influence"],
            rr.Ellipses2D.from_fields(
                colors=[_PURPLE],
                line_radii=rr.components.Radius.ui_points(0.75),
                draw_order=_Z_INFL,
            ),
            static=True,
        )
        rec.log(
            ENTITIES["contacts"],
            rr.Points2D.from_fields(
                colors=[_RED], radii=rr.components.Radius.ui_points(5.0), draw_order=_Z_CONTACT
            ),
            static=True,
        )

    def _log_still_obstacles(self, scenario: Any) -> None:
        """``world/obstacles``: the obstacles that do not move, static (the moving ones are
        logged per step: log_obstacles)."""
        still = [j for j, o in enumerate(scenario.obstacles) if o.velocity is None]
        if not still:
            return
        c = scenario.obstacle_centers[still].astype(np.float32)
        r = scenario.obstacle_radii[still].astype(np.float32)
        labels = [f"obstacle{j + 1}" for j in still]
        self._rec.log(
            ENTITIES["obstacles"],
            rr.Points2D(c, radii=r, colors=[_GREY], labels=labels, draw_order=_Z_OBST),
            rr.Ellipses2D(
                centers=c,
                half_sizes=np.stack([r, r], axis=1),
                colors=[_DARK],
                line_radii=rr.components.Radius.ui_points(1.5),
                draw_order=_Z_OBST + 1,
            ),
            static=True,
        )

    def _log_target(self, scenario: Any) -> None:
        """``world/target``: the target's point and tolerance circle, static (if any)."""
        if scenario.target is None:
            return
        p = np.array([scenario.target.position], dtype=np.float32)
        tol = float(scenario.target.tolerance)
        self._rec.log(
            ENTITIES["target"],
            rr.Points2D(
                p,
                radii=rr.components.Radius.ui_points(6.0),
                colors=[_GREEN],
                labels=["target"],
                draw_order=_Z_TARGET + 1,
            ),
            rr.Ellipses2D(
                centers=p,
                half_sizes=[[tol, tol]],
                colors=[_GREEN],
                line_radii=rr.components.Radius.ui_points(1.0),
                draw_order=_Z_TARGET,
            ),
            static=True,
        )

    def _blueprint(self, scenario: Any) -> rrb.Blueprint:
        dt = self._dt or 0.01
        trail = rrb.VisibleTimeRanges(
            [
                rrb.VisibleTimeRange(
                    "sim_time",
                    start=rrb.TimeRangeBoundary.cursor_relative(seconds=-TRAIL_SECONDS),
                    end=rrb.TimeRangeBoundary.cursor_relative(),
                ),
                rrb.VisibleTimeRange(
                    "step",
                    start=rrb.TimeRangeBoundary.cursor_relative(
                        seq=-max(1, round(TRAIL_SECONDS / dt))
                    ),
                    end=rrb.TimeRangeBoundary.cursor_relative(),
                ),
            ]
        )
        so_far = rrb.VisibleTimeRanges(
            [
                rrb.VisibleTimeRange(
                    tl,
                    start=rrb.TimeRangeBoundary.infinite(),
                    end=rrb.TimeRangeBoundary.cursor_relative(),
                )
                for tl in ("sim_time", "step")
            ]
        )
        # 2-D bounds around everything known up front (view space is y-flipped, see `world`)
        lo = scenario.positions0.min(axis=0) - 1.0
        hi = scenario.positions0.max(axis=0) + 1.0
        if scenario.obstacles:
            c, r = scenario.obstacle_centers, scenario.obstacle_radii[:, None]
            lo, hi = np.minimum(lo, (c - r).min(axis=0)), np.maximum(hi, (c + r).max(axis=0))
        if scenario.target is not None:
            t = np.asarray(scenario.target.position, dtype=float)
            tol = scenario.target.tolerance
            lo, hi = np.minimum(lo, t - tol), np.maximum(hi, t + tol)
            # the formation's slots there, where the UAVs end with their labels
            slots = t + scenario.offsets
            lo, hi = np.minimum(lo, slots.min(axis=0)), np.maximum(hi, slots.max(axis=0))
        # room for the labels (drawn beside their points) at the edges
        pad = 0.08 * float(np.max(hi - lo)) + 5.0
        lo, hi = lo - pad, hi + pad
        world = rrb.Spatial2DView(
            name="world",
            origin="/",
            contents="/world/**",
            visual_bounds=rrb.VisualBounds2D(x_range=[lo[0], hi[0]], y_range=[-hi[1], -lo[1]]),
            overrides={ENTITIES["uavs"]: trail, ENTITIES["contacts"]: so_far},
        )
        grouped: list[str] = []
        plots = []
        for title, names in _METRIC_GROUPS:
            plots.append(
                rrb.TimeSeriesView(
                    name=title, origin="/metrics", contents=[f"/metrics/{m}" for m in names]
                )
            )
            grouped += names
        # one rule per entry: a single newline-joined string showed nothing
        other = ["+ /metrics/**", *(f"- /metrics/{m}" for m in grouped)]
        plots.append(rrb.TimeSeriesView(name="other metrics", origin="/metrics", contents=other))
        right = rrb.Vertical(
            *plots, rrb.TextLogView(name="log", origin="/log"), row_shares=[2, 2, 1, 1, 1]
        )
        return rrb.Blueprint(
            rrb.Horizontal(world, right, column_shares=[3, 2]), collapse_panels=False
        )

    # ------------------------------------------------------------------ events
    def _uav_style(self, active: np.ndarray):
        """The styles of the UAVs drawn: ``world/uavs`` (their trails' points carry no
        visible label, which would smear into a band) and ``world/labels`` (the labels at
        the current positions only)."""
        sc = self._scenario
        idx = np.flatnonzero(active)
        colors = np.tile(np.array(_BLUE, dtype=np.uint8), (len(idx), 1))
        leader = sc.formation.leader
        if leader is not None and leader in idx:
            colors[int(np.flatnonzero(idx == leader)[0])] = _ORANGE
        labels = [f"UAV{i + 1}" for i in idx.tolist()]
        return (rr.Points2D.from_fields(radii=sc.radii[idx].astype(np.float32), colors=colors,
                                        labels=labels, show_labels=False, draw_order=_Z_UAV),
                rr.Points2D.from_fields(radii=rr.components.Radius.ui_points(1.0),
                                        colors=colors, labels=labels, show_labels=True,
                                        draw_order=_Z_UAV + 1))

    def _at(self, k: int, t: float) -> None:
        rec = self._rec
        rec.reset_time()
        rec.set_time("step", sequence=int(k))
        rec.set_time("sim_time", duration=_nanos(np.array([float(t)]))[0])

    def _log_uav_style(self, active: np.ndarray, k: int, t: float) -> None:
        self._at(k, t)
        uavs, labels = self._uav_style(active)
        self._rec.log(ENTITIES["uavs"], uavs)
        self._rec.log(ENTITIES["labels"], labels)
        self._rec.reset_time()

    def log_event(self, k: int, t: float, text: str) -> None:
        """A line at ``log/events`` at step k (an event applied: testbed.core.events)."""
        if self._closed:
            return
        self._at(k, t)
        self._rec.log(ENTITIES["events"], rr.TextLog(str(text), level=rr.TextLogLevel.INFO))
        self._rec.reset_time()

    def set_active(self, active: np.ndarray, k: int, t: float) -> None:
        """From step k on only the UAVs ``active`` (N,) bool are drawn (a lost UAV's body
        is gone): ``world/uavs`` and the per-UAV entities drop the others' rows; the links
        are re-indexed to the rows drawn."""
        if self._closed:
            return
        self.flush()  # the steps before keep every row
        self._active = np.asarray(active, dtype=bool).copy()
        self._remap = np.cumsum(self._active) - 1
        self._edges_in = self._edges_out = None
        self._log_uav_style(self._active, k, t)

    def log_obstacles(self, k: int, t: float, centres: np.ndarray, radii: np.ndarray) -> None:
        """Moving obstacles where they are at step k (``world/moving_obstacles``)."""
        if self._closed:
            return
        c, r = np.asarray(centres, np.float32), np.asarray(radii, np.float32)
        self._at(k, t)
        self._rec.log(ENTITIES["moving_obstacles"],
                      rr.Points2D(c, radii=r, colors=[_GREY], draw_order=_Z_OBST),
                      rr.Ellipses2D(centers=c, half_sizes=np.stack([r, r], axis=1),
                                    colors=[_DARK], draw_order=_Z_OBST + 1,
                                    line_radii=rr.components.Radius.ui_points(1.5)))
        self._rec.reset_time()

    def log_scalar(self, name: str, k: int, t: float, value: float) -> None:
        """One value of ``metrics/<name>`` at step k (sent at once)."""
        if self._closed:
            return
        self._at(k, t)
        self._rec.log(f"{ENTITIES['metrics']}/{name}", rr.Scalars(float(value)))
        self._rec.reset_time()

    def log_series(self, name: str, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        """``metrics/<name>`` at steps k, times t [s] (m,): values (m,), sent as columns."""
        if self._closed or not len(k):
            return
        self._rec.send_columns(f"{ENTITIES['metrics']}/{name}", indexes=_index(
            np.asarray(k), _nanos(np.asarray(t, dtype=float))), columns=rr.Scalars.columns(
            scalars=np.asarray(values, dtype=float)))

    def log_links(self, k: int, t: float, positions: np.ndarray, stale: np.ndarray) -> None:
        """``world/links_stale`` from step k on: the links in force delivering nothing
        fresh, red, between the UAVs' positions of step k (sent at once)."""
        if self._closed:
            return
        self._at(k, t)
        e = np.asarray(stale, dtype=np.intp).reshape(-1, 2)
        strips = np.asarray(positions, dtype=np.float32)[e] if len(e) else np.zeros((0, 2, 2))
        self._rec.log(ENTITIES["stale_links"], rr.LineStrips2D(
            strips, colors=[_RED], radii=rr.components.Radius.ui_points(0.75),
            draw_order=_Z_LINKS))
        self._rec.reset_time()

    def _drawn(self, frame: StepFrame) -> StepFrame:
        """``frame`` with only the rows of the UAVs drawn (set_active)."""
        a = self._active
        e = frame.edges
        if e is not self._edges_in:
            ea = np.asarray(e, dtype=np.int64).reshape(-1, 2)
            keep = a[ea].all(axis=1) if len(ea) else np.zeros(0, dtype=bool)
            self._edges_in, self._edges_out = e, self._remap[ea[keep]]

        def rows(x):
            return None if x is None else np.asarray(x)[a]

        return StepFrame(k=frame.k, t=frame.t, positions=rows(frame.positions),
                         velocities=rows(frame.velocities), u=rows(frame.u),
                         weight_on=rows(frame.weight_on), d0=rows(frame.d0),
                         edges=self._edges_out, scalars=frame.scalars,
                         contacts=frame.contacts, owned=False)

    # ------------------------------------------------------------------ per step
    def log_step(self, frame: StepFrame) -> None:
        """Buffer one step; every ``flush_every`` steps (or ``flush_bytes``) the buffer is sent."""
        if self._closed:
            return
        if self._active is not None:
            frame = self._drawn(frame)
        owned = frame.owned
        n = len(frame.positions)
        scal = frame.scalars or {}
        self._prepare(n, owned, frame.edges, scal, frame.k)
        staged = self._stage_step(frame, n)
        if staged is not None:
            pos, vel, w, d0 = staged
        else:
            pos, vel, w, d0 = self._step_arrays(frame, n, owned)
        # the values as given (None: not defined at this step); made floats, None -> nan,
        # for the whole buffer at once when it is sent
        vals = tuple(map(scal.get, self._metric_names))
        if not self._metric_set.issuperset(scal):
            self._warn_new_metrics(scal, frame.k, frame.t)
        contacts = tuple(frame.contacts) if frame.contacts else ()
        if frame.terms:
            self._stage_terms(frame, pos if pos.dtype == np.float32 else None)
        # one atomic append: an interrupt leaves either the whole step or none of it (a
        # staged step not counted as staged is sent as the others are; the steps counted
        # as buffered before it: an interrupt between them stages no more steps)
        self._buffered += 1
        self._buf.append(
            (int(frame.k), float(frame.t), pos, vel, self._links, w, d0, vals, contacts)
        )
        if staged is not None:
            self._staged += 1
        self.steps_logged += 1
        if self._buffered >= self._flush_at:
            self.flush()

    def _stage_terms(self, frame: StepFrame, origins32: np.ndarray | None = None) -> None:
        """A step's control terms, kept until the next flush sends them as columns: its
        steps, times, positions (``origins32``: those already as float32) and the terms
        stacked (T, N, 2) as float32, one list entry each (no container object per term
        for the garbage collector to walk). Terms of other names than the staged steps'
        are sent after those are."""
        ks, ts, origins, vectors = self._terms_staged(tuple(frame.terms))
        ks.append(np.array([frame.k], dtype=np.int64))
        ts.append(np.array([frame.t], dtype=np.float64))
        origins.append(np.array(frame.positions, dtype=np.float32) if origins32 is None
                       else origins32)
        vectors.append(np.array(list(frame.terms.values()), dtype=np.float32))

    def _terms_staged(self, names: tuple) -> tuple:
        """The staged terms' lists (steps, times, origins, vectors) for terms ``names``;
        those staged under other names are sent first."""
        if self._terms and self._terms[0] != names:
            self._send_terms()
        if not self._terms:
            self._terms = (names, [], [], [], [])
        return self._terms[1:]

    def _send_terms(self) -> None:
        """Every staged term as one ``send_columns`` per name (``world/terms/<name>``):
        the steps' index and origins (their positions) built once for all the names."""
        (names, ks, ts, origins, vectors), self._terms = self._terms, ()
        k = np.concatenate(ks)
        index = _index(k, _nanos(np.concatenate(ts)))
        at = _float32(np.concatenate(origins).reshape(-1, 2))
        lengths = np.repeat([len(o) // len(s) for s, o in zip(ks, origins)],
                            [len(s) for s in ks])  # each step's UAVs
        stacked = np.concatenate(vectors, axis=1)  # (T, steps x N, 2) float32
        origins_col = _column(rr.Arrows2D.descriptor_origins(), _vec2(at), lengths)
        for j, name in enumerate(names):
            self._rec.send_columns(
                f"{ENTITIES['terms']}/{name}", indexes=index,
                columns=[origins_col, _column(rr.Arrows2D.descriptor_vectors(),
                                              _vec2(stacked[j]), lengths)])

    def _step_arrays(self, frame: StepFrame, n: int, owned: bool) -> tuple:
        """A step's (positions, velocities, weights, d0) as it is buffered when not staged:
        float32 copies (an owned frame's own position and velocity arrays, made float32
        when sent)."""
        if owned:
            pos, vel = frame.positions, frame.velocities
        else:
            pos, vel = _float32_rows(frame.positions), _float32_rows(frame.velocities)
        w = frame.weight_on
        if w is None:
            w = np.zeros(n, dtype=bool)
        elif type(w) is np.ndarray and w.dtype == np.bool_ and w.ndim == 1:
            if not owned:
                w = w.copy()  # (a fresh copy: the caller may reuse its array)
        else:
            w = np.array(w, dtype=bool).reshape(-1)
        if frame.d0 is None:
            d0 = np.zeros(n, dtype=np.float32)
        else:  # a fresh float32 (N,) array; a scalar d0 holds for every UAV
            d0 = np.array(frame.d0, dtype=np.float32)
            if d0.shape != (n,):
                d0 = np.full(n, d0, dtype=np.float32) if d0.size == 1 else d0.reshape(n)
        return pos, vel, w, d0

    def _stage_step(self, frame: StepFrame, n: int) -> tuple | None:
        """The step copied into the next rows of the staging arrays (float32 as
        :meth:`_step_arrays` makes them, the same values): their views, or None when it
        is not staged (an earlier step of the buffer was not, the stage is full, or the
        frame's arrays are not the usual (N, 2), (N, 2), (N,) bool and (N,) d0)."""
        j = self._buffered
        if self._staged != j:
            return None
        p, v, w, d = frame.positions, frame.velocities, frame.weight_on, frame.d0
        if not (type(p) is np.ndarray and p.shape == (n, 2) and type(v) is np.ndarray
                and v.shape == (n, 2) and type(w) is np.ndarray and w.dtype == np.bool_
                and w.shape == (n,) and type(d) is np.ndarray and d.shape == (n,)):
            return None
        st = self._stage
        if st is None or st[0].shape[1] != n or j >= len(st[0]):
            if j:
                return None
            cap = self._flush_at
            st = self._stage = (np.empty((cap, n, 2), np.float32),
                                np.empty((cap, n, 2), np.float32),
                                np.empty((cap, n), dtype=bool), np.empty((cap, n), np.float32))
        sp, sv, sw, sd = st
        sp[j], sv[j], sw[j], sd[j] = p, v, w, d
        return sp[j], sv[j], sw[j], sd[j]

    def _prepare(self, n: int, owned: bool, e, scal: dict, k: int) -> None:
        """What a step of n UAVs with links ``e`` and metrics ``scal`` changes before it is
        buffered: the step size once frames are owned, the links' trails (converted once
        for the same edge array object), the metric names (the first step's)."""
        if owned and not self._owned:
            self._owned = True
            if self._metric_names is not None:
                self._set_flush_at(n)
        if self._n is None:
            self._n = n
        if e is not self._edges_src:
            self._edges_src = e
            edges = (
                np.zeros((0, 2), dtype=np.int64)
                if e is None
                else np.array(e, dtype=np.int64).reshape(-1, 2)
            )
            if len(edges) and (edges.min() < 0 or edges.max() >= n):
                raise ValueError(f"step {k}: edges index outside 0..{n - 1}")
            self._links = edge_trails(edges)
            self._set_flush_at(n)
        if self._metric_names is None:
            self._metric_names = tuple(scal)
            self._metric_set = frozenset(scal)
            self._log_metric_names()
            self._set_flush_at(n)

    def log_steps(self, steps: StepColumns) -> None:
        """Buffer consecutive steps given as columns, as :meth:`log_step` buffers each as a
        frame (the same recording), in one append of one :class:`_Block`. The buffer is
        sent before it when these steps would fill it, not after, so they stay in the
        buffer until the next call or the close (the caller counts them as recorded right
        after this returns); a flush sends ``flush_every`` steps at most per send (more
        steps than that in one call are sent in parts)."""
        if self._closed:
            return
        m, n, owned = len(steps.t), steps.positions.shape[1], steps.owned
        if self._buf and self._buffered + m > self._flush_at:  # full with these steps
            self.flush()
        self._prepare(n, owned, steps.edges, steps.scalars, steps.k)
        if not self._metric_set.issuperset(steps.scalars):
            self._warn_new_metrics(steps.scalars, steps.k, float(steps.t[0]))
        staged = self._stage_columns(steps, m, n)
        if staged is not None:
            pos, vel, w, d0 = staged
        else:  # copies, as log_step makes them (an owned run's arrays as they are)
            pos, vel = ((a if owned else np.array(a, dtype=np.float32)).reshape(m * n, 2)
                        for a in (steps.positions, steps.velocities))
            w = np.array(steps.weight_on, dtype=bool).reshape(m * n)
            d0 = np.array(steps.d0, dtype=np.float32).reshape(m * n)
        # the metrics in the first step's order (nan: not given), as log_step keeps them
        vals = np.full((m, len(self._metric_names)), np.nan)
        for j, name in enumerate(self._metric_names):
            if name in steps.scalars:
                vals[:, j] = np.asarray(steps.scalars[name], dtype=np.float64).reshape(m)
        if steps.terms:
            self._stage_terms_columns(steps, _float32(pos))
        block = _Block((np.arange(steps.k, steps.k + m, dtype=np.int64),
                        np.array(steps.t, dtype=np.float64).reshape(m), pos, vel,
                        self._links, w, d0, vals, ()))
        self._buffered += m  # (before the append, as in log_step)
        self._buf.append(block)  # one atomic append: an interrupt leaves all or none
        if staged is not None:
            self._staged += m
        self.steps_logged += m

    def _stage_columns(self, steps: StepColumns, m: int, n: int) -> tuple | None:
        """:meth:`_stage_step` for the m steps of ``steps`` at once: their (m N, ...)
        views of the staging arrays' next rows, or None when they are not staged."""
        j = self._buffered
        if self._staged != j:
            return None
        st = self._stage
        if st is None or st[0].shape[1] != n or j + m > len(st[0]):
            if j or m > self._flush_at:
                return None
            cap = self._flush_at
            st = self._stage = (np.empty((cap, n, 2), np.float32),
                                np.empty((cap, n, 2), np.float32),
                                np.empty((cap, n), dtype=bool), np.empty((cap, n), np.float32))
        sp, sv, sw, sd = st
        sp[j : j + m], sv[j : j + m] = steps.positions, steps.velocities
        sw[j : j + m] = np.asarray(steps.weight_on, dtype=bool).reshape(m, n)
        sd[j : j + m] = np.asarray(steps.d0).reshape(m, n)
        return (sp[j : j + m].reshape(-1, 2), sv[j : j + m].reshape(-1, 2),
                sw[j : j + m].reshape(-1), sd[j : j + m].reshape(-1))

    def _stage_terms_columns(self, steps: StepColumns, origins32: np.ndarray) -> None:
        """:meth:`_stage_terms` for the m steps of ``steps`` at once (the same staged
        values: their positions as float32 and their terms stacked (T, m N, 2))."""
        names = tuple(steps.terms)
        ks, ts, origins, vectors = self._terms_staged(names)
        m, n = steps.positions.shape[:2]
        stacked = np.empty((len(names), m, n, 2), dtype=np.float32)
        for j, name in enumerate(names):
            stacked[j] = steps.terms[name]
        ks.append(np.arange(steps.k, steps.k + m, dtype=np.int64))
        ts.append(np.array(steps.t, dtype=np.float64).reshape(m))
        origins.append(origins32)
        vectors.append(stacked.reshape(len(names), m * n, 2))

    def _set_flush_at(self, n: int) -> None:
        """Steps per flush: flush_every, or fewer when that many steps of data would pass
        flush_bytes. A step's bytes: positions and velocities (float32 pairs; float64 once
        an owned frame came), d0 (float32), weights (bool), the links' points (8 bytes
        each), the metrics (float64, 8 bytes on 64-bit builds for each reference) and the
        tuple."""
        step_bytes = ((37 if self._owned else 21) * n + 8 * len(self._links[0])
                      + 16 * len(self._metric_names or ()) + 128)
        self._flush_at = max(1, min(self.flush_every, self.flush_bytes // step_bytes))

    def _log_metric_names(self) -> None:
        for m in self._metric_names or ():
            self._rec.log(f"{ENTITIES['metrics']}/{m}", rr.SeriesLines(names=m), static=True)

    def _warn_new_metrics(self, scal: dict, k: int, t: float) -> None:
        new = [m for m in scal if m not in self._metric_names and m not in self._ignored_metrics]
        if new:
            self._ignored_metrics.update(new)
            self.log_warning(
                f"metric(s) {', '.join(new)} first appeared at step {k}: not recorded "
                "(metric names are fixed by the first frame)",
                k=k,
                t=t,
            )

    def log_warning(self, text: str, k: int | None = None, t: float | None = None) -> None:
        """A TextLog line at ``log/warnings`` (sent at once, not buffered)."""
        if self._closed:
            return
        rec = self._rec
        rec.reset_time()
        if k is not None:
            rec.set_time("step", sequence=int(k))
        if t is not None:
            rec.set_time("sim_time", duration=_nanos(np.array([float(t)]))[0])
        rec.log(ENTITIES["warnings"], rr.TextLog(str(text), level=rr.TextLogLevel.WARN))
        rec.reset_time()

    # ------------------------------------------------------------------ flushing
    def flush(self) -> None:
        """Send everything buffered now (one ``send_columns`` per entity)."""
        if self._disconnected:
            return
        if self._terms:
            self._send_terms()
        if self._buf:
            at, buf = self._flush_at, self._buf  # (more than flush_at only after log_steps)
            stage = self._stage if self._staged == _steps_in(buf) else None
            jobs = [_Job(f) for part, i in _parts(buf, at)  # interruptible: buffer intact
                    for f in self._build_jobs(part, None if stage is None else (stage, i))]
            with _DeferSignals():  # the stage goes with the jobs: the next steps get another
                self._jobs, self._buf, self._buffered = self._jobs + jobs, [], 0
                self._stage, self._staged = None, 0
        # A job builds its columns (interruptible: rebuilt if interrupted), then is sent and
        # marked done with signal handlers held back: a signal arriving during the native
        # send_columns call would otherwise raise right after it returns, before the job is
        # marked done, and close() would send the same rows again.
        while self._jobs:
            job = self._jobs[0]
            if not job.done:
                entity, indexes, columns = job.build()
                with _DeferSignals():
                    if not job.done:  # a close() from a signal handler may have sent it
                        self._rec.send_columns(entity, indexes=indexes, columns=columns)
                        job.done = True
            self._jobs = self._jobs[1:]

    def _build_jobs(self, buf: list[tuple], stage: tuple | None = None
                    ) -> list[Callable[[], _Send]]:
        """The send jobs of the buffered steps ``buf``; stage: (the staging arrays, the row
        of buf's first step) when every step of buf is staged there."""
        cols = _FlushColumns(buf, stage)
        jobs: list[Callable[[], _Send]] = [cols.uavs, cols.labels, cols.velocity, cols.links,
                                           cols.influence]
        jobs += cols.metrics(self._metric_names or ())
        jobs += cols.contacts()
        return jobs

    def close(self) -> None:
        """Flush and disconnect (writes the footer). Idempotent; after it, logging is a no-op."""
        if self._closed:
            return
        self._closed = True
        try:
            self.flush()
        finally:
            if not self._disconnected:
                self._disconnected = True
                self._rec.disconnect()


class NullRecorder(Recorder):
    """Same interface as :class:`RerunRecorder`; records nothing (``--no-record``)."""

    path = None
    steps_logged = 0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def begin(self, scenario: Any) -> None:
        pass

    def log_step(self, frame: StepFrame) -> None:
        pass

    def log_steps(self, steps: StepColumns) -> None:
        pass

    def log_warning(self, text: str, k: int | None = None, t: float | None = None) -> None:
        pass

    def log_event(self, k: int, t: float, text: str) -> None:
        pass

    def set_active(self, active, k: int, t: float) -> None:
        pass

    def log_obstacles(self, k: int, t: float, centres, radii) -> None:
        pass

    def log_scalar(self, name: str, k: int, t: float, value: float) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


# ----------------------------------------------------------------------------- reading back
def _norm(entity: str) -> str:
    return entity.strip("/")


def read_columns(path: str | os.PathLike) -> dict[tuple[str, str], list]:
    """(entity path, column name) -> every row of that temporal column of ``path``, in the
    order recorded: row ids and wall-clock times left out, durations as int64 nanoseconds,
    every float nan as the string "nan" (so two recordings compare with ==)."""
    import pyarrow as pa

    out: dict[tuple[str, str], list] = {}
    for chunk in RrdReader(Path(path)).stream():
        if chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            col = rb.column(name)
            if "RowId" in name or pa.types.is_timestamp(col.type):
                continue
            if pa.types.is_duration(col.type):
                col = col.cast(pa.int64())
            out.setdefault((chunk.entity_path, name), []).extend(_nan_named(col.to_pylist()))
    return out


def _nan_named(x):
    if isinstance(x, list):
        return [_nan_named(v) for v in x]
    return "nan" if isinstance(x, float) and x != x else x


def read_recording(path: str | os.PathLike) -> dict[str, int]:
    """Entity path (no leading '/') -> number of temporal (non-static) rows in ``path``."""
    counts: dict[str, int] = {}
    for chunk in RrdReader(Path(path)).stream():
        if chunk.is_static:
            continue
        e = _norm(chunk.entity_path)
        counts[e] = counts.get(e, 0) + chunk.num_rows
    return counts


def read_steps(path: str | os.PathLike, entity: str = "world/uavs") -> np.ndarray:
    """The distinct values of the ``step`` timeline at which ``entity`` has temporal rows
    in ``path``, sorted (a whole run of K steps holds 0..K, however many rows an event
    added at one step)."""
    want = _norm(entity)
    ks: list[np.ndarray] = []
    for chunk in RrdReader(Path(path)).stream():
        if chunk.is_static or _norm(chunk.entity_path) != want:
            continue
        rb = chunk.to_record_batch()
        if "step" in rb.schema.names:
            ks.append(rb.column("step").to_numpy(zero_copy_only=False).astype(np.int64))
    return np.unique(np.concatenate(ks)) if ks else np.zeros(0, dtype=np.int64)


def read_positions(
    path: str | os.PathLike, entity: str = "world/uavs", component: str | None = None
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The points of a 2-D entity of a recording at every step it was logged.

    Returns ``(steps, points)``, sorted by step: ``steps`` an (M,) int64 array of step
    indices k (the state at t = k dt [s], k = 0..K), ``points`` a list of M float32
    arrays, one per step, each (n, 2) [m]. A list, because n may change during a run:
    from a ``uav_lost`` event on, ``world/uavs`` holds the rows of the UAVs still flying,
    in index order; ``np.stack(points)`` is (M, N, 2) when none was lost. Entities logged
    once without a step (``world/obstacles``, ``world/target``) give ``(empty, [])``.

    entity: ``world/uavs`` (default), ``world/labels``, ``world/velocity`` (the arrows'
    origins), ``world/contacts``, ``world/moving_obstacles``, ... (docs/outputs.md).
    component: the Arrow column to read; default the first of ``*:positions``,
    ``*:centers``, ``*:origins`` present (Points2D, Ellipses2D, Arrows2D). The recording
    holds float32: the float64 trajectory of a run is ``series.npz``.
    """
    want = _norm(entity)
    steps: list[np.ndarray] = []
    rows: list[np.ndarray] = []
    for chunk in RrdReader(Path(path)).stream():
        if chunk.is_static or _norm(chunk.entity_path) != want:
            continue
        rb = chunk.to_record_batch()
        col_name = component
        if col_name is None:
            for suffix in (":positions", ":centers", ":origins"):
                col_name = next((c for c in rb.schema.names if c.endswith(suffix)), None)
                if col_name is not None:
                    break
        if col_name is None or col_name not in rb.schema.names:
            continue
        col = rb.column(col_name)  # list<fixed_size_list<float32, 2>>, one entry per row
        k = rb.column("step").to_numpy(zero_copy_only=False).astype(np.int64)
        off = col.offsets.to_numpy(zero_copy_only=False).astype(np.int64)
        flat = (
            col.flatten().flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(-1, 2)
        )
        off = off - off[0]
        rows.extend(flat[off[i] : off[i + 1]] for i in range(len(col)))
        steps.append(k)
    if not steps:
        return np.zeros(0, dtype=np.int64), []
    k_all = np.concatenate(steps)
    order = np.argsort(k_all, kind="stable")
    return k_all[order], [rows[i] for i in order]


# ------------------------------------------------------------------ comparisons
_COMPARE_COLOURS = ((31, 119, 180, 255), (255, 127, 14, 255), (44, 160, 44, 255),
                    (214, 39, 40, 255), (148, 103, 189, 255), (140, 86, 75, 255),
                    (227, 119, 194, 255), (23, 190, 207, 255))
COMPARE_METRICS = ("min_separation", "min_clearance", "formation_error", "goal_distance")


def write_comparison(path: str | os.PathLike, scenario: Any, runs: dict[str, dict]) -> Path:
    """One ``.rrd`` with several controllers' runs of one scenario side by side.

    runs: controller name -> {"trajectory": positions (K+1, N, 2), "series": the metrics'
    series (name -> (K+1,)), "ledger" (optional)}. Each run is under its own entity prefix:
    ``<name>/world/uavs`` (Points2D, one row per step), ``<name>/world/obstacles`` and
    ``<name>/world/target`` (static), ``<name>/metrics/<metric>`` (Scalars); the blueprint
    shows one 2-D view per controller side by side above one time-series view per metric
    of COMPARE_METRICS with every controller's line overlaid (a recording cannot be split
    across views of two recordings)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("testbed")
    rec.save(path)
    rec.send_recording_name(f"{scenario.name}: compare")
    dt = float(scenario.dt)
    names = list(runs)
    for j, name in enumerate(names):
        colour = _COMPARE_COLOURS[j % len(_COMPARE_COLOURS)]
        pos = np.asarray(runs[name]["trajectory"], dtype=np.float32)
        k1, n = pos.shape[0], pos.shape[1]
        rec.log(f"{name}/world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log(f"{name}/world/uavs", rr.Points2D.from_fields(
            radii=scenario.radii.astype(np.float32), colors=[colour],
            labels=[f"UAV{i + 1}" for i in range(n)], draw_order=_Z_UAV), static=True)
        if scenario.obstacles:
            c = scenario.obstacle_centers.astype(np.float32)
            r = scenario.obstacle_radii.astype(np.float32)
            rec.log(f"{name}/world/obstacles",
                    rr.Points2D(c, radii=r, colors=[_GREY], draw_order=_Z_OBST), static=True)
        if scenario.target is not None:
            p = np.array([scenario.target.position], dtype=np.float32)
            rec.log(f"{name}/world/target", rr.Points2D(
                p, radii=rr.components.Radius.ui_points(6.0), colors=[_GREEN],
                labels=["target"], draw_order=_Z_TARGET), static=True)
        steps = np.arange(k1, dtype=np.int64)
        index = [rr.TimeColumn("step", sequence=steps),
                 rr.TimeColumn("sim_time", duration=_nanos(steps * dt))]
        rec.send_columns(f"{name}/world/uavs", indexes=index,
                         columns=rr.Points2D.columns(positions=pos.reshape(-1, 2)).partition(
                             np.full(k1, n)))
        series = runs[name].get("series") or {}
        for metric in COMPARE_METRICS:
            y = series.get(metric)
            if y is None or len(y) != k1:
                continue
            rec.log(f"{name}/metrics/{metric}", rr.SeriesLines(colors=[colour], names=[name]),
                    static=True)
            rec.send_columns(f"{name}/metrics/{metric}", indexes=index,
                             columns=rr.Scalars.columns(scalars=np.asarray(y, dtype=float)))
    views = [rrb.Spatial2DView(name=name, origin=f"/{name}/world",
                               contents=f"/{name}/world/**") for name in names]
    plots = [rrb.TimeSeriesView(name=m, contents=[f"/{name}/metrics/{m}" for name in names])
             for m in COMPARE_METRICS]
    rec.send_blueprint(rrb.Blueprint(rrb.Vertical(rrb.Horizontal(*views), rrb.Horizontal(*plots),
                                                  row_shares=[3, 2]), collapse_panels=False))
    rec.flush()
    rec.disconnect()
    return path
