"""Consensus terms over an undirected communication graph given as an edge array.

edges: (E, 2) int array of undirected links (i, j), each listed once; weights (E,)
optional (a_ij, default 1). Everything is O(E) with no Python loop.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from .potentials import scatter_sum



def edge_array(edges) -> np.ndarray:
    """Edges as an (E, 2) intp array (empty (0, 2) for no edges)."""
    return np.asarray(edges, dtype=np.intp).reshape(-1, 2)


def laplacian_action(values: np.ndarray, edges: np.ndarray, weights=None) -> np.ndarray:
    """sum_j a_ij (v_j - v_i) for every i: (-L v), with L = D - A. values (N, 2) -> (N, 2)."""
    n = len(values)
    if len(edges) == 0:
        return np.zeros_like(values)
    i, j = edges[:, 0], edges[:, 1]
    diff = values[j] - values[i]
    if weights is not None:
        diff = diff * np.asarray(weights, dtype=float)[:, None]
    return scatter_sum(i, diff, n) - scatter_sum(j, diff, n)


def formation_consensus(positions, offsets, edges, k1: float, weights=None) -> np.ndarray:
    """k1 sum_j a_ij [(xi_j - r_j) - (xi_i - r_i)], the formation term of eq. (3)/(17). (N, 2)."""
    return k1 * laplacian_action(positions - offsets, edges, weights)


def formation_edge_energy(positions, offsets, edges, k1: float, weights=None) -> float:
    """(k1/2) sum over edges a_ij |p_i - p_j|^2, p = xi - r: the consensus part of V (20),
    each edge counted once (the paper's double sum counts it twice)."""
    if len(edges) == 0:
        return 0.0
    p = positions - offsets
    diff = p[edges[:, 0]] - p[edges[:, 1]]
    sq = np.einsum("ij,ij->i", diff, diff)
    if weights is not None:
        sq = sq * np.asarray(weights, dtype=float)
    return 0.5 * k1 * float(sq.sum())


def second_order_consensus(
    positions, velocities, offsets, edges, k_p: float, c_v: float, c_d: float, zeta_star
) -> np.ndarray:
    """Stand-alone formation consensus, eq. (3):

    u_i = sum_j a_ij { k_p [(xi_j - r_j) - (xi_i - r_i)] + c_v (zeta_j - zeta_i) }
          - c_d (zeta_i - zeta*).

    The paper calls these gains k1, k2, k3, names it reuses for other gains in eq. (15);
    here they are k_p, c_v, c_d.
    """
    return (
        formation_consensus(positions, offsets, edges, k_p)
        + c_v * laplacian_action(velocities, edges)
        - c_d * (velocities - np.asarray(zeta_star, dtype=float))
    )


class LaplacianOperator:
    """L = D - A of one edge set as a CSR matrix, so the consensus term is one product:
    sum_j a_ij (v_j - v_i) = -(L v)_i. CSR at every size: its product is scipy's plain
    loop over each row's entries in order, the same on every CPU (a dense matrix's product
    goes through BLAS, whose kernels, chosen by CPU, round differently), and the compiled
    kernels do the same loop."""

    def __init__(self, n: int, edges: np.ndarray):
        edges = edge_array(edges)
        i, j = edges[:, 0], edges[:, 1]
        ones = np.ones(len(edges))
        a = sparse.coo_matrix((np.r_[ones, ones], (np.r_[i, j], np.r_[j, i])), shape=(n, n)).tocsr()
        a.sum_duplicates()
        a.data[:] = 1.0  # an edge listed twice is still one link (0/1 adjacency)
        lap = sparse.diags(np.asarray(a.sum(axis=1)).ravel()) - a
        self.matrix = lap.tocsr()

    def action(self, values: np.ndarray) -> np.ndarray:
        """-(L values): (N, 2) -> (N, 2)."""
        return -(self.matrix @ values)

    def product(self, values: np.ndarray) -> np.ndarray:
        """L values: (N, 2) -> (N, 2) (so c (-(L v)) = (L v) (-c), bit for bit)."""
        return self.matrix @ values
