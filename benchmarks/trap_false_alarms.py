"""False alarms of the stall classifier (testbed.core.verdict): Case 1 and Case 2 over
seeds 0-19 with a 1e-6 m jitter of the initial positions, and every bundled scenario, run
whole with the default options; prints, per run, the UAVs trapped at the end and the stall
episodes.

    python benchmarks/trap_false_alarms.py [--seeds 20] [--only case1,case2]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from testbed import load_scenario, simulate

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def one(path: Path, overrides: list[str]) -> dict:
    sc = load_scenario(path, overrides)
    s = simulate(sc, keep_trajectory=False, keep_series=False).summary
    return {"trapped": s["trapped_count"], "stalls": len(s["stalls"]),
            "goal_reached": s["goal_reached"], "completed": s["completed"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--only", default=None, help="comma-separated bundled names")
    a = ap.parse_args()
    runs = [(f"{name} seed={k}", name, [f"jitter=1e-6", f"seed={k}"])
            for name in ("case1", "case2") for k in range(a.seeds)]
    runs += [(p.stem, p.stem, []) for p in sorted(SCENARIOS.glob("*.toml"))]
    if a.only:
        keep = set(a.only.split(","))
        runs = [r for r in runs if r[1] in keep]
    for label, name, ov in runs:
        t0 = time.perf_counter()
        r = one(SCENARIOS / f"{name}.toml", ov)
        print(f"{label:32s} goal_reached={r['goal_reached']!s:5s} trapped={r['trapped']} "
              f"stalls={r['stalls']} ({time.perf_counter() - t0:.1f} s)", flush=True)


if __name__ == "__main__":
    main()
