"""Neighbour search: which UAV pairs and UAV-obstacle pairs are within a reach.

Pure numpy/scipy, shared by the protocol, the world's audit and the metrics.

Brute force for small problems (vectorised numpy), scipy's cKDTree above a size where
it wins. Both return the same pairs in the same canonical order (sorted by i, then j), so
results never depend on which path ran.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

BRUTE_MAX_PAIRS = 40_000  # N*(N-1)/2 below this: brute force
BRUTE_MAX_OBSTACLE_PAIRS = 4_000  # N*M below this (or under 8 obstacles): brute force


def _canonical(i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort((j, i))
    return i[order].astype(np.intp), j[order].astype(np.intp)


@lru_cache(maxsize=16)
def _triu(n: int) -> tuple[np.ndarray, np.ndarray]:
    """All pairs i < j of n items (read-only, cached: a pure function of n)."""
    i, j = np.triu_indices(n, k=1)
    i, j = i.astype(np.intp), j.astype(np.intp)
    i.flags.writeable = j.flags.writeable = False
    return i, j


def uav_pairs(positions: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i, j), i < j, with |xi_i - xi_j| <= reach. Two (P,) index arrays."""
    n = len(positions)
    if n < 2:
        e = np.empty(0, dtype=np.intp)
        return e, e
    if n * (n - 1) // 2 <= BRUTE_MAX_PAIRS:
        i, j = _triu(n)
        rel = positions[i] - positions[j]
        keep = np.einsum("ij,ij->i", rel, rel) <= reach * reach
        return i[keep], j[keep]
    pairs = cKDTree(positions).query_pairs(reach, output_type="ndarray")
    if len(pairs) == 0:
        e = np.empty(0, dtype=np.intp)
        return e, e
    return _canonical(pairs[:, 0], pairs[:, 1])


class ObstacleIndex:
    """Static obstacles (discs) with a spatial index built once.

    ``near(positions, reach)`` returns pairs (i, k) with surface distance
    |xi_i - c_k| - R_k <= reach[i] (reach per UAV, (N,) or scalar).
    """

    def __init__(self, centers: np.ndarray, radii: np.ndarray):
        self.centers = np.asarray(centers, dtype=float).reshape(-1, 2)
        self.radii = np.asarray(radii, dtype=float)
        self.r_max = float(self.radii.max()) if len(self.radii) else 0.0
        self._tree = cKDTree(self.centers) if len(self.radii) >= 8 else None

    def __len__(self) -> int:
        return len(self.radii)

    def near(self, positions: np.ndarray, reach) -> tuple[np.ndarray, np.ndarray]:
        n, m = len(positions), len(self.radii)
        reach = np.broadcast_to(np.asarray(reach, dtype=float), (n,))
        if m == 0 or n == 0:
            e = np.empty(0, dtype=np.intp)
            return e, e
        if self._tree is None or n * m <= BRUTE_MAX_OBSTACLE_PAIRS:
            rel = positions[:, None, :] - self.centers[None, :, :]
            surf = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel)) - self.radii[None, :]
            i, k = np.nonzero(surf <= reach[:, None])
            return i.astype(np.intp), k.astype(np.intp)
        r = float(reach.max()) + self.r_max
        coo = cKDTree(positions).sparse_distance_matrix(self._tree, r, output_type="ndarray")
        i, k = coo["i"].astype(np.intp), coo["j"].astype(np.intp)
        # sparse_distance_matrix omits exact zero distances; a UAV centred on an obstacle
        # centre is deep inside it anyway and the physics engine reports that contact.
        surf = coo["v"] - self.radii[k]
        keep = surf <= reach[i]
        return _canonical(i[keep], k[keep])


class PairList:
    """UAV pairs within a cutoff, from a candidate list reused across calls (Verlet list).

    Candidates are the pairs within ``cutoff + skin`` at the last build. A pair now within
    ``cutoff`` was within ``cutoff + 2 D`` then (D: the largest displacement since), so
    the list is reused while ``cutoff + 2 D <= built radius``. Calls return exactly what
    a fresh search would, in the same canonical order: (i, j) with i < j, and distances.
    The cutoff may change from call to call.
    """

    def __init__(self, cutoff: float | None = None, skin: float = 2.0):
        self.cutoff = cutoff
        self.skin = float(skin)
        self._ref: np.ndarray | None = None
        self._radius = -1.0
        self._ci = self._cj = np.empty(0, dtype=np.intp)
        self.builds = 0

    def __call__(self, positions: np.ndarray, cutoff: float | None = None):
        cutoff = float(self.cutoff if cutoff is None else cutoff)
        stale = self._ref is None or self._ref.shape != positions.shape
        if not stale:
            moved = positions - self._ref
            d_max = float(np.sqrt(np.einsum("ij,ij->i", moved, moved).max())) if len(moved) else 0.0
            stale = cutoff + 2.0 * d_max > self._radius
        if stale:
            self._radius = cutoff + self.skin
            self._ci, self._cj = uav_pairs(positions, self._radius)
            self._ref = positions.copy()
            self.builds += 1
        rel = positions[self._ci] - positions[self._cj]
        d2 = np.einsum("ij,ij->i", rel, rel)
        keep = d2 <= cutoff * cutoff
        return self._ci[keep], self._cj[keep], np.sqrt(d2[keep])


class ObstaclePairList:
    """UAV-obstacle pairs with surface distance <= reach_i, from reused candidates.

    Candidates: surface distance <= reach_i + skin at the last build (per UAV). A pair now
    within reach_i was within reach_i + D_i then (D_i: UAV i's displacement since), so the
    list is reused while reach_i + D_i <= built reach for every UAV. Returns (i, k, surf)
    exactly as a fresh :meth:`ObstacleIndex.near` would, with surf = |xi - c| - R.
    """

    def __init__(self, index: ObstacleIndex, skin: float = 2.0):
        self.index = index
        self.skin = float(skin)
        self._ref: np.ndarray | None = None
        self._built: np.ndarray | None = None
        self._ci = self._ck = np.empty(0, dtype=np.intp)
        self.builds = 0

    def __call__(self, positions: np.ndarray, reach):
        n = len(positions)
        reach = np.broadcast_to(np.asarray(reach, dtype=float), (n,))
        if len(self.index) == 0 or n == 0:
            e = np.empty(0, dtype=np.intp)
            return e, e, np.empty(0)
        stale = self._ref is None or self._ref.shape != positions.shape
        if not stale:
            moved = positions - self._ref
            disp = np.sqrt(np.einsum("ij,ij->i", moved, moved))
            stale = bool(np.any(reach + disp > self._built))
        if stale:
            self._built = reach + self.skin
            self._ci, self._ck = self.index.near(positions, self._built)
            self._ref = positions.copy()
            self.builds += 1
        rel = positions[self._ci] - self.index.centers[self._ck]
        surf = np.sqrt(np.einsum("ij,ij->i", rel, rel)) - self.index.radii[self._ck]
        keep = surf <= reach[self._ci]
        return self._ci[keep], self._ck[keep], surf[keep]
