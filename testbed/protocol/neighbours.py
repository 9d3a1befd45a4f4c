"""Neighbour search: which UAV pairs and UAV-obstacle pairs are within a reach.

Brute force for small problems (vectorised numpy), scipy's cKDTree above a size where
it wins. Both return the same pairs in the same canonical order (sorted by i, then j), so
results never depend on which path ran.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

BRUTE_MAX_PAIRS = 40_000  # N*(N-1)/2 or N*M below this: brute force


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
        self._tree = cKDTree(self.centers) if len(self.radii) > 64 else None

    def __len__(self) -> int:
        return len(self.radii)

    def near(self, positions: np.ndarray, reach) -> tuple[np.ndarray, np.ndarray]:
        n, m = len(positions), len(self.radii)
        reach = np.broadcast_to(np.asarray(reach, dtype=float), (n,))
        if m == 0 or n == 0:
            e = np.empty(0, dtype=np.intp)
            return e, e
        if self._tree is None or n * m <= BRUTE_MAX_PAIRS:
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
    """UAV pairs within ``cutoff``, from a candidate list reused across steps (Verlet list).

    Candidates are all pairs within ``cutoff + skin`` when the list was built; the list is
    valid while no UAV has moved more than skin/2 since, so every pair now within cutoff
    is among them. Calls return exactly the pairs a fresh search would, in the same
    canonical order: (i, j) index arrays (i < j) and their distances d.
    """

    def __init__(self, cutoff: float, skin: float = 2.0):
        self.cutoff = float(cutoff)
        self.skin = float(skin)
        self._ref: np.ndarray | None = None
        self._ci = self._cj = np.empty(0, dtype=np.intp)
        self.builds = 0

    def _stale(self, positions: np.ndarray) -> bool:
        if self._ref is None or self._ref.shape != positions.shape:
            return True
        moved = positions - self._ref
        return bool(np.einsum("ij,ij->i", moved, moved).max() > 0.25 * self.skin * self.skin)

    def __call__(self, positions: np.ndarray):
        if self._stale(positions):
            self._ci, self._cj = uav_pairs(positions, self.cutoff + self.skin)
            self._ref = positions.copy()
            self.builds += 1
        rel = positions[self._ci] - positions[self._cj]
        d2 = np.einsum("ij,ij->i", rel, rel)
        keep = d2 <= self.cutoff * self.cutoff
        return self._ci[keep], self._cj[keep], np.sqrt(d2[keep])


class ObstaclePairList:
    """UAV-obstacle pairs with surface distance <= reach_i, from reused candidates.

    Candidates: surface distance <= reach_i + skin at the last build; valid while no UAV
    moved more than skin/2 and no reach grew by more than skin/2 since. Returns (i, k,
    surf) exactly as a fresh :meth:`ObstacleIndex.near` would, with surf = |xi - c| - R.
    """

    def __init__(self, index: ObstacleIndex, skin: float = 2.0):
        self.index = index
        self.skin = float(skin)
        self._ref: np.ndarray | None = None
        self._reach: np.ndarray | None = None
        self._ci = self._ck = np.empty(0, dtype=np.intp)
        self.builds = 0

    def __call__(self, positions: np.ndarray, reach: np.ndarray):
        n = len(positions)
        reach = np.broadcast_to(np.asarray(reach, dtype=float), (n,))
        if len(self.index) == 0 or n == 0:
            e = np.empty(0, dtype=np.intp)
            return e, e, np.empty(0)
        half = 0.5 * self.skin
        stale = self._ref is None or self._ref.shape != positions.shape
        if not stale:
            moved = positions - self._ref
            stale = bool(np.einsum("ij,ij->i", moved, moved).max() > half * half) \
                or bool((reach - self._reach).max() > half)
        if stale:
            self._ci, self._ck = self.index.near(positions, reach + self.skin)
            self._ref = positions.copy()
            self._reach = reach.copy()
            self.builds += 1
        rel = positions[self._ci] - self.index.centers[self._ck]
        surf = np.sqrt(np.einsum("ij,ij->i", rel, rel)) - self.index.radii[self._ck]
        keep = surf <= reach[self._ci]
        return self._ci[keep], self._ck[keep], surf[keep]
