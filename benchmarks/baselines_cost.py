"""Per-control-step cost of each controller and safety filter at N = 5, 20, 100.

A ring of N UAVs (neighbours ~6 m apart) whose slots are the antipodal points, so every
UAV flies through the centre: the filters' hardest case, with many pairs in range. Each
controller flies ``--duration`` seconds of it; the time is measured around the
controller's and the filter's calls only (``testbed.experiments.compare.run_one``), so the loop's
shared cost (physics, metrics) does not blur the comparison. Not run in CI.

    .venv/bin/python benchmarks/baselines_cost.py [--n 5,20,100] [--duration 5]
        [--controllers paper,apf,...] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys

from testbed.experiments.compare import run_one, with_controller
from testbed.spec.scenario import parse_scenario

CONTROLLERS = ("paper", "apf", "cbf", "orca", "paper+cbf", "paper+orca")


def ring_swap(n: int, duration: float):
    radius = max(20.0, 6.0 * n / (2.0 * math.pi))
    pos = [(radius * math.cos(2 * math.pi * i / n), radius * math.sin(2 * math.pi * i / n))
           for i in range(n)]
    return parse_scenario({
        "name": f"ring_swap{n}", "duration": duration, "dt": 0.01, "substeps": 10,
        "uav": {"radius": 0.5, "max_speed": 15.0, "max_turn_rate": 28.64788975654116,
                "hover_speed": 0.5},
        "uavs": [{"position": list(p)} for p in pos],
        "formation": {"offsets": [[-x, -y] for x, y in pos]},
        "topology": {"edges": [[i, (i + 1) % n] for i in range(n)]},
        "target": {"position": [0.0, 0.0]},
        "protocol": {"right_hand_rule": True},
    })


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", default="5,20,100")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    sizes = [int(v) for v in args.n.split(",")]
    rows = []
    print(f"CPython {platform.python_version()} on {platform.machine()}; "
          f"{args.duration:g} s of a ring swap per run (ms per control step)")
    print(f"{'controller':<12}" + "".join(f"{'N=' + str(n):>22}" for n in sizes))
    for c in args.controllers.split(","):
        cells = []
        for n in sizes:
            s = run_one(with_controller(ring_swap(n, args.duration), c), 0)
            ct, ft = s["controller_time_per_step"], s.get("filter_time_per_step")
            rows.append({"controller": c, "n": n, "controller_ms": 1e3 * ct,
                         "filter_ms": None if ft is None else 1e3 * ft,
                         "contacts": s["contacts"], "steps": s["steps"],
                         "filter_infeasible_steps": s.get("filter_infeasible_steps")})
            cells.append(f"{1e3 * ct:8.3f}" + (f" + {1e3 * ft:7.3f}" if ft is not None else
                                                " " * 10))
        print(f"{c:<12}" + "".join(f"{cell:>22}" for cell in cells))
        sys.stdout.flush()
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
