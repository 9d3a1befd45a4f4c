"""The PettingZoo environment (testbed.env): the API checks, the same flight as `testbed
run` bit for bit, contacts in infos and rewards at their ledger step, the policy adapter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from testbed.fast import make_controller
from testbed.env import Observer, Reward, parallel_env, policy_controller, resolve
from testbed.io.record import RerunRecorder, read_positions
from testbed.spec.scenario import parse_scenario
from testbed.loop.sim import initial_positions, simulate

AVOIDANCE_OFF = ["protocol.k2=0", "protocol.k4=0"]


def paper_flight(env, seed=None):
    """Drive ``env`` with the paper protocol's own actions (a fresh controller, as
    `testbed run` makes one) to the episode's end. Returns the positions (K+1, N, 2), the
    infos and rewards of each step."""
    ctrl = make_controller(env.scenario, compiled=False)
    env.reset(seed=seed)
    xs, infos, rewards = [env.swarm_state.positions], [], []
    while env.agents:
        u = ctrl(env.swarm_state, env.time).u
        _, rew, _, _, info = env.step({a: u[i] for i, a in enumerate(env.possible_agents)})
        xs.append(env.swarm_state.positions)
        infos.append(info)
        rewards.append(rew)
    return np.array(xs), infos, rewards


@pytest.mark.parametrize("name", ["case2", "ring20"])
def test_pettingzoo_api_and_seed_tests(name):
    env = parallel_env(name)
    assert env.possible_agents == [f"uav_{i}" for i in range(env.scenario.n_uavs)]
    parallel_api_test(env, num_cycles=60)
    # to the truncation at the scenario's (shortened) duration
    parallel_seed_test(lambda: parallel_env(name, overrides=["duration=0.4"]), num_cycles=60)


def test_truncation_at_duration_and_spaces():
    env = parallel_env("case2", overrides=["duration=0.05"])
    obs, infos = env.reset()
    assert set(obs) == set(infos) == set(env.possible_agents)
    for k in range(5):
        assert env.agents
        acts = {a: env.action_space(a).sample() for a in env.agents}
        obs, rew, term, trunc, info = env.step(acts)
        assert all(env.observation_space(a).contains(o) for a, o in obs.items())
        assert not any(term.values())
        assert all(trunc.values()) == (k == 4)
        assert {i["step"] for i in info.values()} == {k}
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    box = env.action_space("uav_0")
    assert box.dtype == np.float64 and np.all(box.high == 2 * 15.0 / 0.01)


def test_reset_seed_draws_the_scenarios_jitter():
    sc = resolve("case2", ["jitter=0.5"])
    env = parallel_env(sc)
    env.reset()  # no seed: the scenario's own, as `testbed run`
    np.testing.assert_array_equal(
        env.swarm_state.positions, initial_positions(sc, np.random.default_rng(sc.seed)))
    env.reset(seed=7)
    a = env.swarm_state.positions
    b_obs, _ = env.reset(seed=7)
    np.testing.assert_array_equal(a, env.swarm_state.positions)
    env.reset(seed=8)
    assert not np.array_equal(a, env.swarm_state.positions)
    env.reset(seed=7)
    obs, _ = env.reset(seed=7)
    for agent in env.possible_agents:
        np.testing.assert_array_equal(obs[agent], b_obs[agent])


@pytest.mark.parametrize("name, steps", [("case2", 2500), ("ring20", 800)])
def test_paper_actions_reproduce_testbed_run_bit_for_bit(name, steps):
    # case2: 2,500 steps take the swarm into the first obstacle's field (the obstacle
    # weight is on from step 1,847); eq. (14) clamps from step 0
    sc = resolve(name, [f"duration={steps * 0.01}"])
    env = parallel_env(sc, clip_actions=False)
    xs, _, _ = paper_flight(env)
    for compiled in (False, None):  # the plain loop and the fused compiled step
        run = simulate(sc, compiled=compiled, keep_series=False)
        assert run.positions.shape == xs.shape
        np.testing.assert_array_equal(xs, run.positions)
    if name == "ring20":  # the env's world without its compiled loops: the same bits
        plain, _, _ = paper_flight(parallel_env(sc, clip_actions=False, compiled=False))
        np.testing.assert_array_equal(plain, xs)
    # the same with the seed of a jittered start
    sc = resolve(name, [f"duration={min(steps, 300) * 0.01}", "jitter=0.3", "seed=5"])
    xs, _, _ = paper_flight(parallel_env(sc, clip_actions=False), seed=5)
    np.testing.assert_array_equal(xs, simulate(sc, keep_series=False).positions)


def test_contact_in_infos_and_reward_at_its_ledger_step():
    # ring20 with avoidance off: UAVs fly into the first obstacle (ledger steps 509, 606)
    sc = resolve("ring20", AVOIDANCE_OFF + ["duration=7.0"])
    run = simulate(sc, keep_series=False)
    assert len(run.ledger) >= 2
    env = parallel_env(sc, clip_actions=False, reward={"contact": 100.0})
    xs, infos, rewards = paper_flight(env)
    np.testing.assert_array_equal(xs, run.positions)
    assert env.ledger == run.ledger
    free = parallel_env(sc, clip_actions=False, reward={"contact": 0.0})
    _, _, rewards0 = paper_flight(free)
    expect = {}
    for ev in run.ledger:
        for i in (ev.a, ev.b) if ev.kind == "uav_uav" else (ev.a,):
            expect.setdefault((ev.step, f"uav_{i}"), []).append(ev)
    for k, (info, rew, rew0) in enumerate(zip(infos, rewards, rewards0)):
        for agent in env.possible_agents:
            want = expect.get((k, agent), [])
            # the episode as it began (the ledger's entry later gets its end and depth)
            assert [began(e) for e in info[agent]["contacts"]] == [began(e) for e in want]
            assert rew0[agent] - rew[agent] == pytest.approx(100.0 * len(want), abs=1e-9)
    # the safety mechanism on (the scenario as bundled): no contact over the same span
    _, infos_on, _ = paper_flight(parallel_env(resolve("ring20", ["duration=7.0"]),
                                               clip_actions=False))
    assert not any(i["contacts"] for info in infos_on for i in info.values())


def began(ev):
    return ev.step, ev.time, ev.kind, ev.a, ev.b, ev.point, ev.source


def swept_scenario(substeps: int):
    """A UAV at 15 m/s across a small obstacle; one substep of 1.5 m jumps over it."""
    return parse_scenario({
        "name": "swept", "duration": 0.8, "dt": 0.1, "substeps": substeps,
        "uav": {"radius": 0.1, "max_speed": 15.0},
        "uavs": [{"position": [0.0, 0.0], "velocity": [15.0, 0.0]},
                 {"position": [0.0, 40.0], "velocity": [0.0, 0.0]}],
        "formation": {"offsets": [[0.0, 0.0], [0.0, 40.0]]},
        "topology": {"edges": [[0, 1]]},
        "obstacles": [{"center": [5.05, 0.0], "radius": 0.1}],
    })


@pytest.mark.parametrize("substeps, source", [(1, "swept"), (100, "engine")])
def test_swept_audit_contact_reaches_infos(substeps, source):
    env = parallel_env(swept_scenario(substeps), respond=False, reward={"progress": 0.0,
                                                                          "formation": 0.0})
    env.reset()
    hits = []
    while env.agents:
        _, rew, _, _, info = env.step({a: np.zeros(2) for a in env.agents})
        hits += [(info["uav_0"]["step"], ev.source, rew["uav_0"]) for ev in
                 info["uav_0"]["contacts"]]
        assert not info["uav_1"]["contacts"] and rew["uav_1"] == 0.0
    assert [(h[0], h[1]) for h in hits] == [(3, source)]
    assert hits[0][2] == -Reward().contact
    assert [(e.step, e.source) for e in env.ledger] == [(3, source)]


def test_terminate_on_contact():
    sc = resolve("ring20", AVOIDANCE_OFF + ["duration=7.0"])
    env = parallel_env(sc, terminate_on_contact=True)
    ctrl = make_controller(sc)
    env.reset()
    k = 0
    while env.agents:
        u = ctrl(env.swarm_state, env.time).u
        _, _, term, trunc, info = env.step({a: u[i] for i, a in enumerate(env.agents)})
        k += 1
    assert all(term.values()) and not any(trunc.values())
    assert k == 510 and info["uav_4"]["contacts"][0].step == 509


def test_bad_actions_are_refused():
    env = parallel_env("case2")
    env.reset()
    acts = {a: np.zeros(2) for a in env.agents}
    with pytest.raises(KeyError, match="uav_4"):
        env.step({a: v for a, v in acts.items() if a != "uav_4"})
    with pytest.raises(ValueError, match="uav_2 is not finite"):
        env.step({**acts, "uav_2": np.array([0.0, math.nan])})
    with pytest.raises(ValueError, match="2 numbers"):
        env.step({a: np.zeros(3) for a in env.agents})
    with pytest.raises(ValueError, match="unknown weight"):
        parallel_env("case2", reward={"progres": 1.0})
    # clipped to the box unless asked not to
    env.step({**acts, "uav_0": np.array([1e9, 0.0])})
    ref = parallel_env("case2")
    ref.reset()
    ref.step({**acts, "uav_0": np.array([3000.0, 0.0])})
    np.testing.assert_array_equal(env.swarm_state.positions, ref.swarm_state.positions)


def test_observer_nearest_within_range_padded():
    sc = parse_scenario({
        "name": "obs", "duration": 1.0, "dt": 0.01,
        "uavs": [{"position": [0.0, 0.0]}, {"position": [3.0, 0.0], "velocity": [1.0, 0.0]},
                 {"position": [0.0, -2.0], "radius": 1.0}, {"position": [40.0, 0.0]}],
        "formation": {"offsets": [[0.0, 0.0], [3.0, 0.0], [0.0, -2.5], [40.0, 0.0]]},
        "topology": {"edges": [[0, 1], [1, 2], [2, 3]]},
        "target": {"position": [100.0, 0.0]},
        "obstacles": [{"center": [0.0, 10.0], "radius": 2.0}],
    })
    ob = Observer(sc, k_uavs=3, k_obstacles=2, sensing_range=20.0)
    x, v = sc.positions0, sc.velocities0
    o = ob(x, v)
    assert o.shape == (4, 4 + 8 * 3 + 6 * 2)
    np.testing.assert_array_equal(o[0, 0:4], [-100.0, 0.0, 0.0, 0.0])
    # UAV 0: UAV 2 (gap 1 m), then UAV 1 (gap 2.5 m); UAV 3 (39.5 m) out of range: padding.
    # UAV 2 sits 0.5 m off its slot relative to UAV 0's: (x_2 - r_2) - (x_0 - r_0)
    np.testing.assert_array_equal(o[0, 4:12], [0.0, -2.0, 0.0, 0.0, 0.0, 0.5, 1.0, 1.0])
    np.testing.assert_array_equal(o[0, 12:20], [3.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5, 1.0])
    np.testing.assert_array_equal(o[0, 20:28], np.zeros(8))
    # the obstacle (gap 8 m), then an empty slot
    np.testing.assert_array_equal(o[0, 28:34], [0.0, 10.0, 0.0, 0.0, 2.0, 1.0])
    np.testing.assert_array_equal(o[0, 34:40], np.zeros(6))
    np.testing.assert_array_equal(o[1, 28:34], [-3.0, 10.0, -1.0, 0.0, 2.0, 1.0])
    assert not o[3, 4:].any()  # UAV 3 sees nothing within 20 m
    # the blocked computation (rows in blocks) gives the same rows
    import testbed.env as tenv
    old, tenv._BLOCK = tenv._BLOCK, 4
    try:
        np.testing.assert_array_equal(ob(x, v), o)
    finally:
        tenv._BLOCK = old


def test_policy_controller_flies_what_the_env_flies():
    sc = resolve("case2", ["duration=1.0"])
    w = 20.0 * np.random.default_rng(1).normal(size=(Observer(sc).size, 2))

    def batched(obs):
        return obs @ w

    def per_agent(obs):
        return {a: o @ w for a, o in obs.items()}

    env = parallel_env(sc)
    obs, _ = env.reset()
    ctrls = [policy_controller(batched, batched=True)(sc),
             policy_controller(per_agent)(sc)]
    clipped = False
    while env.agents:
        u_batched, u_agents = (c(env.swarm_state, env.time) for c in ctrls)
        acts = per_agent(obs)
        rows = np.array([obs[a] for a in env.possible_agents])
        np.testing.assert_array_equal(u_batched, np.clip(rows @ w, -3000.0, 3000.0))
        np.testing.assert_array_equal(
            u_agents, np.clip(np.array([acts[a] for a in env.possible_agents]), -3000, 3000))
        clipped |= bool(np.abs(rows @ w).max() > 3000.0)
        obs, *_ = env.step(acts)
    assert clipped  # the clip to the action box was exercised
    with pytest.raises(TypeError, match="k_uav"):
        policy_controller(batched)(sc, k_uav=3)
    assert Observer(sc, 1, 0).size == 12 and Observer(sc, 0, 1).size == 10


def test_recording_holds_every_sample(tmp_path):
    sc = resolve("case2", ["duration=0.5"])
    env = parallel_env(sc, record=tmp_path / "env.rrd", clip_actions=False)
    xs, _, _ = paper_flight(env)
    paper_flight(env)  # a second episode: its own file
    assert (tmp_path / "env-1.rrd").exists()
    steps, rows = read_positions(tmp_path / "env.rrd")
    assert steps.tolist() == list(range(51))
    np.testing.assert_array_equal(np.array(rows), xs.astype(np.float32))
    with RerunRecorder(tmp_path / "run.rrd") as rec:
        simulate(sc, rec)
    steps_run, rows_run = read_positions(tmp_path / "run.rrd")
    np.testing.assert_array_equal(steps, steps_run)
    np.testing.assert_array_equal(np.array(rows), np.array(rows_run))


def test_example_imitation_smoke(tmp_path, capsys, monkeypatch):
    """examples/imitate_paper.py end to end at tiny sizes: demonstrations, least squares,
    one round flown by the policy, and both flights through `testbed run`."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "examples" / "imitate_paper.py"
    spec = importlib.util.spec_from_file_location("imitate_paper", path)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(__import__("sys").modules, "imitate_paper", mod)
    spec.loader.exec_module(mod)
    out = tmp_path / "imitation"
    assert mod.main(["--scenario", "case2", "--steps", "30", "--every", "2", "--dagger", "1",
                     "--fly-duration", "0.2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "75 (UAV, step) samples" in text and "round 1" in text
    data = np.load(out / "policy.npz")
    assert data["w"].shape == (4 + 8 * 4 + 6 * 2 + 1 + 2 * 2 * 6, 2)
    import json
    for run in ("paper", "imitation"):
        summary = json.loads((out / run / "summary.json").read_text())
        assert summary["steps"] == 20 and summary["completed"]


POLICIES = '''
import numpy as np
from testbed.env import policy_controller

W = np.random.default_rng(3).normal(size=(4 + 8 * 4 + 6 * 2, 2))


def linear(obs):
    return obs @ W


factory = policy_controller(linear, batched=True)


def capped(scenario, cap=0.5):
    return lambda state, t, u: np.clip(u, -cap, cap)
'''


@pytest.fixture()
def policies(tmp_path, monkeypatch):
    from conftest import importable_module

    yield from importable_module(tmp_path, monkeypatch, "env_policies", POLICIES)


def test_a_policy_named_in_a_scenario_flies_what_the_env_flew(policies):
    import importlib

    mod = importlib.import_module(policies)
    sc = resolve("case2", ["duration=3.0", f'controller.name="{policies}:factory"'])
    run = simulate(sc, keep_series=False)  # the scenario's [controller]: the policy
    assert run.completed
    env = parallel_env(sc)
    obs, _ = env.reset()
    xs = [env.swarm_state.positions]
    while env.agents:
        rows = np.array([obs[a] for a in env.possible_agents])
        u = mod.linear(rows)
        obs, *_ = env.step({a: u[i] for i, a in enumerate(env.possible_agents)})
        xs.append(env.swarm_state.positions)
    np.testing.assert_array_equal(np.array(xs), run.positions)
    assert not np.array_equal(run.positions, simulate(resolve("case2", ["duration=3.0"]),
                                                      keep_series=False).positions)


def test_the_scenarios_safety_filter_acts_in_the_env(policies):
    sc = resolve("case2", ["duration=3.0", f'controller.filter="{policies}:capped"'])
    run = simulate(sc, keep_series=False)  # the paper's law, then the filter
    xs, _, _ = paper_flight(parallel_env(sc, clip_actions=False))
    np.testing.assert_array_equal(xs, run.positions)
    unfiltered = resolve("case2", ["duration=3.0"])
    assert not np.array_equal(xs, simulate(unfiltered, keep_series=False).positions)
