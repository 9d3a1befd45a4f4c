"""Long runs stay flat: resident memory of a long run of a small scenario.

Acceptance (issue): a 1,000,000-step run of a small scenario (recording off) keeps
resident memory within 10 % of its value at step 10,000.

The scenario: 3 UAVs in a triangle formation flying past one obstacle to a target and
holding there, dt = 0.01 s, 1 substep; ``--steps`` sets the duration (steps * dt).
``testbed.loop.sim.simulate(keep_trajectory=False, keep_series=False)`` runs it; its progress
callback (every 200 steps) samples RSS from /proc/self/statm. The baseline is the first
sample at k >= ``--baseline`` (default 10,000); the check is max(RSS after it) / baseline.

Prints one JSON line: steps, wall time, rss_mb at the baseline, max, final, ratio, and
the run's summary essentials. Exit 0 if ratio <= 1 + tolerance (default 0.10), else 1;
2 for bad arguments.

    python benchmarks/longrun.py                  # 1e6 steps, recording off
    python benchmarks/longrun.py --steps 200000   # shorter
    python benchmarks/longrun.py --record         # also write a temporary run.rrd
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import tomllib
from pathlib import Path

PAGE = os.sysconf("SC_PAGE_SIZE")
DT = 0.01

SCENARIO_TOML = """
name = "longrun"
description = "3 UAVs in a triangle past one obstacle to a target, then holding there"
duration = 1.0
dt = 0.01
substeps = 1

[uav]
radius = 0.5
mass = 1.0
min_speed = 0.0
max_speed = 10.0
max_turn_rate = 57.29577951308232   # 1 rad/s
hover_speed = 0.5

[[uavs]]
position = [0.0, 0.0]
velocity = [2.0, 0.0]
[[uavs]]
position = [-10.0, 8.0]
[[uavs]]
position = [-10.0, -8.0]

[formation]
offsets = [[0.0, 0.0], [-10.0, 8.0], [-10.0, -8.0]]
leader = 0
tolerance = 0.5

[topology]
edges = [[0, 1], [0, 2], [1, 2]]

[target]
position = [150.0, 0.0]
tolerance = 2.0

[[obstacles]]
center = [70.0, 4.0]
radius = 5.0
"""


def rss_mb() -> float:
    """Resident set size of this process [MiB] (second field of /proc/self/statm)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


def build_scenario(steps: int):
    from testbed.spec.model import Limits
    from testbed.spec.scenario import parse_scenario

    data = tomllib.loads(SCENARIO_TOML)
    data["duration"] = steps * DT
    return parse_scenario(data, source="benchmarks/longrun.py",
                          limits=Limits(max_steps=max(steps, 20_000_000)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=1_000_000, help="control steps (default 1e6)")
    ap.add_argument("--baseline", type=int, default=10_000,
                    help="step whose RSS is the reference (default 10,000)")
    ap.add_argument("--tolerance", type=float, default=0.10,
                    help="allowed relative growth over the baseline (default 0.10)")
    ap.add_argument("--record", action="store_true",
                    help="record to a temporary .rrd (testbed.io.record.RerunRecorder)")
    args = ap.parse_args(argv)
    if args.baseline < 0 or args.steps <= args.baseline + 200:
        print(f"longrun: --steps ({args.steps}) must exceed --baseline ({args.baseline}) "
              f"by more than 200", file=sys.stderr)
        return 2

    from testbed.loop.sim import simulate

    sc = build_scenario(args.steps)
    recorder, tmp = None, None
    if args.record:
        from testbed.io.record import RerunRecorder

        tmp = Path(tempfile.mkdtemp(prefix="longrun-"))
        recorder = RerunRecorder(tmp / "run.rrd")

    samples: list[tuple[int, float]] = []  # (k, rss) from the baseline on
    rss_start = rss_mb()

    def progress(k: int, total: int) -> None:
        if k >= args.baseline:
            samples.append((k, rss_mb()))

    t0 = time.perf_counter()
    try:
        result = simulate(sc, recorder, keep_trajectory=False, keep_series=False,
                          progress=progress)
        wall = time.perf_counter() - t0
        final = rss_mb()
        rrd_bytes = (tmp / "run.rrd").stat().st_size if tmp else None
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    samples.append((result.summary["steps"], final))
    base_k, base = samples[0]
    peak_k, peak = max(samples, key=lambda s: s[1])
    ratio = peak / base
    s = result.summary
    report = {
        "steps": s["steps"],
        "completed": s["completed"],
        "record": bool(args.record),
        "wall_s": round(wall, 2),
        "us_per_step": round(1e6 * wall / max(s["steps"], 1), 2),
        "rss_mb_start": round(rss_start, 2),
        "rss_mb_baseline": round(base, 2),
        "baseline_step": base_k,
        "rss_mb_max": round(peak, 2),
        "max_step": peak_k,
        "rss_mb_final": round(final, 2),
        "ratio": round(ratio, 4),
        "final_ratio": round(final / base, 4),
        "tolerance": args.tolerance,
        "ok": ratio <= 1.0 + args.tolerance,
        "contacts": s["contacts"],
        "goal_reached": s["goal_reached"],
        "rrd_bytes": rrd_bytes,
    }
    print(json.dumps(report), flush=True)
    if not s["completed"]:
        print(f"longrun: the run did not complete: {s.get('failure')}", file=sys.stderr)
        return 1
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
