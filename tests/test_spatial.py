"""Reused neighbour lists (Verlet lists) give exactly what a fresh search gives."""

import numpy as np

from testbed.spatial import ObstacleIndex, ObstaclePairList, PairList, uav_pairs


def test_pair_list_equals_fresh_search_while_points_move():
    rng = np.random.default_rng(7)
    x = rng.uniform(0, 200, (600, 2))
    v = rng.normal(0, 1.0, (600, 2))
    plist = PairList(skin=2.0)
    for step in range(60):
        cutoff = 10.0 + 2.0 * np.sin(step / 7.0)  # the cutoff may change between calls
        i, j, d = plist(x, cutoff)
        fi, fj = uav_pairs(x, cutoff)
        np.testing.assert_array_equal(i, fi)
        np.testing.assert_array_equal(j, fj)
        np.testing.assert_allclose(d, np.linalg.norm(x[fi] - x[fj], axis=1), rtol=0, atol=1e-12)
        x = x + 0.3 * v
    assert 1 < plist.builds < 60  # it was reused, and rebuilt when it had to be


def test_obstacle_pair_list_equals_fresh_search_while_points_move():
    rng = np.random.default_rng(8)
    x = rng.uniform(0, 200, (500, 2))
    v = rng.normal(0, 1.0, (500, 2))
    index = ObstacleIndex(rng.uniform(0, 200, (40, 2)), rng.uniform(0.5, 5.0, 40))
    olist = ObstaclePairList(index, skin=2.0)
    phase = rng.uniform(0, 6.3, 500)
    for step in range(60):
        reach = 8.0 + 0.5 * np.sin(step / 5.0 + phase)  # per-UAV reach, changing every call
        i, k, surf = olist(x, reach)
        fi, fk = index.near(x, reach)
        np.testing.assert_array_equal(i, fi)
        np.testing.assert_array_equal(k, fk)
        want = np.linalg.norm(x[fi] - index.centers[fk], axis=1) - index.radii[fk]
        np.testing.assert_allclose(surf, want, rtol=0, atol=1e-12)
        x = x + 0.2 * v
    assert 1 < olist.builds < 60
