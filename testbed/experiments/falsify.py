"""An adversarial search for the scenario that breaks a protocol (``testbed falsify``).

The search box: ``--vary KEY=±DELTA`` moves each number at KEY (``*`` matches every entry
of an array, a vector is one dimension per component) by at most DELTA from the scenario's
value. In the unit box x in [-1, 1]^d a scenario is ``nominal + DELTA * x``. CMA-ES (the
maintained ``cma`` package, the only importer) minimises the objective, a summary key
(``--minimize min_separation``, or ``--maximize KEY``: its negative), one generation at a
time, each generation's runs batched on an executor
(:func:`testbed.experiments.executors.run_many`);
``method="random"`` draws the same number of points uniformly from the box instead (the
baseline). A point whose scenario is invalid (a UAV moved into another at t = 0) or whose
run failed or has no value for the key is given a penalty (the worst value seen so far
plus the box's range of values, or 1e6) and is never the worst scenario found.

Deterministic for a seed: the points of a generation are fixed before any runs, and its
results are told to CMA-ES in the order they were asked, whatever order they finish in.
Outputs: ``worst.toml`` (the worst scenario found, a valid scenario file), ``worst/`` (its
run: run.rrd, summary.json, ...), ``history.json`` (best per generation), every
evaluation's row in ``results.jsonl`` / ``results.parquet``, ``study.json``, and
``report.html`` (written by the CLI).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..spec import scenario as _sc
from .executors import Executor, TaskFailed, run_many
from ..spec.checks import Problem, BadValue
from ..spec.model import Scenario
from ..spec.scenario import ScenarioError
from ..spec.study import RunSpec, _expand, scenario_controller
from ..io.results import RESULTS_PARQUET, STUDY_JSON, ResultStore, write_parquet
from ..io.rundir import atomic_write
from .sweep import error_row, run_task

__all__ = ["Dimension", "Search", "parse_vary", "build_search", "falsify", "scenario_toml",
           "summary_keys"]

PENALTY = 1e6


@dataclass(frozen=True)
class Dimension:
    """One coordinate of the box: the dotted key (``uavs.1.position.0``), its nominal value
    and the largest move DELTA."""

    key: str
    nominal: float
    delta: float


def parse_vary(text: str) -> tuple[str, float]:
    """``KEY=±DELTA`` (also ``KEY=+-DELTA`` or ``KEY=DELTA``) -> (KEY, DELTA)."""
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    raw = re.sub(r"^(±|\+-|\+/-)", "", raw).strip()
    try:
        delta = float(raw)
    except ValueError:
        delta = math.nan
    if not sep or not key or not math.isfinite(delta) or delta <= 0:
        raise ValueError(f"--vary {text}: expected KEY=±DELTA with DELTA > 0, "
                         "e.g. uavs.*.position=±3")
    return key, delta


@dataclass(frozen=True)
class Search:
    """A validated search: the nominal scenario (file form), its box, the objective."""

    source: str
    base: dict
    dims: tuple[Dimension, ...]
    objective: str
    sense: str  # "min" | "max"
    controller: str

    def values(self, x) -> dict[str, float]:
        return {d.key: d.nominal + d.delta * float(xi) for d, xi in zip(self.dims, x)}

    def scenario(self, x) -> Scenario:
        """The scenario at unit-box point x (ScenarioError if it is invalid)."""
        data = self.base
        for key, v in self.values(x).items():
            data = _sc.set_in(data, key.split("."), v, [])
        return _sc.parse_scenario(data, source=self.source)


def build_search(scenario: Scenario, vary: list[tuple[str, float]], objective: str,
                 sense: str = "min") -> Search:
    """The box of ``vary`` around ``scenario``; ScenarioError names a bad key."""
    base = scenario.to_dict()
    problems = []
    dims: list[Dimension] = []
    for key, delta in vary:
        try:
            matches = _expand(base, key.split("."), [])
        except BadValue as e:
            problems.append(Problem(f"--vary {key}", str(e)))
            continue
        found = False
        for path, value in matches:
            if isinstance(value, bool) or value is None:
                continue
            if isinstance(value, (int, float)):
                dims.append(Dimension(path, float(value), delta))
                found = True
            elif isinstance(value, list) and value and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                dims += [Dimension(f"{path}.{i}", float(v), delta) for i, v in enumerate(value)]
                found = True
        if not found:
            problems.append(Problem(f"--vary {key}", "matches no number of the scenario"))
    if not problems and not dims:
        problems.append(Problem("--vary", "nothing to vary"))
    if problems:
        raise ScenarioError(scenario.source or "(scenario)", problems)
    return Search(scenario.source, base, tuple(dims), objective, sense,
                  scenario_controller(scenario))


def _objective_of(row: dict, key: str):
    v = row.get(key)
    if row.get("status") != "ok" or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def falsify(search: Search, executor: Executor, out: Path, *, budget: int = 200,
            seed: int = 0, popsize: int | None = None, sigma0: float = 0.3,
            method: str = "cma", record_worst: bool = True, progress=None) -> dict:
    """Search the box for the worst value of the objective within ``budget`` runs.

    Returns ``{"best": row, "best_value", "evaluations", "generations", "worst_toml"}``.
    progress: optional callable ``(evaluations, budget, best_value)``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    d = len(search.dims)
    popsize = popsize or 4 + int(3 * math.log(d))
    rng = np.random.default_rng(seed)
    es = _strategy(method, d, sigma0, seed, popsize)
    _write_study(out, search, method, budget, seed, popsize)
    store = ResultStore(out)
    store.path.unlink(missing_ok=True)
    scores = _Scores(search.objective, 1.0 if search.sense == "min" else -1.0)
    done = generation = 0
    while done < budget:
        n = min(popsize, budget - done)
        if es is not None:
            asked = es.ask()
            X = [np.asarray(x, dtype=float) for x in asked]
        else:
            X = [rng.uniform(-1.0, 1.0, d) for _ in range(popsize)]
        results = _run_generation(search, X[:n], done, generation, executor)
        values = []
        for j in range(n):
            values.append(scores.take(results[j], X[j], generation))
            store.append(results[j])
        if es is not None and n == len(X):
            es.tell(asked, scores.fitness(values))
        done += n
        scores.close_generation(generation, done)
        if progress is not None:
            progress(done, budget, scores.best_value)
        generation += 1
    write_parquet(scores.rows, out / RESULTS_PARQUET)
    atomic_write(out / "history.json", (json.dumps(
        {"objective": search.objective, "sense": search.sense, "method": method,
         "generations": scores.history}, indent=1) + "\n").encode())
    result = {"best": None if scores.best is None else scores.best[1],
              "best_value": scores.best_value,
              "evaluations": done, "generations": generation, "worst_toml": None}
    if scores.best is not None:
        result |= _write_worst(search, scores.best, out, method, seed, done, record_worst)
    return result


def _strategy(method: str, d: int, sigma0: float, seed: int, popsize: int):
    """The CMA-ES strategy on the unit box [-1, 1]^d (method "cma"), or None ("random")."""
    import cma

    if method == "cma":
        return cma.CMAEvolutionStrategy(np.zeros(d), sigma0, {
            "seed": seed + 1,  # cma's seed 0 means "from the clock"
            "bounds": [-1.0, 1.0], "popsize": popsize, "verbose": -9})
    if method != "random":
        raise ValueError(f"unknown method {method!r}: cma or random")
    return None


def _write_study(out: Path, search: Search, method: str, budget: int, seed: int,
                 popsize: int) -> None:
    """``study.json`` of the search: its scenario, objective, method and box."""
    meta = {"kind": "falsify", "name": Path(search.source).stem or "scenario",
            "scenario": search.source, "objective": search.objective, "sense": search.sense,
            "method": method, "budget": budget, "seed": seed, "popsize": popsize,
            "controller": search.controller,
            "vary": [dataclasses.asdict(dm) for dm in search.dims]}
    atomic_write(out / STUDY_JSON, (json.dumps(meta, indent=1) + "\n").encode())


def _run_generation(search: Search, X: list, done: int, generation: int,
                    executor: Executor) -> dict[int, dict]:
    """The rows of the points X of a generation, by position in X (run indices from
    ``done`` on): a run of each valid scenario on the executor, an "invalid" row for
    each point whose scenario is not."""
    specs, invalid = {}, {}
    for j, x in enumerate(X):
        varied = {f"vary.{k}": v for k, v in search.values(x).items()}
        try:
            sc = search.scenario(x)
        except (ScenarioError, BadValue) as err:
            invalid[j] = (varied, str(err).splitlines()[0])
            continue
        specs[j] = RunSpec(done + j, generation, int(sc.seed), search.controller, varied, sc)
    results: dict[int, dict] = {}
    order = sorted(specs)
    tasks = [functools.partial(run_task, specs[j]) for j in order]
    for i, res in run_many(tasks, executor):
        j = order[i]
        results[j] = error_row(specs[j], res) if isinstance(res, TaskFailed) else res
    for j, (varied, message) in invalid.items():
        results[j] = {"run": done + j, "point": generation, "seed": None,
                      "controller": search.controller, **varied, "status": "invalid",
                      "success": False, "failure": f"invalid scenario: {message}"}
    return results


class _Scores:
    """The evaluations so far: every row, the best (value, row, point), the worst value
    seen (signed: larger is worse) and the best per generation (``history``)."""

    def __init__(self, objective: str, sign: float) -> None:
        self.objective, self.sign = objective, sign
        self.rows: list[dict] = []
        self.history: list[dict] = []
        self.best = None  # (value, row, x)
        self.worst_seen = None
        self.gen_best = None

    @property
    def best_value(self):
        return None if self.best is None else self.best[0]

    def take(self, row: dict, x, generation: int):
        """Score one row (its objective value set on it): the signed value CMA-ES
        minimises, or None when the row has no value."""
        sign = self.sign
        row["generation"] = generation
        v = _objective_of(row, self.objective)
        row["objective"] = v
        self.rows.append(row)
        if v is None:
            return None
        self.worst_seen = sign * v if self.worst_seen is None else max(self.worst_seen, sign * v)
        if self.best is None or sign * v < sign * self.best[0]:
            self.best = (v, row, x)
        if self.gen_best is None or sign * v < sign * self.gen_best:
            self.gen_best = v
        return sign * v

    def fitness(self, values: list) -> list[float]:
        """The values told to CMA-ES: a penalty (worse than any seen) for those missing."""
        w = self.worst_seen
        penalty = PENALTY if w is None else w + max(1.0, abs(w))
        return [penalty if v is None else v for v in values]

    def close_generation(self, generation: int, evaluations: int) -> None:
        """The generation's entry of ``history``; the next generation starts."""
        self.history.append({"generation": generation, "evaluations": evaluations,
                             "best": self.gen_best, "best_so_far": self.best_value})
        self.gen_best = None


def _write_worst(search: Search, best: tuple, out: Path, method: str, seed: int, done: int,
                 record_worst: bool) -> dict:
    """``worst.toml`` (the scenario at the best point) and, with record_worst, its run in
    ``worst/``: the result's ``worst_toml`` (and ``worst_summary``)."""
    worst = search.scenario(best[2])
    worst = dataclasses.replace(worst, name=f"{worst.name}_worst", description=(
        f"the worst {search.objective} ({search.sense}imised) found by testbed falsify "
        f"({method}, seed {seed}, {done} runs): {best[0]:.6g}"))
    path = out / "worst.toml"
    atomic_write(path, scenario_toml(worst).encode())
    result = {"worst_toml": path}
    if record_worst:
        from ..io.record import RerunRecorder
        from ..loop.sim import simulate, write_outputs

        (out / "worst").mkdir(exist_ok=True)
        run = simulate(worst, RerunRecorder(out / "worst" / "run.rrd"),
                       keep_trajectory=False, keep_series=False)
        write_outputs(run, out / "worst")
        result["worst_summary"] = run.summary
    return result


def summary_keys(sc: Scenario) -> list[str]:
    """The dotted summary keys a run of this scenario has (numbers, booleans or null): from
    a run of one control step."""
    from ..loop.sim import simulate

    one = dataclasses.replace(sc, duration=sc.dt)
    summary = simulate(one, keep_trajectory=False, keep_series=False).summary

    def leaves(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from leaves(v, f"{prefix}{k}.")
            elif v is None or isinstance(v, (int, float)):
                yield f"{prefix}{k}"
    return list(leaves(summary))


def scenario_toml(sc: Scenario) -> str:
    """A scenario as a scenario file (``load_scenario`` of it gives the same scenario)."""
    import tomli_w

    data = sc.to_dict()
    return tomli_w.dumps(data)
