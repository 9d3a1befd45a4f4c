"""Graph helpers against closed-form spectra and brute-force connectivity."""

import math

import numpy as np
import pytest

from testbed.core import graph


def path_edges(n):
    return [(i, i + 1) for i in range(n - 1)]


def ring_edges(n):
    return [(i, (i + 1) % n) for i in range(n)]


def test_adjacency_is_symmetric_01_and_ignores_duplicates():
    a = graph.adjacency(4, [(0, 1), (1, 0), (0, 1), (2, 3)])
    expected = np.zeros((4, 4))
    expected[0, 1] = expected[1, 0] = expected[2, 3] = expected[3, 2] = 1.0
    np.testing.assert_array_equal(a, expected)
    assert a.dtype == float


def test_laplacian_is_degree_minus_adjacency():
    lap = graph.laplacian(4, ring_edges(4))
    np.testing.assert_array_equal(np.diag(lap), [2, 2, 2, 2])
    np.testing.assert_array_equal(lap.sum(axis=1), 0)
    np.testing.assert_array_equal(lap, lap.T)
    assert lap[0, 1] == -1 and lap[0, 2] == 0


@pytest.mark.parametrize("n", [2, 3, 5, 10, 17])
def test_path_spectrum_closed_form(n):
    # path P_n: eigenvalues 2 - 2 cos(k pi / n), k = 0..n-1
    assert graph.algebraic_connectivity(n, path_edges(n)) == pytest.approx(
        2 - 2 * math.cos(math.pi / n), abs=1e-12
    )
    assert graph.lambda_max(n, path_edges(n)) == pytest.approx(
        2 + 2 * math.cos(math.pi / n), abs=1e-12
    )


@pytest.mark.parametrize("n", [3, 4, 6, 11])
def test_ring_spectrum_closed_form(n):
    # cycle C_n: eigenvalues 2 - 2 cos(2 pi k / n)
    eig = sorted(2 - 2 * math.cos(2 * math.pi * k / n) for k in range(n))
    assert graph.algebraic_connectivity(n, ring_edges(n)) == pytest.approx(eig[1], abs=1e-12)
    assert graph.lambda_max(n, ring_edges(n)) == pytest.approx(eig[-1], abs=1e-12)


def test_complete_graph_lambda2_is_n():
    n = 6
    edges = [(i, j) for i in range(n) for j in range(i + 1, n)]
    assert graph.algebraic_connectivity(n, edges) == pytest.approx(n)
    assert graph.lambda_max(n, edges) == pytest.approx(n)


def test_single_vertex():
    assert graph.is_connected(1, [])
    assert graph.algebraic_connectivity(1, []) == 0.0
    assert graph.lambda_max(1, []) == 0.0


def test_disconnected():
    edges = [(0, 1), (2, 3)]
    assert not graph.is_connected(4, edges)
    assert graph.algebraic_connectivity(4, edges) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_array_equal(graph.component_labels(4, edges), [0, 0, 1, 1])
    assert not graph.is_connected(2, [])


def test_joint_connectivity_of_a_split_ring():
    n = 6
    ring = ring_edges(n)
    parts = [ring[0::3], ring[1::3], ring[2::3]]  # each part alone is disconnected
    assert not any(graph.is_connected(n, p) for p in parts)
    assert graph.jointly_connected(n, parts)
    assert not graph.jointly_connected(n, parts[:2] + [[]])  # two parts: a path missing a link
    assert graph.jointly_connected(n, [ring])


def test_connectivity_agrees_with_lambda2_on_random_graphs():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(2, 9))
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
        edges = [e for e in pairs if rng.random() < 0.3]
        assert graph.is_connected(n, edges) == (graph.algebraic_connectivity(n, edges) > 1e-9)


def test_large_sparse_ring_is_cheap():
    n = 20_000
    assert graph.is_connected(n, ring_edges(n))
    assert not graph.is_connected(n, ring_edges(n)[:-2])  # path minus its last link


@pytest.mark.parametrize(
    "edges, word",
    [([(0, 3)], "out of range"), ([(-1, 0)], "out of range"), ([(1, 1)], "self-loop")],
)
def test_bad_edges_raise(edges, word):
    with pytest.raises(ValueError, match=word):
        graph.adjacency(3, edges)
    with pytest.raises(ValueError, match=word):
        graph.is_connected(3, edges)


def test_lambda2_of_large_graphs_from_the_sparse_laplacian_equals_the_dense(monkeypatch):
    # above DENSE_MAX vertices lambda_2 comes from ARPACK on the sparse L: the same value as
    # the dense spectrum, 0 exactly when disconnected, and never the O(n^3) dense solve
    import numpy as np

    from testbed.core import graph

    rng = np.random.default_rng(3)
    n = graph.DENSE_MAX + 100
    ring = [(i, (i + 1) % n) for i in range(n)]
    chords = [tuple(sorted(map(int, rng.choice(n, 2, replace=False)))) for _ in range(300)]
    edges = ring + chords + [ring[0]]  # a duplicate link counts once
    dense = float(np.linalg.eigvalsh(graph.laplacian(n, edges))[1])

    def no_dense(*args):
        raise AssertionError("dense spectrum used above DENSE_MAX")

    monkeypatch.setattr(graph, "_spectrum", no_dense)
    got = graph.algebraic_connectivity(n, edges)
    assert abs(got - dense) <= 1e-9 * dense
    assert graph.algebraic_connectivity(n, ring[:-1]) > 0.0  # a path: connected
    assert graph.algebraic_connectivity(n, ring[: n // 2]) == 0.0  # disconnected
