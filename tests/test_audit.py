"""The swept audit against exact geometry: single fast passes, counted, never resolved.

Acceptance (issue): seeded random loops of >= 2,000 single passes each (UAV past an
obstacle, UAV across UAV) at random offsets, speeds up to 30 m/s, radii 0.05-1 m,
dt up to 0.1 s. The ledger's count equals the geometric truth in every case (0 missed,
0 false) while the engine alone provably misses some.

Set-up per case: a fresh ``World(..., respond=False)`` (contacts are counted, bodies pass
through each other), zero acceleration, so every body moves on one straight line over
the simulated span [0, T], T = steps * dt. Truth: the closest distance of that segment
to the obstacle centre (or of the relative segment to the origin) is strictly below
R + r (r_i + r_j) -> exactly one contact episode, else none. The start and end of the
path are drawn on both sides of the closest approach of the infinite line, so some paths
stop short of it (or begin after it) and their closest point is an end point. Cases
whose closest distance lies within 1e-9 m of the contact distance are skipped (measure
zero; floating-point rounding of the engine's positions is ~1e-13 m here).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from testbed.core.world import World

CASES = 3000  # per kind, after skipping boundary cases
GRAZE = 0.2  # fraction of lines drawn within a relative 1e-6 of the contact distance
BOUNDARY = 1e-9  # [m] closest distances this near the contact distance are skipped
V_MAX = 30.0  # [m/s]
R_UAV = (0.05, 1.0)  # [m]
R_OBS = (0.05, 5.0)  # [m]
DT = (0.001, 0.1)  # [s], half-open (0.001, 0.1]
STEPS_MAX = 12


def _segment_point_distance(a: np.ndarray, d: np.ndarray, c: np.ndarray) -> float:
    """Exact closest distance from point c to the segment a + s d, s in [0, 1]."""
    dd = float(d @ d)
    s = 0.0 if dd == 0.0 else min(1.0, max(0.0, float((c - a) @ d) / dd))
    return float(np.hypot(*(c - (a + s * d))))


def _dt(rng: np.random.Generator) -> float:
    return DT[1] - rng.uniform(0.0, DT[1] - DT[0])  # (0.001, 0.1]; excludes 0.001 itself


def _unit(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(0.0, 2.0 * math.pi)
    return np.array([math.cos(a), math.sin(a)])


def _line_start(rng, lim: float, w: np.ndarray, T: float) -> np.ndarray:
    """A start point (relative to the target at the origin) for motion at velocity w over
    [0, T]: the infinite line passes at a random offset in [0, 1.6 lim) of the origin (or,
    a fraction GRAZE of the time, within a relative 1e-6 of lim: grazing passes), and
    its closest approach falls at a random time in [-0.4 T - margin, 1.4 T + margin], so
    the path covers it, stops short of it or begins after it."""
    speed = float(np.hypot(*w))
    u = w / speed
    n = np.array([-u[1], u[0]])
    if rng.uniform() < GRAZE:
        b = lim * (1.0 + rng.uniform(-1e-6, 1e-6))
    else:
        b = rng.uniform(0.0, 1.6 * lim)
    margin = lim / speed  # time to cross the contact disc's radius
    t_star = rng.uniform(-0.4 * T - margin, 1.4 * T + margin)
    return b * n - (t_star * speed) * u  # at t = t_star it is at b * n


def _obstacle_case(rng):
    r = rng.uniform(*R_UAV)
    R = rng.uniform(*R_OBS)
    speed = rng.uniform(0.0, V_MAX)
    while speed == 0.0:  # pragma: no cover - measure zero
        speed = rng.uniform(0.0, V_MAX)
    v = speed * _unit(rng)
    dt = _dt(rng)
    steps = int(rng.integers(1, STEPS_MAX + 1))
    T = steps * dt
    centre = rng.uniform(-50.0, 50.0, size=2)
    p0 = centre + _line_start(rng, R + r, v, T)
    closest = _segment_point_distance(p0, v * T, centre)
    return dict(r=r, R=R, v=v, dt=dt, steps=steps, centre=centre, p0=p0,
                closest=closest, lim=R + r)


def _uav_pair_case(rng):
    r1, r2 = rng.uniform(*R_UAV, size=2)
    v1 = rng.uniform(0.0, V_MAX) * _unit(rng)
    v2 = rng.uniform(0.0, V_MAX) * _unit(rng)
    w = v1 - v2
    while float(np.hypot(*w)) == 0.0:  # pragma: no cover - measure zero
        v2 = rng.uniform(0.0, V_MAX) * _unit(rng)
        w = v1 - v2
    dt = _dt(rng)
    steps = int(rng.integers(1, STEPS_MAX + 1))
    T = steps * dt
    p2 = rng.uniform(-50.0, 50.0, size=2)
    rel0 = _line_start(rng, r1 + r2, w, T)
    p1 = p2 + rel0
    closest = _segment_point_distance(rel0, w * T, np.zeros(2))
    return dict(r1=r1, r2=r2, v1=v1, v2=v2, dt=dt, steps=steps, p1=p1, p2=p2,
                closest=closest, lim=r1 + r2)


def _tally(kind: str, seed: int, substeps_choices=(1,), cases: int = CASES):
    """Run ``cases`` random passes; return counts and the failing cases."""
    rng = np.random.default_rng(seed)
    done = skipped = hits = engine_missed = missed = false = 0
    engine_false = 0
    bad: list[tuple] = []
    while done < cases:
        c = _obstacle_case(rng) if kind == "uav_obstacle" else _uav_pair_case(rng)
        substeps = int(rng.choice(substeps_choices))
        if abs(c["closest"] - c["lim"]) <= BOUNDARY:
            skipped += 1
            continue
        truth = 1 if c["closest"] < c["lim"] else 0
        if kind == "uav_obstacle":
            w = World(np.array([c["p0"]]), np.array([c["v"]]), np.array([c["r"]]),
                      np.array([1.0]), np.array([c["centre"]]), np.array([c["R"]]),
                      respond=False)
            n_bodies = 1
        else:
            w = World(np.array([c["p1"], c["p2"]]), np.array([c["v1"], c["v2"]]),
                      np.array([c["r1"], c["r2"]]), np.array([1.0, 1.0]), respond=False)
            n_bodies = 2
        zero = np.zeros((n_bodies, 2))
        for k in range(c["steps"]):
            w.advance(zero, c["dt"], substeps, k, k * c["dt"])
        ledger = w.ledger
        got = len(ledger)
        engine = sum(1 for e in ledger if e.source == "engine")
        hits += truth
        if truth and not engine:
            engine_missed += 1
        if engine > truth:
            engine_false += 1
        ok = got == truth and all(
            e.kind == kind and (e.a, e.b) == (0, 0 if kind == "uav_obstacle" else 1)
            and e.source in ("engine", "swept") and e.depth >= 0.0
            and 0 <= e.step < c["steps"]
            for e in ledger)
        if got < truth:
            missed += 1
        elif got > truth:
            false += 1
        if not ok:
            bad.append((done, substeps, truth, [(e.source, e.step, e.depth) for e in ledger], c))
        done += 1
    return dict(cases=done, skipped=skipped, hits=hits, engine_missed=engine_missed,
                engine_false=engine_false, missed=missed, false=false, bad=bad)


def _report(t: dict) -> str:
    head = {k: v for k, v in t.items() if k != "bad"}
    return f"{head}\nfirst failing cases: {t['bad'][:5]}"


@pytest.mark.parametrize("kind,seed", [("uav_obstacle", 20240601), ("uav_uav", 20240602)])
def test_ledger_equals_geometric_truth_and_engine_alone_misses(kind, seed):
    t0 = time.perf_counter()
    t = _tally(kind, seed)
    elapsed = time.perf_counter() - t0
    print(f"\n{kind}: {_report(t)} ({elapsed:.2f} s)")
    assert t["cases"] >= 2000
    assert t["missed"] == 0 and t["false"] == 0 and not t["bad"], _report(t)
    # a real mix of touches and clean passes
    assert 0.3 * t["cases"] < t["hits"] < 0.9 * t["cases"], _report(t)
    # the engine's discrete steps alone miss some touches (the audit is not idle) ...
    assert t["engine_missed"] > 0, _report(t)
    # ... and never invent one (circle-circle contact is exact)
    assert t["engine_false"] == 0, _report(t)


@pytest.mark.parametrize("kind,seed", [("uav_obstacle", 7), ("uav_uav", 8)])
def test_ledger_equals_geometric_truth_with_substeps(kind, seed):
    # Several substeps per control step: the audit's closed-form path until the first
    # engine record and positions read back after it must agree with the engine.
    t = _tally(kind, seed, substeps_choices=(2, 3, 5, 8), cases=500)
    assert t["missed"] == 0 and t["false"] == 0 and not t["bad"], _report(t)
    assert t["engine_missed"] > 0, _report(t)


def test_truth_helper_is_exact():
    # the reference geometry itself: a segment that stops short, covers, or starts after
    c = np.zeros(2)
    assert _segment_point_distance(np.array([-3.0, 1.0]), np.array([6.0, 0.0]), c) == 1.0
    assert _segment_point_distance(np.array([-3.0, 1.0]), np.array([2.0, 0.0]), c) \
        == pytest.approx(math.hypot(1.0, 1.0))
    assert _segment_point_distance(np.array([1.0, 1.0]), np.array([2.0, 0.0]), c) \
        == pytest.approx(math.hypot(1.0, 1.0))
    assert _segment_point_distance(np.array([2.0, 0.0]), np.zeros(2), c) == 2.0
