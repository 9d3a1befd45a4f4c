"""Honest metrics, computed incrementally step by step.

Per sample k (state at t = k dt, k = 0..K):
- formation centre xi_0 = mean_i (xi_i - r_i); formation error e_f = max_i |xi_i - r_i - xi_0| [m]
- velocity disagreement e_v = max_i |zeta_i - mean_j zeta_j| [m/s]
- goal distance |xi_0 - xi_G| [m]
- min separation: smallest centre distance between two UAVs [m] (exact, every sample)
- min clearance: smallest |xi_i - c_k| - R_k - r_i [m] (exact; negative = penetration)
- V: the energy of eq. (20), corrected (from the controller)
- weight_on_count: UAVs with the obstacle weight on (Remark 2)

The per-state spreads (:func:`spreads`) and the running values over the samples
(:func:`running_step`) are laws compiled by :mod:`testbed.core.jit`, written once: the
loop's samples and a compiled chunk's (:func:`running_after`) go through them. The summary keys are the contract of ``spec/scenario-format.md``; the series are kept
only when asked (``keep_series``) so a million-step run stays flat in memory.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from .arrays import amax, amin, row_norms2, rows, sub_row
from .jit import law, typed
from .spatial import ObstacleIndex, triu_pairs, uav_pairs
from .spatial import compiled as spatial_law

SERIES = (
    "time", "formation_error", "velocity_error", "goal_distance", "min_separation",
    "min_clearance", "energy", "weight_on_count", "speed_min", "speed_max",
    "centre_x", "centre_y", "heading_clamped", "speed_clamped", "topology_switched",
    "d0_changed", "contact",
)
# the per-step scalars a recording carries under metrics/<name>
RECORDED_SCALARS = (
    "formation_error", "velocity_error", "goal_distance", "min_separation", "min_clearance",
    "energy", "weight_on_count", "speed_min", "speed_max",
)
# MetricsTracker's running values, in the order running_step carries them (None as nan)
RUNNING = (
    "min_sep", "min_clear", "_form_ok_from", "goal_time", "ef_max_after", "spread_max_after",
    "avoid_samples", "ef_max_avoid", "t_leave", "_prev_weight", "_orbit_sum", "_orbit_n",
    "_orbit_min", "_orbit_max", "_prev_energy", "_prev_clamped", "energy_initial",
    "energy_increases", "energy_rise_max", "energy_rises_broken", "samples")
# summary keys of the paper's notions: left out for a controller that does not report them
WEIGHT_KEYS = ("avoidance_time", "formation_error_max_during_avoidance", "avoidance_end_time",
               "reform_time")
ENERGY_KEYS = ("energy_initial", "energy_final", "energy_ratio_final", "energy_increases",
               "energy_rise_max", "energy_rises_with_broken_assumptions")
ENERGY_RISE_TOL = 1e-12  # relative rise of V per step that counts as an increase
# Below eps * V(0) the energy is round-off (the state's differences are then ~1e-8 of
# their starting size and V's last digits are noise): rises there are not counted.
ENERGY_FLOOR = float(np.finfo(float).eps)
_CONTACT = SERIES.index("contact")
_NONE_AS_NAN = ("_form_ok_from", "goal_time", "t_leave")
_INTEGERS = ("avoid_samples", "_orbit_n", "energy_increases", "energy_rises_broken", "samples")
_FLAGS = ("_prev_weight", "_prev_clamped")
_ZERO = _INTEGERS + _FLAGS + ("_orbit_sum", "energy_rise_max")  # 0 at the start, not nan


def predicted_orbit_radius(scenario) -> float | None:
    """Radius of the formation centre's circle under a rotating v0 (Case 1).

    The consensus and pair terms sum to zero over the swarm, so the centre c obeys
    c'' = -k3 eps (c - xi_G) - kv (c' - v0(t)); for v0 = V0 [-sin wt, cos wt] its steady
    state is a circle about xi_G of radius kv V0 / sqrt((k3 eps - w^2)^2 + (kv w)^2).
    None unless v0 rotates, there is a target and every UAV is attracted.
    """
    p = scenario.protocol
    if not p.v0.rotating or scenario.target is None or p.attraction == "leader":
        return None
    w = 2.0 * math.pi / p.v0.period
    return p.kv * p.v0.speed / math.hypot(p.k3 * p.epsilon - w * w, p.kv * w)


def goal_distance(centre, target) -> float:
    """|xi_0 - xi_G| [m] as sqrt(dx dx + dy dy): plain arithmetic, not numpy's dot (BLAS),
    whose rounding depends on the CPU's kernel."""
    dx, dy = float(centre[0]) - float(target[0]), float(centre[1]) - float(target[1])
    return math.sqrt(dx * dx + dy * dy)


def min_separation(positions: np.ndarray, grid=None) -> float:
    """Smallest centre distance between two UAVs [m]; nan for N < 2. grid: the compiled
    grid search (``core.spatial.compiled("grid_pairs")``) for large swarms, the same number."""
    n = len(positions)
    if n < 2:
        return math.nan
    if n <= 400:
        i, j = triu_pairs(n)
        rel = positions[i] - positions[j]
        return float(np.sqrt(np.einsum("ij,ij->i", rel, rel).min()))
    if not np.isfinite(positions).all():  # a blown-up state (its last sample): nan
        return math.nan
    if grid is not None:
        best = _grid_min_separation(positions, grid)
        if best is not None:
            return best
    d, _ = cKDTree(positions).query(positions, k=2)
    return float(d[:, 1].min())


SAMPLES = 32  # points whose nearest neighbour bounds a large swarm's smallest distance
BOUND_MARGIN = 1e-9  # relative: the search radius above that bound (rounding at the edge)
SEARCH_MARGIN = 1e-9  # [m] a cached minimum's list is trusted only this far inside its reach
TIME_TOL = 1e-9  # [s] a sample this close before settle_time / orbit_after counts as after it
RISE_FLOOR = 1e-300  # the energy rise's denominator, |V| floored (V is 0 at rest)
# the argument types of the laws called from Python (core.jit.signature)
SIGNATURES = {"spreads": "rf2 rf2 wf1", "running_step": "rf2 wf1 rf1"}


@law(inline=True)
def spread(a):
    """(mean of the rows, max_i |a_i - mean|^2) of an (N, 2) array: the rows summed one
    after the other from the first (as numpy's reduction over axis 0 of a C-ordered (N, 2)
    array does), divided by N; the maximum propagates nan as numpy's maximum does."""
    n = a.shape[0]
    s0 = a[0, 0]
    s1 = a[0, 1]
    for i in range(1, n):
        s0 += a[i, 0]
        s1 += a[i, 1]
    c0 = s0 / n
    c1 = s1 / n
    m = -math.inf
    for i in range(n):
        d0 = a[i, 0] - c0
        d1 = a[i, 1] - c1
        q = d0 * d0 + d1 * d1
        if m == m and (q > m or q != q):
            m = q
    return c0, c1, m


@law
def spreads(pf, v, out):
    """out = [xi_0 x, xi_0 y, e_f^2, e_v^2] for pf = xi - r and v = zeta (N >= 1): the
    formation centre xi_0 = mean_i pf_i [m], e_f^2 = max_i |pf_i - xi_0|^2 [m^2] and
    e_v^2 = max_i |zeta_i - mean zeta|^2 [m^2/s^2]."""
    c0, c1, m = spread(pf)
    out[0] = c0
    out[1] = c1
    out[2] = m
    out[3] = spread(v)[2]


@law(inline=True)
def _nanmax(a, b):
    """max(a, b) as Python's max, nan meaning no value yet."""
    if a != a:
        return b
    if b != b:
        return a
    return b if b > a else a


@law
def running_step(rows, st, cfg):
    """The running values of the summary (st, in RUNNING's order) carried over the
    samples ``rows`` (SERIES order), one after the other: the minima of separation and
    clearance, the formation's and the goal's times, the windows after settle_time and
    orbit_after, the avoidance (weight on), and V's rises (:meth:`MetricsTracker.observe`
    says what each is). cfg = [formation tolerance, has a target, its tolerance, has a settle
    time, settle_time - TIME_TOL, has orbit_after, orbit_after - TIME_TOL, the orbit's centre x,
    y, ENERGY_FLOOR, ENERGY_RISE_TOL]."""
    for j in range(rows.shape[0]):
        r = rows[j]
        t, ef, gd, sep, clr, energy = r[0], r[1], r[3], r[4], r[5], r[6]
        count, s_min, s_max, cx, cy = r[7], r[8], r[9], r[10], r[11]
        hc, sc, switched, d0c, contact = r[12], r[13], r[14], r[15], r[16]
        if sep == sep and not sep >= st[0]:
            st[0] = sep
        if clr == clr and not clr >= st[1]:
            st[1] = clr
        if ef <= cfg[0]:
            if st[2] != st[2]:
                st[2] = t
        else:
            st[2] = math.nan
        if cfg[1] != 0.0 and st[3] != st[3] and gd <= cfg[2]:
            st[3] = t
        if cfg[3] != 0.0 and t >= cfg[4]:
            st[4] = _nanmax(st[4], ef)
            st[5] = _nanmax(st[5], s_max - s_min)
        weight = count > 0.0
        if weight:
            st[6] += 1.0
            st[7] = _nanmax(st[7], ef)
        elif st[9] != 0.0:
            st[8] = t
        st[9] = 1.0 if weight else 0.0
        if cfg[5] != 0.0 and t >= cfg[6]:
            dx = cx - cfg[7]
            dy = cy - cfg[8]
            rad = math.sqrt(dx * dx + dy * dy)
            st[10] += rad
            st[11] += 1.0
            if rad < st[12]:
                st[12] = rad
            if rad > st[13]:
                st[13] = rad
        prev = st[14]
        if st[20] == 0.0:
            st[16] = energy
        elif math.isfinite(energy) and math.isfinite(prev) and prev > cfg[9] * abs(st[16]):
            broken = st[15] != 0.0 or switched != 0.0 or d0c != 0.0 or contact != 0.0
            ap = abs(prev)
            rise = (energy - prev) / (RISE_FLOOR if RISE_FLOOR > ap else ap)
            if rise > cfg[10]:
                if broken:
                    st[19] += 1.0
                else:
                    st[17] += 1.0
            if not broken and rise > st[18]:
                st[18] = rise
        st[14] = energy
        st[15] = 1.0 if (hc != 0.0 or sc != 0.0) else 0.0
        st[20] += 1.0


def _sample_rows(n: int) -> np.ndarray:
    """SAMPLES row indices spread over 0 .. n - 1 (fixed: no random draw)."""
    return np.unique(np.linspace(0, n - 1, min(SAMPLES, n)).astype(np.intp))


def _grid_min_separation(positions: np.ndarray, grid) -> float | None:
    """:func:`min_separation` of finite positions by one grid search: the nearest
    neighbour of SAMPLES spread-out points (brute force) bounds the smallest distance from
    above, so the pairs within that bound (and a margin) hold the closest pair, whose
    sqrt(dx dx + dy dy) is the number cKDTree's query gives. The pairs searched are those
    closer than a sampled point's nearest neighbour, however the swarm is spread. None
    when the bound or the swarm's extent is not a finite number (the tree then)."""
    with np.errstate(over="ignore", invalid="ignore"):  # (huge coordinates: the tree)
        extent = np.maximum.reduce(positions, axis=0) - np.minimum.reduce(positions, axis=0)
        if not float(np.add.reduce(extent)) < 1e150:  # (its squares would overflow)
            return None
        s = _sample_rows(len(positions))
        rel = positions[None, :, :] - positions[s][:, None, :]  # (S, N, 2)
        d2 = np.einsum("ijk,ijk->ij", rel, rel)
    d2[np.arange(len(s)), s] = np.inf  # (each point itself)
    bound = math.sqrt(float(np.minimum.reduce(d2, axis=None)))
    if not math.isfinite(bound):
        return None
    i, j = uav_pairs(positions, bound * (1.0 + BOUND_MARGIN) + 1e-300, grid)
    return math.sqrt(float(amin(row_norms2(rows(positions, i) - rows(positions, j)))))


class _SeparationList:
    """The smallest centre distance, exactly as :func:`min_separation` gives it, from a
    candidate list reused across calls.

    At a build (a call of :func:`min_separation`) the candidates are the pairs within
    m + skin (m: the smallest distance then). A pair outside the list was farther than
    m + skin then, so it is farther than m + skin - 2 D now (D bounds how far two points
    moved apart: the largest displacement since, or the largest displacement relative to
    point 0's). While the candidates' smallest distance is within that bound it is the
    smallest of all pairs; it is sqrt(dx dx + dy dy) of the same coordinates, the number
    the brute force and cKDTree's query compute for that pair.
    """

    MARGIN = SEARCH_MARGIN

    def __init__(self, skin: float = 2.0, grid=None):
        self.skin = float(skin)
        self.grid = grid  # the compiled grid search for the builds (the same values)
        self._ref = None
        self._i = self._j = None
        self._radius = -math.inf
        self.builds = 0

    def __call__(self, positions: np.ndarray) -> float:
        if self._ref is not None and self._ref.shape == positions.shape:
            rel = rows(positions, self._i) - rows(positions, self._j)
            best = math.sqrt(float(amin(row_norms2(rel))))
            moved = positions - self._ref
            d = math.sqrt(float(amax(row_norms2(moved))))
            if best + 2.0 * d + self.MARGIN <= self._radius:
                return best
            d = math.sqrt(float(amax(row_norms2(sub_row(moved, moved[0])))))
            if best + 2.0 * d + self.MARGIN <= self._radius:
                return best
        best = min_separation(positions, self.grid)
        if not math.isfinite(best):
            self._ref = None
            return best
        self._radius = best + self.skin
        self._i, self._j = uav_pairs(positions, self._radius + self.MARGIN, self.grid)
        self._ref = None if not len(self._i) else positions.copy()
        self.builds += 1
        return best


class _ClearanceList:
    """The smallest UAV-obstacle clearance, exactly as :func:`min_clearance` gives it, from
    a candidate list reused across calls.

    At a build (a call of :func:`min_clearance`, value m) the candidates are the pairs
    with clearance |xi_i - c_k| - R_k - r_i <= T = m + skin. Any other pair's clearance
    was above T then, so it is above T - D now (D: the largest displacement since); while
    the candidates' smallest clearance is within that it is the smallest of all, computed
    as (|xi - c| - R) - r from the same coordinates as the brute force (and cKDTree).
    """

    MARGIN = SEARCH_MARGIN

    def __init__(self, index: ObstacleIndex, radii: np.ndarray, tree, skin: float = 2.0,
                 grid=None):
        self.index = index
        self.radii = radii
        self.tree = tree
        self.skin = float(skin)
        self.grid = grid  # spatial.compiled("grid_near") for the builds' searches (the same values)
        self._ref = None
        self._limit = -math.inf
        self.builds = 0

    def __call__(self, positions: np.ndarray) -> float:
        if self._ref is not None and self._ref.shape == positions.shape:
            rel = rows(positions, self._ci) - self._cc
            best = float(amin((np.sqrt(row_norms2(rel)) - self._cr) - self._ri))
            moved = positions - self._ref
            d = math.sqrt(float(amax(row_norms2(moved))))
            if best + d + self.MARGIN <= self._limit:
                return best
        ix = self.index
        best = None
        if self.grid is not None and len(positions) * len(ix) > 40_000 \
                and np.isfinite(positions).all():
            best = self._near_min(positions)
        if best is None:
            best = min_clearance(positions, self.radii, ix.centers, ix.radii, self.tree)
        if not math.isfinite(best):
            self._ref = None
            return best
        self._limit = best + self.skin
        self._ci, ck = ix.near(positions, self._limit + self.MARGIN + self.radii, self.grid)
        if not len(self._ci):
            self._ref = None
            return best
        self._cc, self._cr = rows(ix.centers, ck), ix.radii[ck]
        self._ri = self.radii[self._ci]
        self._ref = positions.copy()
        self.builds += 1
        return best


    def _near_min(self, positions: np.ndarray) -> float | None:
        """:func:`min_clearance` of finite positions by one search of the grid: the
        smallest clearance of SAMPLES spread-out UAVs (brute force over every obstacle)
        bounds it from above, so the pairs with a clearance within that bound (and a
        margin) hold the closest pair, whose (|xi - c| - R) - r is the brute force's
        number. None when the bound is not a finite number (min_clearance then)."""
        ix = self.index
        c = ix.centers
        s = _sample_rows(len(positions))
        with np.errstate(over="ignore", invalid="ignore"):  # (huge coordinates: not here)
            rel = positions[s][:, None, :] - c[None, :, :]  # (S, M, 2)
            surf = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel)) - ix.radii[None, :]
            bound = float(amin(surf.min(axis=1) - self.radii[s]))
        if not math.isfinite(bound):
            return None
        t = bound + BOUND_MARGIN * (1.0 + abs(bound))
        i, k = ix.near(positions, t + self.radii, self.grid)
        rel = rows(positions, i) - rows(c, k)
        return float(amin((np.sqrt(row_norms2(rel)) - ix.radii[k]) - self.radii[i]))


def min_clearance(positions: np.ndarray, radii: np.ndarray, centers: np.ndarray,
                  obstacle_radii: np.ndarray, tree: cKDTree | None = None) -> float:
    """Smallest |xi_i - c_k| - R_k - r_i over UAVs and obstacles [m]; nan without obstacles.

    Exact: with a tree over obstacle centres it takes the k nearest centres and falls back
    to brute force for the rows where a farther, larger obstacle could still be closer.
    """
    m = len(obstacle_radii)
    if m == 0 or len(positions) == 0:
        return math.nan
    if tree is None or len(positions) * m <= 40_000:
        rel = positions[:, None, :] - centers[None, :, :]
        surf = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel)) - obstacle_radii[None, :]
        return float((surf.min(axis=1) - radii).min())
    if not np.isfinite(positions).all():  # a blown-up state: brute force (nan-aware)
        return min_clearance(positions, radii, centers, obstacle_radii, None)
    k = min(m, 8)
    d, idx = tree.query(positions, k=k)
    surf = d - obstacle_radii[idx]
    best = surf.min(axis=1)
    unsure = (d[:, -1] - obstacle_radii.max()) < best if k < m else np.zeros(len(best), bool)
    if np.any(unsure):
        rel = positions[unsure][:, None, :] - centers[None, :, :]
        s2 = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel)) - obstacle_radii[None, :]
        best[unsure] = s2.min(axis=1)
    return float((best - radii).min())


class MetricsTracker:
    """Observes one sample per control step and keeps running extremes and times.

    Everything the summary needs is O(1) memory; ``keep_series`` also keeps the per-sample
    series (one tuple of floats per sample) for figures.
    """

    def __init__(self, scenario, keep_series: bool = True, *, pair_grid=None, near_grid=None):
        """pair_grid, near_grid: the grid searches of large swarms' separation and clearance
        (``core.spatial.compiled("grid_pairs")``, ``("grid_near")``), or None (the tree)."""
        self.sc = scenario
        self.offsets = scenario.offsets
        self.radii = scenario.radii
        self.centers = scenario.obstacle_centers
        self.obstacle_radii = scenario.obstacle_radii
        self._tree = cKDTree(self.centers) if len(self.obstacle_radii) > 64 else None
        self._r_max = float(self.radii.max()) if len(self.radii) else 0.0
        self.target = None if scenario.target is None else np.asarray(scenario.target.position)
        self._target_xy = None if self.target is None else tuple(map(float, self.target))
        self.keep_series = keep_series
        self._spread_out = np.empty(4)
        self._rows: list[tuple] = []  # the series: one tuple per sample (keep_series)
        self.last = {}
        mp = scenario.metrics
        self.settle_time = mp.settle_time
        self.orbit_after = mp.orbit_after
        # the running values (RUNNING, each a property of this array): at the start, nan
        # (None) for the extremes and times, 0 for the counts and sums, +-inf for the
        # orbit's extremes; t_leave is the first sample after the last one with weight on,
        # energy_rise_max the largest relative rise among steps with no broken assumption
        self._st = np.array([0.0 if name in _ZERO else math.nan for name in RUNNING])
        self._orbit_min, self._orbit_max = math.inf, -math.inf
        self._cfg = _config(self)  # running_step's constants
        self.v0_varies = bool(scenario.protocol.v0.rotating)
        # whether the controller reports V (energy) and the obstacle weights (weight_on):
        # the summary keys built on them are left out when it does not (None: not yet seen)
        self.reports_energy: bool | None = None
        self.reports_weight: bool | None = None
        self._sep_list = _SeparationList(grid=pair_grid)  # (large swarms: the builds' searches)
        self._all_i = self._all_r = None
        self._clear_list = _ClearanceList(
            ObstacleIndex(self.centers, self.obstacle_radii), self.radii, self._tree,
            grid=near_grid)

    FALLBACK_STRIDE = 10  # large swarms: exact fallback searches every this many samples
    SEPARATION_LIST_MIN = 32  # from this N on the exact search keeps a candidate list
    CLEARANCE_LIST_MIN = 512  # from this N * M on the exact clearance keeps one

    def _separation(self, k: int, x: np.ndarray, out) -> float:
        """Exact from the controller's pair list when a pair is within d_safe; else a
        search of its own (every sample for N <= 400, every FALLBACK_STRIDE-th above; nan
        on the others: the value is then known to exceed d_safe). The search keeps a
        candidate list from SEPARATION_LIST_MIN UAVs on (the same values)."""
        h = None if out is None else out.hints
        if h is not None and len(h.pair_d):
            return float(amin(h.pair_d))
        known = None if h is None else h.min_pair_distance
        if known is not None:
            return known  # the smallest of all pairs: min_separation's value, the same bits
        n = len(x)
        if n > 400 and k % self.FALLBACK_STRIDE:
            return math.nan
        if n >= self.SEPARATION_LIST_MIN:
            return self._sep_list(x)
        return min_separation(x)

    def _clearance(self, k: int, x: np.ndarray, out) -> float:
        """Exact from the controller's UAV-obstacle pairs when they settle it; else as
        :meth:`_separation` (a candidate list from CLEARANCE_LIST_MIN UAV-obstacle pairs
        on)."""
        if len(self.obstacle_radii) == 0:
            return math.nan
        h = None if out is None else out.hints
        if h is not None and len(h.obstacle_surf):
            best = h.obstacle_clearance  # the same value, when computed
            if best is None:
                best = float(amin(h.obstacle_surf - self.radii[h.obstacle_i]))
            if best <= h.obstacle_horizon - self._r_max:
                return best
        all_surf = None if h is None else h.all_obstacle_surf
        if all_surf is not None and len(all_surf):
            # the pairs the controller evaluated hold every pair with surf <= room: their
            # smallest clearance is the smallest of all if within room - r_max (min_clearance's
            # value, the same bits)
            best = h.all_obstacle_clearance
            if best is None:
                ai = h.all_obstacle_i
                if ai is not self._all_i:  # the UAV radius of every pair, once per pair list
                    self._all_i, self._all_r = ai, self.radii[ai]
                best = float(amin(all_surf - self._all_r))
            room = h.obstacle_room
            if room == math.inf or best <= room - self._r_max:
                return best
        if len(x) > 400 and k % self.FALLBACK_STRIDE:
            return math.nan
        if len(x) * len(self.obstacle_radii) >= self.CLEARANCE_LIST_MIN:
            return self._clear_list(x)
        return min_clearance(x, self.radii, self.centers, self.obstacle_radii, self._tree)

    def observe(self, k: int, t: float, state, out, flags=None, spread=None,
                bodies=None) -> dict[str, float]:
        """Record sample k (state at time t, controller output ``out``): its values (SERIES),
        then the running values over it (:func:`running_step`). Returns the sample (for the
        recorder). spread: (centre x, centre y, e_f^2, e_v^2) of this state when computed
        elsewhere (the compiled control step: :func:`spreads`' values). bodies: (positions
        (N, 2), mask (N,) bool) of the UAVs in the world when they are not ``state``'s rows
        (a run with UAVs out of the graph, whose formation rows stand in for them): the
        separation and clearance are searched over those."""
        x, v = state.positions, state.velocities
        if spread is None:
            spread = (math.nan,) * 4
            if len(x):
                typed(spreads, SIGNATURES["spreads"])(x - self.offsets, v, self._spread_out)
                spread = self._spread_out.tolist()
        cx, cy, ef2, ev2 = spread
        gd = math.nan if self.target is None else goal_distance((cx, cy), self._target_xy)
        if bodies is None:
            sep, clr = self._separation(k, x, out), self._clearance(k, x, out)
        else:
            xb, keep = bodies[0][bodies[1]], bodies[1]
            sep = min_separation(xb)
            clr = (math.nan if len(self.obstacle_radii) == 0 else
                   min_clearance(xb, self.radii[keep], self.centers, self.obstacle_radii,
                                 self._tree))
        h = None if out is None else out.hints
        s_min = s_max = speeds = weight_count = None
        if h is not None:
            s_min, s_max, speeds, weight_count = h.speed_min, h.speed_max, h.speeds, \
                h.weight_count
        if out is None or out.weight_on is None:  # a controller without obstacle weights
            weight_count = 0 if out is None else math.nan
        elif weight_count is None:
            weight_count = int(np.count_nonzero(out.weight_on))
        energy = math.nan if out is None or out.energy is None else float(out.energy)
        if out is not None:
            self.reports_energy = out.energy is not None
            self.reports_weight = out.weight_on is not None
        if s_min is None or s_max is None:
            if speeds is None:
                speeds = np.sqrt(np.einsum("ij,ij->i", v, v))
            s_min, s_max = float(amin(speeds)), float(amax(speeds))
        get = (flags or {}).get
        row = np.array([[t, math.sqrt(ef2), math.sqrt(ev2), gd, sep, clr, energy,
                         float(weight_count), s_min, s_max, cx, cy,
                         get("heading_clamped", 0), get("speed_clamped", 0),
                         get("topology_switched", 0), get("d0_changed", 0),
                         get("contact", 0)]], dtype=float)
        values = row[0].tolist()
        if self.keep_series:
            self._rows.append(values)
        if self.v0_varies:  # (V's assumptions broken on every step: running_after)
            row[0, _CONTACT] = 1.0
        typed(running_step, SIGNATURES["running_step"])(row, self._st, self._cfg)
        self.last = sample = dict(zip(SERIES, values))
        return sample

    def running(self) -> dict:
        """The running values (``RUNNING``'s names) as they are now."""
        return {name: getattr(self, name) for name in RUNNING}

    def take_rows(self, rows: np.ndarray, state: dict) -> None:
        """Record samples whose values were computed elsewhere: ``rows`` (m, len(SERIES)),
        one sample per row in SERIES order, the values :meth:`observe` would take for
        them, and ``state``, the running values after them (``RUNNING``'s names, and
        ``last``: the last sample as a dict; :func:`running_after` computes both). The series first (keep_series), then the values at once
        (an interrupt between the two leaves series rows that :meth:`truncate` drops)."""
        if self.keep_series:
            self._rows.extend(rows.tolist())
        self.__dict__.update(state)

    def summary(self) -> dict:
        """The contract's summary keys (see spec/scenario-format.md) and the project's
        additions (README, "Summary keys")."""
        last = self.last
        has_target = self.target is not None

        def num(x):
            return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)

        dt = self.sc.dt
        reform = None
        if self.t_leave is not None and self._form_ok_from is not None:
            reform = max(self._form_ok_from, self.t_leave) - self.t_leave
        speeds_final = ((last.get("speed_max", math.nan) - last.get("speed_min", math.nan))
                        if last else math.nan)
        e0, e1 = self.energy_initial, last.get("energy", math.nan) if last else math.nan
        extra = {
            "formation_error_max_after": num(self.ef_max_after),
            "speed_spread_final": num(speeds_final),
            "speed_spread_max_after": num(self.spread_max_after),
            "avoidance_time": self.avoid_samples * dt,
            "formation_error_max_during_avoidance": num(self.ef_max_avoid),
            "avoidance_end_time": num(self.t_leave),
            "reform_time": num(reform),
            "centre_orbit_radius": num(self._orbit_sum / self._orbit_n) if self._orbit_n else None,
            "centre_orbit_radius_min": num(self._orbit_min) if self._orbit_n else None,
            "centre_orbit_radius_max": num(self._orbit_max) if self._orbit_n else None,
            "centre_orbit_radius_predicted": predicted_orbit_radius(self.sc),
            "energy_initial": num(e0),
            "energy_final": num(e1),
            "energy_ratio_final": num(e1 / e0) if e0 and math.isfinite(e0) and e0 != 0 else None,
            "energy_increases": self.energy_increases,
            "energy_rise_max": self.energy_rise_max,
            "energy_rises_with_broken_assumptions": self.energy_rises_broken,
        }
        if self.reports_weight is False:
            for key in WEIGHT_KEYS:
                del extra[key]
        if self.reports_energy is False:
            for key in ENERGY_KEYS:
                del extra[key]
        return {
            "min_separation": num(self.min_sep),
            "min_clearance": num(self.min_clear),
            "formation_error_final": num(last.get("formation_error")),
            "velocity_error_final": num(last.get("velocity_error")),
            "time_to_formation": num(self._form_ok_from),
            "goal_distance_final": num(last.get("goal_distance")) if has_target else None,
            "centre_goal_time": num(self.goal_time) if has_target else None,
            "centre_goal_reached": (
                bool(last.get("goal_distance", math.inf) <= self.sc.target.tolerance)
                if has_target and last else None
            ),
            **extra,
        }

    def truncate(self, m: int) -> None:
        """Keep the first m samples of every series (a run stopped mid-sample)."""
        del self._rows[m:]

    def series_arrays(self) -> dict[str, np.ndarray]:
        if not self.keep_series:
            return {}
        table = np.array(self._rows, dtype=float).reshape(-1, len(SERIES))
        return {k: table[:, j].copy() for j, k in enumerate(SERIES)}


def _running_value(j: int, name: str) -> property:
    """MetricsTracker's running value RUNNING[j], element j of its array ``_st``: None
    for nan (a time not reached yet), an int (a count) or a bool (a flag) as it is."""
    conv = ((lambda x: None if x != x else x) if name in _NONE_AS_NAN else int
            if name in _INTEGERS else bool if name in _FLAGS else float)

    def get(self):
        return conv(float(self._st[j]))

    def put(self, value):
        self._st[j] = math.nan if value is None else value

    return property(get, put, doc=f"running value {name!r} (RUNNING[{j}])")


for _j, _name in enumerate(RUNNING):
    setattr(MetricsTracker, _name, _running_value(_j, _name))


def _config(tracker) -> np.ndarray:
    """:func:`running_step`'s cfg for this tracker (see its docstring)."""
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
    :meth:`MetricsTracker.take_rows` takes. A rotating v0 breaks V's assumptions on every
    step (the rows' contact flag set, in a copy)."""
    st = tracker._st.copy()
    last = dict(zip(SERIES, rows[-1].tolist()))
    if tracker.v0_varies:
        rows = rows.copy()
        rows[:, _CONTACT] = 1.0
    typed(running_step, SIGNATURES["running_step"])(rows, st, tracker._cfg)
    return {"_st": st, "last": last}


def observe_rows(tracker, rows: np.ndarray) -> None:
    """Record samples whose values were computed elsewhere, as ``tracker.observe`` would
    have recorded them one by one: :func:`running_after`, then ``tracker.take_rows``."""
    if len(rows):
        tracker.take_rows(rows, running_after(tracker, rows))


GRID_ABOVE = 400  # [UAVs] above this, the separation and clearance come from grid searches


def tracker_for(scenario, keep_series: bool = True) -> MetricsTracker:
    """The metrics of one run of ``scenario``: above :data:`GRID_ABOVE` UAVs with the grid
    searches (:func:`testbed.core.spatial.grid_pairs`, ``grid_near``; the same values as
    the tree's)."""
    if scenario.n_uavs <= GRID_ABOVE:
        return MetricsTracker(scenario, keep_series=keep_series)
    near = spatial_law("grid_near") if len(scenario.obstacle_radii) else None
    return MetricsTracker(scenario, keep_series=keep_series,
                          pair_grid=spatial_law("grid_pairs"), near_grid=near)
