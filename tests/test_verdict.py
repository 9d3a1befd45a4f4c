"""The verdict of a run (testbed.core.verdict): stalls, arrival, the exact minima, topology."""

import dataclasses
import math

import numpy as np
import pytest

from testbed.spec.scenario import parse_scenario
from testbed.loop.sim import simulate
from testbed.core.verdict import Verdict, topology_report


def one_uav(**extra):
    d = {"name": "v", "duration": 60.0, "dt": 0.01,
         "uavs": [{"position": [0.0, 0.0]}], "formation": {"offsets": [[0.0, 0.0]]},
         "topology": {"edges": []}, "target": {"position": [100.0, 0.0]}}
    d.update(extra)
    return parse_scenario(d)


def feed(v, xs, dt=0.01):
    xs = np.asarray(xs, dtype=float).reshape(len(xs), -1, 2)
    vs = np.gradient(xs, dt, axis=0)
    for k in range(len(xs)):
        v.observe(k, k * dt, xs[k], vs[k])
    return v.summary()


def test_stall_detected_with_its_start_and_a_moving_uav_is_not():
    sc = one_uav()
    t = np.arange(6001) * 0.01
    # flies 2 m/s to x = 40 m (t = 20 s), then sits there with a 0.3 m, 1 Hz chatter
    x = np.where(t < 20.0, 2.0 * t, 40.0 + 0.3 * np.sin(2 * np.pi * t))
    s = feed(Verdict(sc), np.stack([x, 0 * x], axis=1))
    assert s["trapped_count"] == 1 and s["goal_reached"] is False
    assert 19.0 <= s["trapped"][0]["since"] <= 21.0  # the stall began at t = 20 s
    # negative controls: an orbit at 2 m/s (its net displacement over a 10 s window can be
    # zero: the window's excursion is not), and a slow steady approach (0.1 m/s)
    orbit = np.stack([50 + 20 * np.cos(0.1 * t), 20 * np.sin(0.1 * t)], axis=1)
    assert feed(Verdict(sc), orbit)["trapped_count"] == 0
    slow = np.stack([0.1 * t, 0 * t], axis=1)
    s = feed(Verdict(sc), slow)
    assert s["trapped_count"] == 0 and s["stalls"] == []


def test_a_uav_shuttling_fast_without_progress_is_stalled_and_one_drifting_in_is_not():
    sc = one_uav()
    t = np.arange(6001) * 0.01
    # shuttles x in [55, 75] m (slot at 100 m) at up to 2 pi x 10 x 0.1 ~ 6 m/s
    x = 65.0 + 10.0 * np.sin(2 * np.pi * 0.1 * t)
    s = feed(Verdict(sc), np.stack([x, 0 * x], axis=1))
    assert s["trapped_count"] == 1 and s["trapped"][0]["since"] <= 20.0
    # negative control: the same shuttle drifting towards the slot at 0.1 m/s (1 m per
    # window, more than trap_progress)
    s = feed(Verdict(sc), np.stack([x + 0.1 * t - 40.0, 0 * x], axis=1))
    assert s["trapped_count"] == 0 and s["stalls"] == []
    # trap_progress is the threshold: at 2 m per window asked, the drift is no progress
    sc2 = one_uav(metrics={"trap_progress": 2.0})
    s = feed(Verdict(sc2), np.stack([x + 0.1 * t - 40.0, 0 * x], axis=1))
    assert s["trapped_count"] == 1


def test_arrival_is_per_uav_not_the_centre():
    d = {"name": "v", "duration": 20.0, "dt": 0.01,
         "uavs": [{"position": [-50.0, 0.0]}, {"position": [50.0, 0.0]}],
         "formation": {"offsets": [[10.0, 0.0], [-10.0, 0.0]]}, "topology": {"edges": [[0, 1]]},
         "target": {"position": [0.0, 0.0]}}
    sc = parse_scenario(d)
    # both stay where they are for 20 s (two stall windows): the centre is on the target,
    # no UAV at its slot
    xs = np.repeat(sc.positions0[None], 2001, axis=0)
    s = feed(Verdict(sc), xs)
    assert s["goal_reached"] is False and s["arrived_count"] == 0
    assert s["all_arrived_time"] is None and s["trapped_count"] == 2
    # both at their slots from t = 5 s
    xs[500:] = sc.offsets
    s = feed(Verdict(sc), xs)
    assert s["goal_reached"] is True and s["arrived_count"] == 2
    assert s["all_arrived_time"] == pytest.approx(5.0)


def test_a_crossing_only_the_swept_audit_catches_is_a_contact_with_negative_clearance():
    """A UAV at 14 m/s crosses a thin obstacle between two control steps (dt = 0.1 s, one
    substep): the samples never overlap, the engine does not see it, the audit does; the
    summary then has min_clearance < 0 (the sampled one stays positive)."""
    d = {"name": "x", "duration": 1.0, "dt": 0.1, "substeps": 1,
         "uav": {"radius": 0.2, "max_speed": 15.0},
         "uavs": [{"position": [-7.7, 0.0], "velocity": [14.0, 0.0]}],
         "formation": {"offsets": [[0.0, 0.0]]}, "topology": {"edges": []},
         "obstacles": [{"center": [0.0, 0.0], "radius": 0.1}],
         "protocol": {"k2": 0.0, "v0": [14.0, 0.0]}}
    s = simulate(parse_scenario(d), keep_trajectory=False).summary
    assert s["contacts"]["uav_obstacle"] == 1 and s["contacts"]["missed_by_engine"] == 1
    assert s["min_clearance_sampled"] > 0.3  # the samples at x = -0.7 and +0.7 m
    assert s["min_clearance"] < 0.0
    # negative control: 1 m to the side the crossing misses, and both agree it is clear
    d["uavs"][0]["position"] = [-7.7, 1.0]
    s = simulate(parse_scenario(d), keep_trajectory=False).summary
    assert s["contacts"]["uav_obstacle"] == 0
    assert s["min_clearance"] > 0.0 and s["min_clearance"] <= s["min_clearance_sampled"]


def square(switches, **topo):
    return parse_scenario({
        "name": "s", "duration": 30.0, "dt": 0.01,
        "uavs": [{"position": p} for p in ([0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0])],
        "formation": {"offsets": [[0.0, 0.0]] * 4},
        "topology": {"edges": [[0, 1], [1, 2], [2, 3]], **topo,
                     "switch": [{"at": a, "edges": e} for a, e in switches]}})


def test_topology_windows_and_lambda2():
    # alternating halves of the ring every 2 s: jointly connected over every 2 s window
    a, b = [[0, 1], [2, 3]], [[1, 2], [3, 0]]
    sc = square([(2.0 * k, a if k % 2 else b) for k in range(1, 15)],
                disconnected_fraction=1.0)
    rep, warn = topology_report(sc)
    assert rep["window"] == pytest.approx(2.0) and rep["windows_not_jointly_connected"] == 0
    assert warn == []
    assert rep["lambda2"][0][1] == pytest.approx(2 - math.sqrt(2))  # the path 0-1-2-3
    assert rep["lambda2_min"] == 0.0 and rep["disconnected_fraction"] == pytest.approx(28 / 30)
    # links for 1 s, then a graph that leaves UAVs 2 and 3 alone: disconnected for 29 s
    # (a tail of 29 s: no window shorter than that is jointly connected, so half the run
    # is checked and its windows after 1 s fail)
    sc = square([(1.0, [[0, 1]])])
    rep, warn = topology_report(sc)
    assert rep["joint_connectivity_window"] == pytest.approx(29.0)
    assert rep["window"] == pytest.approx(15.0) and rep["windows_not_jointly_connected"] == 2
    assert len(warn) == 2 and "disconnected for 29 s" in warn[0]
    assert "not jointly connected over 2 window(s) of 15 s, the first [1, 16] s" in warn[1]
    # ... and with a 10 s window asked for, no window after 1 s is jointly connected
    rep, warn = topology_report(square([(1.0, [[0, 1]])], window=10.0))
    assert rep["windows_not_jointly_connected"] == 2 and len(warn) == 2
    assert "not jointly connected over 2 window(s) of 10 s, the first [1, 11] s" in warn[1]
    # a fixed connected graph: nothing to warn about
    rep, warn = topology_report(square([]))
    assert warn == [] and rep["window"] is None and rep["disconnected_time"] == 0.0


def _cycled(tau, duration, tail=None):
    """Four UAVs; three graphs {0-1}, {1-2}, {2-3}, each disconnected, cycled every tau
    from t = 0 (their union, the path, is connected), until ``tail`` [s], from which no
    link is left."""
    graphs = [[[0, 1]], [[1, 2]], [[2, 3]]]
    end = duration if tail is None else tail
    switches = [{"at": k * tau, "edges": graphs[k % 3]}
                for k in range(1, int(round(end / tau))) if k * tau < end - 1e-9]
    if tail is not None:
        switches.append({"at": tail, "edges": []})
    return parse_scenario({
        "name": "c", "duration": duration, "dt": 0.01,
        "uavs": [{"position": [10.0 * i, 0.0]} for i in range(4)],
        "formation": {"offsets": [[0.0, 0.0]] * 4},
        "topology": {"edges": graphs[0], "disconnected_fraction": 1.0, "switch": switches}})


def test_a_periodic_schedule_jointly_connected_over_its_period_is_not_warned():
    rep, warn = topology_report(_cycled(0.5, 1000.0))  # 2000 graphs in force
    assert rep["joint_connectivity_window"] == pytest.approx(1.0)  # 2 tau: any > 2 tau sees 3
    assert rep["window"] == pytest.approx(1.0) and rep["windows_not_jointly_connected"] == 0
    assert warn == []
    # asked for a window of one tau (each graph alone): every window fails, warned
    sc = _cycled(0.5, 1000.0)
    sc = dataclasses.replace(sc, topology=dataclasses.replace(sc.topology, window=0.5))
    rep, warn = topology_report(sc)
    assert rep["windows_not_jointly_connected"] >= 1999 and len(warn) == 1


def test_a_long_disconnected_tail_is_flagged():
    # the cycle for 1 s, then no link for 299 s (from t = 0.5 s the path's link 1-2 is
    # never in force again)
    rep, warn = topology_report(_cycled(0.25, 300.0, tail=1.0))
    assert rep["joint_connectivity_window"] == pytest.approx(299.5)
    assert rep["windows_not_jointly_connected"] >= 1
    assert any("not jointly connected" in w for w in warn)
    # negative control: the cycle kept to the end, nothing flagged
    rep, warn = topology_report(_cycled(0.25, 300.0))
    assert rep["windows_not_jointly_connected"] == 0 and warn == []


def _trapped_at_end(name, seed):
    from pathlib import Path
    from testbed import load_scenario
    path = Path(__file__).resolve().parent.parent / "scenarios" / f"{name}.toml"
    sc = load_scenario(path, ["jitter=1e-6", f"seed={seed}"])
    return simulate(sc, keep_trajectory=False, keep_series=False).summary


@pytest.mark.parametrize("name,seed", [("case1", 0), ("case2", 0), ("case2", 2)])
def test_no_trap_false_alarm_on_the_paper_cases(name, seed):
    """Case 1 orbits its target, Case 2 arrives (seed 2: it mills ~25 s in front of the
    first obstacle, a stall episode that ends): none is trapped at the end. (All 20 seeds:
    the slow test below and benchmarks/trap_false_alarms.py.)"""
    s = _trapped_at_end(name, seed)
    assert s["trapped_count"] == 0 and s["completed"] is True
    assert all(e["until"] is not None for e in s["stalls"])
    if name == "case1":
        assert s["stalls"] == []


@pytest.mark.slow
@pytest.mark.parametrize("name", ["case1", "case2"])
def test_no_trap_false_alarm_over_20_jittered_seeds(name):
    for seed in range(20):
        s = _trapped_at_end(name, seed)
        assert s["trapped_count"] == 0, (seed, s["trapped"])
        if name == "case2":
            assert s["goal_reached"] is True, seed
