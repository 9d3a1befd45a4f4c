"""CMA-ES against random search of the same box with the same budget, on Case 2.

    python benchmarks/falsify_case2.py [--budget 200] [--seeds 0,1,2] [--delta 3]
                                       [--duration 60] [--jobs 2] [--json FILE]

The box: every UAV's start position within ±DELTA m of Case 2's (10 dimensions; exact
gradients, the bundled file). The objective: min_separation, minimised. For each search
seed, both methods get the same budget of runs; the script prints each best value, whether
it is a contact (centre distance below the sum of radii, 1 m), and the medians over the
seeds. The nominal run's closest approach is at t = 4.07 s (1.151 m) and the separation
stays above 12 m after the first minute, so the runs are cut at --duration (default 60 s)
to keep the study short; a perturbed run that came closest after that would be missed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from testbed import load_scenario  # noqa: E402
from testbed.experiments.executors import LocalPool  # noqa: E402
from testbed.experiments.falsify import build_search, falsify  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", type=int, default=200)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--delta", type=float, default=3.0)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    sc = load_scenario(ROOT / "scenarios" / "case2.toml", overrides=[f"duration={args.duration}"])
    search = build_search(sc, [("uavs.*.position", args.delta)], "min_separation")
    seeds = [int(s) for s in args.seeds.split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="falsify-case2-"))
    found: dict[str, list] = {"cma": [], "random": []}
    with LocalPool(args.jobs) as ex:
        for seed in seeds:
            for method in ("cma", "random"):
                t0 = time.perf_counter()
                res = falsify(search, ex, tmp / f"{method}-{seed}", budget=args.budget,
                              seed=seed, method=method, record_worst=False)
                best = res["best"]
                contact = best["contacts.uav_uav"] > 0
                found[method].append({"seed": seed, "min_separation": res["best_value"],
                                      "contact": contact, "wall_s": time.perf_counter() - t0,
                                      "run": best["run"]})
                print(f"seed {seed} {method:<6}: min_separation {res['best_value']:.4f} m "
                      f"(run {best['run']}, {'a contact' if contact else 'no contact'}), "
                      f"{time.perf_counter() - t0:.0f} s", flush=True)
    med = {m: statistics.median(r["min_separation"] for r in rs) for m, rs in found.items()}
    print(f"\nmedian over seeds {seeds} (budget {args.budget} runs each, box ±{args.delta} m "
          f"on {len(search.dims)} coordinates): CMA-ES {med['cma']:.4f} m, random "
          f"{med['random']:.4f} m; contacts found: CMA-ES "
          f"{sum(r['contact'] for r in found['cma'])}/{len(seeds)}, random "
          f"{sum(r['contact'] for r in found['random'])}/{len(seeds)}")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "results": found,
                                               "median": med}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
