"""The delay margin of testbed.core.delay against closed forms and linear simulations.

The closed forms are derived independently of the module's scan (docs/comms.md): the
2-node graph, and the per-mode equation (C4) of a ring solved mode by mode from
|P(j w)| = k1 |mu|. The simulations fly the delayed linear system (C1) (and, to check the
simulator itself, first-order consensus with self-delay, whose margin is
pi / (2 lambda_max) exactly) by semi-implicit Euler with a history buffer.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from testbed.core.delay import (attraction_gains, crossings, delay_independent_bound,
                                delay_margin)

ROOT = Path(__file__).resolve().parents[1]
CASE2_EDGES = [(0, 1), (0, 2), (0, 3), (0, 4), (1, 3), (3, 2), (2, 4), (4, 1)]


def _adj(n, edges):
    a = np.zeros((n, n))
    for i, j in edges:
        a[i, j] = a[j, i] = 1.0
    return a


def _ring(n):
    return [(i, (i + 1) % n) for i in range(n)]


def _per_mode_margin(d, mus, k1, kv, g):
    """The least tau over the modes of (C4): |P(jw)|^2 = (c - W)^2 + kv^2 W = (k1 mu)^2,
    W = w^2 > 0, then P(jw) = k1 mu e^{-j w tau} fixes w tau modulo 2 pi."""
    c = k1 * d + g
    best = math.inf
    for mu in mus:
        roots = np.roots([1.0, kv * kv - 2 * c, c * c - (k1 * mu) ** 2])
        for big_w in roots:
            if abs(big_w.imag) > 1e-9 or big_w.real <= 1e-12:
                continue
            w = math.sqrt(big_w.real)
            p = complex(c - w * w, kv * w)
            if abs(mu) < 1e-12:
                continue
            q = p / (k1 * mu)  # = e^{-j w tau}
            phase = math.atan2(q.imag, q.real)
            best = min(best, ((-phase) % (2 * math.pi)) / w)
    return best


def _simulate2(n, edges, k1, kv, g, tau, dt=5e-4, duration=40.0, seed=0):
    """max_i |e_i| per step of (C1), a constant random history."""
    a = _adj(n, edges)
    base, ka = np.diag(k1 * a.sum(axis=1) + g), k1 * a
    m = int(round(tau / dt))
    x = np.random.default_rng(seed).normal(size=n)
    v = np.zeros(n)
    hist = np.tile(x, (m + 1, 1))
    amp = np.empty(int(duration / dt))
    for k in range(amp.size):
        v = v + dt * (ka @ hist[k % (m + 1)] - base @ x - kv * v)
        x = x + dt * v
        hist[k % (m + 1)] = x
        amp[k] = np.abs(x).max()
    return amp


def _grows(amp) -> bool:
    """The amplitude in the last sixth against the second sixth."""
    q = amp.size // 6
    return bool(amp[-q:].max() > amp[q:2 * q].max())


def test_two_node_graph_matches_its_closed_form():
    rng = np.random.default_rng(3)
    for _ in range(8):
        k1 = rng.uniform(0.5, 10.0)
        kv = rng.uniform(0.1, 0.95) * math.sqrt(2 * k1)
        w = math.sqrt(2 * k1 - kv * kv)
        closed = (math.pi - math.atan2(kv * w, kv * kv - k1)) / w
        assert delay_margin(2, [(0, 1)], k1, kv) == pytest.approx(closed, rel=1e-9)


def test_two_node_graph_is_delay_independent_with_enough_damping():
    assert delay_margin(2, [(0, 1)], 2.0, 2.0) == math.inf  # kv^2 = 2 k1: w^2 = 0 only
    assert delay_independent_bound(2, [(0, 1)], 2.0, 2.0)


@pytest.mark.parametrize("n", [3, 4, 7, 20])
def test_rings_match_the_per_mode_equation(n):
    mus = 2 * np.cos(2 * np.pi * np.arange(n) / n)
    for k1, kv, g in [(7.6, 1.0, 0.06), (1.0, 0.8, 0.0), (3.0, 2.0, 0.5)]:
        want = _per_mode_margin(2.0, mus, k1, kv, g)
        assert delay_margin(n, _ring(n), k1, kv, g) == pytest.approx(want, rel=1e-8)


def test_the_bound_implies_no_crossing_and_its_failure_is_seen():
    rng = np.random.default_rng(5)
    held = 0
    for _ in range(30):
        n = int(rng.integers(3, 8))
        edges = [(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.5]
        edges = edges or [(0, 1)]
        k1, kv, g = rng.uniform(0.2, 3.0), rng.uniform(0.3, 6.0), rng.uniform(0.0, 1.0)
        if delay_independent_bound(n, edges, k1, kv, g):
            held += 1
            assert delay_margin(n, edges, k1, kv, g) == math.inf
    assert held >= 3
    # negative control: the paper's gains are not delay independent on case2's graph
    assert not delay_independent_bound(5, CASE2_EDGES, 7.6, 1.0, 0.06)
    assert math.isfinite(delay_margin(5, CASE2_EDGES, 7.6, 1.0, 0.06))


def test_unstable_without_delay_has_margin_zero():
    assert delay_margin(3, [(0, 1), (1, 2)], 1.0, 1.0, -0.5) == 0.0


def test_simulator_finds_the_first_order_margin():
    """x' = -L x(t - tau): stable iff tau < pi / (2 lambda_max) (Olfati-Saber and Murray,
    2004): the simulator used below sees that edge."""
    a = _adj(5, CASE2_EDGES)
    lap = np.diag(a.sum(axis=1)) - a
    star = math.pi / (2 * np.linalg.eigvalsh(lap).max())
    out = []
    for f in (0.95, 1.05):
        dt = 1e-3
        m = int(round(f * star / dt))
        x = np.random.default_rng(1).normal(size=5)
        hist = np.tile(x, (m + 1, 1))
        amp = np.empty(40_000)
        for k in range(amp.size):
            x = x - dt * (lap @ hist[k % (m + 1)])
            hist[k % (m + 1)] = x
            amp[k] = np.abs(x - x.mean()).max()
        out.append(_grows(amp))
    assert out == [False, True]


@pytest.mark.parametrize("factor,grows", [(0.95, False), (1.05, True)])
def test_case2_graph_diverges_just_above_the_margin(factor, grows):
    star = delay_margin(5, CASE2_EDGES, 7.6, 1.0, 0.06)
    assert 0.03 < star < 0.2
    assert _grows(_simulate2(5, CASE2_EDGES, 7.6, 1.0, 0.06, factor * star)) is grows


def test_delay_independent_gains_converge_at_a_long_delay():
    """kv^2 >= 2 (k1 d + g) on every UAV: the margin is inf and a 2 s delay still settles;
    the paper's gains on the same graph at that delay do not (negative control)."""
    assert delay_margin(5, CASE2_EDGES, 1.0, 3.5, 0.5) == math.inf
    assert not _grows(_simulate2(5, CASE2_EDGES, 1.0, 3.5, 0.5, 2.0, dt=2e-3, duration=60))
    assert _grows(_simulate2(5, CASE2_EDGES, 7.6, 1.0, 0.06, 2.0, dt=2e-3, duration=60))


def _scenario_margin(name):
    doc = tomllib.loads((ROOT / "scenarios" / f"{name}.toml").read_text())
    p, n = doc["protocol"], len(doc["uavs"])
    g = attraction_gains(n, p.get("attraction", "slots"), doc["formation"].get("leader"),
                         p["k3"], p["epsilon"])
    edges = [tuple(e) for e in doc["topology"]["edges"]]
    return delay_margin(n, edges, p["k1"], p.get("kv", 1.0), g), crossings(
        n, edges, p["k1"], p.get("kv", 1.0), g)


@pytest.mark.parametrize("name", ["case2", "ring20"])
def test_bundled_scenarios_have_a_finite_margin(name):
    star, found = _scenario_margin(name)
    assert math.isfinite(star) and star == found[0][0]
    assert all(t > 0 and w > 0 for t, w in found)
