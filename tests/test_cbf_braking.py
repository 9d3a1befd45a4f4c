"""The braking-distance barrier of the cbf filter (Wang, Ames, Egerstedt 2017): a fast
head-on pair that can still stop is stopped, with its negative control; a pair that can no
longer stop is counted in ``filter_unsafe_steps`` and warned about; the row by hand."""

from __future__ import annotations

import math

import numpy as np

from testbed import SwarmState, simulate
from testbed.control import cbf
from testbed.spec.scenario import parse_scenario


def coast(scenario):
    """A nominal controller that keeps flying as it flies: u = 0."""
    n = scenario.n_uavs
    return lambda state, t: np.zeros((n, 2))


def head_on(gap, speed, filt, *, a_max=200.0, duration=1.0, params=None):
    """Two UAVs ``gap`` [m] apart on x, each at ``speed`` [m/s] toward the other, under
    :func:`coast` with the filter ``filt``; max_accel = a_max [m/s^2]."""
    data = {
        "name": "head_on", "duration": duration, "dt": 0.01, "substeps": 10,
        "uav": {"radius": 0.5, "max_speed": 30.0, "max_accel": a_max},
        "uavs": [{"position": [0.0, 0.0], "velocity": [speed, 0.0]},
                 {"position": [gap, 0.0], "velocity": [-speed, 0.0]}],
        "formation": {"offsets": [[0.0, 0.0], [0.0, 0.0]]},
        "topology": {"edges": [], "allow_disconnected": True},
        "controller": {"name": "test_cbf_braking:coast", "filter": filt,
                       "filter_params": params or {}},
    }
    return simulate(parse_scenario(data), keep_series=False, keep_trajectory=False)


def test_braking_barrier_stops_a_fast_head_on_pair():
    s = head_on(5.0, 24.0, "cbf").summary
    assert s["contacts"] == {"uav_obstacle": 0, "uav_uav": 0, "missed_by_engine": 0}
    assert s["min_separation"] > 0.0
    assert s["filter_unsafe_steps"] == 0 and s["filter_infeasible_steps"] == 0
    assert not any("filter_unsafe_steps" in w for w in s.get("warnings", []))


def test_without_the_filter_the_head_on_pair_collides():
    s = head_on(5.0, 24.0, "none").summary  # negative control
    assert s["contacts"]["uav_uav"] >= 1


def test_the_ecbf_barrier_lets_the_fast_pair_through():
    # the second-order barrier without the acceleration bound: 2|dv|^2 keeps its
    # condition true with u = 0 until too late (the failure the braking barrier removes)
    s = head_on(5.0, 24.0, "cbf", params={"barrier": "ecbf"}).summary
    assert s["contacts"]["uav_uav"] >= 1


def test_a_pair_that_cannot_stop_is_counted_and_warned():
    # 3 m apart closing at 2 x 24 m/s with a_max = 20: stopping needs 48^2 / (2 * 32) =
    # 36 m of the 1.8 m left to D: h < 0 from the first step
    r = head_on(3.0, 24.0, "cbf", a_max=20.0, duration=0.3)
    s = r.summary
    assert s["filter_unsafe_steps"] > 0
    warned = [w for w in r.warnings if "filter_unsafe_steps" in w]
    assert len(warned) == 1 and warned == [w for w in s["warnings"] if "filter_unsafe" in w]


def test_braking_row_by_hand():
    # UAVs at (0, 0) and (6, 0), velocities (8, 1) and (-8, 0); r = 0.5, margin 0.2:
    # D = 1.2; a_max = 20, brake 0.8: a_pair = 32; gamma = 1. dp = (-6, 0), dv = (16, 1):
    # dp . dv / |dp| = -16, tangential (|dv|^2 - 16^2) / |dp| = 1/6
    data = {"name": "t", "duration": 1.0, "dt": 0.01, "uav": {"radius": 0.5, "max_speed": 15.0},
            "uavs": [{"position": [0.0, 0.0]}, {"position": [6.0, 0.0]}],
            "formation": {"offsets": [[0.0, 0.0], [0.0, 0.0]]},
            "topology": {"edges": [], "allow_disconnected": True}}
    f = cbf.make_filter(parse_scenario(data))
    x, v = np.array([[0.0, 0], [6, 0]]), np.array([[8.0, 1], [-8, 0]])
    out = f(SwarmState(x, v), 0.0, np.zeros((2, 2)))
    a, b = f.last_rows
    s = math.sqrt(2 * 32 * (6 - 1.2))
    h = s - 16.0  # sqrt(2 a (|dp| - D)) + dp . dv / |dp| = 1.527 > 0
    rhs = 1.0 * h ** 3 + 1.0 / 6.0 + 32 * (-16.0) / s  # gamma h^3 + tangential + a d'/s
    assert rhs < 0  # binds at u = 0
    np.testing.assert_allclose(a, [[1.0, 0.0, -1.0, 0.0]])  # -n.(u_0 - u_1), n = (-1, 0)
    np.testing.assert_allclose(b, [rhs], rtol=1e-12)
    # minimum-norm correction: u_0x - u_1x = rhs, split evenly
    np.testing.assert_allclose(out.u, [[rhs / 2, 0.0], [-rhs / 2, 0.0]], atol=1e-9)
    assert f.unsafe_steps == 0 and f.infeasible_steps == 0


def braking_rows_by_loop(x, v, radii, centers, oradii, a_max, gamma, brake, margin):
    """Every braking condition with h >= 0, one pair at a time: (i, j or None, n, rhs),
    the row -n . u_i + n . u_j <= rhs, n = dp / |dp| (j None: an obstacle)."""
    out = []

    def row(dp, dv, big, a):
        d = math.sqrt(dp @ dp)
        c = dp @ dv / d
        s = math.sqrt(2 * a * (d - big))
        return dp / d, gamma * (s + c) ** 3 + (dv @ dv - c * c) / d + a * c / s, s + c

    for i in range(len(x)):
        for j in range(i + 1, len(x)):
            n, rhs, h = row(x[i] - x[j], v[i] - v[j], radii[i] + radii[j] + margin,
                            2 * brake * a_max)
            out.append((i, j, n, rhs, h))
        for k in range(len(oradii)):
            n, rhs, h = row(x[i] - centers[k], v[i], oradii[k] + radii[i] + margin,
                            brake * a_max)
            out.append((i, None, n, rhs, h))
    return out


def test_braking_filter_meets_every_barrier_on_random_states():
    """500 random states (outside D) whose QP was feasible: every braking row holds at the
    filter's u; states with some h < 0 are counted unsafe, the others not."""
    rng = np.random.default_rng(7)
    checked = active = unsafe = 0
    while checked < 500:
        n = int(rng.integers(2, 7))
        x = rng.uniform(-10, 10, size=(n, 2))
        m = int(rng.integers(0, 3))
        centers, oradii = rng.uniform(-10, 10, size=(m, 2)), rng.uniform(0.5, 2.0, size=m)
        if any(np.linalg.norm(x[i] - x[j]) <= 1.3 for i in range(n) for j in range(i)) or \
                any(np.linalg.norm(x[i] - centers[k]) <= oradii[k] + 0.8
                    for i in range(n) for k in range(m)):
            continue
        data = {"name": "t", "duration": 1.0, "dt": 0.01,
                "uav": {"radius": 0.5, "max_speed": 15.0},
                "uavs": [{"position": list(map(float, p))} for p in x],
                "formation": {"offsets": [[0.0, 0.0]] * n},
                "topology": {"edges": [], "allow_disconnected": True}}
        if m:
            data["obstacles"] = [{"center": list(map(float, c)), "radius": float(r)}
                                 for c, r in zip(centers, oradii)]
        f = cbf.make_filter(parse_scenario(data))
        v = rng.normal(0, 5, size=(n, 2))
        u_nom = rng.normal(0, 5, size=(n, 2))
        u = f(SwarmState(x, v), 0.0, u_nom).u
        rows = braking_rows_by_loop(x, v, np.full(n, 0.5), centers, oradii, 20.0, 1.0, 0.8,
                                    0.2)
        some_negative = any(h < 0 for *_, h in rows)
        assert f.unsafe_steps == int(some_negative or f.infeasible_steps > 0)
        unsafe += f.unsafe_steps
        if f.infeasible_steps:
            continue
        checked += 1
        for i, j, nrm, rhs, _ in rows:
            lhs = -nrm @ u[i] + (nrm @ u[j] if j is not None else 0.0)
            assert lhs <= rhs + 1e-6 * (1 + abs(rhs)), (i, j, lhs, rhs)
        if any(-nrm @ u_nom[i] + (nrm @ u_nom[j] if j is not None else 0.0) > rhs
               for i, j, nrm, rhs, _ in rows):
            active += 1
    assert active >= 50 and unsafe >= 10, (active, unsafe)  # the QP ran; h < 0 was met


def test_bad_barrier_parameters_are_refused_by_field():
    import pytest
    from testbed.control.base import ChoiceError

    data = {"name": "t", "duration": 1.0, "dt": 0.01, "uavs": [{"position": [0.0, 0.0]}],
            "formation": {"offsets": [[0.0, 0.0]]},
            "topology": {"edges": [], "allow_disconnected": True}}
    sc = parse_scenario(data)
    for params, field in (({"barrier": "cubic"}, "barrier"), ({"brake": 1.5}, "brake"),
                          ({"brake": 0.0}, "brake"), ({"gamma": -1.0}, "gamma")):
        with pytest.raises(ChoiceError) as err:
            cbf.make_filter(sc, **params)
        assert err.value.field == f"controller.filter_params.{field}"
    cbf.make_filter(sc, barrier="ecbf", brake=1.0, gamma=2.0)  # accepted
