"""Throughput of a sweep: runs per second of a 40-run Case 2 study on 1 and 2 workers, on
the local process pool and on a Dask LocalCluster, and the parallel efficiency
(rate on 2 workers / (2 x rate on 1 worker)).

    python benchmarks/sweep_throughput.py [--runs 40] [--json FILE]

Each configuration starts its executor, runs the study into a fresh directory and stops
the executor; "runs/s" counts the sweep alone (rows streamed, parquet and stats written),
"with start" adds the executor's start and a warm-up of 6 short runs (worker processes
importing the testbed and loading its compiled kernels).
Not run in CI: the full study takes some minutes. The 1-minute load average before and
after each configuration is printed: on a machine that other work shares, the wall-clock
rates (and the efficiency) say more about that work than about the sweep.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from testbed.experiments.executors import make_executor, run_many  # noqa: E402
from testbed.spec.study import load_study  # noqa: E402
from testbed.experiments.sweep import run_sweep, run_task  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--duration", type=float, default=None, help="override Case 2's 300 s")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="throughput-"))
    text = (f'scenario = "{ROOT / "scenarios" / "case2.toml"}"\nseeds = "0-{args.runs - 1}"\n'
            "[set]\njitter = 1e-6\n")
    if args.duration:
        text += f"duration = {args.duration}\n"
    (tmp / "study.toml").write_text(text)
    study = load_study(tmp / "study.toml")
    (tmp / "warm.toml").write_text(f'scenario = "{ROOT / "scenarios" / "case2.toml"}"\n'
                                   'seeds = "0-5"\n[set]\nduration = 2.0\n')
    specs = study.runs()
    results = []
    for label, kw in (("local pool", {"jobs": 1}), ("local pool", {"jobs": 2}),
                      ("dask LocalCluster", {"dask_local": 1}),
                      ("dask LocalCluster", {"dask_local": 2})):
        workers = kw.get("jobs") or kw.get("dask_local")
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        ex = make_executor(**kw)
        # every worker process imports the testbed and loads the compiled kernels once
        warm = load_study(tmp / "warm.toml").runs()
        list(run_many([functools.partial(run_task, w) for w in warm], ex))
        t1 = time.perf_counter()
        try:
            log = tmp / f"{label.split()[0]}-{workers}.log"
            out = run_sweep(study, tmp / f"{label.split()[0]}-{workers}", ex, specs=specs,
                            progress=False, run_log=str(log))
        finally:
            ex.close()
        t2 = time.perf_counter()
        assert len(out.rows) == args.runs and all(r["status"] == "ok" for r in out.rows)
        sim = sum(r["wall_time"] for r in out.rows)
        cpu = sum(json.loads(line)["cpu"] for line in log.read_text().splitlines())
        results.append({"executor": label, "workers": workers, "start_s": t1 - t0,
                        "sweep_s": out.wall, "runs_per_s": args.runs / out.wall,
                        "runs_per_s_with_start": args.runs / (t2 - t0),
                        "run_wall_time_sum_s": sim, "run_cpu_time_sum_s": cpu,
                        "load_1min_before_after": [load0, os.getloadavg()[0]]})
        r = results[-1]
        print(f"{label:<18} {workers} worker(s): start {r['start_s']:5.1f} s, sweep "
              f"{r['sweep_s']:6.1f} s, {r['runs_per_s']:.3f} runs/s "
              f"({r['runs_per_s_with_start']:.3f} with start); the runs' own wall time "
              f"{sim:.1f} s (CPU {cpu:.1f} s); load {load0:.1f} -> {os.getloadavg()[0]:.1f}", flush=True)
    print()
    for label in ("local pool", "dask LocalCluster"):
        one, two = (next(r for r in results if r["executor"] == label and r["workers"] == w)
                    for w in (1, 2))
        eff = two["runs_per_s"] / (2 * one["runs_per_s"])
        print(f"{label}: parallel efficiency on 2 workers {eff:.2f} "
              f"(speed-up {two['runs_per_s'] / one['runs_per_s']:.2f}x)")
        for r in (one, two):
            r["efficiency_2_workers"] = eff
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": platform.machine(),
                                               "python": platform.python_version(),
                                               "runs": args.runs, "results": results},
                                              indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
