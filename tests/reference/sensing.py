"""What a UAV's sensors give its avoidance terms, in plain Python and numpy: the
independent reference of ``testbed.core.sensing`` (written from its specification, the
``[sensing]`` table: range R_s, noise sigma).

The draws re-implement SplitMix64 (Steele, Lea and Flood, OOPSLA 2014) on Python ints
masked to 64 bits: h <- finalise(h + gamma + word) per key word (seed, stream, a, b),
53 bits of the result as a uniform in [0, 1), Box-Muller's cosine branch on the uniforms
of keys (a, 2 b) and (a, 2 b + 1).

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

MASK = (1 << 64) - 1
GOLDEN, M1, M2 = 0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB
S_NOISE_X, S_NOISE_Y = 5, 6


def mix(h: int, word: int) -> int:
    z = (h + GOLDEN + word) & MASK
    z = ((z ^ (z >> 30)) * M1) & MASK
    z = ((z ^ (z >> 27)) * M2) & MASK
    return z ^ (z >> 31)


def uniform(seed: int, stream: int, a: int, b: int) -> float:
    h = 0
    for word in (seed, stream, a, b):
        h = mix(h, word)
    return (h >> 11) / 2.0**53


def gauss(seed: int, stream: int, a: int, b: int) -> float:
    u1, u2 = uniform(seed, stream, a, 2 * b), uniform(seed, stream, a, 2 * b + 1)
    return math.sqrt(-2.0 * math.log(1.0 - u1)) * math.cos(2.0 * math.pi * u2)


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
