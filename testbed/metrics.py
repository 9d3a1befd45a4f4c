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

from .spatial import _triu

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


def formation_centre(positions: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """xi_0 = mean_i (xi_i - r_i). (2,) [m]."""
    return (positions - offsets).mean(axis=0)


def formation_error(positions: np.ndarray, offsets: np.ndarray) -> float:
    """e_f = max_i |xi_i - r_i - xi_0| [m]."""
    p = positions - offsets
    d = p - p.mean(axis=0)
    return float(np.sqrt(np.einsum("ij,ij->i", d, d)).max())


def velocity_error(velocities: np.ndarray) -> float:
    """e_v = max_i |zeta_i - mean_j zeta_j| [m/s]."""
    d = velocities - velocities.mean(axis=0)
    return float(np.sqrt(np.einsum("ij,ij->i", d, d)).max())


def min_separation(positions: np.ndarray) -> float:
    """Smallest centre distance between two UAVs [m]; nan for N < 2."""
    n = len(positions)
    if n < 2:
        return math.nan
    if n <= 400:
        i, j = _triu(n)
        rel = positions[i] - positions[j]
        return float(np.sqrt(np.einsum("ij,ij->i", rel, rel).min()))
    d, _ = cKDTree(positions).query(positions, k=2)
    return float(d[:, 1].min())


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


def _nanmax(a: float, b: float) -> float:
    if math.isnan(a):
        return b
    if math.isnan(b):
        return a
    return max(a, b)


def _nanmin(a: float, b: float) -> float:
    if math.isnan(a):
        return b
    if math.isnan(b):
        return a
    return min(a, b)


class MetricsTracker:
    """Observes one sample per control step and keeps running extremes and times.

    Everything the summary needs is O(1) memory; ``keep_series`` also keeps the per-sample
    series (lists of floats) for figures.
    """

    def __init__(self, scenario, keep_series: bool = True):
        self.sc = scenario
        self.offsets = scenario.offsets
        self.radii = scenario.radii
        self.centers = scenario.obstacle_centers
        self.obstacle_radii = scenario.obstacle_radii
        self._tree = cKDTree(self.centers) if len(self.obstacle_radii) > 64 else None
        self._r_max = float(self.radii.max()) if len(self.radii) else 0.0
        self.target = None if scenario.target is None else np.asarray(scenario.target.position)
        self.keep_series = keep_series
        self.series: dict[str, list[float]] = {k: [] for k in SERIES} if keep_series else {}
        self.samples = 0
        self.min_sep = math.nan
        self.min_clear = math.nan
        self.last = {}
        self._form_ok_from: float | None = None
        self.goal_time: float | None = None
        mp = scenario.metrics
        self.settle_time = mp.settle_time
        self.orbit_after = mp.orbit_after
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

    FALLBACK_STRIDE = 10  # large swarms: exact fallback searches every this many samples

    def _separation(self, k: int, x: np.ndarray, out) -> float:
        """Exact from the controller's pair list when a pair is within d_safe; else a
        search of its own (every sample for N <= 400, every FALLBACK_STRIDE-th above; nan
        on the others: the value is then known to exceed d_safe)."""
        if out is not None and len(out.pair_d):
            return float(out.pair_d.min())
        if len(x) > 400 and k % self.FALLBACK_STRIDE:
            return math.nan
        return min_separation(x)

    def _clearance(self, k: int, x: np.ndarray, out) -> float:
        """Exact from the controller's UAV-obstacle pairs when they settle it; else as
        :meth:`_separation`."""
        if len(self.obstacle_radii) == 0:
            return math.nan
        if out is not None and len(out.obstacle_surf):
            c = out.obstacle_surf - self.radii[out.obstacle_i]
            best = float(c.min())
            if best <= out.obstacle_horizon - self._r_max:
                return best
        if len(x) > 400 and k % self.FALLBACK_STRIDE:
            return math.nan
        return min_clearance(x, self.radii, self.centers, self.obstacle_radii, self._tree)

    def observe(self, k: int, t: float, state, out, flags=None) -> dict[str, float]:
        """Record sample k (state at time t, controller output ``out``). Returns this
        sample's scalars (for the recorder)."""
        x, v = state.positions, state.velocities
        ef = formation_error(x, self.offsets)
        ev = velocity_error(v)
        centre = formation_centre(x, self.offsets)
        gd = math.nan if self.target is None else float(np.linalg.norm(centre - self.target))
        sep, clr = self._separation(k, x, out), self._clearance(k, x, out)
        speeds = np.sqrt(np.einsum("ij,ij->i", v, v))
        self.min_sep = _nanmin(self.min_sep, sep)
        self.min_clear = _nanmin(self.min_clear, clr)
        tol = self.sc.formation.tolerance
        if ef <= tol:
            if self._form_ok_from is None:
                self._form_ok_from = t
        else:
            self._form_ok_from = None
        if self.target is not None and self.goal_time is None and gd <= self.sc.target.tolerance:
            self.goal_time = t
        flags = flags or {}
        spread = float(speeds.max() - speeds.min())
        if self.settle_time is not None and t >= self.settle_time - 1e-9:
            self.ef_max_after = _nanmax(self.ef_max_after, ef)
            self.spread_max_after = _nanmax(self.spread_max_after, spread)
        weight = out is not None and bool(out.weight_on.any())
        if weight:
            self.avoid_samples += 1
            self.ef_max_avoid = _nanmax(self.ef_max_avoid, ef)
        elif self._prev_weight:
            self.t_leave = t
        self._prev_weight = weight
        if self.orbit_after is not None and t >= self.orbit_after - 1e-9:
            about = self.target if self.target is not None else np.zeros(2)
            rad = float(np.linalg.norm(centre - about))
            self._orbit_sum += rad
            self._orbit_n += 1
            self._orbit_min, self._orbit_max = min(self._orbit_min, rad), max(self._orbit_max, rad)
        energy = math.nan if out is None else float(out.energy)
        if self.samples == 0:
            self.energy_initial = energy
        elif math.isfinite(energy) and math.isfinite(self._prev_energy) \
                and self._prev_energy > ENERGY_FLOOR * abs(self.energy_initial):
            # assumptions of dV/dt <= 0 over (k-1 -> k): no clamp acted at k-1, no topology
            # switch, no d0 change inside an influence region, no contact impulse
            broken = self._prev_clamped or flags.get("topology_switched", 0) \
                or flags.get("d0_changed", 0) or flags.get("contact", 0)
            rise = (energy - self._prev_energy) / max(abs(self._prev_energy), 1e-300)
            if rise > ENERGY_RISE_TOL:
                if broken:
                    self.energy_rises_broken += 1
                else:
                    self.energy_increases += 1
            if not broken:
                self.energy_rise_max = max(self.energy_rise_max, rise)
        self._prev_energy = energy
        self._prev_clamped = bool(flags.get("heading_clamped", 0) or flags.get("speed_clamped", 0))
        sample = {
            "time": t, "formation_error": ef, "velocity_error": ev, "goal_distance": gd,
            "min_separation": sep, "min_clearance": clr,
            "energy": energy,
            "weight_on_count": 0.0 if out is None else float(out.weight_on.sum()),
            "speed_min": float(speeds.min()), "speed_max": float(speeds.max()),
            "centre_x": float(centre[0]), "centre_y": float(centre[1]),
            "heading_clamped": float(flags.get("heading_clamped", 0)),
            "speed_clamped": float(flags.get("speed_clamped", 0)),
            "topology_switched": float(flags.get("topology_switched", 0)),
            "d0_changed": float(flags.get("d0_changed", 0)),
            "contact": float(flags.get("contact", 0)),
        }
        if self.keep_series:
            for key, val in sample.items():
                self.series[key].append(val)
        self.last = sample
        self.samples += 1
        return sample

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
        speeds_final = (last.get("speed_max", math.nan) - last.get("speed_min", math.nan)) if last else math.nan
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
        return {
            "min_separation": num(self.min_sep),
            "min_clearance": num(self.min_clear),
            "formation_error_final": num(last.get("formation_error")),
            "velocity_error_final": num(last.get("velocity_error")),
            "time_to_formation": num(self._form_ok_from),
            "goal_distance_final": num(last.get("goal_distance")) if has_target else None,
            "goal_time": num(self.goal_time) if has_target else None,
            "goal_reached": (
                bool(last.get("goal_distance", math.inf) <= self.sc.target.tolerance)
                if has_target and last else None
            ),
            **extra,
        }

    def series_arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=float) for k, v in self.series.items()}
