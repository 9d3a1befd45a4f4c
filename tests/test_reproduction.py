"""The paper's claims for its two cases, checked with numbers (issue: reproduce the paper).

Each test runs a bundled scenario to its end and asserts the thresholds of the README's
reproduction table. Case 2 is chaotic at the first obstacle (shared/notes/integration.md),
so it is checked over 20 seeds of 1e-6 m position jitter, every criterion in every run.
"""

import dataclasses
from pathlib import Path

import pytest

from testbed import load_scenario, simulate
from testbed.experiments.sweep import describe, repeat

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def summary_of(name, overrides=(), **replace):
    sc = load_scenario(SCENARIOS / f"{name}.toml", overrides=list(overrides))
    if replace:
        sc = dataclasses.replace(sc, **replace)
    return simulate(sc, keep_trajectory=False, keep_series=False).summary


def test_case1_forms_holds_and_circles():
    s = summary_of("case1")
    assert s["completed"]
    assert s["contacts"]["uav_obstacle"] == 0 and s["contacts"]["uav_uav"] == 0
    assert s["formation_error_max_after"] <= 0.05  # for all t in [100, 300] s
    assert s["formation_error_final"] <= 0.01
    assert s["velocity_error_final"] <= 0.01
    assert s["speed_spread_max_after"] <= 0.2  # all speeds within 0.2 m/s after 100 s
    predicted = s["centre_orbit_radius_predicted"]
    assert predicted == pytest.approx(105.43, abs=0.01)
    for key in ("centre_orbit_radius", "centre_orbit_radius_min", "centre_orbit_radius_max"):
        assert abs(s[key] - 105.5) <= 2.0, key  # t >= 150 s


def test_case1_energy_never_increases():
    s = summary_of("case1_energy")
    assert s["completed"]
    assert s["energy_increases"] == 0  # no step with a relative rise > 1e-12
    assert s["energy_rises_with_broken_assumptions"] == 0  # and none was excused
    assert s["energy_ratio_final"] < 1e-6


def test_case1_energy_at_dt_001_shows_the_discrete_scheme_rising():
    """The README's caveat: at dt = 0.01 the discrete scheme itself lets V rise."""
    s = summary_of("case1_energy", ["dt=0.01", "duration=30"])
    assert s["energy_increases"] > 0
    assert s["energy_rise_max"] < 1e-3  # small: a discretisation effect, not a broken law


CASE2_CRITERIA = {
    "contacts.uav_obstacle": ("==", 0),
    "contacts.uav_uav": ("==", 0),
    "contacts.missed_by_engine": ("==", 0),
    "min_clearance": (">=", 4.0),
    "min_separation": (">=", 1.05),
    "avoidance_time": (">=", 5.0),
    "formation_error_max_during_avoidance": (">", 1.0),
    "reform_time": ("<=", 45.0),
    "centre_goal_time": ("<=", 250.0),
    "trapped_count": ("==", 0),  # no false alarm of the stall classifier
    "goal_reached": ("==", True),  # every UAV at its slot
    "goal_distance_final": ("<", 0.01),
    "formation_error_final": ("<", 0.01),
}


def check_case2(s: dict) -> list[str]:
    bad = []
    for key, (op, limit) in CASE2_CRITERIA.items():
        v = s
        for part in key.split("."):
            v = v[part]
        ok = v is not None and {"==": v == limit, ">=": v >= limit, ">": v > limit,
                                "<=": v <= limit, "<": v < limit}[op]
        if not ok:
            bad.append(f"{key} = {v!r} (want {op} {limit})")
    return bad


def test_case2_every_criterion_over_20_jittered_seeds():
    sc = load_scenario(SCENARIOS / "case2.toml", overrides=["jitter=1e-6"])
    summaries = repeat(sc, range(20))
    failures = {i: check_case2(s) for i, s in enumerate(summaries)}
    failures = {i: f for i, f in failures.items() if f}
    assert not failures, failures
    table = describe(summaries)
    # the distribution is really a distribution (chaos at the first obstacle)
    assert table["centre_goal_time"]["max"] > table["centre_goal_time"]["min"]


def test_case2_four_uav_reading_is_collision_free_with_and_without_heading_limit():
    s = summary_of("case2_four")
    assert s["contacts"] == {"uav_obstacle": 0, "uav_uav": 0, "missed_by_engine": 0}
    assert s["avoidance_time"] > 0
    # observed (README): with the heading limit the formation gets past and arrives
    assert s["goal_reached"] is True
    sc = load_scenario(SCENARIOS / "case2_four.toml")
    free = dataclasses.replace(
        sc, uavs=tuple(dataclasses.replace(u, max_turn_rate=None) for u in sc.uavs))
    s2 = simulate(free, keep_trajectory=False, keep_series=False).summary
    assert s2["contacts"] == {"uav_obstacle": 0, "uav_uav": 0, "missed_by_engine": 0}
    assert s2["goal_reached"] is True  # observed: no stall without the heading limit either


# The negative control (avoidance off collides) is tests/test_sim.py::
# test_case2_negative_control_without_avoidance_collides.


def test_case2_printed_gradients_run_and_differ_from_exact():
    exact = summary_of("case2", ["duration=150"])
    printed = summary_of("case2", ["duration=150", 'protocol.gradients="printed"'])
    assert printed["completed"]
    # the printed pair force is weaker by a factor b: the closest pair comes closer
    assert printed["min_separation"] < exact["min_separation"]
    assert printed != exact
