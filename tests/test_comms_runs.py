"""Runs with links: what each UAV knows of its neighbours is what its links delivered.

Every built-in controller (paper, apf, cbf, orca) on both steppers (the compiled steps
and the loop's parts): a perfect ``[comms]`` is the run without it, bit for bit; a range
shorter than every distance is the run with no links, bit for bit; a delay changes the
formation's history and is repeatable; a plug-in controller gets the received states
(the sender's position when sent, its age); links compose with events and recording.
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from testbed import load_scenario, simulate
from testbed.spec.model import Comms, Drop

CONTROLLERS = ("paper", "apf", "cbf", "orca")


def case2(controller: str = "paper", duration: float = 4.0, **changes):
    sc = load_scenario("case2")
    return dataclasses.replace(sc, duration=duration, controller=dataclasses.replace(
        sc.controller, name=controller), **changes)


def same_run(a, b) -> None:
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.velocities, b.velocities)
    for key in ("formation_error", "energy", "min_separation"):
        if key in a.series:
            np.testing.assert_array_equal(a.series[key], b.series[key], err_msg=key)
    assert a.summary["contacts"] == b.summary["contacts"]


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "parts"])
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_a_perfect_link_is_the_run_without_one(controller, compiled):
    plain = simulate(case2(controller), compiled=compiled)
    perfect = simulate(case2(controller, comms=Comms()), compiled=compiled)
    same_run(plain, perfect)
    assert not any(k.startswith("comms.") for k in perfect.summary)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "parts"])
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_a_range_shorter_than_every_distance_is_a_run_with_no_links(controller, compiled):
    sc = case2(controller)
    alone = dataclasses.replace(sc, topology=dataclasses.replace(
        sc.topology, edges=(), allow_disconnected=True))
    cut = simulate(case2(controller, comms=Comms(range=1e-3)), compiled=compiled)
    same_run(simulate(alone, compiled=compiled), cut)
    s = cut.summary
    assert s["comms.delivered"] == 0 and s["comms.out_of_range"] == s["comms.sent"] > 0
    # the negative control: with its links the same run is another run
    linked = simulate(sc, compiled=compiled)
    assert not np.array_equal(linked.positions, cut.positions)


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_a_delay_changes_the_formation_history_repeatably(controller):
    base = simulate(case2(controller, duration=20.0))
    late = case2(controller, duration=20.0, comms=Comms(delay_min=0.5, delay_max=0.5))
    a, b = simulate(late), simulate(late)
    same_run(a, b)
    fe0, fe = base.series["formation_error"], a.series["formation_error"]
    assert np.abs(fe - fe0).max() > 0.1
    assert a.summary["comms.age_max"] == pytest.approx(0.5, abs=1e-9)
    other = simulate(dataclasses.replace(late, seed=1, comms=Comms(
        delay_min=0.2, delay_max=0.8, drop=Drop(p=0.2))))
    again = simulate(dataclasses.replace(late, seed=1, comms=Comms(
        delay_min=0.2, delay_max=0.8, drop=Drop(p=0.2))))
    same_run(other, again)
    assert other.summary["comms.dropped"] > 0


class Keeper:
    """A plug-in that keeps what it received and flies the paper's consensus on it."""

    def __init__(self, scenario):
        self.offsets = scenario.offsets
        self.seen = []

    def __call__(self, state, t):
        rx = state.received  # (its arrays are the links' buffers: copied to be kept)
        self.seen.append((t, state.positions.copy(), SimpleNamespace(
            **{k: np.array(a) for k, a in vars(rx).items()})))
        u = np.zeros_like(state.positions)
        for row in range(len(rx.receiver)):
            if rx.has[row]:
                i, j = rx.receiver[row], rx.sender[row]
                u[i] += 0.5 * ((rx.positions[row] - self.offsets[j])
                               - (state.positions[i] - self.offsets[i]))
        return u - state.velocities


def test_a_plugin_gets_the_senders_state_when_sent_and_its_age():
    sc = case2(duration=2.0, comms=Comms(delay_min=0.3, delay_max=0.3))
    keeper = Keeper(sc)
    res = simulate(sc, controller=keeper)
    assert res.summary["completed"], res.summary.get("failure")
    lag = round(0.3 / sc.dt)
    edges = {tuple(e) for e in sc.topology.edges} | {tuple(e[::-1]) for e in sc.topology.edges}
    for k, (t, x, rx) in enumerate(keeper.seen):
        pairs = set(zip(rx.receiver.tolist(), rx.sender.tolist()))
        assert pairs == edges
        assert list(rx.receiver) == sorted(rx.receiver)
        if k < lag:
            assert not rx.has.any()
            continue
        assert rx.has.all()
        np.testing.assert_allclose(rx.age, 0.3, atol=1e-9)
        np.testing.assert_array_equal(rx.positions, res.positions[k - lag][rx.sender])
        assert k >= lag


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_links_compose_with_a_loss_and_a_link_event(controller):
    from testbed.core.events import LinkDown, UavLost

    sc = case2(controller, duration=6.0, comms=Comms(delay_min=0.1, delay_max=0.3,
                                                     drop=Drop(p=0.1), rate=20.0),
               events=(LinkDown(at=1.0, edge=(0, 1)), UavLost(at=2.0, uav=3)))
    res = simulate(sc)
    s = res.summary
    assert s["completed"], s.get("failure")
    assert [e["kind"] for e in s["events"]] == ["link_down", "uav_lost"]
    assert s["comms.sent"] > 0 and s["comms.dropped"] > 0
    assert np.isnan(res.positions[-1][3]).all()


def test_the_recording_draws_the_stale_links_and_the_links_series(tmp_path):
    from testbed.io.record import RerunRecorder, read_recording

    sc = case2(duration=3.0, comms=Comms(delay_min=0.1, delay_max=0.1, drop=Drop(p=0.3),
                                         rate=10.0))
    res = simulate(sc, recorder=RerunRecorder(tmp_path / "run.rrd"), keep_series=True)
    rows = read_recording(tmp_path / "run.rrd")
    assert rows.get("world/links_stale", 0) > 1
    steps = res.summary["steps"] + 1
    for name in ("comms_age_mean", "comms_stale", "comms_lambda2"):
        assert rows.get(f"metrics/{name}") == steps, (name, rows.get(f"metrics/{name}"))
        assert len(res.series[name]) == steps


def test_the_result_table_says_what_the_links_did():
    from testbed.io.tables import result_table

    plain = dict((k, v) for k, v, _ in result_table(simulate(case2(duration=1.0)).summary))
    linked = dict((k, v) for k, v, _ in result_table(simulate(case2(
        duration=1.0, comms=Comms(delay_min=0.1, delay_max=0.1, drop=Drop(p=0.2)))).summary))
    assert "messages sent" not in plain
    assert int(linked["messages sent"]) == 16 * 101 and int(linked["  dropped"]) > 0
    assert float(linked["message age mean"]) >= 0.1 - 1e-9
