"""Sweeps: the runs of a study on an executor, their rows, their statistics.

A run is a pure function of its :class:`~testbed.spec.study.RunSpec` (``run_task``), so the
rows do not depend on the executor or the number of workers. ``run_sweep`` appends one
JSON line per finished run to ``DIR/results.jsonl`` (flushed and synced: a killed sweep
loses at most the runs in flight), writes ``DIR/results.parquet`` and ``DIR/stats.json``
at the end, and with ``resume`` runs only the runs that have no row yet (or whose task
raised). ``testbed repeat`` is the special case of one grid point and one controller.

Statistics per grid point and controller (and scenario, when the study lists several:
rows then carry a ``scenario`` column): for every numeric summary key, the mean with a
95 % Student-t interval and the median; the success rate (success: the run completed, had
no contact of any kind, reached its goal or had no target, and ends with no UAV trapped:
:func:`testbed.core.verdict.success`) with a 95 % Wilson score interval.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import socket
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..core.verdict import success
from .executors import Executor, Isolated, LocalPool, TaskFailed, run_many
from ..io.results import (RESULTS_PARQUET, STUDY_FILES, STUDY_JSON, ResultStore, numeric_keys,
                          wilson, write_parquet, write_stats)
from ..io.rundir import (OUTPUT_FILES, OutputError, RunDirError, atomic_write, check_names,
                         open_append, read_json)
from ..loop.sim import TIMING_KEYS  # noqa: F401 - wall-clock keys: they differ between equal runs
from ..spec.study import RunSpec, Study


# ============================================================================= one run
def run_seed(scenario, seed: int) -> dict:
    """Fly ``scenario`` with ``seed`` (no recording, no trajectory kept); its summary."""
    from ..loop.sim import simulate

    sc = dataclasses.replace(scenario, seed=int(seed))
    return simulate(sc, keep_trajectory=False, keep_series=False).summary


SEED_MAX = 2**63 - 1  # a scenario's seed is a TOML (64-bit) integer


def parse_seeds(text: str, limit: int = 10_000) -> list[int]:
    """``"0-19"`` -> [0..19]; ``"1,5,9"``; ``"0-3,10"``. At most ``limit`` seeds (counted
    before any list is made), each in 0..2^63-1."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if len(part) > 41:
            raise ValueError(f"{part[:20]!r}...: not a seed or a range of seeds")
        lo, dash, hi = part.partition("-")
        a, b = int(lo), int(hi) if dash else int(lo)
        for v in (a, b):
            if not 0 <= v <= SEED_MAX:
                raise ValueError(f"seed {v} is outside 0..{SEED_MAX}")
        if b < a:
            raise ValueError(f"seed range {part!r} is empty")
        if len(seeds) + (b - a + 1) > limit:
            raise ValueError(f"{len(seeds) + (b - a + 1)} seeds or more exceed the limit of "
                             f"{limit} (raise it with --max-seeds N)")
        seeds.extend(range(a, b + 1))
    if not seeds:
        raise ValueError("no seeds")
    return seeds


def warm_up(scenario) -> None:
    """Fly two steps of ``scenario`` with the bundled controller and filter (the paper's
    law for a plug-in's), no recording: the compiled kernels its runs take loaded (or
    compiled) in this process. A failure is left to the runs themselves."""
    from ..loop.sim import simulate
    from ..control.registry import CONTROLLERS, FILTERS
    from ..spec.model import ControllerSpec

    spec = scenario.controller
    if spec.name not in CONTROLLERS or spec.filter not in FILTERS:
        spec = ControllerSpec()
    one = dataclasses.replace(scenario, duration=2 * scenario.dt, controller=spec,
                              topology=dataclasses.replace(scenario.topology, switches=()))
    try:
        simulate(one, None, keep_trajectory=False, keep_series=False)
    except Exception:  # noqa: BLE001 - only a warm-up
        pass


def run_task(spec: RunSpec, record_dir: str | None = None, run_log: str | None = None) -> dict:
    """Fly one run of a study; its row. With record_dir, the run's outputs (run.rrd,
    summary.json, ...) go to ``record_dir/RUN_ID/``; with run_log, a JSON line
    ``{"run", "host", "pid", "start", "end", "cpu"}`` (cpu: the process's CPU seconds
    in the run) is appended to that file when it finishes."""
    from ..loop.sim import simulate, write_outputs

    start, cpu = time.time(), time.process_time()
    recorder = None
    if record_dir is not None:
        from ..io.record import RerunRecorder

        out = Path(record_dir) / spec.run_id
        out.mkdir(parents=True, exist_ok=True)
        check_names(out, OUTPUT_FILES, (), str(out))  # Rerun writes run.rrd itself
        recorder = RerunRecorder(out / "run.rrd")
    result = simulate(spec.scenario, recorder, keep_trajectory=False, keep_series=False)
    if record_dir is not None:
        write_outputs(result, Path(record_dir) / spec.run_id)
    row = make_row(spec, result.summary)
    if run_log is not None:
        line = json.dumps({"run": spec.index, "host": socket.gethostname(), "pid": os.getpid(),
                           "start": start, "end": time.time(),
                           "cpu": time.process_time() - cpu}) + "\n"
        with open_append(Path(run_log), f"--run-log {run_log}") as f:
            f.write(line.encode())  # one short append: atomic on a local file
    return row


def flatten(summary: dict, prefix: str = "") -> dict:
    """Numeric leaves of a summary by dotted key (booleans count as 0/1)."""
    out = {}
    for k, v in summary.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        elif isinstance(v, bool):
            out[key] = float(v)
        elif isinstance(v, (int, float)) and v is not None:
            out[key] = float(v)
    return out


def _cell(v):
    """A varied value as a row cell: numbers as floats (one type per column)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return [_cell(x) for x in v] if isinstance(v, (list, tuple)) else v
    return float(v)


def _head(spec: RunSpec) -> dict:
    """The run's coordinates: run, (scenario: a study listing several), point, seed,
    controller and the varied values."""
    where = {} if spec.scenario_name is None else {"scenario": spec.scenario_name}
    return {"run": spec.index, **where, "point": spec.point, "seed": spec.seed,
            "controller": spec.controller, **{k: _cell(v) for k, v in spec.varied.items()}}


def is_success(summary_or_row: dict) -> bool:
    """The run's success by the one definition (:func:`testbed.core.verdict.success`);
    takes a summary or a row."""
    return success(summary_or_row)


def make_row(spec: RunSpec, summary: dict) -> dict:
    """One row: the run's coordinates, its status, and every numeric summary key."""
    failure = summary.get("failure")
    row = _head(spec) | {"status": "failed" if failure else "ok",
                         "success": is_success(summary), "failure": failure}
    row |= {k: v for k, v in flatten(summary).items() if k not in row}
    row["completed"] = bool(summary.get("completed"))
    return row


def error_row(spec: RunSpec, failed: TaskFailed) -> dict:
    """The row of a run whose task raised (run again by --resume)."""
    return _head(spec) | {"status": "error", "success": False,
                          "failure": f"error: {failed.message}", "completed": False}


# ============================================================================= statistics
def mean_ci(values: list[float]) -> tuple[float, float | None, float | None]:
    """Mean and its 95 % Student-t interval (None with fewer than 2 values)."""
    n = len(values)
    m = statistics.fmean(values)
    if n < 2:
        return m, None, None
    from scipy.stats import t

    half = float(t.ppf(0.975, n - 1)) * statistics.stdev(values) / math.sqrt(n)
    return m, m - half, m + half


def group_stats(rows: list[dict], grid_keys=()) -> list[dict]:
    """Statistics per (scenario, grid point, controller), in that order (rows without a
    ``scenario`` column: per grid point and controller, and no ``scenario`` in the entry)."""
    groups: dict[tuple, list[dict]] = {}
    for r in sorted(rows, key=lambda r: r["run"]):
        groups.setdefault((r.get("scenario"), r["point"], r["controller"]), []).append(r)
    keys = numeric_keys(rows)
    out = []
    for (scenario, point, controller), rs in groups.items():
        k = sum(bool(r.get("success")) for r in rs)
        lo, hi = wilson(k, len(rs))
        where = {} if scenario is None else {"scenario": scenario}
        entry = {**where, "point": point, "controller": controller,
                 "values": {g: rs[0].get(f"grid.{g}") for g in grid_keys},
                 "runs": len(rs), "failed": sum(r.get("status") != "ok" for r in rs),
                 "success": {"k": k, "n": len(rs), "rate": k / len(rs), "lo": lo, "hi": hi},
                 "keys": {}}
        for key in keys:
            vals = [float(r[key]) for r in rs
                    if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]
            if not vals:
                continue
            m, clo, chi = mean_ci(vals)
            entry["keys"][key] = {"n": len(vals), "mean": m, "ci95": [clo, chi],
                                  "median": statistics.median(vals), "min": min(vals),
                                  "max": max(vals)}
        out.append(entry)
    return out


def describe(summaries: list[dict]) -> dict[str, dict]:
    """min / median / max (and how many runs had a value) of every numeric summary key."""
    flat = [flatten(s) for s in summaries]
    keys = sorted({k for f in flat for k in f})
    table = {}
    for k in keys:
        vals = [f[k] for f in flat if k in f and not math.isnan(f[k])]
        if not vals:
            continue
        table[k] = {"min": min(vals), "median": statistics.median(vals), "max": max(vals),
                    "n": len(vals)}
    return table


# ============================================================================= the sweep
class SweepError(Exception):
    """A sweep directory that cannot be used (exit 2)."""


class Stop:
    """A signal handler that counts: 1 = finish the runs in flight, then stop; 2 = now."""

    def __init__(self):
        self.count = 0
        self.signum = 0

    def __call__(self, signum, frame=None) -> None:
        self.count += 1
        self.signum = int(signum)

    def level(self) -> int:
        return min(self.count, 2)


@dataclass
class SweepOutcome:
    rows: list[dict]
    ran: int  # runs run by this call
    skipped: int  # runs already done (resume)
    wall: float
    interrupted: int = 0  # signal number, 0 if it ran to its end
    stats: list | None = None


def prepare_dir(study: Study, out: Path, resume: bool) -> dict[int, dict]:
    """Check or create the sweep directory; the rows already there (resume). Its files
    (``STUDY_FILES``) must be absent or regular files, ``runs/`` absent or a directory."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out}: exists and is not a directory")
    try:
        check_names(out, STUDY_FILES, ("runs",), f"--out {out}")
    except OutputError as err:
        raise SweepError(str(err)) from None
    meta_path = out / STUDY_JSON
    store = ResultStore(out)
    if meta_path.exists() or store.path.exists():
        if not resume:
            raise SweepError(f"--out {out}: already holds a sweep; use --resume to finish "
                             "it, or choose another --out")
        try:
            meta = read_json(meta_path)
        except RunDirError:
            raise SweepError(f"--out {out}: {STUDY_JSON} is missing or unreadable") from None
        if not isinstance(meta, dict):
            raise SweepError(f"--out {out}: {STUDY_JSON} is not a study") from None
        if meta.get("fingerprint") != study.fingerprint():
            raise SweepError(f"--out {out}: holds the results of a different study (or of a "
                             "changed scenario); choose another --out")
        try:
            return store.load()
        except (ValueError, KeyError, TypeError) as e:
            raise SweepError(f"{store.path}: unreadable row ({e})") from None
        except RunDirError as e:
            raise SweepError(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)
    try:
        atomic_write(meta_path, (json.dumps({"kind": "sweep"} | study.to_dict(), indent=1,
                                            default=str) + "\n").encode())
    except OutputError as err:
        raise SweepError(str(err)) from None
    return {}


def run_sweep(study: Study, out: Path, executor: Executor, *, specs: list[RunSpec] | None = None,
              resume: bool = False, record: bool = False, run_log: str | None = None,
              stop: Stop | None = None, progress: bool = True,
              grace: float = 10.0, done: dict[int, dict] | None = None,
              run_timeout: float | None = None) -> SweepOutcome:
    """Run every run of ``study`` that has no row in ``out`` yet; rows stream to
    results.jsonl, and results.parquet and stats.json are written at the end (also when
    stopped: then with the rows so far). done: the rows ``prepare_dir`` returned, when the
    caller checked the directory already. Each run flies in a process of its own
    (:class:`.executors.Isolated`): one that dies or passes ``run_timeout`` [s] is an
    error row naming why, and the pool goes on."""
    t0 = time.perf_counter()
    out = Path(out)
    specs = specs if specs is not None else study.runs()
    done = prepare_dir(study, out, resume) if done is None else done
    done = {i: r for i, r in done.items() if r.get("status") != "error"}
    todo = [s for s in specs if s.index not in done]
    store = ResultStore(out)
    rec = str((out / "runs").resolve()) if record else None
    log = str(Path(run_log).resolve()) if run_log else None
    tasks = [Isolated(functools.partial(run_task, s, rec, log), run_timeout,
                      functools.partial(warm_up, s.scenario)) for s in todo]
    rows = dict(done)
    failed = sum(r.get("status") != "ok" for r in done.values())
    bar = _Bar(len(specs), len(done), failed, enabled=progress)
    interrupted = 0
    try:
        for i, res in run_many(tasks, executor, stop=stop.level if stop else None,
                               grace=grace):
            spec = todo[i]
            row = error_row(spec, res) if isinstance(res, TaskFailed) else res
            store.append(row)
            rows[spec.index] = row
            bar.advance(row.get("status") != "ok")
    finally:
        bar.close()
        if stop is not None and stop.level():
            interrupted = stop.signum or 15
    result = sorted(rows.values(), key=lambda r: r["run"])
    write_parquet(result, out / RESULTS_PARQUET)
    stats = group_stats(result, list(study.grid))
    write_stats(study, stats, out)
    return SweepOutcome(result, len(rows) - len(done), len(done), time.perf_counter() - t0,
                        interrupted, stats)


class _Bar:
    """The progress bar (rich), on stderr when it is a terminal: done, failed, ETA."""

    def __init__(self, total: int, done: int, failed: int, enabled: bool = True):
        self.failed = failed
        self.progress = None
        if not (enabled and sys.stderr.isatty()):
            return
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        self.progress = Progress(
            TextColumn("runs"), BarColumn(), MofNCompleteColumn(),
            TextColumn("failed {task.fields[failed]}"), TimeElapsedColumn(),
            TextColumn("eta"), TimeRemainingColumn(), console=Console(stderr=True),
            transient=False)
        self.task = self.progress.add_task("runs", total=total, completed=done, failed=failed)
        self.progress.start()

    def advance(self, failed: bool) -> None:
        self.failed += failed
        if self.progress is not None:
            self.progress.update(self.task, advance=1, failed=self.failed)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()


def stats_table(stats: list, grid_keys, show=("min_separation", "min_clearance",
                                              "all_arrived_time", "formation_error_final")) -> str:
    """The statistics as a text table (rich): one line per (scenario,) grid point and
    controller."""
    import io

    from rich.console import Console
    from rich.table import Table

    table = Table(box=None, pad_edge=False)
    listed = any("scenario" in e for e in stats)
    if listed:
        table.add_column("scenario")
    for g in grid_keys:
        table.add_column(g, justify="right")
    table.add_column("controller")
    table.add_column("runs", justify="right")
    table.add_column("failed", justify="right")
    table.add_column("success [95% Wilson]", justify="right")
    shown = [k for k in show if any(k in e["keys"] for e in stats)]
    for k in shown:
        table.add_column(f"{k}: mean ±95% (median)", justify="right")
    for e in stats:
        s = e["success"]
        cells = [e.get("scenario", "-")] if listed else []
        cells += [_fmt(e["values"].get(g)) for g in grid_keys]
        cells += [e["controller"], str(e["runs"]), str(e["failed"]),
                  f"{s['rate']:.2f} [{_fmt(s['lo'], 2)}, {_fmt(s['hi'], 2)}]"]
        for k in shown:
            v = e["keys"].get(k)
            half = None if v is None or v["ci95"][1] is None else v["ci95"][1] - v["mean"]
            cells.append("-" if v is None else f"{_fmt(v['mean'])} ±{_fmt(half, 2)} "
                         f"({_fmt(v['median'])})")
        table.add_row(*cells)
    buf = io.StringIO()
    Console(file=buf, width=1000, no_color=True).print(table)
    return "\n".join(line.rstrip() for line in buf.getvalue().splitlines())


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


# ============================================================================= repeat
def repeat(scenario, seeds, executor=None, workers: int | None = None) -> list[dict]:
    """Summaries of ``scenario`` for each seed, in seed order.

    executor: any object with ``map`` (concurrent.futures), or an
    :class:`~testbed.experiments.executors.Executor`. Default: the local pool with one worker
    per core (none when there is one seed or one core).
    """
    seeds = list(seeds)
    tasks = [functools.partial(run_seed, scenario, s) for s in seeds]
    if executor is not None and not isinstance(executor, Executor):
        return list(executor.map(run_seed, [scenario] * len(seeds), seeds))
    workers = workers or min(len(seeds), os.cpu_count() or 1)
    if executor is None and workers <= 1:
        return [t() for t in tasks]
    out: list = [None] * len(seeds)
    own = executor is None
    ex = executor if executor is not None else LocalPool(workers)
    try:
        for i, res in run_many(tasks, ex):
            if isinstance(res, TaskFailed):
                raise RuntimeError(f"seed {seeds[i]}: {res.message}")
            out[i] = res
    finally:
        if own:
            ex.close()
    return out
