"""The cbf filter's compiled laws (``barrier_rows``, ``bound_rows``, ``qp_matrices``) against
the independent numpy reference (tests/reference/cbf.py) on random states, 1,000 per law,
and the filtered u against the reference rows solved by the same QP solver.

Tolerances: rtol 1e-12, atol 0 on every row, right side and QP matrix (the largest
difference seen is 1.3e-14 relative, a braking right side gamma h^3 + tangential + a c / s
whose terms nearly cancel; h^3 is h h h here and numpy's power in the reference)."""

from __future__ import annotations

import math

import daqp
import numpy as np
from reference import cbf as ref

from testbed import SwarmState
from testbed.control import cbf
from testbed.core.state import Obstacles
from testbed.spec.scenario import parse_scenario

RTOL = 1e-12


def random_world(rng):
    """A random state with random per-UAV parameters: (x, v, u_nom, a_max, radii, brake,
    centres, oradii, ovel, margin, lam, gamma); some obstacles move."""
    n, m = int(rng.integers(1, 9)), int(rng.integers(0, 4))
    ovel = rng.normal(0, 2, (m, 2)) if rng.random() < 0.5 else np.zeros((m, 2))
    a_max = rng.uniform(5.0, 30.0, n)
    return (rng.uniform(-8, 8, (n, 2)), rng.normal(0, 4, (n, 2)), rng.normal(0, 8, (n, 2)),
            a_max, rng.uniform(0.3, 0.7, n), rng.uniform(0.5, 1.0, n) * a_max,
            rng.uniform(-10, 10, (m, 2)), rng.uniform(0.5, 3.0, m), ovel,
            float(rng.uniform(0.0, 0.4)), float(rng.uniform(0.5, 4.0)),
            float(rng.uniform(0.5, 2.0)))


def dense(who, nrm, n):
    """The rows (who, nrm) as A (M, 2N) over the stacked u."""
    a = np.zeros((len(who), 2 * n))
    for r, (i, j) in enumerate(who):
        a[r, 2 * i: 2 * i + 2] = -nrm[r]
        if j >= 0:
            a[r, 2 * j: 2 * j + 2] = nrm[r]
    return a


def compiled_rows(world, barrier):
    x, v, u_nom, a_max, radii, brake, centres, oradii, ovel, margin, lam, gamma = world
    box, who, nrm, b, unsafe = cbf.barrier_rows(x, v, u_nom, a_max, radii, brake, centres,
                                                oradii, ovel, margin, barrier == "ecbf", lam,
                                                gamma, 0, 0, math.inf, 0.0)  # exact sensing
    return box, who, nrm, b, unsafe


def reference_rows(world, barrier):
    x, v, u_nom, a_max, radii, brake, centres, oradii, ovel, margin, lam, gamma = world
    box = ref.box_of(a_max, u_nom)
    return (box,) + ref.barrier_rows(x, v, box, radii, brake, centres, oradii, ovel, margin,
                                     barrier, lam, gamma)


def check_rows(barrier, seed):
    rng = np.random.default_rng(seed)
    seen = {"pair": 0, "obstacle": 0, "moving": 0, "unsafe": 0}
    for _ in range(1000):
        world = random_world(rng)
        box, who, nrm, b, unsafe = compiled_rows(world, barrier)
        box_r, a_r, b_r, unsafe_r = reference_rows(world, barrier)
        np.testing.assert_array_equal(box, box_r)
        assert unsafe == unsafe_r
        np.testing.assert_allclose(dense(who, nrm, len(world[0])), a_r, rtol=RTOL, atol=0.0)
        np.testing.assert_allclose(b, b_r, rtol=RTOL, atol=0.0)
        seen["pair"] += int((who[:, 1] >= 0).sum())
        obstacle = int((who[:, 1] < 0).sum())
        seen["obstacle"] += obstacle
        seen["moving"] += obstacle * bool(world[8].any())
        seen["unsafe"] += unsafe
    # every kind of row was compared, and states with h < 0
    assert min(seen.values()) >= 100, seen


def test_braking_rows_equal_the_reference_on_1000_random_states():
    check_rows("braking", 1)


def test_ecbf_rows_equal_the_reference_on_1000_random_states():
    check_rows("ecbf", 2)


def random_bounds(rng, n):
    """(dt, turn_tan, hover, max_speed, min_speed) for n UAVs: some without a turn limit
    (tan = inf), some with min_speed > 0."""
    theta = rng.uniform(0.05, 0.5, n)
    tan = np.where(rng.random(n) < 0.3, np.inf, np.tan(theta))
    return (0.01, tan, rng.uniform(0.0, 3.0, n), rng.uniform(2.0, 15.0, n),
            np.where(rng.random(n) < 0.5, rng.uniform(0.0, 3.0, n), 0.0))


def test_bound_rows_equal_the_reference_on_1000_random_states():
    rng = np.random.default_rng(3)
    rows_seen = 0
    for _ in range(1000):
        n = int(rng.integers(1, 9))
        v = rng.normal(0, 4, (n, 2))
        v[rng.random(n) < 0.2] = 0.0  # some at rest: no bound row
        idx = np.flatnonzero(rng.random(n) < 0.7)
        bounds = random_bounds(rng, n)
        a, b = cbf.bound_rows(idx, v, *bounds)
        a_r, b_r = ref.bound_rows(idx, v, *bounds)
        np.testing.assert_allclose(a, a_r, rtol=RTOL, atol=0.0)
        np.testing.assert_allclose(b, b_r, rtol=RTOL, atol=0.0)
        rows_seen += len(b)
    assert rows_seen >= 2000, rows_seen


def test_qp_matrices_equal_the_reference_on_1000_random_states():
    rng = np.random.default_rng(4)
    solved = 0
    for trial in range(1000):
        world = random_world(rng)
        barrier = ("braking", "ecbf")[trial % 2]
        box, who, nrm, b, _ = compiled_rows(world, barrier)
        _, a_r, b_r, _ = reference_rows(world, barrier)
        x, v, u_nom = world[:3]
        bounds = random_bounds(rng, len(x))
        for weight in (0.0, 1e4):
            got = cbf.qp_matrices(who, nrm, b, u_nom, v, box, *bounds, weight)
            want = ref.qp(a_r, b_r, u_nom, v, box, bounds, weight)
            np.testing.assert_array_equal(got[0], want[0])
            if not len(want[0]):
                continue
            solved += 1
            for g, w in zip(got[1:], want[1:]):
                np.testing.assert_allclose(g, w, rtol=RTOL, atol=0.0)
    assert solved >= 600, solved  # u_nom broke a row: the matrices were built


def filter_case(rng, barrier):
    """(filter, state, u_nom, reference arguments) for a random scenario and state."""
    n, m = int(rng.integers(2, 8)), int(rng.integers(0, 4))
    uav = {"radius": float(rng.uniform(0.3, 0.7)), "max_speed": float(rng.uniform(5, 20)),
           "max_accel": float(rng.uniform(5, 30)), "hover_speed": float(rng.uniform(0, 2)),
           "min_speed": float(rng.choice([0.0, rng.uniform(0, 2)])),
           "max_turn_rate": float(rng.choice([30.0, 60.0, 120.0]))}
    x = rng.uniform(-8, 8, (n, 2))
    data = {"name": "t", "duration": 1.0, "dt": 0.01, "uav": uav,
            "uavs": [{"position": [10.0 * i, 0.0]} for i in range(n)],  # (the state's differ)
            "formation": {"offsets": [[0.0, 0.0]] * n},
            "topology": {"edges": [], "allow_disconnected": True}}
    sc = parse_scenario(data)
    params = {"barrier": barrier, "gamma": float(rng.uniform(0.5, 2)),
              "brake": float(rng.uniform(0.5, 1)), "lam": float(rng.uniform(0.5, 4)),
              "margin": float(rng.uniform(0, 0.4))}
    f = cbf.make_filter(sc, **params)
    centres, oradii = rng.uniform(-10, 10, (m, 2)), rng.uniform(0.5, 3.0, m)
    ovel = rng.normal(0, 2, (m, 2)) if rng.random() < 0.5 else np.zeros((m, 2))
    v = rng.normal(0, 4, (n, 2))
    state = SwarmState(x, v, obstacles=Obstacles.of(centres, oradii, ovel))
    u_nom = rng.normal(0, 8, (n, 2))
    a_max = np.full(n, uav["max_accel"])
    theta = math.radians(uav["max_turn_rate"]) * sc.dt
    bounds = (sc.dt, np.full(n, math.tan(theta)), np.full(n, uav["hover_speed"]),
              np.full(n, uav["max_speed"]), np.full(n, uav["min_speed"]))
    args = (x, v, u_nom, a_max, np.full(n, uav["radius"]), params["brake"] * a_max, centres,
            oradii, ovel, params["margin"], barrier, params["lam"], params["gamma"], bounds,
            1e4)
    return f, state, u_nom, args


def test_filtered_u_equals_the_reference_qp_on_1000_random_states():
    """u of the compiled filter against daqp on the reference's rows: the same QP, so the
    same optimum to the solver's rounding, which amplifies the rows' last-bit differences
    (largest seen 4.6e-12 relative, 2.9e-11 m/s^2): rtol 1e-10, atol 1e-10 m/s^2."""
    rng = np.random.default_rng(5)
    changed = slack = 0
    for trial in range(1000):
        f, state, u_nom, args = filter_case(rng, ("braking", "ecbf")[trial % 2])
        u = f(state, 0.0, u_nom).u
        np.testing.assert_allclose(u, ref.filtered(daqp.solve, *args), rtol=1e-10, atol=1e-10)
        changed += not np.array_equal(u, u_nom)
        slack += f.infeasible_steps
    assert changed >= 500 and slack >= 20, (changed, slack)
