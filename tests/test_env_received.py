"""The environment with links and sensing: the world stepped with ``[comms]`` as `testbed
run` steps it, and ``observe="received"``, each UAV's observation built from what it knows
(its own exact state, what its links delivered, the obstacles it senses)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from testbed.env import (RECEIVED_FEATURES, ReceivedObserver, parallel_env, policy_controller,
                         resolve, sensed_obstacles)
from testbed.fast import make_controller
from testbed.loop.sim import simulate
from testbed.spec.model import Comms, Drop, Sensing

F = RECEIVED_FEATURES
COMPLETE = [[i, j] for i in range(5) for j in range(i + 1, 5)]
LOSSY = Comms(delay_min=0.02, delay_max=0.08, drop=Drop(p=0.3), rate=40.0)


def case2(duration: float = 1.0, comms=None, sensing=None, edges=None):
    sets = [f"duration={duration}"]
    if edges is not None:
        sets.append(f"topology.edges={edges}")
    sc = resolve("case2", sets)
    return dataclasses.replace(sc, comms=comms, sensing=sensing)


def random_actions(env, rng, scale=30.0):
    return {a: scale * rng.normal(size=2) for a in env.possible_agents}


def rows(obs, env):
    return np.array([obs[a] for a in env.possible_agents])


def expected_block(x_now, v_now, x_sent, v_sent, edges, sc, k_uavs, age):
    """The neighbour block written out link by link: for UAV i, each neighbour j on an
    edge, (x_j' - x_i, v_j' - v_i, (x_j' - r_j) - (x_i - r_i), radius_j, age, 1) with
    (x_j', v_j') j's state when sent, nearest first by |x_j' - x_i| - radius_j."""
    n, off, rad = sc.n_uavs, sc.offsets, sc.radii
    out = np.zeros((n, F * k_uavs))
    for i in range(n):
        nbrs = sorted({b for a, b in edges if a == i} | {a for a, b in edges if b == i})
        cand = []
        for j in nbrs:
            rel = x_sent[j] - x_now[i]
            gap = math.sqrt(rel[0] ** 2 + rel[1] ** 2) - rad[j]
            slot = [*rel, *(v_sent[j] - v_now[i]), *(rel - (off[j] - off[i])), rad[j], age, 1]
            cand.append((gap, j, slot))
        for s, (_, _, slot) in enumerate(sorted(cand)[:k_uavs]):
            out[i, F * s : F * (s + 1)] = slot
    return out


def test_observe_is_validated_and_the_space_matches():
    with pytest.raises(ValueError, match="observe must be one of 'true', 'received'"):
        parallel_env("case2", observe="noisy")
    env = parallel_env(case2(comms=LOSSY), observe="received", k_uavs=3, k_obstacles=1)
    assert env.observation_space("uav_0").shape == (4 + 9 * 3 + 6 * 1,)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        assert all(env.observation_space(a).contains(o) for a, o in obs.items())
        obs, *_ = env.step(random_actions(env, rng))


@pytest.mark.parametrize("comms", [None, Comms(range=1e9)], ids=["no-comms", "delay-0"])
def test_without_delay_received_is_the_true_observation(comms):
    """On the complete graph with k_uavs = N - 1 and an unbounded sensing range, the
    default observation's UAV slot (dx, dy, dvx, dvy, slot error (2), radius, 1) and the
    received one's (the same seven, age, held) hold the same neighbours in the same order:
    columns 0:7 equal, the age 0 and held equal to present; the own state and the
    obstacle block equal. With ``Comms(range=1e9)`` (not perfect: the links' law runs, at
    delay 0) the received values are the true ones now."""
    sc = case2(duration=0.5, comms=comms, edges=COMPLETE)
    opts = dict(k_uavs=4, k_obstacles=2, sensing_range=math.inf)
    env_t, env_r = parallel_env(sc, **opts), parallel_env(sc, observe="received", **opts)
    (ot, _), (orr, _) = env_t.reset(seed=1), env_r.reset(seed=1)
    assert (env_r.swarm_state.received is None) == (comms is None)
    rng = np.random.default_rng(1)
    while env_t.agents:
        t, r = rows(ot, env_t), rows(orr, env_r)
        np.testing.assert_array_equal(r[:, 0:4], t[:, 0:4])
        for s in range(4):
            ct, cr = 4 + 8 * s, 4 + F * s
            np.testing.assert_array_equal(r[:, cr : cr + 7], t[:, ct : ct + 7])
            np.testing.assert_array_equal(r[:, cr + 7], 0.0)  # age
            np.testing.assert_array_equal(r[:, cr + 8], t[:, ct + 7])  # held = present
        assert r[:, 4 + F * 3 + 8].all()  # every slot filled: the complete graph
        np.testing.assert_array_equal(r[:, 4 + F * 4 :], t[:, 4 + 8 * 4 :])
        acts = random_actions(env_t, rng)
        ot, *_ = env_t.step(acts)
        orr, *_ = env_r.step(acts)
    # the negative control: on case2's own graph (8 of the 10 pairs) the received block
    # holds the links only, the default one every UAV
    env_r = parallel_env(case2(duration=0.5, comms=comms), observe="received", **opts)
    orr, _ = env_r.reset(seed=1)
    assert not rows(orr, env_r)[:, 4 + F * 3 + 8].all()


def test_a_fixed_delay_shows_the_state_d_ago_with_age_d():
    """Delay d = 5 dt: the neighbour block at step k is the true relative state with the
    sender's state of step k - 5 (recorded here from the env's true states) and the
    receiver's of step k, age d; before step 5 nothing is held (zeros)."""
    sc = case2(duration=0.3, comms=Comms(delay_min=0.05, delay_max=0.05))
    d, lag, k_uavs = 0.05, 5, 4
    env = parallel_env(sc, observe="received", k_uavs=k_uavs)
    obs, _ = env.reset(seed=2)
    rng = np.random.default_rng(2)
    xs, vs, blocks = [], [], []
    while True:
        s = env.swarm_state
        xs.append(s.positions.copy())
        vs.append(s.velocities.copy())
        blocks.append(rows(obs, env)[:, 4 : 4 + F * k_uavs])
        if not env.agents:
            break
        obs, *_ = env.step(random_actions(env, rng))
    edges = sc.topology.edges
    differs = False
    for k, got in enumerate(blocks):
        if k < lag:
            np.testing.assert_array_equal(got, 0.0)
            continue
        want = expected_block(xs[k], vs[k], xs[k - lag], vs[k - lag], edges, sc, k_uavs, d)
        age = np.s_[:, 7::F]
        np.testing.assert_allclose(got[age], want[age], rtol=0, atol=1e-12)
        got[age] = want[age] = 0.0
        np.testing.assert_array_equal(got, want)
        # the negative control: the true relative state now is another block
        now = expected_block(xs[k], vs[k], xs[k], vs[k], edges, sc, k_uavs, d)
        now[age] = 0.0
        differs |= not np.array_equal(got, now)
    assert differs and len(blocks) == 31


def sensing_case(sensing):
    """Two UAVs, one obstacle: UAV 0's surface gap to it 8 m, UAV 1's 20 m."""
    from testbed.spec.scenario import parse_scenario

    sc = parse_scenario({
        "name": "sense", "duration": 0.1, "dt": 0.01,
        "uavs": [{"position": [0.0, 0.0]}, {"position": [0.0, -12.0]}],
        "formation": {"offsets": [[0.0, 0.0], [0.0, -12.0]]},
        "topology": {"edges": [[0, 1]]}, "target": {"position": [100.0, 0.0]},
        "obstacles": [{"center": [0.0, 10.0], "radius": 2.0}],
    })
    return dataclasses.replace(sc, sensing=sensing)


def test_an_obstacle_beyond_the_sensing_range_is_absent():
    obs_of = {}
    for name, sensing in (("range10", Sensing(range=10.0)), ("none", None)):
        env = parallel_env(sensing_case(sensing), observe="received", k_uavs=1,
                           k_obstacles=1)
        obs, _ = env.reset(seed=0)
        obs_of[name] = rows(obs, env)[:, 4 + F :]
    # within range (8 m <= 10 m): the obstacle as it is; beyond (20 m): zeros
    np.testing.assert_array_equal(obs_of["range10"][0], [0.0, 10.0, 0.0, 0.0, 2.0, 1.0])
    np.testing.assert_array_equal(obs_of["range10"][1], np.zeros(6))
    # the negative control: without [sensing] UAV 1 sees it (within sensing_range 30 m)
    np.testing.assert_array_equal(obs_of["none"][1], [0.0, 22.0, 0.0, 0.0, 2.0, 1.0])
    np.testing.assert_array_equal(obs_of["none"][0], obs_of["range10"][0])
    # the hook itself, at the edge of the range
    x = np.array([[0.0, 0.0], [0.0, -0.5]])
    rel, seen = sensed_obstacles(x, np.array([[0.0, 12.0]]), np.array([2.0]),
                                 Sensing(range=10.0))
    assert seen.tolist() == [[True], [False]]
    np.testing.assert_array_equal(rel[:, 0], [[0.0, 12.0], [0.0, 12.5]])


def test_the_sensed_obstacles_carry_the_laws_sensor_error():
    """With sensing.noise the relative positions are those of core.sensing's pass (the
    laws' own view: the same error per UAV, obstacle, seed and step), a new error each
    step, none without noise; the range test stays on the true distance."""
    from testbed.core.sensing import sensed

    rng = np.random.default_rng(3)
    x, c, r = rng.uniform(-20, 20, (4, 2)), rng.uniform(-20, 20, (3, 2)), np.full(3, 1.5)
    sensing = Sensing(range=25.0, noise=0.4)
    rel, seen = sensed_obstacles(x, c, r, sensing, seed=7, step=12)
    exact, seen0 = sensed_obstacles(x, c, r, Sensing(range=25.0), seed=7, step=12)
    assert np.array_equal(seen, seen0) and seen.any() and not seen.all()
    assert not np.allclose(rel[seen], exact[seen])
    np.testing.assert_array_equal(rel[~seen], exact[~seen])
    i, k = np.nonzero(seen)
    orel = x[i] - c[k]
    d = np.linalg.norm(orel, axis=1)
    law = sensed(i, k, orel, d, d - r[k], r, np.zeros(0, dtype=np.int64),
                 np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros(0), 7, 12, 25.0, 0.4)
    np.testing.assert_array_equal(rel[i, k], -law[2])
    later, _ = sensed_obstacles(x, c, r, sensing, seed=7, step=13)
    assert not np.allclose(later[seen], rel[seen])


def test_pettingzoo_api_with_links_and_received():
    sc = case2(duration=0.6, comms=LOSSY, sensing=Sensing(range=40.0))
    parallel_api_test(parallel_env(sc, observe="received"), num_cycles=60)
    parallel_seed_test(lambda: parallel_env(sc, observe="received"), num_cycles=60)


def flight(env, seed, steps=40):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [rows(obs, env)]
    for _ in range(steps):
        obs, *_ = env.step(random_actions(env, rng))
        out.append(rows(obs, env))
    return np.array(out)


def test_the_env_with_links_is_deterministic_for_a_seed():
    sc = case2(comms=LOSSY)
    env = parallel_env(sc, observe="received")
    a = flight(env, 4)
    b = flight(parallel_env(sc, observe="received"), 4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(flight(env, 4), a)  # a second episode of the same env
    assert not np.array_equal(flight(env, 5), a)  # the negative control: another seed


def test_a_policy_flown_by_simulate_sees_what_it_saw_in_the_env():
    """The same linear policy of the received observation, stepped in the env and flown
    by `testbed run`'s loop as a controller: the same trajectory bit for bit."""
    sc = case2(duration=1.0, comms=LOSSY)
    w = 20.0 * np.random.default_rng(7).normal(size=(ReceivedObserver(sc).size, 2))

    def policy(obs):
        return obs @ w

    run = simulate(sc, controller=policy_controller(policy, batched=True,
                                                    observe="received")(sc),
                   keep_series=False)
    env = parallel_env(sc, observe="received")
    obs, _ = env.reset()
    xs = [env.swarm_state.positions]
    while env.agents:
        u = policy(rows(obs, env))
        obs, *_ = env.step(dict(zip(env.possible_agents, u)))
        xs.append(env.swarm_state.positions)
    np.testing.assert_array_equal(np.array(xs), run.positions)
    # the negative control: the same policy of the true states flies another trajectory
    w_true = w[: 4 + 8 * 4 + 6 * 2]
    other = simulate(sc, controller=policy_controller(lambda o: o @ w_true, batched=True)(sc),
                     keep_series=False)
    assert not np.array_equal(other.positions, run.positions)


def test_the_paper_law_in_the_env_gets_the_received_states():
    """The paper's law (which reads ``state.received``) flown through the env with links
    gives `testbed run`'s trajectory with the same links bit for bit, and not the one
    without them."""
    sc = case2(duration=1.0, comms=Comms(delay_min=0.1, delay_max=0.1))
    env = parallel_env(sc, clip_actions=False)
    ctrl = make_controller(sc, compiled=False)
    env.reset()
    assert env.swarm_state.received is not None
    xs = [env.swarm_state.positions]
    while env.agents:
        u = ctrl(env.swarm_state, env.time).u
        env.step(dict(zip(env.possible_agents, u)))
        xs.append(env.swarm_state.positions)
    np.testing.assert_array_equal(np.array(xs), simulate(sc, keep_series=False).positions)
    plain = simulate(dataclasses.replace(sc, comms=None), keep_series=False)
    assert not np.array_equal(np.array(xs), plain.positions)


def test_links_holding_nothing_take_no_slot():
    """UAV 0 holds a message from UAV 1 (age 0.3 s) and none from UAV 2 (its Received row
    is zeros, nearer than UAV 1 if it counted): the one slot is UAV 1's, column by column;
    UAV 1 holds nothing: zeros."""
    from testbed.core.state import Received, SwarmState

    sc = case2()
    x = np.array([[1.0, 0.0], [30.0, 0.0], [60.0, 0.0], [90.0, 0.0], [120.0, 0.0]])
    v = np.array([[1.0, 0.0], [0.0, 2.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    got = Received(
        receiver=np.array([0, 0, 1, 2]), sender=np.array([1, 2, 0, 0]),
        ptr=np.array([0, 2, 3, 4, 4, 4]), has=np.array([True, False, False, True]),
        positions=np.array([[20.0, 0.0], [0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]),
        velocities=np.array([[0.0, 3.0], [0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]),
        age=np.array([0.3, np.inf, np.inf, 0.1]), fresh=np.ones(4, dtype=bool))
    ob = ReceivedObserver(sc, k_uavs=1, k_obstacles=0)
    o = ob.of(SwarmState(x, v, edges=np.array([[0, 1], [0, 2]]), received=got))
    off = sc.offsets
    want = [19.0, 0.0, -1.0, 3.0, *(np.array([19.0, 0.0]) - (off[1] - off[0])), 0.5, 0.3, 1.0]
    np.testing.assert_array_equal(o[0, 4:], want)
    np.testing.assert_array_equal(o[1, 4:], np.zeros(F))
    assert o[2, 4 + 8] == 1.0 and o[2, 4 + 7] == 0.1 and not o[3:, 4:].any()


def test_a_recording_with_links_is_testbed_runs(tmp_path):
    from testbed.io.record import RerunRecorder, read_positions

    sc = case2(duration=0.5, comms=Comms(delay_min=0.1, delay_max=0.1))
    env = parallel_env(sc, record=tmp_path / "env.rrd", clip_actions=False)
    ctrl = make_controller(sc, compiled=False)
    env.reset()
    while env.agents:
        u = ctrl(env.swarm_state, env.time).u
        env.step(dict(zip(env.possible_agents, u)))
    with RerunRecorder(tmp_path / "run.rrd") as rec:
        simulate(sc, rec)
    steps, rows_env = read_positions(tmp_path / "env.rrd")
    steps_run, rows_run = read_positions(tmp_path / "run.rrd")
    assert steps.tolist() == list(range(51))
    np.testing.assert_array_equal(steps, steps_run)
    np.testing.assert_array_equal(np.array(rows_env), np.array(rows_run))
