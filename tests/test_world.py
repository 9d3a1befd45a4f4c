"""The physical world: coasting, force-driven motion, the contact ledger and its audit."""

import numpy as np
import pytest

from testbed.core.world import World


def one_uav(pos, vel, r=0.5, obstacles=((), ()), respond=True):
    centers = np.array(obstacles[0], dtype=float).reshape(-1, 2)
    radii = np.array(obstacles[1], dtype=float)
    return World(np.array([pos], float), np.array([vel], float), np.array([r]), np.array([1.0]),
                 centers, radii, respond=respond)


def fly(world, accel, steps, dt=0.01, substeps=1, k0=0):
    began = []
    for k in range(k0, k0 + steps):
        began += world.advance(np.asarray(accel, float).reshape(-1, 2), dt, substeps, k, k * dt)
    return began


def test_coasting_body_moves_v_times_t():
    w = one_uav((1.0, -2.0), (3.0, 4.0))
    fly(w, np.zeros((1, 2)), 1000, dt=0.01, substeps=3)
    s = w.read()
    np.testing.assert_allclose(s.positions[0], [1.0 + 3.0 * 10.0, -2.0 + 4.0 * 10.0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(s.velocities[0], [3.0, 4.0], rtol=0, atol=1e-12)


def test_constant_force_gives_exact_velocity_change():
    # m = 1, a = 2 m/s^2 along x held for 1 s: v = 2 m/s regardless of substeps
    for S in (1, 5, 20):
        w = one_uav((0.0, 0.0), (0.0, 0.0))
        fly(w, [[2.0, 0.0]], 100, dt=0.01, substeps=S)
        assert w.read().velocities[0, 0] == pytest.approx(2.0, abs=1e-12)
        # Chipmunk moves with the old velocity first: per control step
        # x += dt v_old + dt^2 a (S-1)/(2S) (integration.md), so after K = 100 steps
        # x = a dt^2 K(K-1)/2 + K a dt^2 (S-1)/(2S) = 0.99 + 0.01 (S-1)/S
        x = w.read().positions[0, 0]
        assert x == pytest.approx(0.99 + 0.01 * (S - 1) / S, abs=1e-12)


def test_driven_into_obstacle_counts_one_episode_per_contact():
    # UAV (r = 0.5) at x = 0, obstacle radius 1 at x = 5: push toward it and hold it there
    w = one_uav((0.0, 0.0), (2.0, 0.0), obstacles=([(5.0, 0.0)], [1.0]))
    fly(w, [[5.0, 0.0]], 300, substeps=5)  # jammed against the obstacle for most of it
    assert len(w.ledger) == 1
    ev = w.ledger[0]
    assert (ev.kind, ev.a, ev.b, ev.source) == ("uav_obstacle", 0, 0, "engine")
    assert ev.end_step is None  # still in contact
    # pull away: the episode ends; push in again: a second episode
    fly(w, [[-30.0, 0.0]], 50, substeps=5, k0=300)
    assert len(w.ledger) == 1 and w.ledger[0].end_step is not None
    fly(w, [[30.0, 0.0]], 200, substeps=5, k0=350)
    assert len(w.ledger) == 2


@pytest.mark.parametrize("clearance,expected", [(1e-3, 0), (-1e-3, 1)])
def test_pass_at_plus_one_mm_counts_zero(clearance, expected):
    # fly past an obstacle along y = R + r + clearance
    R, r = 2.0, 0.5
    w = one_uav((-10.0, R + r + clearance), (5.0, 0.0), r=r, obstacles=([(0.0, 0.0)], [R]),
                respond=False)
    fly(w, [[0.0, 0.0]], 400, dt=0.01, substeps=4)
    assert len(w.ledger) == expected


def test_uav_pair_head_on_counts_once():
    w = World(np.array([[-5.0, 0.0], [5.0, 0.1]]), np.array([[3.0, 0.0], [-3.0, 0.0]]),
              np.array([0.5, 0.5]), np.array([1.0, 1.0]), respond=False)
    fly(w, np.zeros((2, 2)), 400, substeps=2)
    assert [(e.kind, e.a, e.b) for e in w.ledger] == [("uav_uav", 0, 1)]


def test_swept_audit_catches_what_the_engine_steps_over():
    # 0.1 m UAV at 30 m/s stepping 0.05 s (1.5 m per step) through a 0.2 m obstacle
    w = one_uav((-3.75, 0.05), (30.0, 0.0), r=0.1, obstacles=([(0.0, 0.0)], [0.2]), respond=False)
    fly(w, [[0.0, 0.0]], 10, dt=0.05, substeps=1)
    assert len(w.ledger) == 1
    assert w.ledger[0].source == "swept"
    assert w.ledger[0].depth > 0.0


def test_a_contact_flickering_as_it_ends_is_one_episode():
    """A UAV leaving an obstacle at a grazing angle flickers in and out of contact under
    the engine's position correction (seen in ring20 without avoidance: 458 episodes of
    one pair, each a step long). A separation shorter than a control step is no
    separation: consecutive episodes of a pair are more than one step apart."""
    from pathlib import Path

    from testbed import load_scenario, simulate

    path = Path(__file__).resolve().parent.parent / "scenarios" / "ring20.toml"
    sc = load_scenario(path, overrides=["protocol.k2=0", "protocol.k4=0", "duration=30"])
    ledger = simulate(sc, keep_series=False).ledger
    assert ledger, "the negative control must touch"
    by_pair = {}
    for e in ledger:
        by_pair.setdefault((e.kind, e.a, e.b), []).append(e)
    for pair, eps in by_pair.items():
        for prev, nxt in zip(eps, eps[1:]):
            assert prev.end_step is not None and nxt.step > prev.end_step + 1, (pair, prev, nxt)
    assert max(len(v) for v in by_pair.values()) <= 5
