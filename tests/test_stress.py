"""The stress library (scenarios/stress_*.toml): each scenario's verdict, and the d0
clamp in walls of discs."""

from pathlib import Path

import math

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
    good = simulate(sc, keep_trajectory=False, keep_series=False).summary
    assert good["contacts"]["uav_obstacle"] == 0
    assert good["min_clearance"] > 0.3
    # negative control: the old rule (only touching discs left out) clamps d0 to 0.25 m
    # and the UAV flies into the back wall
    old = PaperProtocol(offsets=sc.offsets, params=sc.protocol, target=sc.target.position,
                        obstacle_centers=sc.obstacle_centers, obstacle_radii=sc.obstacle_radii,
                        topology=sc.topology, dt=sc.dt)
    assert old.d0_cap == pytest.approx(0.25)
    bad = simulate(sc, controller=old, keep_trajectory=False, keep_series=False).summary
    assert bad["contacts"]["uav_obstacle"] >= 1
