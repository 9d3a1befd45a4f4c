"""testbed compare: its statistics, and the command on real runs."""

from __future__ import annotations

import math

import pytest

from testbed.experiments.compare import paired, record, wilson


def test_wilson_interval_known_values():
    # Wilson 1927 score interval, z = 1.96: 0/20 -> [0, 0.1611]; 10/20 -> [0.2993, 0.7007]
    lo, hi = wilson(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.16113, abs=1e-4)
    lo, hi = wilson(10, 20)
    assert (lo, hi) == (pytest.approx(0.29929, abs=1e-4), pytest.approx(0.70071, abs=1e-4))
    lo, hi = wilson(20, 20)
    assert lo == pytest.approx(0.83887, abs=1e-4) and hi == 1.0
    assert all(math.isnan(v) for v in wilson(0, 0))


def _summary(sep, arrived, contacts=0, t=None):
    return {"completed": True, "contacts": {"uav_uav": contacts, "uav_obstacle": 0},
            "goal_reached": arrived, "goal_time": t, "min_separation": sep,
            "min_clearance": None, "control_effort": 1.0}


def test_paired_wins_losses_and_tests():
    a = [record(_summary(2.0 + k, True, t=10.0)) for k in range(8)]
    b = [record(_summary(1.0, k % 4 != 0, t=12.0)) for k in range(8)]
    p = paired(a, b)
    assert p["min_separation"]["wins"] == 8 and p["min_separation"]["losses"] == 0
    assert p["min_separation"]["sign_test_p"] == pytest.approx(2 * 0.5 ** 8)
    assert p["min_separation"]["wilcoxon_p"] == pytest.approx(0.0078125)  # exact, n = 8
    # success: a always, b fails seeds 0 and 4 -> 2 wins, 6 ties
    assert (p["success"]["wins"], p["success"]["losses"], p["success"]["ties"]) == (2, 0, 6)
    # arrival: smaller is better; b's failed runs have none and lose
    assert p["arrival_time"]["wins"] == 8
    # identical effort: all ties, no test
    assert p["control_effort"]["ties"] == 8 and p["control_effort"]["sign_test_p"] is None
    assert p["control_effort"]["wilcoxon_p"] is None


def test_success_needs_zero_contacts_and_the_goal():
    assert record(_summary(1.0, True))["success"]
    assert not record(_summary(1.0, True, contacts=1))["success"]
    assert not record(_summary(1.0, False))["success"]


def test_the_infeasible_column_counts_only_where_a_controller_keeps_a_count():
    from testbed.experiments.compare import INFEASIBLE_NOTE, group_stats, record, table

    def runs(infeasible):
        s = {"contacts": {}, "completed": True}
        if infeasible is not None:
            s["filter_infeasible_steps"] = infeasible
        return group_stats([record(s), record(s)])

    per = {"swap": {"paper": runs(None), "cbf": runs(0), "orca": runs(48)}}
    lines = table(per).splitlines()
    last = {ln.split()[1]: ln.split()[-1] for ln in lines[1:4]}
    assert last == {"paper": "-", "cbf": "0", "orca": "48"}
    assert lines[-1] == INFEASIBLE_NOTE
    # control: no controller keeps a count, no note
    plain = table({"swap": {"paper": runs(None), "apf": runs(None)}})
    assert INFEASIBLE_NOTE not in plain and plain.splitlines()[-1].split()[-1] == "-"


def test_success_is_one_definition_everywhere():
    """compare's record, the sweep's rows and the summary's ``success`` are one function:
    completed, no contact of any kind (engine or swept), goal reached, none trapped."""
    from testbed.core.verdict import success
    from testbed.experiments.sweep import is_success
    from testbed.io.tables import result_table

    good = dict(_summary(1.0, True), trapped_count=0)
    cases = [good, dict(good, trapped_count=1), dict(good, completed=False),
             dict(good, failure="x"), dict(good, goal_reached=None),
             dict(good, contacts={"uav_uav": 0, "uav_obstacle": 121}),
             dict(good, contacts={"uav_uav": 0, "uav_obstacle": 1, "missed_by_engine": 1})]
    want = [True, False, False, False, True, False, False]
    assert [success(s) for s in cases] == want
    assert [record(s)["success"] for s in cases] == want
    assert [is_success(s) for s in cases] == want
    # a sweep's row (the keys flattened)
    row = {"completed": True, "contacts.uav_uav": 0, "contacts.uav_obstacle": 3,
           "goal_reached": True, "trapped_count": 0}
    assert not is_success(row) and is_success(dict(row, **{"contacts.uav_obstacle": 0}))
    # the result table shows the summary's key
    table = dict((k, v) for k, v, _ in result_table(dict(
        good, scenario="s", steps=1, sim_time=0.01, success=True, formation_error_final=0.0,
        time_to_formation=None, goal_distance_final=0.0,
        contacts={"uav_uav": 0, "uav_obstacle": 0, "missed_by_engine": 0})))
    assert table["success"] == "True"
