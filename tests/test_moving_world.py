"""The world as each controller sees it (``SwarmState.obstacles``, ``edges``, ``active``,
``leader``) and the swept audit of moving obstacles.

Each safety claim with its negative control: a moving obstacle crossing a formation's
path is avoided by ``apf``, ``cbf``, ``orca`` and a plugin controller
(``examples/avoid_obstacles.py``), each reading it from the state, and hit by the same
controllers flown against its start position (a frozen copy of the start obstacles); a
200 m/s obstacle passing through a resting UAV within one substep is counted by the audit
and not without it.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from testbed import load_scenario, simulate
from testbed.control.base import resolve
from testbed.control.registry import CONTROLLERS
from testbed.core.state import Obstacles, SwarmState
from testbed.core.world import World
from testbed.spec.scenario import parse_scenario

from test_audit import BOUNDARY, _uav_pair_case

ROOT = Path(__file__).resolve().parent.parent
CROSSING = ROOT / "scenarios" / "stress_moving_obstacle.toml"  # a disc crossing at t ~ 10 s


def frozen(scenario, law: str = "apf"):
    """The controller ``law`` flown against the obstacles where they were at the start
    (the scenario it is built from): every state it gets carries that frozen copy."""
    inner = resolve(law, CONTROLLERS, "controller.name")(scenario)
    start = Obstacles.of(scenario.obstacle_centers, scenario.obstacle_radii)
    return lambda state, t: inner(dataclasses.replace(state, obstacles=start), t)


@pytest.fixture
def examples_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "examples"))
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent))


def crossing(*sets):
    sc = load_scenario(CROSSING, ["duration=14", *sets])
    return simulate(sc, keep_series=False, keep_trajectory=False).summary


@pytest.mark.parametrize("law", ["apf", "cbf", "orca", "avoid_obstacles:make"])
def test_a_crossing_obstacle_is_avoided_where_it_is_and_hit_where_it_was(law, examples_on_path):
    on = crossing(f'controller.name="{law}"')
    assert on.get("failure") is None
    assert on["contacts"]["uav_obstacle"] == 0, on["contacts"]
    assert on["min_clearance"] > 0.0
    # negative control: the same law flown against the obstacle's start position
    off = crossing('controller.name="test_moving_world:frozen"',
                   f'controller.params.law="{law}"')
    assert off["contacts"]["uav_obstacle"] >= 1, off["contacts"]
    assert off["min_clearance"] < 0.0


def test_a_filter_sees_the_moving_obstacle_too(examples_on_path):
    """The CBF filter after the nominal law with no obstacle term (k2 = k4 = 0): it reads
    the obstacle from the state; frozen at its start it does not brake for it."""
    off_terms = ["protocol.k2=0", "protocol.k4=0"]
    s = crossing(*off_terms, 'controller.filter="cbf"')
    assert s["contacts"]["uav_obstacle"] == 0, s["contacts"]
    assert crossing(*off_terms)["contacts"]["uav_obstacle"] >= 1  # unfiltered: hits


def test_every_controller_gets_the_world_in_force():
    """The state a controller gets carries the obstacles (one read-only object for a
    static world), every UAV active, the links of the schedule (switched at their time)
    and the leader."""
    seen = []

    def spy(state, t):
        seen.append((t, state))
        return np.zeros_like(state.positions)

    sc = load_scenario(ROOT / "scenarios" / "case2.toml", ["duration=0.2"])
    sw = dataclasses.replace(sc.topology.switches[0], at=0.1) if sc.topology.switches \
        else None
    topo = sc.topology if sw is None else dataclasses.replace(
        sc.topology, switches=(sw,) + sc.topology.switches[1:])
    sc = dataclasses.replace(sc, topology=topo)
    simulate(sc, controller=spy, keep_series=False)
    states = [s for _, s in seen]
    assert all(s.obstacles is states[0].obstacles for s in states)
    obs = states[0].obstacles
    np.testing.assert_array_equal(obs.centres, sc.obstacle_centers)
    np.testing.assert_array_equal(obs.radii, sc.obstacle_radii)
    assert not obs.centres.flags.writeable and not obs.velocities.any()
    assert all(s.active.all() and len(s.active) == sc.n_uavs for s in states)
    assert all(s.leader == sc.formation.leader for s in states)
    for t, s in seen:
        want = np.array(sc.topology.edges_at(t), dtype=int).reshape(-1, 2)
        np.testing.assert_array_equal(s.edges, want)
    if sw is not None:  # the graph switched mid-run: the state's edges did too
        assert not np.array_equal(seen[0][1].edges, seen[-1][1].edges)


SEEN: list = []  # (t, state) of each call of the spy below


def spy(scenario):
    """A controller that keeps every state it gets (in SEEN) and commands nothing."""
    def law(state, t):
        SEEN.append((t, state))
        return np.zeros_like(state.positions)
    return law


def test_the_state_follows_moving_obstacles_and_events(examples_on_path):
    """With a moving obstacle and a lost UAV: the controller's state has the obstacle where
    the engine has it, its velocity, the UAVs left and the graph among them."""
    d = {"name": "m", "duration": 0.3, "dt": 0.01,
         "uavs": [{"position": [0, 0]}, {"position": [10, 0]}, {"position": [20, 0]}],
         "formation": {"offsets": [[-10, 0], [0, 0], [10, 0]], "leader": 0},
         "topology": {"edges": [[0, 1], [1, 2]]},
         "obstacles": [{"center": [0, 30], "radius": 1.0, "velocity": [2.0, 0.0]},
                       {"center": [50, 50], "radius": 2.0}],
         "events": [{"at": 0.15, "kind": "uav_lost", "uav": 0}],
         "controller": {"name": "test_moving_world:spy"}}
    SEEN.clear()
    simulate(parse_scenario(d), keep_series=False)
    t, s = SEEN[10]  # t = 0.1 s: 10 steps of 2 m/s
    np.testing.assert_allclose(s.obstacles.centres[0], [0.2, 30.0], atol=1e-9)
    np.testing.assert_array_equal(s.obstacles.velocities[0], [2.0, 0.0])
    np.testing.assert_array_equal(s.obstacles.centres[1], [50.0, 50.0])
    assert s.obstacles is not SEEN[9][1].obstacles  # a new object when it moved
    assert len(s.positions) == 3 and s.leader == 0
    np.testing.assert_array_equal(s.edges, [[0, 1], [1, 2]])
    t, s = SEEN[-1]  # after the loss: two rows, re-indexed, no leader
    assert len(s.positions) == 2 and s.leader is None and s.active.all()
    np.testing.assert_array_equal(s.edges, [[0, 1]])


def test_a_bare_state_flies_the_scenarios_obstacles():
    """SwarmState(x, v) (no world given): the bundled laws take the scenario's obstacles;
    given other obstacles in the state, they fly against those."""
    sc = load_scenario(ROOT / "scenarios" / "case2.toml")
    x = 1000.0 + 50.0 * np.arange(2 * sc.n_uavs, dtype=float).reshape(-1, 2)  # far off
    c, goal = sc.obstacle_centers[0], np.asarray(sc.target.position) + sc.offsets[0]
    away = (c - goal) / np.hypot(*(c - goal))  # UAV 0 on the far side of obstacle 0
    x[0] = c + (sc.obstacle_radii[0] + 2.0) * away
    v = np.zeros_like(x)
    v[0] = -10.0 * away  # towards the obstacle (and its goal behind it)
    for name in ("apf", "cbf", "orca"):
        law = resolve(name, CONTROLLERS, "controller.name")(sc)
        bare = law(SwarmState(x, v), 0.0).u
        same = law(SwarmState(x, v, obstacles=Obstacles.of(sc.obstacle_centers,
                                                           sc.obstacle_radii)), 0.0).u
        np.testing.assert_array_equal(bare, same)
        gone = law(SwarmState(x, v, obstacles=Obstacles.of(np.empty((0, 2)),
                                                           np.empty(0))), 0.0).u
        assert not np.array_equal(gone[0], bare[0]), name  # the obstacle's part is gone


# ------------------------------------------------------------------ the audit, moving
def _fast_pass(substeps=1):
    """A resting UAV (r = 0.5 m) and a disc (R = 0.3 m) at 200 m/s that starts 1.1 m to
    its left: in one control step of 0.01 s it jumps 2 m to 0.9 m on the right, so at no
    substep end do they overlap (substeps = 1)."""
    return {"name": "fast", "duration": 0.05, "dt": 0.01, "substeps": substeps,
            "uav": {"radius": 0.5},
            "uavs": [{"position": [0, 0]}],
            "formation": {"offsets": [[0, 0]]}, "topology": {"edges": []},
            "obstacles": [{"center": [-1.1, 0.0], "radius": 0.3, "velocity": [200.0, 0.0]}]}


def test_a_fast_obstacle_through_a_resting_uav_is_counted():
    s = simulate(parse_scenario(_fast_pass()), keep_series=False).summary
    assert s["contacts"]["uav_obstacle"] >= 1 and s["contacts"]["missed_by_engine"] >= 1


def test_without_the_moving_audit_the_fast_pass_is_not_counted(monkeypatch):
    monkeypatch.setattr(World, "audit_moving", lambda self, *a: [])
    s = simulate(parse_scenario(_fast_pass()), keep_series=False).summary
    assert s["contacts"]["uav_obstacle"] == 0 and s["contacts"]["missed_by_engine"] == 0


def test_the_moving_audit_counts_random_passes_exactly():
    """Random single passes of a UAV and a moving obstacle (both straight lines at
    constant velocity: the pair cases of test_audit, the second UAV a kinematic disc):
    the ledger holds one episode iff the relative segment comes within R + r."""
    rng = np.random.default_rng(7)
    done = bad = engine_missed = hits = 0
    while done < 400:
        c = _uav_pair_case(rng)
        if abs(c["closest"] - c["lim"]) <= BOUNDARY:
            continue
        truth = 1 if c["closest"] < c["lim"] else 0
        w = World(np.array([c["p1"]]), np.array([c["v1"]]), np.array([c["r1"]]),
                  np.array([1.0]), np.array([c["p2"]]), np.array([c["r2"]]), respond=False)
        w.make_obstacle_kinematic(0)
        w.set_obstacle_velocity(0, c["v2"])
        substeps = int(rng.choice([1, 3]))
        for k in range(c["steps"]):
            w.advance(np.zeros((1, 2)), c["dt"], substeps, k, k * c["dt"])
        got = len(w.ledger)
        bad += got != truth
        hits += truth
        engine_missed += truth and not any(e.source == "engine" for e in w.ledger)
        done += 1
    assert bad == 0
    assert hits > 50 and engine_missed > 5  # the engine alone misses some


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
