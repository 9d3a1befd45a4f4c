"""The communication graph as the consensus term reads it: an edge array and its
Laplacian's CSR layout (the term itself is :func:`testbed.control.terms.consensus`).

edges: (E, 2) int array of undirected links (i, j), each listed once.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse


def edge_array(edges) -> np.ndarray:
    """Edges as an (E, 2) intp array (empty (0, 2) for no edges)."""
    return np.asarray(edges, dtype=np.intp).reshape(-1, 2)


class LaplacianOperator:
    """L = D - A of one edge set (0/1 adjacency: an edge listed twice is one link) as a
    CSR matrix, ``matrix``: the rows the consensus term sums, each in index order."""

    def __init__(self, n: int, edges: np.ndarray):
        edges = edge_array(edges)
        i, j = edges[:, 0], edges[:, 1]
        ones = np.ones(len(edges))
        a = sparse.coo_matrix((np.r_[ones, ones], (np.r_[i, j], np.r_[j, i])), shape=(n, n)).tocsr()
        a.sum_duplicates()
        a.data[:] = 1.0
        lap = sparse.diags(np.asarray(a.sum(axis=1)).ravel()) - a
        self.matrix = lap.tocsr()


_NO_ROWS = np.zeros(1, dtype=np.int64)


class ReceivedConsensus:
    """The consensus arguments of :func:`testbed.control.terms.paper_law` from what the
    links delivered (``state.received``, :class:`testbed.core.state.Received`) rather than
    the graph's Laplacian: the product L p computed on the received positions
    (:func:`terms.received_consensus`, into one (N, 2) array overwritten every call), and
    the edges of V's consensus part, those holding a message both ways (``received.linked``).

    ``args(terms, received, x, offsets)`` -> ((ptr, idx, val, cons_in, e0, e1) for
    ``paper_law`` with its flag F_USE_CSR = 0, those edges (E, 2))."""

    def __init__(self, n: int):
        self.cons_in = np.zeros((n, 2))
        self._edges = None
        self._ends = (_NO_ROWS[:0], _NO_ROWS[:0])

    def args(self, terms, received, x, offsets):
        terms.received_consensus(x, offsets, received.ptr, received.sender, received.has,
                                 received.positions, self.cons_in)
        d = received.linked
        if d is not self._edges:
            self._edges = d
            self._ends = (np.ascontiguousarray(d[:, 0], dtype=np.int64),
                          np.ascontiguousarray(d[:, 1], dtype=np.int64))
        return (_NO_ROWS, _NO_ROWS[:0], np.zeros(0), self.cons_in, *self._ends), d
