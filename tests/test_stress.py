"""The stress library (scenarios/stress_*.toml): each scenario's verdict, and the d0
clamp in walls of discs."""

import functools
from dataclasses import replace
from pathlib import Path

import math
import re

import numpy as np
import pytest

from testbed import load_scenario, simulate
from testbed.control import PaperProtocol, placement_bound

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def stress(name: str, *overrides: str):
    return load_scenario(SCENARIOS / f"stress_{name}.toml", list(overrides))


def test_placement_bound_ignores_gaps_narrower_than_a_uav():
    # two discs 0.6 m apart (surface gap) and a third 6 m away
    c = np.array([[0.0, 0.0], [3.6, 0.0], [0.0, 9.0]])
    r = np.array([1.5, 1.5, 1.5])
    assert placement_bound(c, r, None) == pytest.approx(0.3)  # the old rule: d1 = 0.3 m
    assert placement_bound(c, r, None, uav_diameter=1.0) == pytest.approx(3.0)  # 6 m gap
    assert placement_bound(c, r, None, uav_diameter=7.0) == math.inf  # nothing fits
    assert placement_bound(c, r, None, uav_diameter=0.6) == pytest.approx(0.3)  # just fits


def test_u_trap_of_discs_keeps_d0():
    sc = stress("u_trap", "duration=40")
    ctrl = PaperProtocol.from_scenario(sc)
    # the wall's gaps (0.5-0.6 m) are narrower than the UAV (1 m), the corner pockets are
    # closed by a third disc: d1 is half the U's inside, between discs (27, -9) and (34, -1.8)
    inside = math.hypot(7.0, 7.2) - 3.0
    assert ctrl.d0_cap == pytest.approx(0.5 * inside)
    good = verdict("u_trap", "duration=40")
    assert good["contacts"]["uav_obstacle"] == 0
    assert good["min_clearance"] > 0.3
    # negative control: the old rule (only touching discs left out) clamps d0 to 0.25 m
    # and the UAV flies into the back wall
    old = PaperProtocol(offsets=sc.offsets, params=sc.protocol, target=sc.target.position,
                        obstacle_centers=sc.obstacle_centers, obstacle_radii=sc.obstacle_radii,
                        topology=sc.topology, dt=sc.dt)
    assert old.d0_cap == pytest.approx(0.25)
    bad = simulate(replace(sc, duration=16.0), controller=old, keep_trajectory=False,
                   keep_series=False).summary  # (measured: touches at t = 13.6 s)
    assert bad["contacts"]["uav_obstacle"] >= 1


@functools.cache
def verdict(name: str, *overrides: str) -> dict:
    s = simulate(stress(name, *overrides), keep_trajectory=False, keep_series=False).summary
    # never a contact next to a positive clearance or a gap between bodies
    if s["contacts"]["uav_obstacle"]:
        assert s["min_clearance"] <= 0.0, s
    if s["contacts"]["uav_uav"]:
        assert s["min_separation"] <= 1.0, s  # bodies of radius 0.5 m
    return s


def test_on_line_without_escape_is_trapped_with_it_reaches():
    s = verdict("on_line", "duration=30")
    assert s["trapped_count"] == 1 and s["goal_reached"] is False
    assert 5.0 <= s["trapped"][0]["since"] <= 15.0  # measured: 10.0 s
    assert any("trapped" in w for w in s["warnings"])
    s = verdict("on_line", "protocol.escape=true")
    assert s["trapped_count"] == 0 and s["goal_reached"] is True
    assert s["contacts"]["uav_obstacle"] == 0


def test_u_trap_is_a_trap():
    s = verdict("u_trap", "duration=40")
    assert s["trapped_count"] == 1 and 5.0 <= s["trapped"][0]["since"] <= 20.0  # 11.5 s
    assert s["contacts"]["uav_obstacle"] == 0


def test_gnron_reaches_the_goal_next_to_the_obstacle():
    s = verdict("gnron", "duration=62")
    assert s["goal_reached"] is True and s["trapped_count"] == 0 and s["stalls"] == []
    assert s["contacts"]["uav_obstacle"] == 0 and s["min_clearance"] > 1.0


def test_swap_deadlock_is_not_a_goal_reached():
    s = verdict("swap_deadlock", "duration=30")
    # the centre sits on the target from t = 0 while no UAV is near its slot
    assert s["centre_goal_time"] == 0.0 and s["centre_goal_reached"] is True
    assert s["goal_reached"] is False and s["arrived_count"] == 0
    assert s["trapped_count"] == 6
    s = verdict("swap_deadlock", "duration=30", "protocol.right_hand_rule=true")
    assert s["goal_reached"] is True and s["trapped_count"] == 0
    assert s["contacts"]["uav_uav"] == 0


def test_dense_start_spreads_without_contact():
    s = verdict("dense_start", "duration=75")
    assert s["contacts"]["uav_uav"] == 0 and s["goal_reached"] is True
    assert s["trapped_count"] == 0 and s["stalls"] == []


def test_switching_jointly_connected_and_not():
    s = verdict("switch_joint")
    assert "warnings" not in s and s["topology"]["windows_not_jointly_connected"] == 0
    assert s["topology"]["lambda2_min"] == 0.0  # each graph alone is disconnected
    assert s["goal_reached"] is True and s["trapped_count"] == 0
    s = verdict("switch_not_joint", "duration=20")
    assert s["topology"]["windows_not_jointly_connected"] >= 1
    assert sum("topology:" in w for w in s["warnings"]) == 2


def test_validate_warns_on_a_topology_not_jointly_connected(capsys):
    from testbed.cli import main
    assert main(["validate", str(SCENARIOS / "stress_switch_not_joint.toml")]) == 0
    err = capsys.readouterr().err
    assert "not jointly connected" in err and "disconnected for 59 s" in err
    assert main(["validate", str(SCENARIOS / "stress_switch_joint.toml")]) == 0
    assert "warning" not in capsys.readouterr().err


def test_leader_loss_leaves_the_followers_stalled():
    # (the file loses the leader at 40 s, the followers stall from 42.25 s: here at 5 s)
    s = verdict("leader_loss", "duration=25", "events.0.at=5.0")
    assert s["uavs_lost"] == 1 and [e["kind"] for e in s["events"]] == ["leader_lost"]
    assert s["trapped_count"] == 4 and all(5.0 <= t["since"] <= 15.0 for t in s["trapped"])
    assert s["goal_reached"] is False


def test_follower_loss_mid_avoidance():
    s = verdict("follower_loss", "duration=30")
    assert s["uavs_lost"] == 1 and s["contacts"] == {"uav_obstacle": 0, "uav_uav": 0,
                                                      "missed_by_engine": 0}
    assert s["trapped_count"] == 0


def test_moving_obstacle_is_avoided():
    s = verdict("moving_obstacle")
    assert s["contacts"]["uav_obstacle"] == 0 and s["min_clearance"] > 0.0


def test_cli_prints_a_warning_line_for_a_trapped_run(tmp_path, capsys):
    from testbed.cli import main
    code = main(["run", str(SCENARIOS / "stress_on_line.toml"), "--set", "duration=25",
                 "--out", str(tmp_path / "o"), "--no-record", "--quiet"])
    assert code == 0
    err = capsys.readouterr().err
    m = re.search(r"warning: 1 UAV\(s\) trapped at the end: UAV1 \(since ([0-9.]+) s\)", err)
    assert m and 5.0 <= float(m.group(1)) <= 15.0, err
    code = main(["run", str(SCENARIOS / "stress_on_line.toml"), "--set", "duration=25",
                 "--out", str(tmp_path / "r"), "--quiet"])
    from test_record import texts
    assert any("trapped at the end" in w for w in texts(tmp_path / "r" / "run.rrd",
                                                         "log/warnings"))
    assert texts(tmp_path / "r" / "run.rrd", "log/events") == [
        "verdict: goal reached False, 0 arrived, 1 trapped"]
    capsys.readouterr()
    # negative control: a run that reaches its goal has no such line
    code = main(["run", str(SCENARIOS / "stress_gnron.toml"), "--set", "duration=62",
                 "--out", str(tmp_path / "g"), "--no-record", "--quiet"])
    assert code == 0 and "trapped" not in capsys.readouterr().err


def _shuttle(name, *overrides):
    """(summary, x range of the UAV over its last 30 s, its largest speed there [m/s])."""
    sc = stress(name, *overrides)
    res = simulate(sc, keep_series=False)
    last = res.positions[-int(round(30.0 / sc.dt)):, 0]
    speed = np.linalg.norm(np.diff(last, axis=0), axis=1).max() / sc.dt
    return res.summary, np.ptp(last[:, 0]), speed


def test_a_uav_shuttling_in_front_of_an_obstacle_is_trapped():
    """The obstacle on the line to a goal 200 m away: the UAV shuttles 20 m back and forth
    at full speed (measured: x in [55, 75] m at 15 m/s) and comes no closer."""
    s, span, speed = _shuttle("on_line", "target.position=[200.0, 0.0]",
                              "obstacles.0.center=[90.0, 0.0]", "duration=60")
    assert span > 15.0 and speed > 10.0  # it really shuttles
    assert s["goal_reached"] is False and s["trapped_count"] == 1, s["trapped"]
    # negative control: the same obstacle off the line; the UAV arrives, its last 40 s a
    # slow steady approach (2 m/s down to 0.3 m/s), never stalled
    s, _, _ = _shuttle("on_line", "target.position=[200.0, 0.0]",
                       "obstacles.0.center=[90.0, 30.0]", "duration=80")
    assert s["goal_reached"] is True and s["trapped_count"] == 0 and s["stalls"] == []


def test_a_uav_bouncing_in_a_u_of_discs_is_trapped():
    """The U of discs with the target 120 m away: the UAV bounces ~6 m inside the U at up
    to ~13 m/s (measured) and comes no closer."""
    s, span, speed = _shuttle("u_trap", "target.position=[120.0, 0.0]", "duration=60")
    assert span > 4.0 and speed > 5.0  # it really bounces
    assert s["goal_reached"] is False and s["trapped_count"] == 1, s["trapped"]
    assert s["contacts"]["uav_obstacle"] == 0
