"""The stress library's verdicts (scenarios/stress_*.toml) as the README's table.

    python benchmarks/stress_table.py [--jobs 2] [--json FILE]

Runs every stress scenario as its file stands (and the variants its header names) to its
end, and prints one markdown row per run: contacts, the closest approaches (exact, over
the swept motion), the verdict (arrived, goal reached, trapped with the time the stall
began, topology warnings) and the events applied.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RUNS = [
    ("on_line", ()),
    ("on_line", ("protocol.escape=true",)),
    ("u_trap", ()),
    ("gnron", ()),
    ("swap_deadlock", ()),
    ("swap_deadlock", ("protocol.right_hand_rule=true",)),
    ("dense_start", ()),
    ("switch_joint", ()),
    ("switch_not_joint", ()),
    ("leader_loss", ()),
    ("leader_loss", ('protocol.attraction="slots"',)),
    ("follower_loss", ()),
    ("moving_obstacle", ()),
    ("moving_obstacle", ("protocol.k2=0", "protocol.k4=0")),
    ("gust", ()),
    ("swarm50", ()),
    ("swarm50", ("protocol.escape=false", "protocol.right_hand_rule=false")),
]


def one(job):
    sys.path.insert(0, str(ROOT))
    from testbed import load_scenario, simulate

    name, sets = job
    sc = load_scenario(ROOT / "scenarios" / f"stress_{name}.toml", list(sets))
    s = simulate(sc, keep_trajectory=False, keep_series=False).summary
    s = {k: v for k, v in s.items() if k not in ("stalls", "arrival_times")}
    s["n_flying"] = sc.n_uavs - s["uavs_lost"] - s["uavs_frozen"]
    return name, sets, s


def fmt(x, nd=3):
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}g}"
    return str(x)


def row(name, sets, s):
    c = s["contacts"]
    trapped = ", ".join(f"UAV{t['uav'] + 1} from {t['since']:.4g} s" for t in s["trapped"])
    topo = sum(w.startswith("topology:") for w in s.get("warnings", []))
    events = ", ".join(f"{e['kind']} @ {e['applied_at']:g} s" for e in s["events"]) or "-"
    arrived = "-" if s["arrived_count"] is None else \
        f"{s['arrived_count']} of {s['n_flying']}"
    return (f"| `stress_{name}` {' '.join(f'`--set {v}`' for v in sets)} "
            f"| {c['uav_obstacle']} / {c['uav_uav']} ({c['missed_by_engine']}) "
            f"| {fmt(s['min_separation'])} | {fmt(s['min_clearance'])} "
            f"| {arrived} | {fmt(s['goal_reached'])} ({fmt(s['all_arrived_time'], 4)} s) "
            f"| {s['trapped_count']}{': ' + trapped if trapped else ''} "
            f"| {topo} | {events} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", help="also write every summary to FILE")
    args = ap.parse_args(argv)
    with ProcessPoolExecutor(args.jobs) as ex:
        results = list(ex.map(one, RUNS))
    print("| scenario | contacts obst / UAV (swept only) | min sep [m] | min clear [m] "
          "| arrived | goal reached (all arrived at) | trapped | topology warnings | events |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, sets, s in results:
        print(row(name, sets, s))
    if args.json:
        Path(args.json).write_text(json.dumps([{"scenario": n, "set": list(v), "summary": s}
                                               for n, v, s in results], indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
