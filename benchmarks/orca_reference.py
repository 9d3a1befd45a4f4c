"""Write tests/data/orca_rvo2.json: RVO2's new velocities for stored ORCA configurations.

RVO2 (van den Berg et al.'s reference implementation of ORCA) through its Python binding
``pyrvo``, which is not a dependency of testbed: install it into a development venv to
regenerate the file (``pip install pyrvo``), then

    python benchmarks/orca_reference.py [tests/data/orca_rvo2.json]

Each configuration: 2-10 discs of one radius r [m], one max speed [m/s], time horizon tau
[s], control step dt [s], max_neighbors, neighbor_dist [m] (RVO2's reach, a centre
distance), positions [m], velocities and preferred velocities [m/s], and RVO2's velocity
after one ``do_step`` (``new_velocity``). No obstacles (RVO2's are polygons, testbed's
discs). Half the configurations hold one overlapping pair (the others none) (ORCA's one-step horizon), a
third take max_neighbors = 3 and a third a neighbor_dist that leaves some UAVs out. The
inputs are multiples of 2^-10 (exact in RVO2's float32); speeds stay below 3 m/s so that
float32 round-off in RVO2 stays below 1e-6 m/s. tests/test_orca_rvo2.py reads the file.
"""

from __future__ import annotations

import json
import sys
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pyrvo

OUT = Path(__file__).resolve().parent.parent / "tests" / "data" / "orca_rvo2.json"
Q = 1024.0  # inputs on the grid 2^-10


def grid(a):
    return np.round(np.asarray(a, float) * Q) / Q


def configuration(rng, k: int) -> dict:
    """The k-th configuration's inputs, drawn from ``rng``."""
    n = int(rng.integers(2, 11))
    radius, vmax = 0.5, 2.0
    side = 3.0 * np.sqrt(n) + 3.0  # a box that holds n discs 1.2 r apart at most
    x = np.zeros((0, 2))
    while len(x) < n:  # no two closer than 2.4 r, but the planted pair
        p = grid(rng.uniform(0.0, side, size=2))
        if not len(x) or np.sqrt(((x - p) ** 2).sum(axis=1)).min() > 2.4 * radius:
            x = np.vstack([x, p])
    if k % 2 == 0:  # an overlapping pair
        x[1] = grid(x[0] + rng.uniform(-0.6, 0.6, size=2))
    v = grid(rng.uniform(-1.4, 1.4, size=(n, 2)))
    pref = grid(rng.uniform(-1.4, 1.4, size=(n, 2)))
    return {"dt": 0.25 if k % 4 == 1 else 0.125, "tau": float(grid(rng.uniform(0.5, 3.0))),
            "radius": radius, "max_speed": vmax,
            "max_neighbors": 3 if k % 3 == 0 else 10,
            "neighbor_dist": 2.5 if k % 3 == 1 else 20.0,
            "positions": x.tolist(), "velocities": v.tolist(),
            "preferred_velocities": pref.tolist()}


def rvo2_velocities(c: dict) -> list:
    """RVO2's velocity of every agent after one step of configuration ``c``."""
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(c["dt"])
    sim.set_agent_defaults(c["neighbor_dist"], c["max_neighbors"], c["tau"], c["tau"],
                           c["radius"], c["max_speed"])
    for i, (p, v, w) in enumerate(zip(c["positions"], c["velocities"],
                                      c["preferred_velocities"])):
        sim.add_agent(tuple(p))
        sim.set_agent_velocity(i, tuple(v))
        sim.set_agent_pref_velocity(i, tuple(w))
    sim.do_step()
    return [list(sim.get_agent_velocity(i).to_tuple()) for i in range(len(c["positions"]))]


def main(out: Path = OUT, count: int = 24, seed: int = 2026) -> None:
    rng = np.random.default_rng(seed)
    cases = []
    for k in range(count):
        c = configuration(rng, k)
        c["new_velocity"] = rvo2_velocities(c)
        cases.append(c)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"generator": "benchmarks/orca_reference.py",
                               "rvo2": "pyrvo " + version("pyrvo"),
                               "configurations": cases}, indent=0) + "\n")
    print(f"{out}: {count} configurations")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else OUT)
