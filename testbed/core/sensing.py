"""What a UAV's own sensors give its avoidance terms: a range and a ranging error.

A scenario's ``[sensing]`` (``spec.model.Sensing``: range R_s [m], noise sigma [m]) acts
on the pairs an avoidance law evaluates, UAV-obstacle pairs (i, k) and UAV pairs (i, j):

- range: obstacle k exists for UAV i only while its true surface distance
  |x_i - c_k| - R_k <= R_s; UAV j only while the true |x_i - x_j| <= R_s (what is
  physically in range). A pair out of range does not enter i's avoidance at all.
- noise: the relative position a kept pair is seen at carries a Gaussian error e of
  sd sigma per axis, e = sigma (g_x, g_y), g = ``draws.gauss(seed, S_NOISE_X / S_NOISE_Y,
  step, key)`` with step = round(t / dt) the control step. For an obstacle the measured
  vector is c_k - x_i + e, so the law's x_i - c_k becomes x_i - c_k - e. For a UAV pair the
  error belongs to the unordered pair {a, b}, a < b: one ranging measurement per pair and
  step, x_b - x_a + e, seen by both ends (antisymmetric: i = a sees x_b - x_a + e, i = b
  sees x_a - x_b - e), so the law's x_i - x_j becomes x_i - x_j - s e, s = +1 for i < j
  and -1 for i > j. Distances (and surface distances, |rel| - R_k) are recomputed from the
  noisy vector.
- keys: obstacle pair (i, k) 2 C(i, k), UAV pair {a, b} 2 C(a, b) + 1, with Cantor's
  pairing C(p, q) = (p + q)(p + q + 1) / 2 + q: injective over both kinds together and
  independent of the swarm's and the obstacle field's sizes. i, j, k are the indices of
  the law's own swarm and obstacles (after a loss, of the UAVs left).

:func:`sense_pairs` is the pass over evaluated pair arrays: the paper's law and ``apf``
call it (through :func:`sensed`) on the pairs their neighbour lists give, selected there
by the true distances (a pair beyond the law's reach that noise would show within it is
not among them); without ``[sensing]`` (or with the perfect one) they skip it. The inline
helpers (:func:`beyond`, :func:`obstacle_seen`, :func:`pair_seen`) are what ``orca`` and
``cbf`` call inside their own pair loops, with range inf and noise 0 without
``[sensing]``: then every pair is kept and every value is the one given.
"""

from __future__ import annotations

import math

import numpy as np

from .draws import S_NOISE_X, S_NOISE_Y, gauss
from .jit import law, typed


def step_of(t: float, dt: float) -> int:
    """The control step k = round(t / dt) of time t [s] (dt [s] the control step)."""
    return int(round(t / dt))


def law_args(scenario) -> tuple[int, float, float]:
    """(seed, range [m], noise [m]) of a scenario's [sensing] for the sensing parameters
    of the laws with their own pair loops: (seed, inf, 0) without one (every pair sensed,
    exactly)."""
    s = scenario.sensing
    if s is None:
        return int(scenario.seed), math.inf, 0.0
    return int(scenario.seed), float(s.range), float(s.noise)


@law(inline=True)
def cantor(p, q):
    """Cantor's pairing of two non-negative integers, (p + q)(p + q + 1) / 2 + q."""
    s = p + q
    return s * (s + 1) // 2 + q


@law(inline=True)
def obstacle_key(i, k):
    """The draw key of UAV i's sensing of obstacle k: 2 C(i, k) (even)."""
    return 2 * cantor(i, k)


@law(inline=True)
def pair_key(i, j):
    """The draw key of the unordered UAV pair {i, j}: 2 C(min, max) + 1 (odd)."""
    return 2 * cantor(min(i, j), max(i, j)) + 1


@law(inline=True)
def beyond(d2, radius, reach):
    """Whether a pair at squared centre distance d2 [m^2] is out of the range ``reach``
    [m]: sqrt(d2) - radius > reach (radius: the obstacle's R_k [m], 0 for a UAV pair;
    never with reach = inf, and a nan distance is left to the caller's own test)."""
    return reach < math.inf and not math.sqrt(d2) - radius <= reach


@law(inline=True)
def error(seed, step, key, sigma):
    """The sensing error (e_x, e_y) [m] of one measurement: sigma times the standard normal
    draws of streams S_NOISE_X and S_NOISE_Y at (step, key)."""
    return (sigma * gauss(seed, S_NOISE_X, step, key),
            sigma * gauss(seed, S_NOISE_Y, step, key))


@law(inline=True)
def obstacle_seen(rx, ry, i, k, seed, step, sigma):
    """UAV i's view of obstacle k: the law's rel = x_i - c_k [m] as measured, rel - e
    (sigma > 0), else rel itself."""
    if sigma > 0.0:
        ex, ey = error(seed, step, obstacle_key(i, k), sigma)
        return rx - ex, ry - ey
    return rx, ry


@law(inline=True)
def pair_seen(rx, ry, i, j, seed, step, sigma):
    """UAV i's view of UAV j: the law's rel = x_i - x_j [m] as measured, rel - s e with
    s = +1 for i < j, -1 for i > j (the pair's one measurement; sigma > 0), else rel."""
    if sigma > 0.0:
        ex, ey = error(seed, step, pair_key(i, j), sigma)
        if i < j:
            return rx - ex, ry - ey
        return rx + ex, ry + ey
    return rx, ry


# sense_pairs' one signature (core.jit.signature): the pairs, the parameters, the outputs
SIGNATURE = ("ri1 ri1 rf2 rf1 rf1 rf1 ri1 ri1 rf2 rf1 i i f f "
             "wi1 wi1 wf2 wf1 wf1 wi1 wi1 wf2 wf1 wi1")


@law
def sense_pairs(oi, ok, orel, odist, osurf, oradii, pi, pj, prel, pdist, seed, step, reach,
                sigma, s_oi, s_ok, s_orel, s_odist, s_osurf, s_pi, s_pj, s_prel, s_pdist,
                counts):
    """The sensed pairs of one step. Obstacle pairs p: UAV oi[p], obstacle ok[p], rel
    orel[p] = x_i - c_k [m], dist odist[p] = |rel|, surf osurf[p] = dist - R_k (oradii [m]
    by obstacle); UAV pairs q: pi[q], pj[q], prel[q] = x_i - x_j, pdist[q] = |prel|. Kept:
    the pairs with osurf <= reach, pdist <= reach (the true values), in their order; each
    seen through :func:`obstacle_seen` / :func:`pair_seen`, dist = |rel| and surf =
    dist - R_k of the seen rel (sigma > 0; else the values given). The kept pairs go to
    s_oi ... s_pdist (sized as the inputs), their counts to counts[0] (obstacle pairs),
    counts[1] (UAV pairs)."""
    no = 0
    for p in range(len(oi)):
        if not osurf[p] <= reach:
            continue
        i, k = oi[p], ok[p]
        rx, ry = obstacle_seen(orel[p, 0], orel[p, 1], i, k, seed, step, sigma)
        s_oi[no], s_ok[no], s_orel[no, 0], s_orel[no, 1] = i, k, rx, ry
        s_odist[no], s_osurf[no] = odist[p], osurf[p]
        if sigma > 0.0:
            s_odist[no] = math.sqrt(rx * rx + ry * ry)
            s_osurf[no] = s_odist[no] - oradii[k]
        no += 1
    npair = 0
    for q in range(len(pi)):
        if not pdist[q] <= reach:
            continue
        rx, ry = pair_seen(prel[q, 0], prel[q, 1], pi[q], pj[q], seed, step, sigma)
        s_pi[npair], s_pj[npair], s_prel[npair, 0], s_prel[npair, 1] = pi[q], pj[q], rx, ry
        s_pdist[npair] = math.sqrt(rx * rx + ry * ry) if sigma > 0.0 else pdist[q]
        npair += 1
    counts[0], counts[1] = no, npair


def sensed(oi, ok, orel, odist, osurf, oradii, pi, pj, prel, pdist, seed: int, step: int,
           reach: float, sigma: float) -> tuple:
    """:func:`sense_pairs` on one step's pairs (its one compiled signature): (oi, ok, orel,
    odist, osurf, pi, pj, prel, pdist) of the kept pairs, new arrays."""
    po, pp = len(oi), len(pi)
    out = (np.empty(po, np.int64), np.empty(po, np.int64), np.empty((po, 2)), np.empty(po),
           np.empty(po), np.empty(pp, np.int64), np.empty(pp, np.int64), np.empty((pp, 2)),
           np.empty(pp))
    counts = np.zeros(2, np.int64)
    typed(sense_pairs, SIGNATURE)(oi, ok, orel, odist, osurf, oradii, pi, pj, prel, pdist,
                                  seed, step, reach, sigma, *out, counts)
    no, npair = counts.tolist()
    return tuple(a[:no] for a in out[:5]) + tuple(a[:npair] for a in out[5:])
