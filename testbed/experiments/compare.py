"""Controllers side by side: every controller on every scenario and seed, the same physics
and the same contact audit, with statistics that say how sure each difference is.

``compare(scenarios, controllers, seeds)`` flies each (scenario, controller, seed) as a
task on the parallel executor of :mod:`testbed.experiments.sweep` (through :func:`run_tasks`, the one
place that knows the executor), and :func:`statistics` turns the summaries into:

- per scenario and controller: success rate (:func:`testbed.core.verdict.success`: the
  run completed, no contact of any kind, every UAV at its slot at the end, none trapped)
  with its Wilson 95 % score interval; contact episodes per run; min separation and min
  clearance (min / median over seeds); arrival time (median, IQR, over the runs that
  arrived); final formation error; control effort (mean |a| of the applied acceleration
  over the run); the controller's and the filter's own compute time per control step
  (measured around their calls only);
- per scenario and pair of controllers, paired on the same seeds: wins / losses / ties for
  success, min separation, arrival time and control effort, with scipy's exact sign test
  (binomial, ties dropped) and, for the continuous ones, the Wilcoxon signed-rank test.

A controller name is one of the bundled controllers, or ``CONTROLLER+FILTER`` (e.g.
``paper+cbf``) for a controller followed by a safety filter. Pure Python + numpy + scipy;
the figures are :mod:`testbed.io.plots`'s, the replay :mod:`testbed.io.record`'s.
"""

from __future__ import annotations

import dataclasses
import math
import statistics as stats
import time

import numpy as np

from ..core.verdict import success

# summary keys that are wall-clock measurements: left out of the paired comparison and of
# the determinism check
TIMING = ("wall_time", "setup_time", "realtime_factor", "realtime_factor_wall", "controller_time_per_step",
          "filter_time_per_step")
# paired metrics: (key in the run record, True if larger is better)
PAIRED = (("success", True), ("min_separation", True), ("min_clearance", True),
          ("arrival_time", False), ("control_effort", False))
Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


# ----------------------------------------------------------------------------- stats
def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson's score interval for a binomial proportion (E. B. Wilson, JASA 22, 1927):
    centre (k + z^2/2) / (n + z^2), half-width z sqrt(k (n - k) / n + z^2 / 4) / (n + z^2).
    (nan, nan) for n = 0."""
    if n == 0:
        return (math.nan, math.nan)
    k = successes
    denom = n + z * z
    centre = (k + 0.5 * z * z) / denom
    half = z * math.sqrt(k * (n - k) / n + 0.25 * z * z) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def reached(summary: dict) -> bool | None:
    """Every UAV at its slot at the end (``slots_reached``, which compare adds), else the
    summary's ``goal_reached``."""
    v = summary.get("slots_reached")
    return summary.get("goal_reached") if v is None else v


def succeeded(summary: dict) -> bool:
    """The run's success, by the one definition (:func:`testbed.core.verdict.success`:
    completed, no contact of any kind, goal reached, no UAV trapped)."""
    return success(summary)


def arrival_time(summary: dict) -> float | None:
    """From when every UAV stayed at its slot (``slots_time``), else the summary's
    ``all_arrived_time`` or ``goal_time``; None for runs that did not end there."""
    if reached(summary) is not True:
        return None
    for key in ("slots_time", "all_arrived_time", "goal_time"):
        v = summary.get(key)
        if v is not None:
            return float(v)
    return None


def record(summary: dict) -> dict:
    """The quantities compared, from one run's summary."""
    c = summary.get("contacts", {})
    return {
        "success": succeeded(summary),
        "contact_episodes": int(c.get("uav_uav", 0)) + int(c.get("uav_obstacle", 0)),
        "min_separation": summary.get("min_separation"),
        "min_clearance": summary.get("min_clearance"),
        "arrival_time": arrival_time(summary),
        "formation_error_final": summary.get("formation_error_final"),
        "control_effort": summary.get("control_effort"),
        "controller_time_per_step": summary.get("controller_time_per_step"),
        "filter_time_per_step": summary.get("filter_time_per_step"),
        "filter_infeasible_steps": summary.get("filter_infeasible_steps"),
    }


def _finite(values) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def _spread(values) -> dict:
    v = _finite(values)
    if not v:
        return {"n": 0, "min": None, "median": None, "max": None, "q1": None, "q3": None,
                "mean": None}
    q1, q3 = (np.percentile(v, [25, 75]).tolist())
    return {"n": len(v), "min": min(v), "median": stats.median(v), "max": max(v),
            "q1": q1, "q3": q3, "mean": stats.fmean(v)}


def group_stats(records: list[dict]) -> dict:
    """The per-(scenario, controller) statistics of its runs' records."""
    n = len(records)
    k = sum(1 for r in records if r["success"])
    lo, hi = wilson(k, n)
    out = {
        "runs": n,
        "success": {"k": k, "n": n, "rate": k / n if n else None, "wilson95": [lo, hi]},
    }
    for key in ("contact_episodes", "min_separation", "min_clearance", "arrival_time",
                "formation_error_final", "control_effort", "controller_time_per_step",
                "filter_time_per_step", "filter_infeasible_steps"):
        out[key] = _spread(r[key] for r in records)
    return out


def paired(a: list[dict], b: list[dict]) -> dict:
    """a against b on the same seeds (lists in seed order): per metric, wins / losses /
    ties of a, the exact sign test's two-sided p (ties dropped) and, for continuous
    metrics, the Wilcoxon signed-rank test's (zero differences dropped; None when every
    difference is zero). A run without a value (e.g. no arrival) loses to one with it."""
    from scipy.stats import binomtest, wilcoxon

    out = {}
    for key, larger_better in PAIRED:
        wins = losses = ties = 0
        diffs = []
        for ra, rb in zip(a, b):
            va, vb = ra[key], rb[key]
            if key == "success":
                va, vb = float(va), float(vb)
            if va is None and vb is None:
                ties += 1
                continue
            if va is None or vb is None:
                better_a = vb is None
            else:
                d = (float(va) - float(vb)) * (1.0 if larger_better else -1.0)
                if key != "success":
                    diffs.append(d)
                if d == 0.0:
                    ties += 1
                    continue
                better_a = d > 0.0
            if better_a:
                wins += 1
            else:
                losses += 1
        sign_p = binomtest(wins, wins + losses, 0.5).pvalue if wins + losses else None
        wil_p = None
        if key != "success" and any(d != 0.0 for d in diffs):
            wil_p = float(wilcoxon(diffs, zero_method="wilcox").pvalue)
        out[key] = {"wins": wins, "losses": losses, "ties": ties,
                    "sign_test_p": None if sign_p is None else float(sign_p),
                    "wilcoxon_p": wil_p}
    return out


def statistics(runs: dict) -> tuple[dict, dict]:
    """(per scenario -> controller -> :func:`group_stats`, per scenario -> "a vs b" ->
    :func:`paired`) of ``runs``: scenario -> controller -> summaries in seed order."""
    per, pairs = {}, {}
    for scen, by_ctrl in runs.items():
        recs = {c: [record(s) for s in summaries] for c, summaries in by_ctrl.items()}
        per[scen] = {c: group_stats(r) for c, r in recs.items()}
        names = list(recs)
        pairs[scen] = {f"{a} vs {b}": paired(recs[a], recs[b])
                       for i, a in enumerate(names) for b in names[i + 1:]}
    return per, pairs


# ----------------------------------------------------------------------------- runs
def controller_spec(name: str) -> tuple[str, str]:
    """``"paper"`` -> ("paper", "none"); ``"paper+cbf"`` -> ("paper", "cbf")."""
    ctrl, _, filt = name.partition("+")
    return ctrl.strip(), (filt.strip() or "none")


def with_controller(scenario, name: str, seed: int | None = None):
    """``scenario`` flying the controller ``name`` (see :func:`controller_spec`), its
    [controller] params kept when the name is the one the file chose, else none."""
    ctrl, filt = controller_spec(name)
    spec = scenario.controller
    params = dict(spec.params) if ctrl == spec.name else {}
    fparams = dict(spec.filter_params) if filt == spec.filter else {}
    spec = dataclasses.replace(spec, name=ctrl, filter=filt, params=params,
                               filter_params=fparams)
    sc = dataclasses.replace(scenario, controller=spec)
    return sc if seed is None else dataclasses.replace(sc, seed=int(seed))


def run_one(scenario, seed: int, keep_trajectory: bool = False, timed: bool = True) -> dict:
    """Fly one (scenario with its controller, seed): the summary with ``control_effort``
    (mean over samples and UAVs of |zeta_{k+1} - zeta_k| / dt, the acceleration the
    physics applied). timed: the controller is built here and handed to the loop, so that
    even the paper's law takes the plain step, whose calls are timed (its fused step gives
    the same values); else the paper's law takes its fused step, untimed.
    ``controller_time_per_step`` and ``filter_time_per_step`` [s] are the loop's (a
    ``cbf`` or ``orca`` controller's time holds its own filter's, which it reports as
    ``filter_time_per_step``). keep_trajectory: the result is {"summary", "trajectory"
    (positions (K+1, N, 2)), "series" (the metrics' series)}."""
    from ..control.registry import CONTROLLERS, FILTERS
    from ..loop.wiring import make_controller
    from ..loop.sim import simulate

    sc = dataclasses.replace(scenario, seed=int(seed))
    own = timed or not sc.controller.is_paper
    # a bundled controller, built here, is called as it is (a plug-in's under the watchdog)
    trusted = own and sc.controller.name in CONTROLLERS and sc.controller.filter in FILTERS
    result = simulate(sc, controller=make_controller(sc) if own else None,
                      keep_trajectory=True, keep_series=keep_trajectory,
                      **({"step_timeout": None} if trusted else {}))
    s = dict(result.summary)
    if not own:  # the fused step: the loop timed only the steps it ran plainly
        s["controller_time_per_step"] = None
    s.update(slot_arrival(sc, result.positions))
    vel = result.velocities
    if vel is not None and len(vel) > 1:
        acc = np.sqrt(((np.diff(vel, axis=0) / sc.dt) ** 2).sum(axis=2))
        s["control_effort"] = float(acc.mean())
    else:
        s["control_effort"] = None
    if keep_trajectory:
        s = {"summary": s, "trajectory": result.positions, "series": result.series}
    return s


def slot_arrival(scenario, positions) -> dict:
    """``slots_reached``: every UAV within the target's tolerance of its goal (the target
    plus its slot offset; the target itself for attraction = "common") at the end;
    ``slots_time`` [s]: the first sample from which that holds to the end (None if never).
    Both None without a target. (The summary's ``goal_reached`` may be the formation
    centre's: a swarm deadlocked around the target can have its centre on it.)"""
    from ..control.paper import slot_goals

    if scenario.target is None or positions is None or not len(positions):
        return {"slots_reached": None, "slots_time": None}
    goals = slot_goals(scenario.target.position, scenario.offsets,
                       scenario.protocol.attraction)
    within = (np.sqrt(((positions - goals[None]) ** 2).sum(axis=2))
              <= scenario.target.tolerance).all(axis=1)
    if not within[-1]:
        return {"slots_reached": False, "slots_time": None}
    out = np.flatnonzero(~within)
    k = int(out[-1]) + 1 if len(out) else 0
    return {"slots_reached": True, "slots_time": k * scenario.dt}


def _task(args):
    scenario, seed, keep, timed = args
    return run_one(scenario, seed, keep, timed)


def run_tasks(tasks: list[tuple], jobs: int | None = None) -> list:
    """Each task (scenario, seed, keep_trajectory, timed) flown by :func:`run_one`, in order, on
    a process pool of ``jobs`` workers (None: one per core; 1: in this process)."""
    import os
    from concurrent.futures import ProcessPoolExecutor

    jobs = jobs or min(len(tasks), os.cpu_count() or 1)
    if jobs <= 1 or len(tasks) <= 1:
        return [_task(t) for t in tasks]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(_task, tasks, chunksize=1))


def compare(scenarios: dict, controllers: list[str], seeds: list[int],
            jobs: int | None = None, first_runs: bool = True, timed: bool = True) -> dict:
    """Every controller on every scenario (name -> Scenario) and seed. Returns {"runs":
    scenario -> controller -> summaries in seed order, "stats", "paired", "first":
    scenario -> controller -> the first seed's {"summary", "trajectory", "series"} (when
    first_runs), "wall_time"}. timed: see :func:`run_one`."""
    t0 = time.perf_counter()
    tasks, keys = [], []
    for sname, sc in scenarios.items():
        for c in controllers:
            base = with_controller(sc, c)
            for j, seed in enumerate(seeds):
                tasks.append((base, seed, first_runs and j == 0, timed))
                keys.append((sname, c, j))
    results = run_tasks(tasks, jobs)
    runs = {s: {c: [None] * len(seeds) for c in controllers} for s in scenarios}
    first: dict = {s: {} for s in scenarios}
    for (sname, c, j), res in zip(keys, results):
        if isinstance(res, dict) and "trajectory" in res:
            first[sname][c] = res
            res = res["summary"]
        runs[sname][c][j] = res
    per, pairs = statistics(runs)
    return {"runs": runs, "stats": per, "paired": pairs, "first": first,
            "wall_time": time.perf_counter() - t0}


def deterministic(runs: dict) -> dict:
    """``runs`` without the wall-clock keys (what two identical comparisons share)."""
    return {s: {c: [{k: v for k, v in r.items() if k not in TIMING} for r in rs]
                for c, rs in by.items()} for s, by in runs.items()}


# ----------------------------------------------------------------------------- table
def _num(v, fmt="{:.3g}") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


INFEASIBLE_NOTE = ("infeas: the most control steps of a run on which the controller's safety "
                   "program was infeasible (cbf: its QP, solved with slack; orca: its velocity "
                   "LP, solved by the 3-D program); - for a controller without one")


def table(per: dict, markdown: bool = False) -> str:
    """A table, one row per scenario and controller: aligned plain text, or markdown. The
    ``infeas`` column shows a count only for a controller or filter that keeps one
    (``filter_infeasible_steps`` in its runs' summaries), and a note under the table says
    what it counts when any does."""
    head = ("scenario", "controller", "success [95% CI]", "contacts/run", "min sep",
            "min clear", "arrival [IQR] s", "effort", "ctrl ms", "filter ms", "infeas")
    rows = [head]
    for scen, by in per.items():
        for c, g in by.items():
            s = g["success"]
            lo, hi = s["wilson95"]
            arr = g["arrival_time"]
            rows.append((
                scen, c,
                f"{s['k']}/{s['n']} [{_num(lo, '{:.2f}')}, {_num(hi, '{:.2f}')}]",
                _num(g["contact_episodes"]["mean"], "{:.2f}"),
                _num(g["min_separation"]["min"]),
                _num(g["min_clearance"]["min"]),
                (f"{_num(arr['median'], '{:.1f}')} [{_num(arr['q1'], '{:.1f}')}, "
                 f"{_num(arr['q3'], '{:.1f}')}]" if arr["n"] else "-"),
                _num(g["control_effort"]["median"]),
                _num(None if g["controller_time_per_step"]["median"] is None
                     else 1e3 * g["controller_time_per_step"]["median"]),
                _num(None if g["filter_time_per_step"]["median"] is None
                     else 1e3 * g["filter_time_per_step"]["median"]),
                _num(g["filter_infeasible_steps"]["max"], "{:.0f}"),
            ))
    counted = any(g["filter_infeasible_steps"]["n"] for by in per.values() for g in by.values())
    note = [f"\n{INFEASIBLE_NOTE}"] if counted else []
    if markdown:
        lines = ["| " + " | ".join(r) + " |" for r in rows]
        lines.insert(1, "|" + " --- |" * len(head))
        return "\n".join(lines + note)
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    return "\n".join(["  ".join(f"{v:<{w}}" for v, w in zip(r, widths)).rstrip()
                      for r in rows] + note)
