"""Static figures of a finished run (PNG, matplotlib Agg), like the paper's Fig. 4, 5 and 7.

This is the only module of the package that imports matplotlib. It uses the object API
(:class:`matplotlib.figure.Figure` on a :class:`FigureCanvasAgg`), never ``pyplot``, so it
touches no global state and needs no display.

Python use::

    from testbed.io.plots import write_figures
    paths = write_figures("runs/case2")          # -> runs/case2/figures/*.png

It reads what ``testbed run --out DIR`` writes (``scenario.json``, ``series.npz`` with
``positions``/``velocities``, ``contacts.json``; ``summary.json`` is optional) and draws:

- ``trajectories.png``: every UAV's path, start (circle), leader (diamond) / followers
  (square) at a few instants with the formation polygon along the communication edges,
  obstacles as discs at their true radius (a moving one at its start, its path dashed
  and outlined discs where it is at the snapshot instants: :func:`obstacle_track`), the
  target (star) with its tolerance circle;
- ``velocities.png``: speeds |v_i|, v_x and v_y over time (Fig. 4b);
- ``errors.png``: formation and velocity error over time, log scale (Fig. 5);
- ``separation.png``: minimum UAV-UAV separation and UAV-obstacle clearance over time,
  with the contact thresholds, d_safe and the contact episodes;
- ``energy.png``: the energy V over time (log scale) with the steps where the
  assumptions behind its decrease break (clamps, topology switch, d0 change, contact).

From a study's rows (``testbed plot SWEEP_DIR``), :func:`success_figure` draws
``success.png``: the success rate with its Wilson 95 % band against one varied key, a
colour per controller, a line style per value of a second key, a panel per scenario.

Long series are decimated for drawing (min/max per bucket, so dips such as the closest
approach survive), so a 30,000-step run plots in a couple of seconds.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch

from ..core.state import ContactEvent

__all__ = ["FIGURES", "compare_figures", "write_figures", "success_figure", "success_points",
           "SUCCESS_PNG"]

SUCCESS_PNG = "success.png"

FIGURES = ("trajectories.png", "velocities.png", "errors.png", "separation.png", "energy.png")

MAX_POINTS = 5000  # points per drawn line at most
DPI = 100
N_SNAPSHOTS = 5  # formation polygons drawn on the trajectory figure (start and end included)
MAX_LABELLED_UAVS = 12  # more UAVs than this: one legend entry for all of them
LOG_FLOOR = 1e-12  # non-positive values are clipped here on log axes
ENVELOPE_BUCKETS = 200  # a chattering series is drawn as min / mean / max over this many runs
CHATTER_SWING = 0.25  # a bucket chatters when its speeds swing over this share of the range
CHATTER_SHARE = 0.05  # ... and the series does when this share of its buckets do

# flag series -> (legend text, colour, the flag at sample k describes step k -> k+1?)
_EVENT_FLAGS = (
    ("heading_clamped", "heading clamped", "tab:orange", True),
    ("speed_clamped", "speed clamped", "tab:purple", True),
    ("topology_switched", "topology switch", "tab:green", False),
    ("d0_changed", "d0 changed", "tab:cyan", False),
    ("contact", "contact", "tab:red", False),
)


# ============================================================================ loading
class _Run:
    """What the figures need from a run directory."""

    def __init__(self, run_dir: Path, max_read_bytes: int | None = None):
        from .rundir import MAX_READ_BYTES, RunDirError, read_json, read_series
        from ..spec.scenario import parse_scenario  # local: keeps `import testbed.io.plots` light

        self.dir: Path | None = run_dir
        if not run_dir.is_dir():
            raise FileNotFoundError(f"run directory not found: {run_dir}")
        npz_path = run_dir / "series.npz"
        if not npz_path.is_file():
            raise FileNotFoundError(
                f"{npz_path}: series.npz not found (write the run with "
                "testbed.write_outputs / `testbed run --out DIR`)")
        sc_path = run_dir / "scenario.json"
        if not sc_path.is_file():
            raise FileNotFoundError(f"{sc_path}: scenario.json not found")
        # every size from a header is checked before anything is read (testbed.io.rundir)
        z = read_series(npz_path, MAX_READ_BYTES if max_read_bytes is None else max_read_bytes)
        missing = [k for k in ("positions", "velocities") if k not in z]
        if missing:
            raise ValueError(
                f"{npz_path}: series.npz has no {' / '.join(missing)} array (the "
                "trajectory was not kept: keep_trajectory=False or a run too large); "
                f"it has: {', '.join(sorted(z)) or 'nothing'}")
        self.positions = np.asarray(z["positions"], dtype=float)
        self.velocities = np.asarray(z["velocities"], dtype=float)
        self.series = {k[len("series_"):]: np.asarray(z[k], dtype=float)
                       for k in z if k.startswith("series_")}
        if self.positions.ndim != 3 or self.positions.shape[-1] != 2:
            raise ValueError(f"{npz_path}: positions has shape {self.positions.shape}, "
                             "expected (K+1, N, 2)")
        if self.velocities.shape != self.positions.shape:
            raise ValueError(f"{npz_path}: velocities has shape {self.velocities.shape}, "
                             f"positions {self.positions.shape}: not one run")
        if self.positions.shape[0] == 0 or self.positions.shape[1] == 0:
            raise RunDirError(f"{npz_path}: positions has shape {self.positions.shape}: no "
                              "sample to plot")
        data = read_json(sc_path)
        if not isinstance(data, dict):
            raise RunDirError(f"{sc_path}: not a table of the scenario")
        self.scenario = parse_scenario(data, source=str(sc_path))
        if self.scenario.n_uavs != self.positions.shape[1]:
            raise RunDirError(f"{npz_path}: {self.positions.shape[1]} UAVs, the scenario has "
                              f"{self.scenario.n_uavs}: not one run")
        contacts_path = run_dir / "contacts.json"
        self.contacts = read_json(contacts_path) if contacts_path.is_file() else []
        summary_path = run_dir / "summary.json"
        self.summary = read_json(summary_path) if summary_path.is_file() else {}
        if not isinstance(self.contacts, list) or not all(
                isinstance(c, dict) for c in self.contacts):
            raise RunDirError(f"{contacts_path}: not a list of contact records")
        if not isinstance(self.summary, dict):
            raise RunDirError(f"{summary_path}: not a table")
        self._finish()

    @classmethod
    def from_result(cls, result) -> "_Run":
        """The same from an in-memory ``testbed.RunResult`` (no files read)."""
        if result.positions is None or result.velocities is None:
            raise ValueError("the run result has no positions/velocities (the trajectory "
                             "was not kept: keep_trajectory=False or a run too large)")
        run = cls.__new__(cls)
        run.dir = None
        run.positions = np.asarray(result.positions, dtype=float)
        run.velocities = np.asarray(result.velocities, dtype=float)
        run.series = {k: np.asarray(v, dtype=float) for k, v in (result.series or {}).items()}
        run.scenario = result.scenario
        run.contacts = [e.to_dict() if isinstance(e, ContactEvent) else dict(e)
                        for e in (result.ledger or ())]
        run.summary = dict(result.summary or {})
        run._finish()
        return run

    def _finish(self) -> None:
        k1 = self.positions.shape[0]
        t = self.series.get("time")
        if t is None or len(t) != k1:
            t = np.arange(k1) * self.scenario.dt
        self.time = t
        self.name = self.scenario.name or (self.dir.name if self.dir else "run")

    def get(self, name: str) -> np.ndarray | None:
        """Series `name` if present with one value per sample, else None."""
        a = self.series.get(name)
        return a if a is not None and len(a) == len(self.time) else None


# ======================================================================== decimation
def _stride(n: int, max_points: int = MAX_POINTS) -> np.ndarray:
    """Evenly spaced sample indices (first and last included), at most max_points."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(int))


def _minmax(y: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices keeping each bucket's min and max (NaN-safe), first and last: about
    max_points indices, so extremes (closest approaches, spikes) survive decimation."""
    n = len(y)
    if n <= max_points:
        return np.arange(n)
    nb = max(1, max_points // 2)
    b = math.ceil(n / nb)
    pad = nb * b - n
    finite = np.isfinite(y)
    lo = np.concatenate([np.where(finite, y, np.inf), np.full(pad, np.inf)]).reshape(nb, b)
    hi = np.concatenate([np.where(finite, y, -np.inf), np.full(pad, -np.inf)]).reshape(nb, b)
    base = np.arange(nb) * b
    idx = np.concatenate([base + lo.argmin(axis=1), base + hi.argmax(axis=1), [0, n - 1]])
    return np.unique(np.clip(idx, 0, n - 1))


def _plot_series(ax, t, y, max_points: int = MAX_POINTS, **kw):
    i = _minmax(y, max_points)
    return ax.plot(t[i], y[i], **kw)


def _envelope(t: np.ndarray, y: np.ndarray, buckets: int | None = None):
    """(bucket times, min, mean, max) of y over ``buckets`` equal runs of samples (NaN-safe):
    a series that chatters faster than a pixel drawn as its envelope and mean."""
    n = len(y)
    nb = min(n, buckets or ENVELOPE_BUCKETS)
    b = math.ceil(n / nb)
    nb = math.ceil(n / b)
    pad = nb * b - n
    yy = np.concatenate([np.asarray(y, float), np.full(pad, np.nan)]).reshape(nb, b)
    tt = np.concatenate([np.asarray(t, float), np.full(pad, np.nan)]).reshape(nb, b)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN buckets stay NaN
        return (np.nanmean(tt, axis=1), np.nanmin(yy, axis=1), np.nanmean(yy, axis=1),
                np.nanmax(yy, axis=1))


def _chatters(speed: np.ndarray) -> bool:
    """Whether speeds (K+1, N) swing over a large part of their range within a bucket of
    :func:`_envelope` in a good share of the run (drawn as lines they fill a solid block)."""
    k1 = speed.shape[0]
    if k1 < 4 * ENVELOPE_BUCKETS:
        return False
    span = float(np.nanmax(speed) - np.nanmin(speed)) if np.isfinite(speed).any() else 0.0
    if span <= 0.0:
        return False
    swings = []
    for i in range(speed.shape[1]):
        _, lo, _, hi = _envelope(np.arange(k1), speed[:, i])
        swings.append(np.nan_to_num(hi - lo) > CHATTER_SWING * span)
    return float(np.mean(swings)) > CHATTER_SHARE


def _runs(flag: np.ndarray, merge: int) -> list[tuple[int, int]]:
    """Runs [start, stop) of nonzero samples; runs closer than `merge` samples are joined."""
    on = np.asarray(flag) > 0
    if not on.any():
        return []
    d = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    out = [(int(starts[0]), int(stops[0]))]
    for a, b in zip(starts[1:], stops[1:]):
        if a - out[-1][1] <= merge:
            out[-1] = (out[-1][0], int(b))
        else:
            out.append((int(a), int(b)))
    return out


def _log_safe(y: np.ndarray) -> tuple[np.ndarray, bool]:
    """y for a log axis: non-positive values raised to the smallest positive value (or
    LOG_FLOOR); non-finite ones dropped (NaN). Returns (values, whether any was raised)."""
    y = np.asarray(y, dtype=float)
    finite = np.isfinite(y)
    pos = finite & (y > 0)
    floor = float(y[pos].min()) if pos.any() else LOG_FLOOR
    low = finite & ~pos
    return np.where(finite, np.where(low, floor, y), np.nan), bool(low.any())


# ============================================================================ helpers
def _new_figure(size) -> tuple[Figure, FigureCanvasAgg]:
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    return fig, FigureCanvasAgg(fig)


def _save(fig: Figure, path: Path) -> Path:
    """Render and write an opaque RGB PNG (no alpha channel: smaller files), through
    ``atomic_write`` (OutputError for a name that is a link, a FIFO or a device)."""
    from PIL import Image  # a matplotlib dependency

    from .rundir import atomic_write

    canvas = fig.canvas
    canvas.draw()
    img = Image.frombuffer("RGBA", canvas.get_width_height(), canvas.buffer_rgba(),
                           "raw", "RGBA", 0, 1).convert("RGB")
    atomic_write(path, lambda f: img.save(f, format="PNG", dpi=(DPI, DPI)))
    return path


def _colours(n: int):
    """One colour per UAV: tab10 up to 10 UAVs, a continuous map beyond."""
    if n <= 10:
        cmap = matplotlib.colormaps["tab10"]
        return [cmap(i) for i in range(n)]
    cmap = matplotlib.colormaps["turbo"]
    return [cmap(x) for x in np.linspace(0.05, 0.95, n)]


def _uav_label(run: _Run, i: int) -> str:
    leader = run.scenario.formation.leader
    return f"UAV{i + 1}" + (" (leader)" if leader == i else "")


def _legend_uavs(n: int) -> bool:
    return n <= MAX_LABELLED_UAVS


def _outside_legend(ax, handles=None, **kw):
    if handles is not None:
        kw["handles"] = handles
    return ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                     fontsize="small", **kw)


def _readable_log_ticks(ax) -> None:
    """Ticks at 1, 2 and 5 times the powers of ten, labelled as plain numbers (a log axis
    over one or two decades otherwise shows two labels, 10^0 and 10^1)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


# ======================================================================= trajectories
def _snapshot_indices(pos: np.ndarray, offsets: np.ndarray, time: np.ndarray,
                      count: int = N_SNAPSHOTS) -> np.ndarray:
    """Sample indices of the formation snapshots: start, end and instants evenly spaced
    along the path of the formation centre (so snapshots do not pile up where the swarm
    hovers, e.g. at the target); evenly spaced in time when the centre barely moves or
    the run goes round (Case 1: a closed orbit)."""
    k1 = len(pos)
    by_time = np.unique(np.linspace(0, k1 - 1, min(count, k1)).round().astype(int))
    if k1 < 3 or count < 3:
        return by_time
    centre = (pos - offsets[None]).mean(axis=1)
    step = np.hypot(*np.diff(centre, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    span = np.ptp(centre, axis=0).max()
    if arc[-1] < 1e-9 or arc[-1] > 3.0 * max(span, 1e-9):  # still, or loops round
        return by_time
    want = np.linspace(0.0, arc[-1], count)
    idx = np.searchsorted(arc, want[1:-1])
    return np.unique(np.concatenate([[0], idx, [k1 - 1]]).clip(0, k1 - 1))


def obstacle_track(obstacle, times) -> np.ndarray:
    """(len(times), 2) centre [m] of a moving obstacle at ``times`` [s], as
    :func:`testbed.core.events.obstacle_velocity` flies it: ``center + velocity t``
    without a path; with one, along the polyline centre, waypoints... at |velocity|,
    stopped at the last waypoint. A fixed obstacle stays at its centre."""
    c = np.asarray(obstacle.center, dtype=float)
    t = np.asarray(times, dtype=float).reshape(-1)
    if obstacle.velocity is None:
        return np.repeat(c[None], len(t), axis=0)
    v = np.asarray(obstacle.velocity, dtype=float)
    if not obstacle.path:
        return c + t[:, None] * v
    pts = np.vstack([c, np.asarray(obstacle.path, dtype=float)])
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    s = np.clip(float(np.hypot(*v)) * t, 0.0, along[-1])
    return np.column_stack([np.interp(s, along, pts[:, 0]), np.interp(s, along, pts[:, 1])])


def _moving(sc) -> list[int]:
    return [k for k, o in enumerate(sc.obstacles) if o.velocity is not None]


def _extent(run: _Run) -> tuple[np.ndarray, np.ndarray]:
    """(lower-left, upper-right) corner [m] of everything the trajectory figure draws."""
    sc = run.scenario
    p = run.positions.reshape(-1, 2)
    lo, hi = np.nanmin(p, axis=0), np.nanmax(p, axis=0)
    if len(sc.obstacle_radii):
        c, r = sc.obstacle_centers, sc.obstacle_radii[:, None]
        lo, hi = np.minimum(lo, (c - r).min(axis=0)), np.maximum(hi, (c + r).max(axis=0))
    for k in _moving(sc):
        track, r = obstacle_track(sc.obstacles[k], run.time), sc.obstacles[k].radius
        lo, hi = np.minimum(lo, track.min(axis=0) - r), np.maximum(hi, track.max(axis=0) + r)
    if sc.target is not None:
        tp, tol = np.asarray(sc.target.position, float), float(sc.target.tolerance)
        lo, hi = np.minimum(lo, tp - tol), np.maximum(hi, tp + tol)
    return lo, hi


def _trajectories(run: _Run, path: Path) -> Path:
    sc = run.scenario
    n = run.positions.shape[1]
    cols = _colours(n)
    # size the figure to the data's aspect; the legend goes below the axes, so a wide
    # scenario keeps the full width
    lo, hi = _extent(run)
    ext = hi - lo
    aspect = ext[1] / ext[0] if ext[0] > 0 else 1.0
    fig, _ = _new_figure((9.5, float(np.clip(8.3 * aspect + 2.2, 4.5, 11.0))))
    ax = fig.add_subplot()
    handles = _draw_scene(ax, sc)
    handles += _draw_paths(ax, run, cols)
    snaps = _snapshot_indices(run.positions, sc.offsets, run.time)
    handles += _draw_moving_obstacles(ax, run, snaps)
    _draw_snapshots(ax, run, snaps, cols, lo, ext)
    handles += _snapshot_handles(sc, n, snaps)
    ax.set_aspect("equal", adjustable="box")
    ax.margins(0.04)
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{run.name}: UAV trajectories over {run.time[-1]:.4g} s")
    uav_handles, _ = ax.get_legend_handles_labels()
    entries = uav_handles + handles
    fig.legend(handles=entries, loc="outside lower center", fontsize="small",
               ncols=min(4, len(entries)), frameon=False)
    return _save(fig, path)


def _draw_scene(ax, sc) -> list:
    """The obstacles (discs of their true radius, numbered) and the target (star and
    tolerance circle); their legend handles."""
    handles: list = []
    for j, (c, r) in enumerate(zip(sc.obstacle_centers, sc.obstacle_radii)):
        ax.add_patch(Circle(c, r, facecolor="0.55", edgecolor="0.2", lw=1.0, alpha=0.8,
                            zorder=1))
        ax.annotate(f"O{j + 1}", c, ha="center", va="center", fontsize=8, color="white",
                    zorder=2)
    if len(sc.obstacle_radii):
        handles.append(Patch(facecolor="0.55", edgecolor="0.2", label="obstacle (true radius)"))
    if sc.target is not None:
        tp, tol = np.asarray(sc.target.position, float), float(sc.target.tolerance)
        ax.add_patch(Circle(tp, tol, fill=False, ls="--", ec="goldenrod", lw=1.2, zorder=3))
        ax.plot(*tp, marker="*", ms=18, color="gold", mec="darkgoldenrod", ls="", zorder=10,
                alpha=0.9)
        handles.append(Line2D([], [], marker="*", ms=12, color="gold", mec="darkgoldenrod",
                              ls="", label="target"))
        handles.append(Line2D([], [], ls="--", color="goldenrod",
                              label=f"target tolerance ({tol:g} m)"))
    return handles


def _draw_moving_obstacles(ax, run: _Run, snaps: np.ndarray) -> list:
    """Each moving obstacle's path over the run (dashed, from its start disc) and its disc
    (outlined, true radius, labelled with the time) at the snapshot samples after the
    start; their legend handles (none without a moving obstacle)."""
    sc = run.scenario
    moving = _moving(sc)
    for k in moving:
        o = sc.obstacles[k]
        track = obstacle_track(o, run.time[_stride(len(run.time))])
        ax.plot(track[:, 0], track[:, 1], ls="--", color="0.35", lw=1.0, zorder=2,
                gid=f"obstacle-path-{k}")
        later = run.time[snaps[snaps > 0]]
        for c, t in zip(obstacle_track(o, later), later):
            ax.add_patch(Circle(c, o.radius, fill=False, ec="0.35", lw=1.0, ls=":", zorder=2,
                                gid=f"obstacle-at-{k}"))
            ax.annotate(f"O{k + 1}, {t:.0f} s" if t >= 10 else f"O{k + 1}, {t:.3g} s", (c[0] + o.radius, c[1]), xytext=(3, 0),
                        textcoords="offset points", va="center", fontsize=7, color="0.3")
    if not moving:
        return []
    return [Line2D([], [], ls="--", color="0.35", label="moving obstacle: its path"),
            Patch(fill=False, ec="0.35", ls=":", label="moving obstacle at the snapshots")]


def _draw_paths(ax, run: _Run, cols) -> list:
    """Every UAV's path (the leader's thicker), labelled per UAV when few; the legend
    handle of all the paths when many."""
    pos = run.positions
    k1, n, _ = pos.shape
    leader = run.scenario.formation.leader
    labelled = _legend_uavs(n)
    idx = _stride(k1)
    for i in range(n):
        lw = 2.0 if i == leader else 1.2
        ax.plot(pos[idx, i, 0], pos[idx, i, 1], color=cols[i], lw=lw, zorder=4,
                label=_uav_label(run, i) if labelled else None)
    if not labelled:
        return [Line2D([], [], color="0.3", lw=1.2, label=f"UAV paths (N = {n})")]
    return []


def _draw_snapshots(ax, run: _Run, snaps: np.ndarray, cols, lo: np.ndarray,
                    ext: np.ndarray) -> None:
    """The formation at the snapshot samples: its communication links, the UAVs (start:
    circles; then leader diamond, followers squares) and the time, one label for the
    snapshots in the same place."""
    sc, pos = run.scenario, run.positions
    n = pos.shape[1]
    leader = sc.formation.leader
    followers = [i for i in range(n) if i != leader]
    ms = 7 if n <= 20 else 4
    time_labels: list[tuple[np.ndarray, list[float]]] = []
    for s in snaps:
        p = pos[s]
        t_s = run.time[s]
        edges_s = np.asarray(sc.topology.edges_at(t_s), dtype=int).reshape(-1, 2)
        if len(edges_s):
            ax.add_collection(LineCollection(p[edges_s], colors="0.25", lw=0.8, alpha=0.7,
                                             zorder=5))
        if s == 0:
            ax.scatter(p[:, 0], p[:, 1], marker="o", s=ms ** 2, facecolors="white",
                       edgecolors=cols, lw=1.5, zorder=7)
        else:
            if followers:
                ax.scatter(p[followers, 0], p[followers, 1], marker="s", s=(ms - 1) ** 2,
                           c=[cols[i] for i in followers], edgecolors="k", lw=0.5, zorder=7)
            if leader is not None:
                ax.scatter(p[leader, 0], p[leader, 1], marker="D", s=(ms + 1) ** 2,
                           c=[cols[leader]], edgecolors="k", lw=0.8, zorder=8)
        top = p[np.argmax(p[:, 1])]
        near = [lab for lab in time_labels
                if np.all(np.abs(lab[0] - top) < 0.06 * max(ext.max(), 1e-9))]
        if near:  # snapshots in the same place share one label
            near[0][1].append(t_s)
        else:
            time_labels.append((top, [t_s]))
    for anchor, times in time_labels:
        _time_label(ax, anchor, times, lo, ext)


def _time_label(ax, anchor: np.ndarray, times: list[float], lo: np.ndarray,
                ext: np.ndarray) -> None:
    """``t = ... s`` above ``anchor`` (the highest UAV of the snapshots at ``times``)."""
    text = ", ".join(f"{x:.0f}" if x >= 10 else f"{x:.3g}" for x in times)
    rel = (anchor[0] - lo[0]) / max(ext[0], 1e-12)  # keep long labels inside the axes
    ha = "left" if rel < 0.25 and len(times) > 1 else "right" if rel > 0.75 and \
        len(times) > 1 else "center"
    ax.annotate(f"t = {text} s", anchor, xytext=(0, 6), textcoords="offset points",
                ha=ha, fontsize=8, color="0.15", zorder=9,
                bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.7))


def _snapshot_handles(sc, n: int, snaps: np.ndarray) -> list:
    """The legend handles of the snapshots of n UAVs: start, leader, follower, formation
    links."""
    leader = sc.formation.leader
    followers = [i for i in range(n) if i != leader]
    handles = [Line2D([], [], marker="o", mfc="white", mec="0.2", ls="", ms=7,
                      label="start")]
    if leader is not None:
        handles.append(Line2D([], [], marker="D", color="0.5", mec="k", ls="", ms=7,
                              label="leader"))
    if followers:
        handles.append(Line2D([], [], marker="s", color="0.5", mec="k", ls="", ms=6,
                              label="follower" if leader is not None else "UAV"))
    if len(sc.topology.edges):
        handles.append(Line2D([], [], color="0.25", lw=0.8,
                              label=f"formation (comm. links) at {len(snaps)} instants"))
    return handles


# ========================================================================= velocities
def _velocities(run: _Run, path: Path) -> Path:
    sc = run.scenario
    t, v = run.time, run.velocities
    n = v.shape[1]
    cols = _colours(n)
    speed = np.hypot(v[..., 0], v[..., 1])
    fig, _ = _new_figure((9.5, 8.0))
    axes = fig.subplots(3, 1, sharex=True)
    data = ((speed, "speed |v| [m/s]"), (v[..., 0], "$v_x$ [m/s]"), (v[..., 1], "$v_y$ [m/s]"))
    labelled = _legend_uavs(n)
    per_line = max(500, min(MAX_POINTS, 2 * MAX_POINTS // max(n, 1)))  # bounded total
    banded = _chatters(speed)
    for ax, (y, ylabel) in zip(axes, data):
        for i in range(n):
            kw = {"color": cols[i], "lw": 1.2 if i == sc.formation.leader else 0.8,
                  "label": _uav_label(run, i) if labelled else None}
            if banded:
                tb, lo_, mean, hi_ = _envelope(t, y[:, i])
                ax.fill_between(tb, lo_, hi_, color=cols[i], alpha=0.22, lw=0)
                ax.plot(tb, mean, **kw)
            else:
                _plot_series(ax, t, y[:, i], max_points=per_line, **kw)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    vmax = {u.max_speed for u in sc.uavs}
    vmin = {u.min_speed for u in sc.uavs}
    if len(vmax) == 1:
        axes[0].axhline(vmax.pop(), color="k", ls="--", lw=1.0, label="max speed")
    if len(vmin) == 1 and (m := vmin.pop()) > 0:
        axes[0].axhline(m, color="k", ls=":", lw=1.0, label="min speed")
    if not labelled:
        axes[0].plot([], [], color="0.3", label=f"UAV1..UAV{n}")
    note = ""
    if banded:
        width = (t[-1] - t[0]) / ENVELOPE_BUCKETS
        note = (f"\nthe speeds chatter: lines are means over {width:.2g} s, "
                "bands their min-max")
    axes[0].set_title(f"{run.name}: UAV velocities{note}")
    axes[-1].set_xlabel("time t [s]")
    axes[-1].set_xlim(t[0], t[-1])
    _outside_legend(axes[0])
    _mark_events(run, fig.axes)
    return _save(fig, path)


def _mark_events(run: _Run, axes) -> None:
    """A vertical line at each event applied (testbed.core.events), named on the first axes."""
    evs = run.summary.get("events") or [
        {"applied_at": e.at, "kind": e.kind} for e in run.scenario.events]
    for j, e in enumerate(evs):
        t = float(e.get("applied_at", e.get("at", 0.0)))
        for ax in axes:
            ax.axvline(t, color="tab:purple", ls="-.", lw=0.9, alpha=0.8)
        top = axes[0]
        top.annotate(e["kind"], (t, 1.0), xycoords=("data", "axes fraction"),
                     xytext=(2, -2 - 9 * (j % 3)), textcoords="offset points", fontsize=7,
                     color="tab:purple", va="top")


# ============================================================================= errors
def _errors(run: _Run, path: Path) -> Path:
    t = run.time
    fig, _ = _new_figure((9.5, 6.5))
    axes = fig.subplots(2, 1, sharex=True)
    ef = run.get("formation_error")
    ev = run.get("velocity_error")
    if ef is None:  # recompute from the states (same definition as testbed.core.metrics)
        p = run.positions - run.scenario.offsets[None]
        d = p - p.mean(axis=1, keepdims=True)
        ef = np.hypot(d[..., 0], d[..., 1]).max(axis=1)
    if ev is None:
        d = run.velocities - run.velocities.mean(axis=1, keepdims=True)
        ev = np.hypot(d[..., 0], d[..., 1]).max(axis=1)
    tol = run.scenario.formation.tolerance
    ef, low_f = _log_safe(ef)
    ev, low_v = _log_safe(ev)
    _plot_series(axes[0], t, ef, color="tab:blue",
                 label=r"formation error $\max_i |\xi_i - r_i - \xi_0|$")
    axes[0].axhline(tol, color="k", ls="--", lw=1.0, label=f"formation tolerance ({tol:g} m)")
    axes[0].set_ylabel("formation error [m]")
    _plot_series(axes[1], t, ev, color="tab:red",
                 label=r"velocity error $\max_i |\zeta_i - \bar\zeta|$")
    axes[1].set_ylabel("velocity error [m/s]")
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(True, which="major", alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    note = "; values <= 0 drawn at the smallest positive one" if (low_f or low_v) else ""
    axes[0].set_title(f"{run.name}: formation and velocity errors (log scale{note})")
    axes[-1].set_xlabel("time t [s]")
    axes[-1].set_xlim(t[0], t[-1])
    _mark_events(run, fig.axes)
    return _save(fig, path)


# ========================================================================= separation
def _separation(run: _Run, path: Path) -> Path:
    sc = run.scenario
    t = run.time
    fig, _ = _new_figure((9.5, 6.5))
    axes = fig.subplots(2, 1, sharex=True)
    sep = run.get("min_separation")
    clr = run.get("min_clearance")
    r_min = float(sc.radii.min()) if sc.n_uavs else 0.0
    d_safe = sc.protocol.d_safe
    contacts = [c for c in run.contacts if isinstance(c, dict)]

    def mark_contacts(ax, kind, y, label):
        cs = [c for c in contacts if c.get("kind") == kind]
        if not cs:
            return
        tc = np.array([float(c.get("time", 0.0)) for c in cs])
        if y is not None:
            k = np.clip(np.searchsorted(t, tc), 0, len(t) - 1)
            yc = y[k]
        else:
            yc = np.zeros_like(tc)
        ax.plot(tc, yc, "x", color="red", ms=9, mew=2, zorder=6,
                label=f"{label} ({len(cs)} episode{'s' if len(cs) != 1 else ''})")

    def mark_min(ax, y, col):
        k = int(np.nanargmin(y))
        ax.plot(t[k], y[k], "v", color=col, mec="k", ms=8, zorder=7, clip_on=False,
                label=f"minimum {y[k]:.3g} m at t = {t[k]:.3g} s")

    ax = axes[0]
    if sep is not None and np.isfinite(sep).any():
        sep_log = _log_safe(sep)[0]
        _plot_series(ax, t, sep_log, color="tab:blue", label="min separation (centres)")
        ax.axhline(2 * r_min, color="red", ls="-", lw=1.0,
                   label=f"contact: 2 min r_i = {2 * r_min:g} m")
        ax.axhline(d_safe, color="k", ls="--", lw=1.0, label=f"d_safe = {d_safe:g} m")
        mark_min(ax, sep, "tab:blue")
        mark_contacts(ax, "uav_uav", sep_log, "UAV-UAV contact")
        ax.set_yscale("log")
        _readable_log_ticks(ax)
    else:
        ax.text(0.5, 0.5, "fewer than two UAVs: no separation", transform=ax.transAxes,
                ha="center", va="center")
    ax.set_ylabel("min UAV-UAV distance [m]")
    ax.set_title(f"{run.name}: closest approach between UAVs and to obstacles")

    ax = axes[1]
    if clr is not None and np.isfinite(clr).any():
        _plot_series(ax, t, clr, color="tab:green", label="min clearance (surface to surface)")
        ax.axhline(0.0, color="red", ls="-", lw=1.0, label="contact: clearance = 0 m")
        ax.axhline(d_safe, color="k", ls="--", lw=1.0, label=f"d_safe = {d_safe:g} m")
        mark_min(ax, clr, "tab:green")
        mark_contacts(ax, "uav_obstacle", clr, "UAV-obstacle contact")
        # show the zero line even when the clearance stays large
        lo, hi = ax.get_ylim()
        ax.set_ylim(min(lo, -0.05 * (hi - lo)), hi)
    else:
        ax.text(0.5, 0.5, "no obstacles in this scenario", transform=ax.transAxes,
                ha="center", va="center", color="0.3")
        ax.set_yticks([])
    ax.set_ylabel("min UAV-obstacle clearance [m]")
    ax.set_xlabel("time t [s]")
    ax.set_xlim(t[0], t[-1])
    for a in axes:
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="best", fontsize="small")
    _mark_events(run, fig.axes)
    return _save(fig, path)


# ============================================================================= energy
def _energy(run: _Run, path: Path) -> Path:
    t = run.time
    dt = run.scenario.dt
    fig, _ = _new_figure((9.5, 6.0))
    events = [(name, label, col, forward, run.get(name)) for name, label, col, forward
              in _EVENT_FLAGS]
    events = [e for e in events if e[4] is not None and np.any(e[4] > 0)]
    rows = max(1, len(events))
    axes = fig.subplots(2, 1, sharex=True, height_ratios=[4, 0.45 * rows + 0.3])
    ax, strip = axes
    e = run.get("energy")
    if e is not None and np.isfinite(e).any():
        _plot_series(ax, t, _log_safe(e)[0], color="k", lw=1.2, label="V (eq. 20)")
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "no energy series in this run", transform=ax.transAxes,
                ha="center", va="center")
    merge = max(1, len(t) // 1000)  # join runs closer than 0.1 % of the run
    extra: list = []
    for row, (name, label, col, forward, flag) in enumerate(events):
        runs = _runs(flag, merge)
        # sample k flags step k -> k+1 (clamps) or k-1 -> k (the others)
        spans = [((a if forward else a - 1) * dt, (b - a) * dt) for a, b in runs]
        spans = [(max(s, t[0]), max(w, (t[-1] - t[0]) / 1500)) for s, w in spans]
        steps = int(np.count_nonzero(flag > 0))
        if name in ("topology_switched", "contact") and len(runs) <= 50:
            for a, _b in runs:  # rare point events: also a line through the V panel
                ax.axvline(a * dt, color=col, ls=":", lw=1.0, zorder=1)
        strip.broken_barh(spans, (rows - 1 - row + 0.1, 0.8), facecolors=col)
        extra.append(Patch(color=col, label=f"{label} ({steps} steps, lower panel)"))
    strip.set_ylim(0, rows)
    strip.set_yticks([rows - 1 - r + 0.5 for r in range(len(events))],
                     [ev[1] for ev in events], fontsize="small")
    if not events:
        strip.text(0.5, 0.5, "no clamp, topology switch, d0 change or contact in this run",
                   transform=strip.transAxes, ha="center", va="center", fontsize="small",
                   color="0.3")
        strip.set_yticks([])
    strip.set_xlabel("time t [s]")
    strip.set_xlim(t[0], t[-1])
    strip.grid(True, axis="x", alpha=0.3)
    ax.set_ylabel("energy V [m$^2$/s$^2$]")
    ax.grid(True, which="major", alpha=0.3)
    ax.set_title(f"{run.name}: energy V and the steps where its decrease is not guaranteed")
    ax.legend(handles=ax.get_legend_handles_labels()[0] + extra, loc="upper right",
              fontsize="small")
    _mark_events(run, fig.axes)
    return _save(fig, path)


# ================================================================================ API
def write_figures(run_dir, out_dir: str | os.PathLike | None = None, *,
                  max_read_bytes: int | None = None) -> list[Path]:
    """Draw the run in run_dir (a directory as written by ``testbed run --out`` /
    ``write_outputs``) into PNGs in out_dir (default ``run_dir/figures``); returns their
    paths in :data:`FIGURES` order.

    run_dir may also be an in-memory ``testbed.RunResult``; out_dir is then required.
    Raises FileNotFoundError (naming the file) when series.npz or scenario.json is
    missing, ValueError when the positions/velocities were not kept,
    ``testbed.io.rundir.RunDirError`` for a damaged or crafted directory.
    """
    if not isinstance(run_dir, (str, os.PathLike)):  # a RunResult (testbed.loop.sim)
        if out_dir is None:
            raise ValueError("write_figures(result, out_dir): out_dir is required for a RunResult")
        run = _Run.from_result(run_dir)
    else:
        run = _Run(Path(run_dir), max_read_bytes)
    out = Path(out_dir) if out_dir is not None else run.dir / "figures"
    out.mkdir(parents=True, exist_ok=True)
    drawers = (_trajectories, _velocities, _errors, _separation, _energy)
    return [draw(run, out / name) for draw, name in zip(drawers, FIGURES)]


# ============================================================================ compare
# the box plots of ``testbed compare``: (record key, axis label)
COMPARE_METRICS = (
    ("min_separation", "min separation [m]"),
    ("min_clearance", "min clearance [m]"),
    ("arrival_time", "arrival time [s]"),
    ("formation_error_final", "final formation error [m]"),
    ("control_effort", "control effort, mean |a| [m/s^2]"),
    ("contact_episodes", "contact episodes per run"),
)


def compare_figures(records: dict, per: dict, first: dict, scenarios: dict,
                    out_dir: str | os.PathLike) -> list[Path]:
    """The figures of ``testbed compare`` into out_dir: ``box_<metric>.png`` (one panel per
    scenario, one box per controller, every seed's value as a dot), ``success.png``
    (success rate with its Wilson 95 % interval per scenario and controller) and
    ``trajectories_<scenario>.png`` (each controller's first-seed paths overlaid).

    records: scenario -> controller -> list of per-run records (``compare.record``);
    per: ``compare.statistics``' first result; first: scenario -> controller ->
    positions (K+1, N, 2) of the first seed; scenarios: name -> Scenario."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = list(records)
    ctrls = list(next(iter(records.values()))) if names else []
    cols = matplotlib.colormaps["tab10"]
    colour = {c: cols(i % 10) for i, c in enumerate(ctrls)}
    paths = []
    for key, label in COMPARE_METRICS:
        fig, _ = _new_figure((3.2 * max(len(names), 1) + 0.8, 3.6))
        axes = fig.subplots(1, max(len(names), 1), squeeze=False)[0]
        for ax, scen in zip(axes, names):
            _box_panel(ax, scen, records[scen], key, ctrls, colour)
        axes[0].set_ylabel(label)
        paths.append(_save(fig, out / f"box_{key}.png"))
    paths.append(_success_figure(per, names, ctrls, colour, out / "success.png"))
    for scen in names:
        runs = first.get(scen, {})
        if runs:
            paths.append(_compare_trajectories(scen, scenarios[scen], runs, colour,
                                               out / f"trajectories_{scen}.png"))
    return paths


def _box_panel(ax, scen: str, records: dict, key: str, ctrls: list, colour: dict) -> None:
    """One scenario's panel of a box figure: a box per controller of the records' finite
    values of ``key``, each value a dot ("none" where a controller has none)."""
    data = [[float(r[key]) for r in records[c]
             if r[key] is not None and math.isfinite(float(r[key]))] for c in ctrls]
    pos = np.arange(1, len(ctrls) + 1)
    shown = [d if d else [math.nan] for d in data]
    ax.boxplot(shown, positions=pos, widths=0.6, showfliers=False)
    for x, d, c in zip(pos, data, ctrls):
        if d:
            jit = np.linspace(-0.15, 0.15, len(d)) if len(d) > 1 else np.zeros(1)
            ax.plot(x + jit, d, "o", ms=3, color=colour[c], alpha=0.7)
        else:
            ax.annotate("none", (x, 0.5), xycoords=("data", "axes fraction"),
                        ha="center", fontsize=8, color="0.4")
    ax.set_xticks(pos, ctrls, rotation=30, fontsize=8)
    if not any(data):  # no run has a value here (e.g. none arrived)
        ax.set_yticks([])
    ax.set_title(scen, fontsize=10)
    ax.grid(True, axis="y", alpha=0.3)


def _success_figure(per: dict, names: list, ctrls: list, colour: dict, path: Path) -> Path:
    """``success.png``: the success rate per scenario and controller, with its Wilson
    95 % interval as error bars."""
    fig, _ = _new_figure((max(4.0, 1.2 * len(names) * max(len(ctrls), 1) * 0.5 + 2.0), 3.8))
    ax = fig.add_subplot()
    width = 0.8 / max(len(ctrls), 1)
    for j, c in enumerate(ctrls):
        x = np.arange(len(names)) + (j - (len(ctrls) - 1) / 2) * width
        rate = [per[s][c]["success"]["rate"] or 0.0 for s in names]
        lo = [per[s][c]["success"]["wilson95"][0] for s in names]
        hi = [per[s][c]["success"]["wilson95"][1] for s in names]
        err = np.array([[r - a for r, a in zip(rate, lo)], [b - r for r, b in zip(rate, hi)]])
        ax.bar(x, rate, width, color=colour[c], label=c, yerr=err, capsize=3)
    ax.set_xticks(np.arange(len(names)), names)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (0 contacts, goal reached)")
    ax.set_title("success with Wilson 95 % intervals")
    _outside_legend(ax)
    return _save(fig, path)


def _compare_trajectories(scen: str, sc, runs: dict, colour: dict, path: Path) -> Path:
    """``trajectories_<scenario>.png``: each controller's paths of the first seed
    (controller -> positions (K+1, N, 2)) overlaid, dots at their ends, circles at the
    start."""
    pts = [p.reshape(-1, 2) for p in runs.values()]
    lo = np.nanmin(np.concatenate(pts), axis=0)
    hi = np.nanmax(np.concatenate(pts), axis=0)
    if len(sc.obstacle_radii):
        c0, r0 = sc.obstacle_centers, sc.obstacle_radii[:, None]
        lo, hi = np.minimum(lo, (c0 - r0).min(0)), np.maximum(hi, (c0 + r0).max(0))
    ext = np.maximum(hi - lo, 1e-6)
    fig, _ = _new_figure((8.5, float(np.clip(6.0 * ext[1] / ext[0] + 1.0, 4.0, 9.0))))
    ax = fig.add_subplot()
    for c, r in zip(sc.obstacle_centers, sc.obstacle_radii):
        ax.add_patch(Circle(c, r, facecolor="0.6", edgecolor="0.2", alpha=0.8, zorder=1))
    if sc.target is not None:
        tp = np.asarray(sc.target.position, float)
        ax.plot(*tp, marker="*", ms=16, color="gold", mec="darkgoldenrod", ls="", zorder=9)
    handles = []
    styles = ("-", "--", "-.", ":")  # paths that coincide stay visible
    for j, (c, pos) in enumerate(runs.items()):
        stride, ls = _stride(len(pos)), styles[j % len(styles)]
        for i in range(pos.shape[1]):
            ax.plot(pos[stride, i, 0], pos[stride, i, 1], color=colour[c], lw=1.2, ls=ls,
                    alpha=0.8, zorder=3)
        ax.plot(pos[-1, :, 0], pos[-1, :, 1], "o", color=colour[c], ms=4, zorder=5)
        handles.append(Line2D([], [], color=colour[c], ls=ls, label=c))
    # the start, of the last controller's run (the seed is the same: every run starts there)
    ax.plot(pos[0, :, 0], pos[0, :, 1], "o", mfc="none", mec="k", ms=6, zorder=6)
    handles.append(Line2D([], [], marker="o", mfc="none", mec="k", ls="", label="start"))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{scen}: first seed of each controller (dots: the end)")
    ax.grid(True, alpha=0.3)
    _outside_legend(ax, handles)
    return _save(fig, path)


# ============================================================================= a study
_LINE_STYLES = ("-", "--", ":", "-.")
_MARKERS = ("o", "s", "^", "D", "v")


def _column(rows: list[dict], key: str | None) -> str | None:
    """The row column a key names: itself, or ``grid.KEY``; ValueError naming the keys a
    study varies when neither is a column."""
    if key is None:
        return None
    for name in (key, f"grid.{key}"):
        if any(name in r for r in rows):
            return name
    varied = sorted({k for r in rows for k in r if k.startswith(("grid.", "random."))})
    raise ValueError(f"{key}: not a column of the study's rows (varied: "
                     f"{', '.join(varied) or 'none'})")


def _order(values) -> list:
    """Distinct values sorted: numbers by value, then anything else by its text."""
    def key(v):
        num = isinstance(v, (int, float)) and not isinstance(v, bool)
        return (0, v, "") if num else (1, 0, str(v))
    return sorted(dict.fromkeys(values), key=key)


def _hashable(v):
    """A cell as a dict key: arrays (a varied position, ...) as tuples."""
    return tuple(_hashable(x) for x in v) if isinstance(v, list) else v


def success_points(rows: list[dict], x: str, lines: str | None = None) -> list[dict]:
    """The success rate per (scenario, controller, lines value, x value), pooled over every
    other varied value and seed: ``{"scenario", "controller", "line", "x", "k", "n",
    "rate", "lo", "hi"}`` in that order of keys (lo, hi: the Wilson 95 % interval,
    :func:`testbed.io.results.wilson`). Rows without a ``scenario`` column are one
    scenario, None; a row without the x column is left out."""
    from .results import wilson

    xc, lc = _column(rows, x), _column(rows, lines)
    groups: dict[tuple, list[int]] = {}
    for r in rows:
        if r.get(xc) is None:
            continue
        key = (r.get("scenario"), r["controller"], _hashable(r.get(lc)) if lc else None,
               _hashable(r[xc]))
        groups.setdefault(key, [0, 0])
        groups[key][0] += bool(r.get("success"))
        groups[key][1] += 1
    scen = list(dict.fromkeys(k[0] for k in groups))
    ctrl = list(dict.fromkeys(k[1] for k in groups))
    line = _order([k[2] for k in groups])
    xs = _order([k[3] for k in groups])
    out = []
    for key in sorted(groups, key=lambda k: (scen.index(k[0]), ctrl.index(k[1]),
                                             line.index(k[2]), xs.index(k[3]))):
        k, n = groups[key]
        lo, hi = wilson(k, n)
        out.append(dict(zip(("scenario", "controller", "line", "x"), key, strict=True))
                   | {"k": k, "n": n, "rate": k / n, "lo": lo, "hi": hi})
    return out


def success_figure(rows: list[dict], path: str | os.PathLike, x: str,
                   lines: str | None = None, title: str | None = None
                   ) -> tuple[Path, list[dict]]:
    """Write the success figure of a study's rows to ``path`` (PNG): a panel per scenario,
    the success rate against ``x`` (a row column, or a grid key without ``grid.``) per
    controller (colour) and value of ``lines`` (line style), each with its Wilson 95 %
    band drawn as an error bar; each controller and line is drawn a little apart from the
    others (2.5 % of the x range in all), so equal rates do not hide each other. Values
    of ``x`` that are not numbers, or numbers spaced unevenly (the largest gap more than
    three times the smallest, e.g. delays 0, 0.05, 0.1, ..., 1 s), stand evenly spaced,
    labelled with their values. Returns the path and the points drawn
    (:func:`success_points`). ValueError: no row has ``x``, or a key is not a column."""
    pts = success_points(rows, x, lines)
    if not pts:
        raise ValueError(f"{x}: no row has a value for it")
    scen = list(dict.fromkeys(p["scenario"] for p in pts))
    ctrl = list(dict.fromkeys(p["controller"] for p in pts))
    line = list(dict.fromkeys(p["line"] for p in pts))
    xs = _order([p["x"] for p in pts])
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xs)
    cols = matplotlib.colormaps["tab10"]
    fig, _ = _new_figure((4.2 * len(scen) + 1.8, 3.9))
    axes = fig.subplots(1, len(scen), squeeze=False, sharey=True)[0]
    if numeric and len(xs) > 2:
        gaps = np.diff(np.asarray(xs, dtype=float))
        numeric = bool(gaps.max() <= 3.0 * gaps.min())  # else: evenly spaced, labelled
    span = (max(xs) - min(xs) if numeric else len(xs) - 1) or 1.0
    series = [(ci, li) for ci in range(len(ctrl)) for li in range(len(line))]
    dodge = 0.025 * span / max(len(series) - 1, 1)
    for ax, sc in zip(axes, scen, strict=True):
        for j, (ci, li) in enumerate(series):
            p = [q for q in pts if q["scenario"] == sc and q["controller"] == ctrl[ci]
                 and q["line"] == line[li]]
            if not p:
                continue
            at = dodge * (j - (len(series) - 1) / 2)
            xv = [(q["x"] if numeric else xs.index(q["x"])) + at for q in p]
            rate = np.array([q["rate"] for q in p])
            ax.errorbar(xv, rate, yerr=[rate - [q["lo"] for q in p],
                                        np.array([q["hi"] for q in p]) - rate],
                        fmt=_MARKERS[li % len(_MARKERS)], ls=_LINE_STYLES[li % len(_LINE_STYLES)],
                        color=cols(ci % 10), ms=4, lw=1.4, elinewidth=0.7, capsize=2,
                        alpha=0.9)
        if not numeric:
            ax.set_xticks(range(len(xs)), [f"{v:g}" if isinstance(v, float) else str(v)
                                           for v in xs], fontsize=8)
        ax.set_title(str(sc) if sc is not None else (title or ""), fontsize=10)
        ax.set_xlabel(_column(rows, x))
        ax.set_ylim(-0.03, 1.03)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("success rate, Wilson 95 % band")
    handles = [Line2D([], [], color=cols(i % 10), lw=2, label=c) for i, c in enumerate(ctrl)]
    if lines is not None:
        handles += [Line2D([], [], color="0.3", ls=_LINE_STYLES[i % len(_LINE_STYLES)],
                           marker=_MARKERS[i % len(_MARKERS)], ms=4,
                           label=f"{_column(rows, lines)} = {v}") for i, v in enumerate(line)]
    _outside_legend(axes[-1], handles)
    if title and scen != [None]:
        fig.suptitle(title, fontsize=11)
    return _save(fig, Path(path)), pts
