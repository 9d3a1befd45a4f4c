"""What a UAV's sensors give its avoidance terms, in plain Python and numpy: the
independent reference of ``testbed.core.sensing`` (written from its specification, the
``[sensing]`` table: range R_s, noise sigma).

The draws are ``reference.draws``' (SplitMix64 on Python ints, Box-Muller).

The pass keeps an obstacle pair while its true surface distance <= R_s, a UAV pair while
its true distance <= R_s; the seen relative vector of the law (x_i - c_k, x_i - x_j) is
rel - e (obstacles; e the error of the measured c_k - x_i) and rel - s e (UAV pairs,
s = +1 for i < j, -1 for i > j: the unordered pair's one measurement x_b - x_a + e, a < b);
e = sigma (gauss(S_NOISE_X), gauss(S_NOISE_Y)) at (step, key), key 2 C(i, k) for obstacle
pairs and 2 C(a, b) + 1 for UAV pairs, C Cantor's pairing. Distances come from the seen
vector (sigma > 0).
"""

from __future__ import annotations


import math

import numpy as np

from .draws import S_NOISE_X, S_NOISE_Y, gauss, mix, uniform  # noqa: F401

def cantor(p: int, q: int) -> int:
    return (p + q) * (p + q + 1) // 2 + q


def err(seed: int, step: int, key: int, sigma: float) -> np.ndarray:
    return np.array([sigma * gauss(seed, S_NOISE_X, step, key),
                     sigma * gauss(seed, S_NOISE_Y, step, key)])


def sense_pairs(oi, ok, orel, odist, osurf, oradii, pi, pj, prel, pdist, seed, step, reach,
                sigma):
    """The kept pairs, in order, as (oi, ok, orel, odist, osurf, pi, pj, prel, pdist)."""
    ko = np.asarray(osurf) <= reach
    kp = np.asarray(pdist) <= reach
    o_rel = np.array(orel, dtype=float)[ko].reshape(-1, 2)
    p_rel = np.array(prel, dtype=float)[kp].reshape(-1, 2)
    o_i, o_k, p_i, p_j = oi[ko], ok[ko], pi[kp], pj[kp]
    if sigma > 0.0:
        for r, (i, k) in enumerate(zip(o_i.tolist(), o_k.tolist())):
            o_rel[r] -= err(seed, step, 2 * cantor(i, k), sigma)
        for r, (i, j) in enumerate(zip(p_i.tolist(), p_j.tolist())):
            e = err(seed, step, 2 * cantor(min(i, j), max(i, j)) + 1, sigma)
            p_rel[r] -= e if i < j else -e
        o_dist = np.hypot(o_rel[:, 0], o_rel[:, 1])
        o_surf = o_dist - np.asarray(oradii)[o_k]
        p_dist = np.hypot(p_rel[:, 0], p_rel[:, 1])
    else:
        o_dist, o_surf, p_dist = odist[ko], osurf[ko], pdist[kp]
    return o_i, o_k, o_rel, o_dist, o_surf, p_i, p_j, p_rel, p_dist
