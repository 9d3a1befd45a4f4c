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

from .protocol.neighbours import _triu

SERIES = (
    "time", "formation_error", "velocity_error", "goal_distance", "min_separation",
    "min_clearance", "energy", "weight_on_count", "speed_min", "speed_max",
    "centre_x", "centre_y", "heading_clamped", "speed_clamped", "topology_switched",
)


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


def min_separation(positions: np.ndarray, pair_d: np.ndarray | None = None, reach: float = 0.0) -> float:
    """Smallest centre distance between two UAVs [m]; nan for N < 2.

    pair_d: distances of all pairs within ``reach`` (from the controller's neighbour
    search): when not empty its minimum is exact and no search is repeated.
    """
    n = len(positions)
    if n < 2:
        return math.nan
    if pair_d is not None and len(pair_d):
        return float(pair_d.min())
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
        self.target = None if scenario.target is None else np.asarray(scenario.target.position)
        self.keep_series = keep_series
        self.series: dict[str, list[float]] = {k: [] for k in SERIES} if keep_series else {}
        self.samples = 0
        self.min_sep = math.nan
        self.min_clear = math.nan
        self.last = {}
        self._form_ok_from: float | None = None
        self.goal_time: float | None = None

    def observe(self, k: int, t: float, state, out, flags=None) -> dict[str, float]:
        """Record sample k (state at time t, controller output ``out``). Returns this
        sample's scalars (for the recorder)."""
        x, v = state.positions, state.velocities
        ef = formation_error(x, self.offsets)
        ev = velocity_error(v)
        centre = formation_centre(x, self.offsets)
        gd = math.nan if self.target is None else float(np.linalg.norm(centre - self.target))
        sep = min_separation(x, out.pair_d if out is not None else None)
        clr = min_clearance(x, self.radii, self.centers, self.obstacle_radii, self._tree)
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
        sample = {
            "time": t, "formation_error": ef, "velocity_error": ev, "goal_distance": gd,
            "min_separation": sep, "min_clearance": clr,
            "energy": math.nan if out is None else out.energy,
            "weight_on_count": 0.0 if out is None else float(out.weight_on.sum()),
            "speed_min": float(speeds.min()), "speed_max": float(speeds.max()),
            "centre_x": float(centre[0]), "centre_y": float(centre[1]),
            "heading_clamped": float(flags.get("heading_clamped", 0)),
            "speed_clamped": float(flags.get("speed_clamped", 0)),
            "topology_switched": float(flags.get("topology_switched", 0)),
        }
        if self.keep_series:
            for key, val in sample.items():
                self.series[key].append(val)
        self.last = sample
        self.samples += 1
        return sample

    def summary(self) -> dict:
        """The contract's summary keys (see spec/scenario-format.md)."""
        last = self.last
        has_target = self.target is not None

        def num(x):
            return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)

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
        }

    def series_arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=float) for k, v in self.series.items()}
