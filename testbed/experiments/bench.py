"""``testbed bench``: cost per control step against the physics engine's own floor.

For each swarm size N a generated scenario (UAVs on a jittered grid spaced above d_safe,
a formation of the same shape, the grid's 4-neighbour topology, ~N/20 obstacles (at least
3) in grid cells between UAVs so the repulsion acts, a target far ahead) is timed in one
process, per control step, after a warm-up (an untimed run of the same size first: the
kernels, numpy's and Rerun's first calls paid there); each timed run is timed whole, from
its sample 0 to its return (a compiled chunk may run every step in one call, so no step
inside a run marks where a clock could start); each repeat is a round of the four
measurements back to back, a time is the median over rounds and a ratio the median over
rounds of that round's ratio (the load of a shared machine drifts between rounds, much
less within one):

- ``floor``: the bare engine on the same bodies: batch read, then substeps x (batch force
  write + Chipmunk's step, as the world drives them: from the compiled substep loop when
  numba is there); no control law (``World.floor_step``);
- ``full``: the complete step (protocol, limits, world, contact ledger and audit,
  metrics) with recording to a file, timed to the recording's close (its last flush);
- ``norecord``: the same without recording;
- ``comms`` (with ``--comms``): ``norecord`` with the links given (a ``[comms]`` table:
  delay, drop, rate, range): comms / norecord is what the links cost;
- ``naive``: the same complete step, recording to a file as ``full`` does, with the plain
  per-UAV Python-loop protocol of ``benchmarks/naive_protocol.py`` as the controller
  (N <= 1000; the tests check it gives the package's forces): naive / full is the cost
  of the protocol's implementation, everything else equal.

Each controller named (``controllers``: bundled names or CONTROLLER+FILTER, default the
paper's law alone) flies the same generated scenarios with its ``[controller]`` set, and
its rows add its own time per step and its filter's (``controller_us``, ``filter_us``: the
loop's clocks around their calls in the ``norecord`` run; None for the paper's law in its
fused step, where the law runs inside one compiled call with the rest of the step). The
naive baseline is the paper's law's: its rows only.
Ratios measured in one run are the result; absolute times depend on the machine's load.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import platform
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..spec.scenario import parse_scenario

NAIVE_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "naive_protocol.py"
SPACING = 14.0  # [m] grid spacing, above d_safe = 10 m


def bench_scenario_dict(n: int, steps: int, seed: int = 0, dt: float = 0.01) -> dict:
    """The benchmark scenario for N UAVs, in file format (plain data)."""
    rng = np.random.default_rng(seed)
    side = max(2, math.ceil(math.sqrt(n)))
    cells = np.array([(c % side, c // side) for c in range(n)], dtype=float)
    grid = cells * SPACING
    pos = grid + rng.uniform(-1.0, 1.0, size=grid.shape)
    offsets = grid - grid.mean(axis=0)
    index = {(int(a), int(b)): i for i, (a, b) in enumerate(cells)}
    edges = []
    for (a, b), i in index.items():
        for nb in ((a + 1, b), (a, b + 1)):
            if nb in index:
                edges.append([i, index[nb]])
    # obstacles in cell centres (between four UAVs): ~9.9 m from each, so inside d0
    m = max(3, n // 20)
    free = [(a, b) for a in range(side - 1) for b in range(side - 1)
            if (a + 1, b + 1) in index]
    pick = rng.choice(len(free), size=min(m, len(free)), replace=False)
    obstacles = [{"center": [(free[p][0] + 0.5) * SPACING, (free[p][1] + 0.5) * SPACING],
                  "radius": 2.0} for p in sorted(pick)]
    span = grid.max(axis=0)
    for j in range(m - len(obstacles)):  # small swarms: the rest ahead, on the way
        obstacles.append({"center": [float(span[0] + 30.0 + 20.0 * j),
                                     float(span[1] / 2 + (8.0 if j % 2 else -8.0))],
                          "radius": 2.0})
    return {
        "name": f"bench{n}", "duration": steps * dt, "dt": dt, "substeps": "auto", "seed": seed,
        "uav": {"radius": 0.5, "max_speed": 15.0, "max_turn_rate": 28.64788975654116},
        "uavs": [{"position": [float(x), float(y)], "velocity": [5.0, 0.0]} for x, y in pos],
        "formation": {"offsets": offsets.tolist()},
        "topology": {"edges": edges},
        "target": {"position": [float(span[0] + 500.0), float(span[1] / 2)]},
        "obstacles": obstacles,
        "protocol": {"k1": 7.6, "k2": 18.0, "k3": 2.0, "k4": 1.0},
    }


def load_naive():
    """The NaiveProtocol class from benchmarks/naive_protocol.py (None if not there)."""
    if not NAIVE_PATH.exists():
        return None
    spec = importlib.util.spec_from_file_location("testbed_naive_protocol", NAIVE_PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.NaiveProtocol


def _time_loop(scenario, recorder=None, **kw) -> tuple[float, dict]:
    """(seconds per control step of simulate(), its summary): from the report of sample 0
    (the set-up done, the recording's static scene flushed) to its return, over all
    n_steps steps: the recorder's closing flush (it holds the last steps' columns and waits
    for Rerun's writer) is part of the cost. Sample 0 is always reported on its own, before
    any compiled chunk, so the window holds every step whatever the chunks."""
    from ..loop.sim import simulate

    stamps: list[float] = []

    def stamp(k, total):
        if not stamps:
            if recorder is not None:
                recorder.flush()
            stamps.append(time.perf_counter())

    res = simulate(scenario, recorder=recorder, keep_trajectory=False, keep_series=False,
                   progress=stamp, progress_every=1, **kw)
    t_end = time.perf_counter()
    return (t_end - (stamps[0] if stamps else t_end)) / max(scenario.n_steps, 1), res.summary


def _warm_up(scenario, steps: int, tmp: str, naive_cls=None) -> None:
    """An untimed run of ``steps`` control steps (at least 2) of ``scenario`` (its size,
    its controller), recorded (and one of the naive controller): the first calls of a
    size, whatever they load, compile or allocate, are paid here, not in a timed run."""
    import dataclasses

    from ..io.record import RerunRecorder
    from ..loop.sim import simulate

    steps = max(steps, 2)
    sc = dataclasses.replace(scenario, duration=steps * scenario.dt)
    simulate(sc, recorder=RerunRecorder(Path(tmp) / f"warm{sc.n_uavs}.rrd"),
             keep_trajectory=False, keep_series=False)
    if naive_cls is not None:
        simulate(sc, controller=naive_cls(sc), keep_trajectory=False, keep_series=False)


def _time_floor(scenario, steps: int, warmup: int) -> float:
    from ..core.world import World

    w = World(scenario.positions0, scenario.velocities0, scenario.radii, scenario.masses,
              scenario.obstacle_centers, scenario.obstacle_radii)
    accel = np.zeros((scenario.n_uavs, 2))
    s = scenario.resolved_substeps
    for _ in range(warmup):
        w.floor_step(accel, scenario.dt, s)
    t0 = time.perf_counter()
    for _ in range(steps):
        w.floor_step(accel, scenario.dt, s)
    return (time.perf_counter() - t0) / steps


def machine() -> str:
    """The machine and the stack's versions (no host name). Versions come from the
    installed distributions, so this module imports neither pymunk nor rerun."""
    from importlib.metadata import version

    from ..loop.wiring import compiled_version

    kernels = f"numba {compiled_version()} (compiled step)"
    return (f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_implementation()} "
            f"{platform.python_version()}, pymunk {version('pymunk')}, "
            f"rerun-sdk {version('rerun-sdk')}, numpy {np.__version__}, {kernels}")


def _scenario(n: int, steps: int, controller: str = "paper"):
    """The bench scenario of n UAVs over ``steps`` control steps, flying ``controller``
    (a bundled name or CONTROLLER+FILTER, :func:`testbed.experiments.compare.controller_spec`)."""
    from .compare import with_controller

    sc = parse_scenario(bench_scenario_dict(n, steps), source=f"<bench {n}>",
                        limits=_big_limits())
    return sc if controller == "paper" else with_controller(sc, controller)


def _median(rounds: list[dict], key: str):
    """The median over rounds of ``key`` (None when a round has none)."""
    vals = [r.get(key) for r in rounds]
    return None if not vals or None in vals else statistics.median(vals)


def with_links(sc, comms: dict):
    """``sc`` with the links of ``comms`` (keys delay [s], drop, rate [Hz], range [m] as in
    a scenario's [comms] table; a Bernoulli drop)."""
    import dataclasses

    from ..spec.model import Comms, Drop

    delay = float(comms.get("delay", 0.0))
    return dataclasses.replace(sc, comms=Comms(
        delay_min=delay, delay_max=delay, drop=Drop(p=float(comms.get("drop", 0.0))),
        rate=float(comms.get("rate", math.inf)), range=float(comms.get("range", math.inf))))


def _rounds(sc, naive_sc, naive_cls, repeats: int, k: int, warmup: int, tmp: str,
            comms_sc=None) -> list:
    """``repeats`` rounds of floor, full, norecord (and comms, naive) back to back, in us
    per control step; the controller's and the filter's own time per step from the
    norecord run's summary (None where the loop did not measure them: the fused step).
    comms_sc: the same scenario with links, timed as norecord is (``comms_us``)."""
    from ..io.record import RerunRecorder

    rounds = []
    for _ in range(repeats):
        rnd = {"floor_us": _time_floor(sc, k, warmup) * 1e6}
        rec = RerunRecorder(Path(tmp) / f"bench{sc.n_uavs}.rrd")
        rnd["full_us"] = _time_loop(sc, recorder=rec)[0] * 1e6
        per_step, summary = _time_loop(sc)
        rnd["norecord_us"] = per_step * 1e6
        if comms_sc is not None:
            rnd["comms_us"] = _time_loop(comms_sc)[0] * 1e6
        for key, name in (("controller_us", "controller_time_per_step"),
                          ("filter_us", "filter_time_per_step")):
            v = summary.get(name)
            rnd[key] = None if v is None else v * 1e6
        if naive_sc is not None:
            rec = RerunRecorder(Path(tmp) / f"naive{sc.n_uavs}.rrd")
            rnd["naive_us"] = _time_loop(naive_sc, recorder=rec,
                                         controller=naive_cls(naive_sc))[0] * 1e6
        rounds.append(rnd)
    return rounds


def _row(controller: str, sc, rounds: list, prev) -> dict:
    """A table row from a size's rounds: times the rounds' medians, ratios the medians
    of each round's ratio (both under one load)."""
    n, full = sc.n_uavs, _median(rounds, "full_us") / 1e6
    naive = _median(rounds, "naive_us")
    return {
        "controller": controller, "n": n, "substeps": sc.resolved_substeps,
        "obstacles": len(sc.obstacles),
        **{key: _median(rounds, key) for key in ("floor_us", "full_us", "norecord_us",
                                                 "controller_us", "filter_us", "naive_us")},
        "full_over_floor": statistics.median(r["full_us"] / r["floor_us"] for r in rounds),
        "naive_over_full": (None if naive is None else
                            statistics.median(r["naive_us"] / r["full_us"] for r in rounds)),
        "comms_us": _median(rounds, "comms_us"),
        "comms_over_norecord": (None if "comms_us" not in rounds[0] else statistics.median(
            r["comms_us"] / r["norecord_us"] for r in rounds)),
        "agent_steps_per_s": n / full,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "scaling_exponent": (math.log(full / prev[1]) / math.log(n / prev[0])) if prev else None,
        "rounds": rounds,
    }


def run_bench(sizes, *, steps=None, repeats=3, warmup=20, naive_max=1000, out=print,
              controllers=("paper",), comms: dict | None = None) -> dict:
    """Time every controller at every size; returns the JSON document (see module
    docstring). The naive baseline is the paper's law's: its rows only. comms: also time
    each norecord run with these links (:func:`with_links`)."""
    naive_cls = load_naive()
    results = []
    tmp = tempfile.mkdtemp(prefix="testbed-bench-")
    for controller in controllers:
        prev = None
        for n in sizes:
            # 1,000 steps: the recorder's periodic flushes (every ~220 steps at N = 1,000,
            # by bytes) fall inside the window, as in any real run; over fewer steps the
            # whole recording is paid at the close, after the run, with nothing to overlap
            k = steps or (1000 if n <= 1000 else 100)
            sc = _scenario(n, k, controller)
            naive_sc = None
            if naive_cls is not None and n <= naive_max and controller == "paper":
                # as many steps as full where affordable (~1 s a round), so that the
                # recording's fixed cost (its set-up and close, ~10-20 ms) weighs the same
                kn = max(3, min(k, int(5e5 / n ** 1.5)))
                naive_sc = _scenario(n, kn + 2)
            comms_sc = None if comms is None else with_links(sc, comms)
            _warm_up(sc, warmup, tmp, naive_cls if naive_sc is not None else None)
            if comms_sc is not None:
                _warm_up(comms_sc, warmup, tmp)
            row = _row(controller, sc, _rounds(sc, naive_sc, naive_cls, repeats, k, warmup,
                                               tmp, comms_sc), prev)
            prev = (n, row["full_us"] / 1e6)
            results.append(row)
            out(_row_text(row))
    for f in Path(tmp).glob("*.rrd"):
        f.unlink()
    os.rmdir(tmp)
    return {"machine": machine(), "results": results}


# where the time goes: cProfile's own time grouped by the part of the step it belongs to
# (matched on the function's file, first match wins)
PROFILE_GROUPS = (
    ("compiled kernels", ("testbed/fast/",)),
    ("protocol", ("testbed/control/",)),
    ("neighbour lists", ("testbed/core/spatial.py",)),
    ("limits", ("testbed/core/limits.py",)),
    ("world + audit", ("testbed/core/world.py",)),
    ("engine (pymunk)", ("pymunk",)),
    ("metrics", ("testbed/core/metrics.py",)),
    ("recording", ("testbed/io/record.py", "rerun")),
    ("loop (sim)", ("testbed/loop/",)),
    ("array helpers", ("testbed/core/arrays.py",)),
)


def _group_of(filename: str, name: str) -> str:
    path = filename.replace(os.sep, "/")
    for group, keys in PROFILE_GROUPS:
        if any(k in path or k in name for k in keys):
            return group
    if "scipy" in path or "scipy" in name:
        return "scipy"
    if "numpy" in path or "numpy" in name or "ufunc" in name or "ndarray" in name:
        return "numpy (called directly)"
    return "other"


def profile_size(n: int, steps: int = 300, top: int = 12, warmup: int = 20) -> dict:
    """cProfile of the full step (recording on) for the bench scenario of size n: the
    control steps after ``warmup`` (at least ``steps``; the count profiled is returned),
    and the recording's close (set-up is left out). Own time per part of the step, and the ``top`` functions by own time. The
    profiler's overhead inflates small calls, so the shares are indicative; the table's
    times are not profiled."""
    import cProfile
    import pstats

    from ..io.record import RerunRecorder
    from ..loop.sim import STAGES, simulate, simulate_timed

    # a chunk's steps (fast.stepper.FusedStep.chunk) are reported together, at its end: room for
    # one past the warm-up, so that at least ``steps`` steps are profiled
    sc = parse_scenario(bench_scenario_dict(n, steps + warmup + 256), source=f"<bench {n}>",
                        limits=_big_limits())
    tmp = tempfile.mkdtemp(prefix="testbed-profile-")
    rrd = Path(tmp) / "profile.rrd"
    # unprofiled: wall time per part of the step, over the whole run (set-up excluded)
    times: dict[str, float] = {}
    res = simulate_timed(sc, times, RerunRecorder(rrd), keep_trajectory=False,
                         keep_series=False)
    k = res.summary["steps"] + 1  # samples observed
    stages = {stage: times.get(stage, 0.0) / k * 1e6 for stage in STAGES}
    floor = _time_floor(sc, min(steps, 200), warmup) * 1e6
    rrd.unlink(missing_ok=True)
    prof = cProfile.Profile()

    started = []

    def start(k, total):  # from the end of step `warmup` on (or the first step reported
        if k >= warmup and not started:  # after it: a chunk's), to the recording's close
            started.append(k)
            prof.enable()

    simulate(sc, keep_trajectory=False, keep_series=False, recorder=RerunRecorder(rrd),
             progress=start, progress_every=1)
    prof.disable()
    steps = sc.n_steps - (started[0] if started else 0)  # the steps profiled
    rrd.unlink(missing_ok=True)
    os.rmdir(tmp)
    stats = pstats.Stats(prof).stats  # (file, line, name) -> (cc, nc, tottime, cumtime, callers)
    total = sum(v[2] for v in stats.values()) or 1.0
    groups: dict[str, float] = {}
    rows_ = []
    for (filename, line, name), (_, ncalls, tottime, _, _) in stats.items():
        g = _group_of(filename, name)
        groups[g] = groups.get(g, 0.0) + tottime
        where = f"{Path(filename).name}:{line}" if line else "~"
        rows_.append((tottime, ncalls, f"{where}({name})"))
    rows_.sort(reverse=True)
    return {
        "n": n, "steps": steps, "stages_us": stages, "floor_us": floor,
        "profiled_us_per_step": total / steps * 1e6,
        "groups": {g: t / total for g, t in sorted(groups.items(), key=lambda kv: -kv[1])},
        "top": [{"function": f, "calls_per_step": c / steps, "share": t / total}
                for t, c, f in rows_[:top]],
    }


def _profile_text(p: dict) -> str:
    lines = [f"stages N={p['n']} (wall time per control step, not profiled, the parts run one "
             f"by one, not as the compiled step; the engine's floor is {p['floor_us']:.1f} us "
             f"of 'world'):"]
    lines += [f"  {stage:<26} {us:9.1f} us" for stage, us in p["stages_us"].items()]
    lines.append(f"profile N={p['n']} ({p['steps']} steps, {p['profiled_us_per_step']:.0f} us "
                 f"per step under cProfile), own time by part of the step:")
    lines += [f"  {g:<26} {share:6.1%}" for g, share in p["groups"].items()]
    lines.append("  top functions by own time:")
    lines += [f"  {t['share']:6.1%} {t['calls_per_step']:7.1f}/step  {t['function']}"
              for t in p["top"]]
    return "\n".join(lines)


def _big_limits():
    from ..spec.model import Limits

    return Limits(max_uavs=1_000_000)


HEADER = (f"{'controller':<10} {'N':>6} {'S':>2} {'floor us':>9} {'full us':>9} "
          f"{'norec us':>9} {'ctrl us':>9} {'filter us':>9} {'naive us':>10} "
          f"{'full/floor':>10} {'naive/full':>10} {'agent-steps/s':>13} {'exp':>5} "
          f"{'rss MB':>7} {'comms/norec':>7}")


def _row_text(r: dict) -> str:
    def f(v, spec):
        return format(v, spec) if v is not None else format("-", spec.split(".")[0].rstrip("f"))

    return (f"{r['controller']:<10} {r['n']:>6} {r['substeps']:>2} {r['floor_us']:>9.1f} "
            f"{r['full_us']:>9.1f} {r['norecord_us']:>9.1f} {f(r['controller_us'], '>9.1f')} "
            f"{f(r['filter_us'], '>9.1f')} {f(r['naive_us'], '>10.0f')} "
            f"{r['full_over_floor']:>10.2f} {f(r['naive_over_full'], '>10.1f')} "
            f"{r['agent_steps_per_s']:>13.0f} {f(r['scaling_exponent'], '>5.2f')} "
            f"{r['peak_rss_mb']:>7.0f} {f(r['comms_over_norecord'], '>7.2f')}")


def main_bench(args) -> int:
    if args.quick:
        sizes, steps, repeats, warmup = [5, 100], 40, 1, 5
    else:
        sizes, steps, repeats, warmup = args.n, args.steps, args.repeats, 20
    print(HEADER)
    doc = run_bench(sizes, steps=steps, repeats=repeats, warmup=warmup,
                    controllers=args.controllers, comms=args.comms)
    print(f"machine: {doc['machine']}")
    if args.profile:
        doc["profiles"] = []
        for n in args.profile:
            prof = profile_size(n, steps=40 if args.quick else 300)
            doc["profiles"].append(prof)
            print(_profile_text(prof))
    if args.json:  # checked before the timing (testbed.cli.bench); OutputError: exit 1
        from ..io.rundir import atomic_write

        atomic_write(Path(args.json), (json.dumps(doc, indent=1) + "\n").encode(),
                     where=f"--json {args.json}")
    sys.stdout.flush()
    return 0
