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
