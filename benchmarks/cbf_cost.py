"""The cbf filter's cost per step, and its pair search against core.spatial's.

    python benchmarks/cbf_cost.py [--scenarios case2,ring20] [--states FILE.npz]

Flies each bundled scenario with the ``cbf`` controller once, keeping the state and the
nominal acceleration the filter got at every step (or reads them from ``--states``, as a
file this script wrote with ``--save``), then times ``filter(state, t, u_nominal)`` over
those states (the best of 3 passes, microseconds a call). Run it in two checkouts with the
same ``--states`` to compare them on the same inputs. ``--search``: the rows' compiled
search (all pairs i < j against the reach) against ``uav_pairs`` + ``ObstacleIndex.near``
at N = 5, 20, 100 (a grid 6 m apart, 3 obstacles of radius 4 m).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from testbed import SwarmState, load_scenario, simulate
from testbed.control import cbf
from testbed.core.spatial import ObstacleIndex, uav_pairs


def record(sc):
    """(x, v, u_nom) stacked over every filter call of a cbf run of ``sc``."""
    law = cbf.make(sc)
    inner, seen = law.filter, []

    def spy(state, t, u):
        seen.append((np.array(state.positions), np.array(state.velocities), np.array(u)))
        return inner(state, t, u)

    law.filter = spy
    simulate(sc, controller=law, keep_series=False, keep_trajectory=False)
    return {k: np.stack([s[i] for s in seen]) for i, k in enumerate("xvu")}


def best_of(fn, calls, passes=3):
    fn()
    best = np.inf
    for _ in range(passes):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls * 1e6)
    return best


def search(rng):
    for n in (5, 20, 100):
        side = int(np.ceil(np.sqrt(n)))
        x = 6.0 * np.array([(i % side, i // side) for i in range(n)]) + rng.normal(0, 1, (n, 2))
        v, u = rng.normal(0, 5, (n, 2)), rng.normal(0, 5, (n, 2))
        c, r = rng.uniform(0, 6 * side, (3, 2)), np.full(3, 4.0)
        args = (np.full(n, 20.0), np.full(n, 0.5), np.full(n, 16.0))
        for label, scale in (("pairs in reach", 1.0), ("nothing in reach", 1e4)):
            numpy_search, compiled = time_search(x * scale, v, u, args, c * scale, r)
            print(f"N = {n:3d}, {label}: uav_pairs + near {numpy_search:7.1f} us; "
                  f"barrier_rows (its search and rows) {compiled:7.1f} us")


def time_search(x, v, u, args, c, r):
    """(uav_pairs + ObstacleIndex.near, barrier_rows) [us a call] at reach 12 m."""
    index = ObstacleIndex(c, r)
    return (best_of(lambda: (uav_pairs(x, 12.0), index.near(x, 12.0)), 300),
            best_of(lambda: cbf.barrier_rows(x, v, u, *args, c, r, np.zeros((3, 2)), 0.2,
                                             False, 2.0, 1.0, 0, 0, math.inf, 0.0), 300))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", default="case2,ring20")
    ap.add_argument("--states", help="an .npz of recorded states per scenario")
    ap.add_argument("--save", help="write the recorded states here")
    ap.add_argument("--search", action="store_true")
    args = ap.parse_args(argv)
    if args.search:
        search(np.random.default_rng(0))
        return
    stored = dict(np.load(args.states)) if args.states else {}
    for name in args.scenarios.split(","):
        sc = load_scenario(ROOT / "scenarios" / f"{name}.toml",
                           overrides=['controller.name="cbf"'])
        if f"{name}_x" not in stored:
            stored.update({f"{name}_{k}": a for k, a in record(sc).items()})
        f = cbf.make(sc).filter
        steps = list(zip(stored[f"{name}_x"], stored[f"{name}_v"], stored[f"{name}_u"]))
        states = [(SwarmState(x, v), u) for x, v, u in steps]
        f(*states[0][:1], 0.0, states[0][1])  # compiled (or loaded from numba's cache)
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for state, u in states:
                f(state, 0.0, u)
            best = min(best, (time.perf_counter() - t0) / len(states) * 1e6)
        print(f"{name}: {best:.1f} us per filter call ({len(states)} recorded steps)")
    if args.save:
        np.savez(args.save, **stored)


if __name__ == "__main__":
    main()
