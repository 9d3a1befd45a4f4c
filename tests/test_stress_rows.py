"""The rows of docs/stress.md that tests/test_stress.py does not fly: the gust, the
followers' own attraction after a leader loss, the moving obstacle with avoidance off
(the negative control of its row) and the 49-UAV swarm."""

from pathlib import Path

from testbed import load_scenario, simulate

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def summary(name: str, *overrides: str) -> dict:
    sc = load_scenario(SCENARIOS / f"stress_{name}.toml", list(overrides))
    return simulate(sc, keep_trajectory=False, keep_series=False).summary


def test_gust_mid_avoidance_is_survived():
    s = summary("gust", "duration=170")  # measured: all at their slots at 149.8 s
    assert [e["kind"] for e in s["events"]] == ["gust"]
    assert s["contacts"] == {"uav_obstacle": 0, "uav_uav": 0, "missed_by_engine": 0}
    assert s["goal_reached"] is True and s["trapped_count"] == 0
    assert s["min_clearance"] > 4.0  # measured: 9.40 m


def test_leader_loss_with_slot_attraction_the_followers_arrive():
    """The row after the followers-stall row (tests/test_stress.py): the same loss, each
    follower attracted to its own slot."""
    s = summary("leader_loss", 'protocol.attraction="slots"')
    assert s["uavs_lost"] == 1 and [e["kind"] for e in s["events"]] == ["leader_lost"]
    assert s["goal_reached"] is True and s["trapped_count"] == 0
    assert s["contacts"]["uav_obstacle"] == 0 and s["contacts"]["uav_uav"] == 0


def test_moving_obstacle_without_avoidance_is_hit():
    """The negative control of test_stress.py::test_moving_obstacle_is_avoided."""
    s = summary("moving_obstacle", "protocol.k2=0", "protocol.k4=0")
    assert s["contacts"]["uav_obstacle"] >= 1 and s["min_clearance"] < 0.0


def test_swarm50_arrives_with_both_rules():
    s = summary("swarm50")  # seed 0; measured: 2 UAV-UAV contacts, all at 205.3 s
    assert s["contacts"]["uav_obstacle"] == 0
    assert s["min_separation"] > 0.95  # bodies 1 m: the touches are shallow
    assert s["goal_reached"] is True and s["trapped_count"] == 0
