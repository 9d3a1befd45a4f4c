"""Honest metrics, computed incrementally step by step (pure numpy).

Per sample k (state at t = k dt, k = 0..K):
- formation centre xi_0 = mean_i (xi_i - r_i); formation error e_f = max_i |xi_i - r_i - xi_0| [m]
- velocity disagreement e_v = max_i |zeta_i - mean_j zeta_j| [m/s]
- goal distance |xi_0 - xi_G| [m]
- min separation: smallest centre distance between two UAVs [m] (exact, every sample)
- min clearance: smallest |xi_i - c_k| - R_k - r_i [m] (exact; negative = penetration)
- V: the energy of eq. (20), corrected (from the controller)
- weight_on_count: UAVs with the obstacle weight on (Remark 2)

The summary keys are the contract of ``spec/scenario-format.md``; the series are kept
only when asked (``keep_series``) so a million-step run stays flat in memory.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from .arrays import amax, amin, row_norms2, rows, sub_row
from .spatial import ObstacleIndex, triu_pairs, uav_pairs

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
# MetricsTracker's running values, in the order its compiled form (fast.kernels._observe_rows)
# carries them over a chunk's samples (None as nan)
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


def _mean0(a: np.ndarray) -> np.ndarray:
    """a.mean(axis=0) of an (N, 2) float array, bit for bit: the sum divided by N.

    numpy sums the rows of a C-ordered (N, 2) array one after the other (its inner loop
    runs over the 2 columns, so no pairwise summation), slowly for large N. A running sum
    of the rows viewed as complex numbers is the same additions in the same order (a
    complex sum adds real and imaginary parts separately), in one fast inner loop."""
    n = len(a)
    if n >= 64 and a.dtype == np.float64 and a.flags.c_contiguous and a.shape[1:] == (2,):
        last = np.add.accumulate(a.view(np.complex128)[:, 0])[-1]
        return np.array([last.real, last.imag]) / n
    return np.add.reduce(a, axis=0) / n


def _max_row_norm(a: np.ndarray) -> float:
    """max_i |a_i| of an (N, 2) array: sqrt(max |a_i|^2), the same number as the max of the
    square roots (sqrt is correctly rounded, so monotone)."""
    return math.sqrt(float(amax(row_norms2(a))))


def formation_centre(positions: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """xi_0 = mean_i (xi_i - r_i). (2,) [m]."""
    return (positions - offsets).mean(axis=0)


def goal_distance(centre, target) -> float:
    """|xi_0 - xi_G| [m] as sqrt(dx dx + dy dy): plain arithmetic, not numpy's dot (BLAS),
    whose rounding depends on the CPU's kernel."""
    dx, dy = float(centre[0]) - float(target[0]), float(centre[1]) - float(target[1])
    return math.sqrt(dx * dx + dy * dy)


def formation_error(positions: np.ndarray, offsets: np.ndarray) -> float:
    """e_f = max_i |xi_i - r_i - xi_0| [m]."""
    p = positions - offsets
    d = p - p.mean(axis=0)
    return float(np.sqrt(np.einsum("ij,ij->i", d, d)).max())


def velocity_error(velocities: np.ndarray) -> float:
    """e_v = max_i |zeta_i - mean_j zeta_j| [m/s]."""
    d = velocities - velocities.mean(axis=0)
    return float(np.sqrt(np.einsum("ij,ij->i", d, d)).max())


def min_separation(positions: np.ndarray, grid=None) -> float:
    """Smallest centre distance between two UAVs [m]; nan for N < 2. grid: the compiled
    grid search (``compiled.grid_pairs_kernel()``) for large swarms, the same number."""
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
        self.grid = grid  # compiled.grid_near_kernel() for the builds' searches (the same values)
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


def _nan_ignoring(pick):
    """max / min of two floats where nan means "no value yet"."""
    def f(a: float, b: float) -> float:
        if math.isnan(a):
            return b
        if math.isnan(b):
            return a
        return pick(a, b)
    return f


_nanmax, _nanmin = _nan_ignoring(max), _nan_ignoring(min)


class MetricsTracker:
    """Observes one sample per control step and keeps running extremes and times.

    Everything the summary needs is O(1) memory; ``keep_series`` also keeps the per-sample
    series (one tuple of floats per sample) for figures.
    """

    def __init__(self, scenario, keep_series: bool = True, *, spread=None, pair_grid=None,
                 near_grid=None):
        """spread, pair_grid, near_grid: faster forms of the same computations, or None (the
        numpy ones): the spreads of p = xi - r and zeta (``spread(p, zeta, out)``, out = [the
        centre's x, y, max |p_i - centre|^2, max |zeta_i - mean|^2]) and the grid searches of
        large swarms' separation and clearance (``testbed.fast.metrics.make_tracker`` passes
        the compiled ones)."""
        self.sc = scenario
        self.offsets = scenario.offsets
        self.radii = scenario.radii
        self.centers = scenario.obstacle_centers
        self.obstacle_radii = scenario.obstacle_radii
        self._tree = cKDTree(self.centers) if len(self.obstacle_radii) > 64 else None
        self._r_max = float(self.radii.max()) if len(self.radii) else 0.0
        self.target = None if scenario.target is None else np.asarray(scenario.target.position)
        self._target_xy = None if self.target is None else tuple(map(float, self.target))
        self._orbit_xy = (0.0, 0.0) if self._target_xy is None else self._target_xy  # its centre
        self._formation_tol = scenario.formation.tolerance  # [m]
        self._goal_tol = None if scenario.target is None else scenario.target.tolerance  # [m]
        self.keep_series = keep_series
        self._spread = spread  # (None: numpy's)
        self._spread_out = np.empty(4)
        self._rows: list[tuple] = []  # the series: one tuple per sample (keep_series)
        self.samples = 0
        self.min_sep = math.nan
        self.min_clear = math.nan
        self.last = {}
        self._form_ok_from: float | None = None
        self.goal_time: float | None = None
        mp = scenario.metrics
        self.settle_time = mp.settle_time
        self.orbit_after = mp.orbit_after
        self._windowed = self.settle_time is not None or self.orbit_after is not None
        self.ef_max_after = math.nan
        self.spread_max_after = math.nan
        self.avoid_samples = 0
        self.ef_max_avoid = math.nan
        self.t_leave: float | None = None  # first sample after the last one with weight on
        self._prev_weight = False
        self._orbit_sum = 0.0
        self._orbit_n = 0
        self._orbit_min = math.inf
        self._orbit_max = -math.inf
        self._prev_energy = math.nan
        self._prev_clamped = False
        self.energy_initial = math.nan
        self.energy_increases = 0
        self.energy_rise_max = 0.0  # largest relative rise among steps with no broken assumption
        self.energy_rises_broken = 0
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

    def observe(self, k: int, t: float, state, out, flags=None, spread=None) -> dict[str, float]:
        """Record sample k (state at time t, controller output ``out``). Returns this
        sample's scalars (for the recorder). spread: (centre x, centre y, max |p_i -
        centre|^2, max |zeta_i - mean zeta|^2) of this state when computed elsewhere (the
        compiled control step: the compiled spreads' values)."""
        x, v = state.positions, state.velocities
        if spread is not None:
            cx, cy, ef2, ev2 = spread
            ef, ev = math.sqrt(ef2), math.sqrt(ev2)
        elif self._spread is not None and len(x):  # the compiled spreads (the same bits)
            sp = self._spread_out
            self._spread(x - self.offsets, v, sp)
            cx, cy, ef2, ev2 = sp.tolist()
            ef, ev = math.sqrt(ef2), math.sqrt(ev2)
        else:
            cx, cy, ef, ev = self._spreads(x, v)
        target = self.target
        if target is None:
            gd = math.nan
        else:
            gd = goal_distance((cx, cy), self._target_xy)
        sep, clr = self._separation(k, x, out), self._clearance(k, x, out)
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
        # running minima, nan meaning "no value yet" (_nanmin, inline)
        if not math.isnan(sep) and not sep >= self.min_sep:
            self.min_sep = sep
        if not math.isnan(clr) and not clr >= self.min_clear:
            self.min_clear = clr
        if ef <= self._formation_tol:
            if self._form_ok_from is None:
                self._form_ok_from = t
        else:
            self._form_ok_from = None
        if target is not None and self.goal_time is None and gd <= self._goal_tol:
            self.goal_time = t
        if flags:
            get = flags.get
            hc, sc, switched = get("heading_clamped", 0), get("speed_clamped", 0), \
                get("topology_switched", 0)
            d0c, contact = get("d0_changed", 0), get("contact", 0)
        else:
            hc = sc = switched = d0c = contact = 0
        if self._windowed:
            self._windows(t, ef, s_min, s_max, cx, cy)
        weight = weight_count > 0  # (nan: never)
        if weight:  # the avoidance: its samples, the largest formation error, its end
            self.avoid_samples += 1
            self.ef_max_avoid = _nanmax(self.ef_max_avoid, ef)
        elif self._prev_weight:
            self.t_leave = t
        self._prev_weight = weight
        self._energy_step(energy, switched or d0c or contact)
        self._prev_clamped = bool(hc or sc)
        row = (t, ef, ev, gd, sep, clr, energy, float(weight_count), s_min, s_max, cx, cy,
               float(hc), float(sc), float(switched), float(d0c), float(contact))
        if self.keep_series:
            self._rows.append(row)  # one tuple per sample, in SERIES order
        self.last = sample = dict(zip(SERIES, row))
        self.samples += 1
        return sample

    def _spreads(self, x: np.ndarray, v: np.ndarray) -> tuple[float, float, float, float]:
        """(centre x, centre y, formation_error, velocity_error) of positions x and
        velocities v in numpy, sharing p = xi - r and its mean (the same operations as
        formation_centre, formation_error and velocity_error; the compiled spreads give
        the same bits)."""
        pf = x - self.offsets
        if len(x) < 64:  # few rows: both at once, as one (N, 4) array [p, zeta]
            a = np.concatenate((pf, v), axis=1)
            mean = np.add.reduce(a, axis=0) / len(a)  # the column sums of p and zeta
            sq = a - mean
            sq *= sq
            centre = mean[:2]
            # |p_i - p_0|^2 and |zeta_i - zeta_mean|^2 (each the sum of its two squares,
            # as row_norms2), then both maxima in one reduction
            big = np.maximum.reduce(np.add.reduce(sq.reshape(-1, 2, 2), axis=2), axis=0)
            ef, ev = math.sqrt(float(big[0])), math.sqrt(float(big[1]))
        else:
            centre = _mean0(pf)
            ef = _max_row_norm(sub_row(pf, centre))
            ev = _max_row_norm(sub_row(v, _mean0(v)))
        return float(centre[0]), float(centre[1]), ef, ev

    def _windows(self, t: float, ef: float, s_min: float, s_max: float, cx: float,
                 cy: float) -> None:
        """The values over the windows of the run the scenario's metrics name, at sample
        time t: after settle_time (the largest formation error and speed spread s_max -
        s_min) and after orbit_after (the centre's distance to the target, or the
        origin)."""
        if self.settle_time is not None and t >= self.settle_time - TIME_TOL:
            self.ef_max_after = _nanmax(self.ef_max_after, ef)
            self.spread_max_after = _nanmax(self.spread_max_after, s_max - s_min)
        if self.orbit_after is not None and t >= self.orbit_after - TIME_TOL:
            rad = goal_distance((cx, cy), self._orbit_xy)
            self._orbit_sum += rad
            self._orbit_n += 1
            self._orbit_min, self._orbit_max = min(self._orbit_min, rad), max(self._orbit_max, rad)

    def _energy_step(self, energy: float, disturbed) -> None:
        """The energy V at this sample against the last one's: a relative rise above
        ENERGY_RISE_TOL counts as an increase, or as a rise with a broken assumption of
        dV/dt <= 0 over (k-1 -> k): a clamp that acted at k-1, ``disturbed`` (a topology
        switch, a d0 change inside an influence region or a contact impulse) or a
        rotating v0."""
        prev = self._prev_energy
        if self.samples == 0:
            self.energy_initial = energy
        elif math.isfinite(energy) and math.isfinite(prev) \
                and prev > ENERGY_FLOOR * abs(self.energy_initial):
            broken = self._prev_clamped or disturbed or self.v0_varies
            rise = (energy - prev) / max(abs(prev), RISE_FLOOR)
            if rise > ENERGY_RISE_TOL:
                if broken:
                    self.energy_rises_broken += 1
                else:
                    self.energy_increases += 1
            if not broken:
                self.energy_rise_max = max(self.energy_rise_max, rise)
        self._prev_energy = energy

    def running(self) -> dict:
        """The running values (``RUNNING``'s names) as they are now."""
        return {name: getattr(self, name) for name in RUNNING}

    def take_rows(self, rows: np.ndarray, state: dict) -> None:
        """Record samples whose values were computed elsewhere: ``rows`` (m, len(SERIES)),
        one sample per row in SERIES order, the values :meth:`observe` would take for
        them, and ``state``, the running values after them (``RUNNING``'s names, and
        ``last``: the last sample as a dict; ``testbed.fast.metrics`` computes both for a
        compiled chunk of steps). The series first (keep_series), then the values at once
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
