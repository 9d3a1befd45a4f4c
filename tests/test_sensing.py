"""[sensing] (testbed.core.sensing): the pass over pair arrays against its independent
reference (tests/reference/sensing.py: SplitMix64 on Python ints, numpy) on random cases;
the inline helpers that cbf and orca call against the same reference; and in flight, for
each built-in law, a UAV that senses nothing within 1 mm hits what it would otherwise
avoid (the negative control of the avoidance claim), a range beyond everything flies the
run without [sensing] bit for bit, and a ranging error changes the path repeatably with
one seed and differently with another."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from reference import sensing as ref
from testbed import simulate
from testbed.core import sensing
from testbed.spec.model import Sensing
from testbed.spec.scenario import parse_scenario

CASES = 1200
RTOL = 1e-12
LAWS = ("paper", "apf", "cbf", "orca")


def draw(rng):
    """One random step's pair arrays (the lists' form) and sensing parameters."""
    n, m = int(rng.integers(1, 9)), int(rng.integers(0, 5))
    x = rng.uniform(-30.0, 30.0, size=(n, 2))
    c = rng.uniform(-30.0, 30.0, size=(m, 2))
    r = rng.uniform(0.5, 6.0, size=m)
    oi, ok = (np.array(a, dtype=np.intp) for a in np.nonzero(np.ones((n, m), bool)))
    keep = rng.random(len(oi)) < 0.7  # a list holds some of the pairs, in order
    oi, ok = oi[keep], ok[keep]
    orel = x[oi] - c[ok]
    odist = np.hypot(orel[:, 0], orel[:, 1])
    osurf = odist - r[ok]
    pi, pj = (np.array(a, dtype=np.intp) for a in np.nonzero(~np.eye(n, dtype=bool)))
    keep = rng.random(len(pi)) < 0.5  # both orders of a pair occur
    pi, pj = pi[keep], pj[keep]
    prel = x[pi] - x[pj]
    pdist = np.hypot(prel[:, 0], prel[:, 1])
    reach = float(rng.choice([math.inf, rng.uniform(0.0, 40.0), 1e-3]))
    sigma = float(rng.choice([0.0, rng.uniform(0.01, 3.0)]))
    seed, step = int(rng.integers(0, 2**31)), int(rng.integers(0, 100_000))
    return (oi, ok, orel, odist, osurf, r, pi, pj, prel, pdist, seed, step, reach, sigma)


def test_the_pass_equals_its_reference_on_random_cases():
    rng = np.random.default_rng(7)
    kept = dropped = noisy = 0
    for _ in range(CASES):
        case = draw(rng)
        got = sensing.sensed(*case)
        want = ref.sense_pairs(*case)
        for g, w in zip(got, want):
            assert g.shape == w.shape
        for g, w in zip(got[:2] + got[5:7], want[:2] + want[5:7]):  # exact selection
            assert np.array_equal(g, w)
        for g, w in zip(got[2:5] + got[7:], want[2:5] + want[7:]):
            np.testing.assert_allclose(g, w, rtol=RTOL, atol=0.0)
        kept += len(got[0]) + len(got[5])
        dropped += len(case[0]) + len(case[6]) - len(got[0]) - len(got[5])
        noisy += case[-1] > 0.0 and len(got[0]) + len(got[5]) > 0
    assert kept > 1000 and dropped > 1000 and noisy > 200  # each part exercised


def test_a_uav_pair_shares_one_measurement_and_keys_do_not_collide():
    # both ends of a pair see the same relative vector (antisymmetric error)
    x = np.array([[0.0, 0.0], [3.0, 4.0]])
    pi, pj = np.array([0, 1], np.intp), np.array([1, 0], np.intp)
    prel = x[pi] - x[pj]
    e = np.empty(0, np.intp)
    out = sensing.sensed(e, e, np.empty((0, 2)), np.empty(0), np.empty(0), np.empty(0),
                              pi, pj, prel, np.hypot(prel[:, 0], prel[:, 1]), 3, 11,
                              math.inf, 0.5)
    np.testing.assert_array_equal(out[7][0], -out[7][1])
    assert not np.array_equal(out[7][0], prel[0])
    # obstacle keys even, pair keys odd, each injective over small indices
    keys = {ref.cantor(i, k) for i in range(60) for k in range(60)}
    assert len(keys) == 3600
    assert all(sensing.obstacle_key(i, k) % 2 == 0 and sensing.pair_key(i, k) % 2 == 1
               for i in range(5) for k in range(5))
    assert sensing.pair_key(2, 7) == sensing.pair_key(7, 2) == 2 * ref.cantor(2, 7) + 1


def test_the_inline_views_equal_the_reference():
    rng = np.random.default_rng(3)
    for _ in range(300):
        rx, ry = rng.normal(0.0, 20.0, 2)
        i, k = (int(a) for a in rng.integers(0, 50, 2))
        seed, step, sigma = int(rng.integers(0, 2**31)), int(rng.integers(0, 10**5)), 0.7
        got = sensing.obstacle_seen.py_func(rx, ry, i, k, seed, step, sigma)
        want = np.array([rx, ry]) - ref.err(seed, step, 2 * ref.cantor(i, k), sigma)
        np.testing.assert_allclose(got, want, rtol=RTOL)
        if i != k:
            e = ref.err(seed, step, 2 * ref.cantor(min(i, k), max(i, k)) + 1, sigma)
            got = sensing.pair_seen.py_func(rx, ry, i, k, seed, step, sigma)
            np.testing.assert_allclose(got, np.array([rx, ry]) - (e if i < k else -e),
                                       rtol=RTOL)
        assert sensing.obstacle_seen.py_func(rx, ry, i, k, seed, step, 0.0) == (rx, ry)


def crossing(name: str) -> dict:
    """UAV 0 flies at an obstacle on its line to the slot; UAVs 1 and 2 fly head-on into
    each other's slots. No links: every UAV's own avoidance is all that keeps it off."""
    return {
        "name": "sensing", "duration": 10.0, "dt": 0.01, "substeps": 10,
        "uav": {"radius": 0.5, "max_speed": 15.0},
        "uavs": [{"position": [0.0, 0.3]}, {"position": [0.0, 30.0]},
                 {"position": [80.0, 30.0]}],
        "formation": {"offsets": [[80.0, 0.0], [80.0, 30.2], [0.0, 29.8]]},
        "target": {"position": [0.0, 0.0]},
        "obstacles": [{"center": [40.0, 0.0], "radius": 4.0}],
        "topology": {"edges": [], "allow_disconnected": True},
        "protocol": {"k3": 6.0},
        "controller": {"name": name},
    }


def fly(name: str, sensed: Sensing | None, compiled: bool | None = None, **changes):
    sc = dataclasses.replace(parse_scenario(crossing(name)), sensing=sensed, **changes)
    return simulate(sc, keep_series=False, compiled=compiled)


def true_min_clearance(run) -> float:
    """The smallest |x_i - c_k| - R_k - r_i [m] over the kept trajectory (one obstacle)."""
    sc = run.scenario
    rel = run.positions - np.asarray(sc.obstacle_centers)[0]
    return float((np.hypot(rel[..., 0], rel[..., 1]) - sc.obstacle_radii[0]
                  - sc.radii).min())


@pytest.mark.parametrize("name", LAWS)
def test_a_blind_uav_hits_what_a_sighted_one_avoids(name):
    sighted = fly(name, None).summary["contacts"]
    assert sighted == {"uav_obstacle": 0, "uav_uav": 0, "missed_by_engine": 0}
    blind = fly(name, Sensing(range=1e-3))  # the negative control
    assert blind.summary["contacts"]["uav_obstacle"] >= 1
    assert blind.summary["contacts"]["uav_uav"] >= 1
    # the metrics measure the world, not what the UAVs saw (nothing)
    assert blind.summary["min_clearance"] == pytest.approx(true_min_clearance(blind),
                                                           abs=1e-6)  # (float32 samples)
    assert blind.summary["min_clearance"] < 0.0


@pytest.mark.parametrize("name", ("paper", "apf"))
def test_without_sensing_the_pass_does_not_run(name, monkeypatch):
    def refuse(*args):
        raise AssertionError("the sensing pass ran")

    monkeypatch.setattr(sensing, "sensed", refuse)
    assert fly(name, None, duration=0.5).summary.get("failure") is None
    # the perfect table: none either
    assert fly(name, Sensing(), duration=0.5).summary.get("failure") is None
    failed = fly(name, Sensing(range=50.0), duration=0.5).summary["failure"]  # the control
    assert "the sensing pass ran" in failed


@pytest.mark.parametrize("name", LAWS)
def test_a_range_beyond_everything_is_no_sensing_bit_for_bit(name):
    plain, far = fly(name, None), fly(name, Sensing(range=1e6))
    assert np.array_equal(plain.positions, far.positions)
    assert np.array_equal(plain.velocities, far.velocities)


@pytest.mark.parametrize("name", LAWS)
def test_a_ranging_error_is_repeatable_with_a_seed_and_differs_with_another(name):
    plain = fly(name, None).positions
    noisy = Sensing(noise=0.3)
    a, b, other = (fly(name, noisy, seed=s).positions for s in (5, 5, 6))
    assert not np.array_equal(a, plain)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, other)


@pytest.mark.parametrize("name", LAWS)
def test_the_compiled_steps_and_the_loops_parts_sense_alike(name):
    # a draw depends on its key alone: the world step and the loop's parts one by one
    # see the same errors
    sensed = Sensing(range=12.0, noise=0.3)
    a, b = fly(name, sensed), fly(name, sensed, compiled=False)
    assert np.array_equal(a.positions, b.positions)
    assert a.summary["contacts"] == b.summary["contacts"]


def test_after_a_loss_the_minima_are_those_of_the_uavs_in_the_world():
    """Without the controller's hints (a sensing run) the metrics search the UAVs in the
    world: the lost one is gone, the formation's stand-in rows for it do not count. A
    range beyond everything gives the minima of the run without sensing, and a short range
    gives minima that agree with its contacts (none: a positive clearance)."""
    import dataclasses

    from testbed import load_scenario, simulate
    from testbed.spec.model import Sensing

    sc = dataclasses.replace(load_scenario("stress_follower_loss"), duration=40.0)
    plain = simulate(sc).summary
    far = simulate(dataclasses.replace(sc, sensing=Sensing(range=1e6))).summary
    near = simulate(dataclasses.replace(sc, sensing=Sensing(range=15.0))).summary
    for key in ("min_clearance", "min_clearance_sampled", "min_separation"):
        assert far[key] == plain[key], key
    assert near["contacts"]["uav_obstacle"] == 0 and near["min_clearance"] > 0.0
