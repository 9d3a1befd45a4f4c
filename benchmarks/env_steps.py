"""Steps per second of the PettingZoo environment (testbed.env) against `testbed run`.

    python benchmarks/env_steps.py [--n 5,100] [--steps 2000] [--json OUT.json]

N = 5 is the bundled case2; other sizes are the bench's swarm (``testbed bench``'s
scenario for N UAVs, obstacles among them). Each size, in one process, back to back:
- ``env``: the wall time of ``env.step(actions)`` alone (clip_actions=False), the actions
  being the paper protocol's for the env's state (the controller's time is not counted);
- ``env+paper``: the same loop with the controller's time counted (a flight of the paper's
  law through the env);
- ``env random``: ``env.step`` with actions drawn from the action boxes beforehand;
- ``run plain`` / ``run``: ``simulate`` without a recorder through the plain loop
  (compiled=False) and as ``testbed run`` flies it (the fused compiled step), from the same
  start, for the ratio.
Medians of ``--repeats`` rounds, after a warm-up of 50 steps.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from testbed.experiments.bench import bench_scenario_dict, machine  # noqa: E402
from testbed.fast import make_controller  # noqa: E402
from testbed.env import parallel_env, resolve  # noqa: E402
from testbed.spec.model import Limits  # noqa: E402
from testbed.spec.scenario import parse_scenario  # noqa: E402
from testbed.loop.sim import simulate  # noqa: E402

WARMUP = 50


def scenario(n: int, steps: int):
    if n == 5:
        return resolve("case2", [f"duration={steps * 0.01}"])
    return parse_scenario(bench_scenario_dict(n, steps), limits=Limits(max_uavs=max(n, 1000)))


def env_rate(sc, mode: str) -> float:
    env = parallel_env(sc, clip_actions=False)
    env.reset()
    agents = env.possible_agents
    ctrl = make_controller(sc)
    rng = np.random.default_rng(0)
    if mode == "random":
        draws = rng.uniform(-1.0, 1.0, size=(sc.n_steps, sc.n_uavs, 2)) * env.bounds[:, None]
    clock = time.perf_counter
    spent, k, t_start = 0.0, 0, None
    while env.agents:
        if k == WARMUP:
            spent, t_start = 0.0, clock()
        t0 = clock()
        if mode == "random":
            u = draws[k]
        else:
            u = ctrl(env.swarm_state, env.time).u
        acts = {a: u[i] for i, a in enumerate(agents)}
        t1 = clock()
        env.step(acts)
        spent += clock() - (t0 if mode == "paper+ctrl" else t1)
        k += 1
    timed = k - WARMUP
    return timed / spent if mode != "paper+ctrl" else timed / (clock() - t_start)


def run_rate(sc, compiled) -> float:
    stamps = []

    def stamp(k, total):
        if k >= WARMUP and not stamps:
            stamps.append((k, time.perf_counter()))

    simulate(sc, keep_trajectory=False, keep_series=False, progress=stamp, progress_every=1,
             compiled=compiled)
    end = time.perf_counter()
    k0, t0 = stamps[0]
    return (sc.n_steps - k0) / (end - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", default="5,100")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    rows = []
    print(machine())
    print(f"{'N':>5} {'env':>9} {'env+paper':>10} {'env random':>11} {'run plain':>10} "
          f"{'run':>9}   steps/s (median of {args.repeats}); env / run plain")
    for n in (int(v) for v in args.n.split(",")):
        sc = scenario(n, args.steps)
        env_rate(sc, "paper")  # warm: the compiled kernels loaded
        run_rate(sc, None)
        r = {k: [] for k in ("env", "env+paper", "env random", "run plain", "run")}
        for _ in range(args.repeats):
            r["env"].append(env_rate(sc, "paper"))
            r["env+paper"].append(env_rate(sc, "paper+ctrl"))
            r["env random"].append(env_rate(sc, "random"))
            r["run plain"].append(run_rate(sc, False))
            r["run"].append(run_rate(sc, None))
        med = {k: statistics.median(v) for k, v in r.items()}
        rows.append({"n": n, "steps": args.steps, "substeps": sc.resolved_substeps, **med})
        print(f"{n:>5} {med['env']:>9.0f} {med['env+paper']:>10.0f} {med['env random']:>11.0f} "
              f"{med['run plain']:>10.0f} {med['run']:>9.0f}   "
              f"{med['env'] / med['run plain']:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
