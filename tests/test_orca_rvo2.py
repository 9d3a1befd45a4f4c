"""testbed's ORCA against RVO2, the reference implementation: the new velocities of the
configurations stored in tests/data/orca_rvo2.json (written once by
benchmarks/orca_reference.py with RVO2 through ``pyrvo``, which this test does not need)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from testbed.control import orca
from testbed.core.state import SwarmState
from testbed.spec.scenario import parse_scenario

DATA = Path(__file__).resolve().parent / "data" / "orca_rvo2.json"
CASES = json.loads(DATA.read_text())["configurations"]


def ours(c: dict, neighbor_dist) -> np.ndarray:
    """testbed's ORCA velocities for configuration ``c`` (no margin: RVO2 has none)."""
    x = np.array(c["positions"], float)
    v = np.array(c["velocities"], float)
    pref = np.array(c["preferred_velocities"], float)
    sc = parse_scenario({
        "name": "rvo2", "duration": 1.0, "dt": c["dt"],
        "uav": {"radius": c["radius"], "max_speed": c["max_speed"]},
        "uavs": [{"position": [100.0 * k, 100.0]} for k in range(len(x))],  # the state: x
        "formation": {"offsets": [[0.0, 0.0]] * len(x)},
        "topology": {"edges": [], "allow_disconnected": True}})
    f = orca.make_filter(sc, tau=c["tau"], tau_obstacle=c["tau"], margin=0.0,
                         max_neighbours=c["max_neighbors"], neighbor_dist=neighbor_dist)
    out = f(SwarmState(x, v), 0.0, (pref - v) / c["dt"])
    return v + out.u * c["dt"]


def test_orca_velocities_equal_rvo2s_on_the_stored_configurations():
    assert len(CASES) >= 20
    assert sum(c["max_neighbors"] < len(c["positions"]) for c in CASES) >= 5
    worst = 0.0
    for k, c in enumerate(CASES):
        new = ours(c, c["neighbor_dist"])
        rvo2 = np.array(c["new_velocity"], float)
        worst = max(worst, float(np.abs(new - rvo2).max()))
        np.testing.assert_allclose(new, rvo2, rtol=0.0, atol=1e-6, err_msg=f"configuration {k}")
    assert worst > 0.0  # RVO2 computes in float32: equal bits would mean a copied answer


def test_rvo2s_neighbor_dist_matters_negative_control():
    # the same configurations with every UAV a neighbour: those where RVO2's shorter
    # reach left someone out now differ from RVO2
    short = [c for c in CASES if c["neighbor_dist"] < 10.0]
    assert short
    differ = sum(not np.allclose(ours(c, 1e3), c["new_velocity"], rtol=0.0, atol=1e-6)
                 for c in short)
    assert differ >= 2, differ
