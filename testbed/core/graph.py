"""Communication graphs: undirected edge lists -> adjacency, Laplacian, connectivity.

An edge is a pair ``(i, j)`` of 0-based UAV indices, undirected; duplicates (including
``(j, i)`` after ``(i, j)``) are harmless. The graph Laplacian is ``L = D - A`` with ``A``
the symmetric 0/1 adjacency and ``D = diag(A 1)``; its eigenvalues are
``0 = lambda_1 <= lambda_2 <= ... <= lambda_N`` and the graph is connected iff
``lambda_2 > 0`` (Fiedler). Switching topologies (protocol.md, "Switching topologies") are
*jointly connected* when the union of their edge sets is connected.

Connectivity is decided on a sparse matrix (``scipy.sparse.csgraph``), so it is cheap for
thousands of UAVs; the spectral functions build the dense ``(N, N)`` Laplacian and are
meant for the small graphs of analysis and tests.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

__all__ = [
    "adjacency",
    "laplacian",
    "component_labels",
    "is_connected",
    "jointly_connected",
    "algebraic_connectivity",
    "lambda_max",
]

Edges = Iterable[tuple[int, int]]


def _endpoints(n: int, edges: Edges) -> tuple[np.ndarray, np.ndarray]:
    """Edge endpoints as two int arrays, checked: 0 <= i, j < n and i != j."""
    if n < 0:
        raise ValueError(f"number of vertices must be >= 0, got {n}")
    e = np.asarray(edges if isinstance(edges, np.ndarray) else list(edges),
                   dtype=np.int64).reshape(-1, 2)
    if e.size and (e.min() < 0 or e.max() >= n):
        bad = e[(e < 0).any(axis=1) | (e >= n).any(axis=1)][0]
        raise ValueError(f"edge {tuple(int(v) for v in bad)} out of range for {n} vertices")
    loops = e[:, 0] == e[:, 1]
    if loops.any():
        raise ValueError(f"self-loop at vertex {int(e[loops][0, 0])}")
    return e[:, 0], e[:, 1]


def adjacency(n: int, edges: Edges) -> np.ndarray:
    """Symmetric 0/1 adjacency matrix A, shape (n, n), float."""
    i, j = _endpoints(n, edges)
    a = np.zeros((n, n))
    a[i, j] = 1.0
    a[j, i] = 1.0
    return a


def laplacian(n: int, edges: Edges) -> np.ndarray:
    """Graph Laplacian L = D - A, shape (n, n), float; rows sum to zero."""
    a = adjacency(n, edges)
    return np.diag(a.sum(axis=1)) - a


def component_labels(n: int, edges: Edges) -> np.ndarray:
    """Connected-component label of every vertex, shape (n,), int; vertex 0 has label 0."""
    i, j = _endpoints(n, edges)
    a = coo_matrix((np.ones(i.size), (i, j)), shape=(n, n))
    _, labels = connected_components(a, directed=False)
    return labels


def is_connected(n: int, edges: Edges) -> bool:
    """True if every vertex reaches every other (n = 1 is connected)."""
    if n < 1:
        raise ValueError(f"a graph needs at least one vertex, got n = {n}")
    return bool(np.all(component_labels(n, edges) == 0))


def jointly_connected(n: int, edge_sets: Sequence[Edges]) -> bool:
    """True if the union of the edge sets (a switching schedule) is connected."""
    union = [tuple(e) for edges in edge_sets for e in edges]
    return is_connected(n, union)


def _spectrum(n: int, edges: Edges) -> np.ndarray:
    return np.linalg.eigvalsh(laplacian(n, edges))


DENSE_MAX = 600  # up to this many vertices lambda_2 comes from the dense spectrum


def algebraic_connectivity(n: int, edges: Edges) -> float:
    """lambda_2(L), the second-smallest Laplacian eigenvalue (0 for n = 1 or disconnected).

    Up to DENSE_MAX vertices from the dense spectrum; above, 0 when disconnected (exact),
    else the two eigenvalues of the sparse L nearest a small negative shift (ARPACK in
    shift-invert mode: O(E) memory, where the dense form takes O(n^2) and O(n^3) time)."""
    if n < 2:
        return 0.0
    if n <= DENSE_MAX:
        return float(max(_spectrum(n, edges)[1], 0.0))
    if not is_connected(n, edges):
        return 0.0
    from scipy.sparse import csc_matrix, identity
    from scipy.sparse.linalg import eigsh

    e = np.asarray(edges, dtype=np.intp).reshape(-1, 2)
    a = csc_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                   shape=(n, n))
    a.data[:] = 1.0  # duplicate links count once
    lap = (identity(n, format="csc").multiply(np.asarray(a.sum(axis=1)).ravel()) - a).tocsc()
    vals = eigsh(lap, k=2, sigma=-1e-3, which="LM", return_eigenvectors=False)
    return float(max(np.sort(vals)[1], 0.0))


def lambda_max(n: int, edges: Edges) -> float:
    """lambda_N(L), the largest Laplacian eigenvalue (<= 2 * max degree)."""
    if n < 1:
        return 0.0
    return float(_spectrum(n, edges)[-1])
