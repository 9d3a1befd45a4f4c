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
