"""The baselines flown in the loop: the safety claims with their negative controls, the
classic field's trap at a goal beside an obstacle, and `testbed compare`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from testbed import load_scenario, simulate
from testbed.spec.scenario import parse_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


def fly(name_or_dict, *sets):
    if isinstance(name_or_dict, dict):
        sc = parse_scenario(name_or_dict, overrides=list(sets))
    else:
        sc = load_scenario(SCENARIOS / f"{name_or_dict}.toml", list(sets))
    return simulate(sc, keep_series=False, keep_trajectory=False).summary


def packed_start() -> dict:
    """Seven UAVs packed in a hexagon 1.3 m apart (0.3 m gaps), each flying to the slot
    across a ring of radius 12 m from where it starts: every path crosses the others."""
    pos = [(0.0, 0.0)] + [(1.3 * math.cos(a), 1.3 * math.sin(a))
                          for a in (k * math.pi / 3 for k in range(6))]
    slots = [(0.0, 0.0)] + [(-12.0 * math.cos(a), -12.0 * math.sin(a))
                            for a in (k * math.pi / 3 for k in range(6))]
    return {
        "name": "packed", "duration": 8.0, "dt": 0.01, "substeps": 10,
        "uav": {"radius": 0.5, "max_speed": 15.0},
        "uavs": [{"position": list(p)} for p in pos],
        "formation": {"offsets": [list(s) for s in slots]},
        "topology": {"edges": [[0, k] for k in range(1, 7)]},
        "target": {"position": [0.0, 0.0]},
        "protocol": {"k4": 0.0, "k3": 20.0},
    }


def test_cbf_filter_keeps_swap_free_of_uav_contacts_and_without_it_they_collide():
    off = ["duration=8", "protocol.k4=0"]
    assert fly("swap", *off)["contacts"]["uav_uav"] >= 1  # negative control
    s = fly("swap", *off, 'controller.filter="cbf"')
    assert s["contacts"] == {"uav_obstacle": 0, "uav_uav": 0, "missed_by_engine": 0}
    assert s["filter_infeasible_steps"] == 0
    assert s["min_separation"] > 1.0


def test_cbf_filter_on_a_packed_start():
    assert fly(packed_start())["contacts"]["uav_uav"] >= 1  # negative control
    s = fly(packed_start(), 'controller.filter="cbf"')
    assert s["contacts"]["uav_uav"] == 0 and s["min_separation"] > 1.0


def test_cbf_filter_keeps_case2_off_the_obstacles_with_k2_zero():
    off = ["duration=30", "protocol.k2=0"]  # the unfiltered law hits by ~25 s
    assert fly("case2", *off)["contacts"]["uav_obstacle"] >= 1  # negative control
    s = fly("case2", *off, 'controller.filter="cbf"')
    assert s["contacts"] == {"uav_obstacle": 0, "uav_uav": 0, "missed_by_engine": 0}
    assert s["min_clearance"] > 0.0


def test_apf_stops_short_of_a_goal_beside_an_obstacle_and_paper_reaches_it():
    # 30 s: the paper's law is within the 1 m tolerance from t = 23.6 s on and still
    # closing; the classic field has settled ~3 m short
    apf = fly("goal_near_obstacle", "duration=30", 'controller.name="apf"')
    paper = fly("goal_near_obstacle", "duration=30")
    assert paper["goal_reached"] is True and paper["goal_distance_final"] < 1.0
    assert apf["goal_reached"] is False and apf["goal_distance_final"] > 2.0
    for s in (apf, paper):
        assert s["contacts"]["uav_obstacle"] == 0


def test_orca_flies_swap_through_the_centre_to_the_antipodes_without_uav_contacts():
    # jitter (0.1 m) breaks the hexagon's symmetry: every UAV passes the others, ends across
    # the centre from where it started (start . end < 0) and in its slot (all_arrived_time; formation
    # error under 1 m, a UAV diameter), with no contact
    def swap(*sets):
        sc = load_scenario(SCENARIOS / "swap.toml", ["duration=8", 'controller.name="orca"',
                                                     *sets])
        run = simulate(sc, keep_series=False)
        return run.summary, (run.positions[0] * run.positions[-1]).sum(axis=1)

    s, crossed = swap("jitter=0.1", "seed=0")
    assert s["contacts"] == {"uav_obstacle": 0, "uav_uav": 0, "missed_by_engine": 0}
    assert s["min_separation"] > 1.0
    assert s["all_arrived_time"] is not None and s["formation_error_final"] < 1.0
    assert (crossed < -0.9 * 20.0**2).all(), crossed
    # negative control: the symmetric start deadlocks (no contact, but no UAV ever passes)
    s, crossed = swap()
    assert s["all_arrived_time"] is None and s["formation_error_final"] > 10.0
    assert (crossed > 0.0).all(), crossed


def test_compare_two_scenarios_four_controllers_three_seeds_twice(tmp_path, capsys):
    from testbed.cli import main
    from testbed.experiments.compare import deterministic
    from testbed.io.record import read_recording

    args = ["compare", "swap", "corridor", "--controllers", "paper,apf,cbf,orca",
            "--seeds", "0-2", "--set", "duration=2", "--jobs", "2"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    printed = capsys.readouterr().out
    assert "success" in printed and "orca" in printed
    assert main([*args, "--out", str(tmp_path / "b"), "--no-figures", "--no-record",
                 "--expect", "cbf:contacts.uav_uav==0"]) == 0
    a = json.loads((tmp_path / "a" / "compare.json").read_text())
    b = json.loads((tmp_path / "b" / "compare.json").read_text())
    assert deterministic(a["runs"]) == deterministic(b["runs"])
    assert a["paired"] == b["paired"]
    assert set(a["stats"]) == {"swap", "corridor"}
    for scen in ("swap", "corridor"):
        assert set(a["stats"][scen]) == {"paper", "apf", "cbf", "orca"}
        assert len(a["paired"][scen]) == 6
        for c in ("paper", "apf", "cbf", "orca"):
            g = a["stats"][scen][c]
            assert g["runs"] == 3
            lo, hi = g["success"]["wilson95"]
            assert 0.0 <= lo <= g["success"]["rate"] <= hi <= 1.0
            assert g["controller_time_per_step"]["median"] > 0.0
        # jitter drew three different starts
        seps = [r["min_separation"] for r in a["runs"][scen]["paper"]]
        assert len(set(seps)) == 3
    figs = {p.name for p in (tmp_path / "a" / "figures").glob("*.png")}
    assert {"success.png", "box_min_separation.png", "trajectories_swap.png"} <= figs
    rows = read_recording(tmp_path / "a" / "swap.rrd")
    for c in ("paper", "apf", "cbf", "orca"):
        assert rows[f"{c}/world/uavs"] == 201
    # a failing expectation exits 1
    assert main([*args[:-2], "--jobs", "1", "--seeds", "0", "--controllers", "paper",
                 "--out", str(tmp_path / "c"), "--no-figures", "--no-record",
                 "--expect", "paper:contacts.uav_uav>=1"]) == 1


def test_compare_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    from testbed.cli import main

    assert main(["compare", "swap", "--controllers", "paper,nope", "--out",
                 str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "controller.name" in err and "nope" in err and "Traceback" not in err
    assert main(["compare", "swap", "--expect", "zzz:contacts.uav_uav==0",
                 "--out", str(tmp_path)]) == 2


def test_apf_on_swap_is_the_paper_law_without_its_right_hand_rule():
    # no obstacles: the two laws differ only in the local rules, so the swap rows of apf
    # measure the right-hand rule (docs/baselines.md)
    def path(*sets):
        sc = load_scenario(SCENARIOS / "swap.toml", ["duration=4", *sets])
        return simulate(sc, keep_series=False).positions

    apf = path('controller.name="apf"')
    assert np.array_equal(apf, path("protocol.right_hand_rule=false"))
    assert not np.array_equal(apf, path())  # the rule on: another flight
