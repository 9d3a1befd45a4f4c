"""The delay margin of the paper's consensus part, measured, set against the linear theory.

For ``case2`` and ``ring20`` the paper's law flies its formation in the regime of
docs/comms.md's linear model: the UAVs start at rest at their slots around the target,
each moved by a small seeded offset; no obstacles; the heading-rate and speed limits of
eq. (14) set far out of reach. Each run has a fixed message delay tau (``[comms]``, no
loss, a message every step). A run is unstable when its formation error grows: the
largest error over the last 10 s of the run exceeds the largest over [5, 15] s. The
measured margin lies between the largest stable delay and the smallest unstable one of
the scan; the theory's tau* (``testbed.core.delay.delay_margin``) is printed beside it,
with tau* - dt / 2 (the control step's zero-order hold, docs/comms.md).

    python benchmarks/delay_margin_measured.py [--delays 0.00:0.12:0.01] [--dt DT] [--json FILE]

A delay acts as a whole number of control steps (a message is used from the first step at
or after its arrival): the scan's resolution is dt.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np

from testbed import load_scenario, simulate
from testbed.core.delay import attraction_gains, delay_margin
from testbed.spec.model import Comms

DURATION = 40.0  # [s]
PERTURB = {"case2": 1.0, "ring20": 0.2}  # [m] sd of the start's offsets (ring20: its
# neighbours are 10.95 m apart, d_safe = 10 m: the collision term stays off)


def linear_regime(name: str, seed: int = 0, dt: float | None = None):
    """The scenario at rest at its slots (+ offsets), no obstacles, limits out of reach
    (and its control step dt [s] when given)."""
    sc = load_scenario(name)
    if dt is not None:
        sc = dataclasses.replace(sc, dt=dt)
    goal = np.asarray(sc.target.position)
    rng = np.random.default_rng(seed)
    start = goal + sc.offsets + rng.normal(0.0, PERTURB[name], size=sc.offsets.shape)
    uavs = tuple(dataclasses.replace(u, position=(float(p[0]), float(p[1])), velocity=(0.0, 0.0),
                                     max_turn_rate=1e4, max_speed=1e3)
                 for u, p in zip(sc.uavs, start))
    return dataclasses.replace(sc, uavs=uavs, obstacles=(), duration=DURATION, jitter=0.0)


def growth(sc, tau: float) -> float:
    """max formation error over the last 10 s / max over [5, 15] s, at delay tau [s]."""
    run = sc if tau == 0.0 else dataclasses.replace(sc, comms=Comms(delay_min=tau,
                                                                    delay_max=tau))
    res = simulate(run, keep_series=True, keep_trajectory=False)
    fe, t = res.series["formation_error"], res.series["time"]
    late = fe[t >= DURATION - 10.0]
    early = fe[(t >= 5.0) & (t <= 15.0)]
    if not res.summary["completed"]:
        return math.inf
    return float(np.nanmax(late) / np.nanmax(early))


def theory(sc) -> float:
    p = sc.protocol
    g = attraction_gains(sc.n_uavs, p.attraction, sc.formation.leader, k3=p.k3,
                         epsilon=p.epsilon)
    return delay_margin(sc.n_uavs, sc.topology.edges, k1=p.k1, kv=p.kv, attract=g)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--delays", default="0.00:0.12:0.01", help="start:stop:step [s]")
    ap.add_argument("--dt", type=float, help="the control step [s] (default: the scenario's)")
    ap.add_argument("--json", help="write the scan as JSON")
    args = ap.parse_args()
    a, b, c = (float(v) for v in args.delays.split(":"))
    delays = np.round(np.arange(a, b + c / 2, c), 6)
    out = {}
    for name in ("case2", "ring20"):
        sc = linear_regime(name, dt=args.dt)
        rows = [(float(tau), growth(sc, float(tau))) for tau in delays]
        stable = [tau for tau, g in rows if g < 1.0]
        unstable = [tau for tau, g in rows if g >= 1.0]
        star = theory(sc)
        out[name] = {"scan": rows, "largest_stable": max(stable, default=None),
                     "smallest_unstable": min(unstable, default=None), "tau_star": star,
                     "tau_star_sampled": star - sc.dt / 2}
        print(f"{name}: growth per delay: "
              + ", ".join(f"{tau:.3f}: {g:.3g}" for tau, g in rows))
        print(f"{name}: measured margin in ({out[name]['largest_stable']}, "
              f"{out[name]['smallest_unstable']}] s; theory tau* = {star:.4f} s, "
              f"tau* - dt/2 = {star - sc.dt / 2:.4f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
