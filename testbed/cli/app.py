"""testbed: fly UAV swarm scenarios in a 2-D physics engine, record them, check the results.

Each command takes a scenario file (TOML) or the name of a bundled scenario (`testbed
list`). A run writes summary.json (the numbers), run.rrd (a Rerun recording) and, with
--plots, PNG figures to its --out directory.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import operator
import os
import signal
import sys
import time
from pathlib import Path

from ..spec.bundled import bundled_scenarios, resolve_scenario  # noqa: F401 (used by callers)

EXIT_OK, EXIT_FAILED, EXIT_INVALID = 0, 1, 2

EPILOG = """\
examples:
  testbed list                                   the bundled scenarios
  testbed run case2                              fly the paper's Case 2 -> runs/case2/
  testbed run case2 --plots --set duration=60    a minute of it, with figures
  testbed run case2 --expect contacts.uav_uav==0 --expect all_arrived_time<=250
  testbed run case2 --serve                      watch it in a browser (127.0.0.1:9090)
  testbed validate my.toml                       check a file without running it
  testbed repeat case2 --seeds 0-19 --set jitter=1e-6
  testbed compare case2 swap --controllers paper,apf,cbf,orca --seeds 0-4
  testbed plot runs/case2                        figures of a finished run
  testbed bench --quick                          cost per control step

exit codes:
  0    the run finished (and every --expect held)
  1    the run failed (a non-finite state) or an --expect did not hold
  2    invalid input: one line per problem, FILE: dotted.path: what is wrong
  130  stopped by Ctrl-C, 143 by SIGTERM (outputs written up to the last step)
"""

# summary keys that describe how a run was made, not what it did (left out of repeat's table)
RUN_FACTS = {"seed", "substeps", "wall_time", "setup_time", "realtime_factor",
             "realtime_factor_wall", "interrupted"}

COMPILING = "compiling kernels (first run only, ~20-60 s)"


class UsageError(Exception):
    """Bad command-line input (exit 2)."""


LIMIT_FLAGS = ("max_uavs", "max_steps", "max_obstacles", "max_agent_steps", "max_file_bytes",
               "max_nesting", "max_key_segments", "max_key_length", "max_number_digits",
               "max_coordinate")


# ----------------------------------------------------------------------------- helpers
def _limits(args):
    from ..spec.model import Limits

    kw = {}
    for name in LIMIT_FLAGS:
        v = getattr(args, name, None)
        if v is not None:
            kw[name] = v
    return Limits(**kw)


def _load(args, path):
    from ..spec.scenario import load_scenario

    return load_scenario(resolve_scenario(path), overrides=args.set or (), limits=_limits(args))


def _refused_controller(sc, file) -> str | None:
    """The one-line error of a controller or filter whose factory refuses its params
    (``FILE: controller.params.KEY: why``), built once before anything is written; None
    when they build (the paper's own law is not built here: its params are [protocol]'s,
    already checked)."""
    from ..control import ChoiceError, make_filter
    from ..fast import make_controller

    if sc.controller.is_paper:
        return None
    try:
        make_controller(sc)
        make_filter(sc)
    except ChoiceError as err:
        return f"{file}: {err.field}: {err.message}"
    return None


_OPS = {"<=": operator.le, ">=": operator.ge, "==": operator.eq}


def parse_expect(text: str) -> tuple[str, str, float | bool | None]:
    """``KEY<=VALUE`` / ``KEY>=VALUE`` / ``KEY==VALUE`` -> (key, op, value)."""
    for op in ("<=", ">=", "=="):
        if op in text:
            key, _, raw = text.partition(op)
            key, raw = key.strip(), raw.strip()
            if not key or not raw:
                break
            low = raw.lower()
            if low in ("true", "false"):
                return key, op, low == "true"
            if low in ("null", "none"):
                return key, op, None
            try:
                return key, op, float(raw)
            except ValueError:
                raise UsageError(f"--expect {text}: value {raw!r} is not a number, true/false or null")
    raise UsageError(f"--expect {text}: expected KEY<=VALUE, KEY>=VALUE or KEY==VALUE")


def lookup(summary: dict, key: str):
    cur = summary
    for part in key.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise KeyError(key)
        cur = cur[part]
    return cur


def check_expectations(summary: dict, expects: list[str]) -> list[tuple[str, bool, str]]:
    """Evaluate each --expect against the summary: [(text, passed, detail)]."""
    results = []
    for text in expects:
        key, op, want = parse_expect(text)
        try:
            got = lookup(summary, key)
        except KeyError:
            results.append((text, False, f"no summary key {key!r}"))
            continue
        if op != "==" and (got is None or want is None or isinstance(got, (dict, list))):
            ok = False
        elif op == "==" and isinstance(want, float) and isinstance(got, (int, float)) \
                and not isinstance(got, bool):
            ok = math.isclose(float(got), want, rel_tol=1e-9, abs_tol=1e-12)
        else:
            ok = bool(_OPS[op](got, want))
        results.append((text, ok, f"measured {got!r}"))
    return results


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if v is None:
        return "-"
    return str(v)


def unit_of(key: str) -> str:
    """The unit of a summary key (dotted), "" for counts, flags and names."""
    leaf = key.rsplit(".", 1)[-1]
    if leaf.startswith("energy_") and leaf not in ("energy_initial", "energy_final"):
        return ""  # counts and ratios
    if leaf in ("energy_initial", "energy_final"):
        return "m^2/s^2"
    if leaf.endswith("_time") or leaf == "sim_time":
        return "s"
    if leaf.startswith(("realtime_factor",)):
        return "x real time"
    if "speed" in leaf or leaf.startswith("velocity_error"):
        return "m/s"
    if leaf.startswith(("min_separation", "min_clearance", "formation_error", "goal_distance",
                        "centre_orbit_radius")):
        return "m"
    return ""


def _table(title: str | None, columns: list[tuple[str, str]], rows) -> None:
    """A table on stdout (rich): columns are (header, justify)."""
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title, box=None, pad_edge=False, show_header=True, header_style="bold")
    for head, justify in columns:
        t.add_column(head, justify=justify)
    for row in rows:
        t.add_row(*row)
    Console(highlight=False, soft_wrap=False).print(t)


def result_table(summary: dict) -> list[tuple[str, str, str]]:
    """The rows (quantity, value, unit) of a run's result table."""
    c = summary["contacts"]
    rows = [
        ("scenario", summary["scenario"], ""),
        ("completed", summary["completed"], ""),
        ("steps", summary["steps"], ""),
        ("sim time", summary["sim_time"], "s"),
        ("contacts uav-obstacle", c["uav_obstacle"], "episodes"),
        ("contacts uav-uav", c["uav_uav"], "episodes"),
        ("  missed by engine", c["missed_by_engine"], "episodes"),
        ("min separation", summary["min_separation"], "m"),
        ("min clearance", summary["min_clearance"], "m"),
        ("formation error final", summary["formation_error_final"], "m"),
        ("time to formation", summary["time_to_formation"], "s"),
        ("goal distance final", summary["goal_distance_final"], "m"),
        ("centre goal time", summary.get("centre_goal_time"), "s"),
        ("UAVs arrived", summary.get("arrived_count"), ""),
        ("  all arrived at", summary.get("all_arrived_time"), "s"),
        ("goal reached (every UAV)", summary.get("goal_reached"), ""),
        ("UAVs trapped", summary.get("trapped_count"), ""),
        ("wall time", summary.get("wall_time"), "s"),
        ("  of which set-up", summary.get("setup_time"), "s"),
        ("realtime factor (steps)", summary.get("realtime_factor"), "x"),
        ("realtime factor (wall)", summary.get("realtime_factor_wall"), "x"),
    ]
    return [(k, _fmt(v), u) for k, v, u in rows]


def print_result_table(summary: dict) -> None:
    _table(None, [("quantity", "left"), ("value", "right"), ("unit", "left")],
           result_table(summary))


class Progress:
    """A progress bar on stderr (rich), shown only on a terminal. It starts at the first
    step reported, so its ETA comes from the steps' own rate (rich's speed estimate over
    the last 30 s), not from the process's start or the kernels' compilation."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr.isatty()
        self._bar = None
        self._next = 0.0

    def __call__(self, k: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self._bar is None:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn
            from rich.progress import Progress as Bar

            self._bar = Bar(TextColumn("  step"), MofNCompleteColumn(), BarColumn(),
                            TextColumn("eta"), TimeRemainingColumn(),
                            console=Console(stderr=True), transient=True, auto_refresh=False)
            self._task = self._bar.add_task("run", total=total, completed=k)
            self._bar.start()
        else:
            self._bar.update(self._task, completed=k)
        if now >= self._next:  # at most 5 redraws a second
            self._bar.refresh()
            self._next = now + 0.2

    def done(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


# ----------------------------------------------------------------------------- commands
def _preflight(args, path, sc, first_step: bool = False) -> list[str] | None:
    """The checks run makes before step 0 (testbed.loop.preflight): the warnings, or None
    after printing the problems (one line each)."""
    from ..loop.preflight import first_step as fly_first_step, preflight
    from ..spec.scenario import ScenarioError

    problems, warnings = preflight(sc, _limits(args))
    if not problems and first_step:
        problems = fly_first_step(sc)
    if problems:
        print(ScenarioError(str(path), problems), file=sys.stderr)
        return None
    return warnings


def cmd_validate(args) -> int:
    from ..spec.scenario import ScenarioError
    from ..spec.plausibility import scenario_warnings

    status = EXIT_OK
    for path in args.files:
        try:
            sc = _load(args, path)
        except ScenarioError as err:
            print(err, file=sys.stderr)
            status = EXIT_INVALID
            continue
        refused = _refused_controller(sc, sc.source or path)
        if refused:
            print(refused, file=sys.stderr)
            status = EXIT_INVALID
            continue
        warnings = _preflight(args, path, sc, first_step=True)
        if warnings is None:
            status = EXIT_INVALID
            continue
        from ..core.verdict import topology_report

        # the warnings `run` prints, and a graph that may not carry consensus
        for w in warnings + scenario_warnings(sc) + list(topology_report(sc)[1]):
            print(f"{path}: warning: {w}", file=sys.stderr)
        if not args.quiet:
            print(f"{path}: ok ({sc.n_uavs} UAVs, {len(sc.obstacles)} obstacles, "
                  f"{sc.n_steps} steps x {sc.resolved_substeps} substeps)")
        from ..core.verdict import topology_report
        for w in topology_report(sc)[1]:  # valid, but the graph may not carry consensus
            print(f"{path}: warning: {w}", file=sys.stderr)
    return status


def cmd_list(args) -> int:
    import tomllib

    for p in bundled_scenarios():
        try:
            desc = tomllib.loads(p.read_text()).get("description", "")
        except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
            desc = "(unreadable)"
        print(f"{p.stem:<20} {desc}")
    return EXIT_OK


def summary_keys(scenario) -> set[str]:
    """The dotted keys of the summary a run of ``scenario`` writes (from a run of one step,
    nothing recorded), and those only some runs add."""
    from dataclasses import replace

    from ..loop.sim import simulate
    from ..experiments.sweep import flatten

    s = simulate(replace(scenario, duration=scenario.dt), None, keep_trajectory=False,
                 keep_series=False).summary
    keys = set()
    for k, v in s.items():
        keys |= {f"{k}.{sub}" for sub in v} | {k} if isinstance(v, dict) else {k}
    return keys | set(flatten(s)) | {"failure", "interrupted", "warnings"}


def _check_expect_keys(expects, keys: set[str]) -> None:
    import difflib

    for text, (key, _, _) in expects:
        if key not in keys:
            close = difflib.get_close_matches(key, sorted(keys), n=1)
            hint = f"did you mean {close[0]}?" if close else "see summary.json of a run"
            raise UsageError(f"--expect {text}: no summary key {key!r} ({hint})")


def _check_viewers(args) -> str | None:
    """--connect's URL and --spawn's display, checked before anything runs (exit 2)."""
    from ..io.viewer import check_connect, check_spawn

    connect = check_connect(args.connect) if args.connect else None
    if args.spawn:
        check_spawn()
    return connect


def _serve_until_stopped(web) -> None:
    print(f"  serving the recording at {web.url} until Ctrl-C", flush=True)
    done = {"stop": False}

    def stop(signum, frame):
        done["stop"] = True

    old = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        while not done["stop"] and web.alive():
            time.sleep(0.2)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        web.stop()


class _Signals:
    """SIGINT / SIGTERM recorded, never raised: the run stops at its next step boundary
    (after step 0 at the earliest) and writes its outputs; a second signal meanwhile is
    only counted, so the final writes are never cut. ``signum``: the first one."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum, self.count, self.old = 0, 0, {}

    def __call__(self, signum, frame=None) -> None:
        self.signum = self.signum or int(signum)
        self.count += 1

    def install(self) -> "_Signals":
        self.old = {sig: signal.signal(sig, self) for sig in self.SIGNALS}
        return self

    def restore(self) -> None:
        for sig, handler in self.old.items():
            signal.signal(sig, handler)
        self.old = {}


def cmd_run(args) -> int:
    # first, before anything slow (main installs them even before parsing): a signal from
    # here on is recorded
    stop = getattr(args, "signals", None)
    if stop is not None:
        return _run(args, stop)
    stop = _Signals().install()
    try:
        return _run(args, stop)
    finally:
        stop.restore()


def _run(args, stop) -> int:
    from ..io.rundir import OutputError, RunDir
    from ..spec.scenario import ScenarioError

    from ..io.viewer import ViewerError

    try:
        sc = _load(args, args.file)
        expects = [(e, parse_expect(e)) for e in (args.expect or [])]
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return EXIT_INVALID
    refused = _refused_controller(sc, sc.source or args.file)
    if refused:
        print(refused, file=sys.stderr)
        return EXIT_INVALID
    warnings = _preflight(args, args.file, sc)
    if warnings is None:
        return EXIT_INVALID
    try:
        args.connect = _check_viewers(args)
    except ViewerError as err:
        raise UsageError(str(err)) from None
    if expects:  # a misspelt key is noticed before the run, not after it
        _check_expect_keys(expects, summary_keys(sc))
    out = Path(args.out) if args.out else Path("runs") / sc.name
    try:
        rundir = RunDir(out, args.force)
    except OutputError as err:
        raise UsageError(str(err))
    with rundir:
        return _fly(args, sc, out, stop, expects, warnings)


def _fly(args, sc, out: Path, stop, expects, checked: list[str]) -> int:
    from ..io import rundir as outputs
    from ..fast.kernels import cache_cold
    from ..io.viewer import ViewerError, WebViewer, wait_for_spawned

    web = None
    if args.serve:
        try:
            web = WebViewer(web_port=args.web_port, grpc_port=args.grpc_port)
        except ViewerError as err:
            raise UsageError(str(err)) from None
        args.connect = web.grpc
        print(f"  watch in a browser: {web.url}", flush=True)
    live = bool(args.spawn or args.connect)
    if not live:  # Rerun's own log lines (a full disk...) would repeat what we report
        os.environ.setdefault("RUST_LOG", "off")
    from ..io.record import NullRecorder, RerunRecorder
    from ..loop.sim import simulate

    if cache_cold() and not args.quiet:
        print(COMPILING, file=sys.stderr, flush=True)
    part = None if args.no_record else out / outputs.RECORDING_PART
    timeout = args.recorder_timeout
    if args.no_record and not live:
        recorder = NullRecorder()
    else:
        try:
            inner = outputs.within(timeout, lambda: RerunRecorder(
                part, spawn=args.spawn, connect=args.connect), "start")
            recorder = outputs.GuardedRecorder(inner, timeout)
        except outputs.RecorderHung as err:
            recorder = outputs.GuardedRecorder(None, timeout)
            recorder.problem, recorder.hung = str(err), True
        except (OSError, RuntimeError, ValueError) as err:
            recorder = outputs.GuardedRecorder(None, timeout)
            recorder.problem = f"the recorder could not start: {err}"
        if args.spawn and getattr(recorder, "problem", None) is None:
            try:
                wait_for_spawned()
            except ViewerError as err:
                recorder.close()
                raise UsageError(str(err)) from None
    progress = Progress(not args.quiet)
    # the objects made so far (mostly the libraries' modules, ~150,000) are left out of the
    # collector's full passes during the run: one such pass over them takes 50-70 ms here
    gc.freeze()
    try:
        result = simulate(sc, recorder, progress=progress, stop=stop)
    except OSError as err:  # a cache or file the run itself writes (numba's, on a full disk)
        print(f"{args.file}: run failed: {err.strerror or err}", file=sys.stderr)
        return _exit(EXIT_FAILED, getattr(recorder, "hung", False))
    finally:
        gc.unfreeze()
        progress.done()
    s = result.summary
    if checked:  # the warnings of the checks before step 0
        s["warnings"] = checked + list(s.get("warnings", ()))
    problem = getattr(recorder, "problem", None)
    if part is not None:
        problem = outputs.finish_recording(part, out / "run.rrd", s["steps"], problem)
    if problem:
        outputs.mark_failed(s, problem)
    write_error = None
    try:
        outputs.write_outputs(result, out)
    except outputs.OutputError as err:
        write_error = str(err)
    if args.plots and result.positions is not None and write_error is None:
        from ..io.plots import write_figures

        try:
            write_figures(result, out / "figures")
        except OSError as err:
            write_error = f"{out / 'figures'}: could not write: {err.strerror or err}"
    for w in (*checked, *result.warnings):
        print(f"warning: {w}", file=sys.stderr)
    if not args.quiet:
        print_result_table(s)
        print(f"  outputs: {out}/")
    status = EXIT_OK
    if expects:
        for text, ok, detail in check_expectations(s, [e for e, _ in expects]):
            print(f"  expect {text}: {'PASS' if ok else 'FAIL'} ({detail})")
            if not ok:
                status = EXIT_FAILED
    hung = getattr(recorder, "hung", False)
    if write_error is not None:
        print(f"{args.file}: run failed: {write_error}", file=sys.stderr)
        return _exit(EXIT_FAILED, hung)
    if "interrupted" in s:
        if web is not None:
            web.stop()
        print(f"{args.file}: {s['failure']}", file=sys.stderr)
        return _exit(128 + int(s["interrupted"]), hung)
    if web is not None:
        _serve_until_stopped(web)
    if s.get("failure"):
        print(f"{args.file}: run failed: {s['failure']}", file=sys.stderr)
        return _exit(EXIT_FAILED, hung)
    if stop.signum:  # came during the final writes: honoured once they were done
        print(f"{args.file}: signal {stop.signum} after the last step; outputs written",
              file=sys.stderr)
        return _exit(128 + stop.signum, hung)
    return status


def _exit(code: int, hard: bool) -> int:
    """code; with ``hard`` (a recorder left hanging in a native call, whose threads would
    block the interpreter's exit) the process ends here, its outputs written."""
    if hard:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def cmd_repeat(args) -> int:
    from ..spec.scenario import ScenarioError
    from ..experiments.sweep import describe, parse_seeds, repeat

    try:
        sc = _load(args, args.file)
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return EXIT_INVALID
    try:
        seeds = parse_seeds(args.seeds, limit=args.max_seeds)
    except ValueError as err:
        raise UsageError(f"--seeds {_short(args.seeds)}: {err} (use e.g. 0-19 or 1,4,7)")
    if args.json:
        _check_json_target(Path(args.json))
    if _preflight(args, args.file, sc) is None:
        return EXIT_INVALID
    t0 = time.perf_counter()
    summaries = repeat(sc, seeds, workers=args.workers)
    wall = time.perf_counter() - t0
    table = describe(summaries)
    print(f"{sc.name}: {len(seeds)} runs (seeds {_short(args.seeds)}) in {wall:.1f} s")
    _table(None, [("key", "left"), ("unit", "left"), ("min", "right"), ("median", "right"),
                  ("max", "right"), ("runs", "right")],
           [(k, unit_of(k), _fmt(r["min"]), _fmt(r["median"]), _fmt(r["max"]), str(r["n"]))
            for k, r in table.items() if k not in RUN_FACTS])
    if args.json:
        from ..io.rundir import OutputError, _jsonable, atomic_write

        doc = {"scenario": sc.name, "seeds": seeds, "summaries": summaries, "table": table}
        try:
            atomic_write(Path(args.json),
                         lambda f: f.write((json.dumps(_jsonable(doc), indent=1) + "\n").encode()))
        except OutputError as err:
            print(f"testbed: --json {err}", file=sys.stderr)
            return EXIT_FAILED
    return EXIT_OK


def _executor_args(args):
    return {"jobs": getattr(args, "jobs", None), "dask_local": getattr(args, "dask_local", None),
            "scheduler": getattr(args, "scheduler", None)}


def _signals(handler):
    """Install handler for SIGINT / SIGTERM; returns the old handlers."""
    return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}


def cmd_sweep(args) -> int:
    from ..experiments.executors import make_executor
    from ..spec.scenario import ScenarioError
    from ..spec.study import MAX_RUNS, load_study
    from ..experiments.sweep import Stop, SweepError, prepare_dir, run_sweep, stats_table

    try:
        study = load_study(args.study, resolve=resolve_scenario, limits=_limits(args),
                           max_runs=args.max_runs or MAX_RUNS)
        specs = study.runs(_limits(args))
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return EXIT_INVALID
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{study.name}"
    try:
        done = prepare_dir(study, out, args.resume)
    except SweepError as err:
        raise UsageError(str(err))
    stop = Stop()
    old = _signals(stop)
    ex = None
    try:
        ex = make_executor(**_executor_args(args))
        if not args.quiet:
            print(f"{study.name}: {study.n_runs} runs ({len(done)} done) on {ex.describe()} "
                  f"-> {out}/", file=sys.stderr)
        outcome = run_sweep(study, out, ex, specs=specs, resume=args.resume, done=done,
                            record=args.record, run_log=args.run_log, stop=stop,
                            progress=not args.quiet)
    except OSError as err:  # a scheduler that cannot be reached, a directory not writable
        print(f"testbed sweep: {err}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        if ex is not None:
            ex.close(kill=bool(stop.count))
        for sig, handler in old.items():
            signal.signal(sig, handler)
    failed = sum(r.get("status") != "ok" for r in outcome.rows)
    if not args.quiet:
        print(stats_table(outcome.stats, list(study.grid)))
    _write_report(out, args.quiet)
    print(f"{study.name}: {len(outcome.rows)}/{study.n_runs} runs ({outcome.ran} now, "
          f"{outcome.skipped} before), {failed} failed, {outcome.wall:.1f} s; {out}/",
          file=sys.stderr)
    if outcome.interrupted:
        print(f"{args.study}: interrupted by signal {outcome.interrupted}; "
              "finish with --resume", file=sys.stderr)
        return 128 + outcome.interrupted
    return EXIT_OK


def _write_report(out: Path, quiet: bool) -> None:
    try:
        from ..io.report import write_report
    except ImportError:  # plotly is in the [sweep] extra
        return
    path = write_report(out)
    if not quiet:
        print(f"  report: {path}", file=sys.stderr)


def cmd_falsify(args) -> int:
    from ..experiments.executors import make_executor
    from ..experiments.falsify import build_search, falsify, parse_vary, summary_keys
    from ..spec.scenario import ScenarioError

    if bool(args.minimize) == bool(args.maximize):
        raise UsageError("give one of --minimize KEY or --maximize KEY")
    try:
        vary = [parse_vary(v) for v in args.vary]
    except ValueError as err:
        raise UsageError(str(err))
    if args.budget < 1:
        raise UsageError(f"--budget {args.budget}: must be >= 1")
    sets = list(args.set or [])
    if args.controller:
        from ..spec.study import controller_names

        if controller_names() is None and args.controller != "paper":
            raise UsageError(f"--controller {args.controller}: scenarios of this version fly "
                             "only 'paper'")
        if controller_names() is not None:
            sets.append(f'controller.name="{args.controller}"')
    args.set = sets
    try:
        sc = _load(args, args.file)
        search = build_search(sc, vary, args.minimize or args.maximize,
                              "min" if args.minimize else "max")
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return EXIT_INVALID
    keys = summary_keys(sc)
    if search.objective not in keys:
        import difflib

        close = difflib.get_close_matches(search.objective, keys, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise UsageError(f"--{'minimize' if args.minimize else 'maximize'} "
                         f"{search.objective}: not a numeric summary key{hint}")
    out = Path(args.out) if args.out else Path("runs") / f"falsify-{sc.name}"
    if (out / "study.json").exists() and not args.force:
        raise UsageError(f"--out {out}: already holds a search; use --force or another --out")
    progress = None
    if not args.quiet and sys.stderr.isatty():
        def progress(done, budget, best):
            sys.stderr.write(f"\r  {done}/{budget} runs, best {search.objective} = {best}   ")
            sys.stderr.flush()
    with make_executor(**_executor_args(args)) as ex:
        res = falsify(search, ex, out, budget=args.budget, seed=args.seed,
                      popsize=args.popsize, method=args.method, progress=progress)
    if progress is not None:
        sys.stderr.write("\n")
    _write_report(out, args.quiet)
    best = res["best"]
    if best is None:
        print(f"{args.file}: no valid run in {res['evaluations']} evaluations", file=sys.stderr)
        return EXIT_FAILED
    c = (best.get("contacts.uav_uav"), best.get("contacts.uav_obstacle"))
    print(f"{sc.name}: {res['evaluations']} runs ({args.method}, seed {args.seed}): "
          f"{'min' if args.minimize else 'max'} {search.objective} = {res['best_value']:.6g} "
          f"(run {best['run']}, contacts uav-uav {c[0]:g}, uav-obstacle {c[1]:g}); "
          f"worst scenario: {res['worst_toml']}")
    return EXIT_OK


def cmd_report(args) -> int:
    from ..io.report import ReportError, write_report

    try:
        print(write_report(Path(args.dir)))
    except ReportError as err:
        raise UsageError(str(err))
    return EXIT_OK


def cmd_plot(args) -> int:
    from ..io.plots import write_figures

def _short(text: str, n: int = 40) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def _check_json_target(path: Path) -> None:
    """--json FILE must be writable before the runs start (not a directory, its folder
    there and writable)."""
    if path.is_dir():
        raise UsageError(f"--json {path}: is a directory")
    if path.is_symlink():
        raise UsageError(f"--json {path}: is a symbolic link: refused")
    parent = path.parent
    if not parent.is_dir():
        raise UsageError(f"--json {path}: its directory {parent} does not exist")
    from ..io.rundir import OutputError, probe_writable

    try:
        probe_writable(parent, f"--json {path}")
    except OutputError as err:
        raise UsageError(str(err))


def cmd_compare(args) -> int:
    from ..experiments.compare import compare, record, table, with_controller
    from ..spec.scenario import ScenarioError, parse_scenario
    from ..experiments.sweep import parse_seeds

    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    if not controllers or len(set(controllers)) != len(controllers):
        raise UsageError(f"--controllers {args.controllers}: expected distinct names, "
                         "e.g. paper,apf,cbf,orca")
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as err:
        raise UsageError(f"--seeds {args.seeds}: {err} (use e.g. 0-19 or 1,4,7)")
    expects = []
    for text in args.expect or []:
        ctrl, sep, rest = text.partition(":")
        if not sep or ctrl not in controllers:
            raise UsageError(f"--expect {text}: expected CONTROLLER:KEY<=VALUE with a "
                             f"controller of --controllers ({', '.join(controllers)})")
        parse_expect(rest)
        expects.append((text, ctrl, rest))
    scenarios = {}
    try:
        for path in args.files:
            sc = _load(args, path)
            if sc.jitter == 0.0 and len(seeds) > 1:
                sc = dataclasses.replace(sc, jitter=args.jitter)
            scenarios.setdefault(sc.name, sc)
        for sc in scenarios.values():  # every controller's name and params resolve
            for c in controllers:
                one = with_controller(sc, c)
                parse_scenario(one.to_dict(), source=sc.source or sc.name)
                refused = _refused_controller(one, sc.source or sc.name)
                if refused:
                    print(refused, file=sys.stderr)
                    return EXIT_INVALID
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return EXIT_INVALID
    out = Path(args.out) if args.out else Path("runs") / "compare"
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    res = compare(scenarios, controllers, seeds, jobs=args.jobs, timed=not args.fused)
    doc = {
        "scenarios": list(scenarios), "controllers": controllers, "seeds": seeds,
        "set": list(args.set or []),
        "jitter": {name: sc.jitter for name, sc in scenarios.items()},
        "success": "0 contacts (uav_uav and uav_obstacle), completed and goal_reached",
        "stats": res["stats"], "paired": res["paired"], "runs": res["runs"],
        "wall_time": res["wall_time"],
    }
    from ..loop.sim import _jsonable

    (out / "compare.json").write_text(json.dumps(_jsonable(doc), indent=1) + "\n")
    if not args.no_figures:
        from ..io.plots import compare_figures

        recs = {s: {c: [record(r) for r in rs] for c, rs in by.items()}
                for s, by in res["runs"].items()}
        first = {s: {c: r["trajectory"] for c, r in by.items()} for s, by in res["first"].items()}
        compare_figures(recs, res["stats"], first, scenarios, out / "figures")
    if not args.no_record:
        from ..io.record import write_comparison

        for name, sc in scenarios.items():
            write_comparison(out / f"{name}.rrd", sc, res["first"][name])
    print(f"{len(scenarios)} scenario(s) x {len(controllers)} controllers x {len(seeds)} "
          f"seeds in {res['wall_time']:.1f} s")
    print(table(res["stats"]))
    print(f"  outputs: {out}/")
    status = EXIT_OK
    for text, ctrl, rest in expects:
        fails = total = 0
        for name, by in res["runs"].items():
            for summary in by[ctrl]:
                total += 1
                (_, ok, detail), = check_expectations(summary, [rest])
                fails += not ok
        print(f"  expect {text}: {'PASS' if not fails else 'FAIL'} "
              f"({total - fails}/{total} runs hold)")
        if fails:
            status = EXIT_FAILED
    failed = [(s, c, r.get("failure")) for s, by in res["runs"].items() for c, rs in by.items()
              for r in rs if r.get("failure")]
    for s, c, why in failed[:10]:
        print(f"{s} / {c}: run failed: {why}", file=sys.stderr)
    if failed:
        status = EXIT_FAILED
    return status


def cmd_plot(args) -> int:
    from ..io.rundir import RunDirError
    from ..io.plots import write_figures
    from ..spec.scenario import ScenarioError

    try:
        paths = write_figures(Path(args.dir), Path(args.out) if args.out else None,
                              max_read_bytes=args.max_read_bytes)
    except (FileNotFoundError, ValueError, RunDirError) as err:
        raise UsageError(str(err).splitlines()[0])
    except ScenarioError as err:
        raise UsageError(f"{str(err).splitlines()[0]} (the run's scenario.json)")
    except OSError as err:
        raise UsageError(f"{args.out or args.dir}: cannot write the figures: "
                         f"{err.strerror or err}")
    for p in paths:
        print(p)
    return EXIT_OK


def cmd_bench(args) -> int:
    from ..experiments.bench import main_bench

    return main_bench(args)


def _int_list(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers")
    if not vals or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: sizes must be >= 1")
    return vals


# ----------------------------------------------------------------------------- parser
def _formatter(raw: bool = False):
    """rich-argparse's help formatter (colour on a terminal only)."""
    from rich_argparse import RawDescriptionRichHelpFormatter, RichHelpFormatter

    base = RawDescriptionRichHelpFormatter if raw else RichHelpFormatter
    return type("Formatter", (base,), {"group_name_formatter": staticmethod(str)})


def _add_limits(p):
    from ..spec.model import Limits

    d = Limits()
    g = p.add_argument_group("size limits", "files beyond them are refused before anything "
                             "is built; raise them deliberately")
    g.add_argument("--max-uavs", type=int, metavar="N",
                   help=f"most UAVs a file may hold (default {d.max_uavs:,})")
    g.add_argument("--max-steps", type=int, metavar="N",
                   help=f"most control steps, duration / dt (default {d.max_steps:,})")
    g.add_argument("--max-obstacles", type=int, metavar="N",
                   help=f"most obstacles (default {d.max_obstacles:,})")
    g.add_argument("--max-agent-steps", type=float, metavar="N",
                   help=f"most UAVs x steps x substeps (default {d.max_agent_steps:.3g})")
    g = p.add_argument_group("input limits", "checked before a file is parsed "
                             "(docs/limits.md)")
    g.add_argument("--max-file-bytes", type=int, metavar="N",
                   help=f"a scenario file's size [bytes] (default {d.max_file_bytes:,})")
    g.add_argument("--max-nesting", type=int, metavar="N",
                   help=f"arrays / tables open at once (default {d.max_nesting})")
    g.add_argument("--max-key-segments", type=int, metavar="N",
                   help=f"parts of a dotted key (default {d.max_key_segments})")
    g.add_argument("--max-key-length", type=int, metavar="N",
                   help=f"characters of a key (default {d.max_key_length})")
    g.add_argument("--max-number-digits", type=int, metavar="N",
                   help=f"digits of a number (default {d.max_number_digits})")
    g.add_argument("--max-coordinate", type=float, metavar="X",
                   help=f"|coordinate| and lengths [m] (default {d.max_coordinate:g})")


def _add_set(p):
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key by its dotted path, VALUE in TOML syntax, "
                        "e.g. protocol.k2=0 or duration=60 (repeatable)")


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1")
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1")
    return v


def _add_executor(p):
    g = p.add_argument_group("where the runs go (one of)").add_mutually_exclusive_group()
    g.add_argument("--jobs", type=_positive, metavar="N",
                   help="local worker processes (default: one per core)")
    g.add_argument("--dask-local", type=_positive, metavar="N",
                   help="a Dask LocalCluster of N worker processes on 127.0.0.1")
    g.add_argument("--scheduler", metavar="ADDR",
                   help="a running Dask scheduler, e.g. tcp://127.0.0.1:8786")


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__
    from ..io.viewer import DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT

    ap = argparse.ArgumentParser(prog="testbed", description=__doc__, epilog=EPILOG,
                                 formatter_class=_formatter(raw=True))
    ap.add_argument("--version", action="version", version=f"testbed {__version__}",
                    help="print the version and exit")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    fmt = _formatter()

    p = sub.add_parser("run", help="fly a scenario; writes summary.json and run.rrd",
                       description="Fly a scenario to its end and write summary.json, "
                       "scenario.json, contacts.json, series.npz and run.rrd to --out.",
                       formatter_class=fmt)
    p.add_argument("file", help="scenario file, or the name of a bundled one (testbed list)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/NAME, NAME "
                   "the scenario's name)")
    _add_set(p)
    p.add_argument("--no-record", action="store_true", help="write no run.rrd (default: "
                   "record every step)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, compile notice or "
                   "result table (default: shown)")
    p.add_argument("--force", action="store_true", help="overwrite a run already in --out "
                   "(default: refuse)")
    p.add_argument("--expect", action="append", metavar="KEY<=VALUE",
                   help="check a summary key by dotted path with <=, >= or ==, e.g. "
                        "contacts.uav_uav==0 (repeatable; keys are checked before the run; "
                        "exit 1 when one fails)")
    p.add_argument("--plots", action="store_true", help="also write PNG figures to "
                   "DIR/figures/ (default: none)")
    v = p.add_argument_group("watching the run", "a viewer that cannot be reached is exit 2, "
                             "before the run starts")
    v.add_argument("--spawn", action="store_true",
                   help="start Rerun's native viewer and stream to it (needs a display)")
    v.add_argument("--connect", metavar="ADDR", help="stream to a running Rerun viewer: "
                   "HOST:PORT or rerun+http://HOST:PORT/proxy")
    v.add_argument("--serve", action="store_true",
                   help="serve Rerun's web viewer on 127.0.0.1 and stream to it; prints the "
                        "URL, keeps serving after the run until Ctrl-C (for a machine "
                        "without a display: ssh -L PORT:127.0.0.1:PORT)")
    v.add_argument("--web-port", type=int, default=DEFAULT_WEB_PORT, metavar="PORT",
                   help="--serve's HTTP port (default %(default)s)")
    v.add_argument("--grpc-port", type=int, default=DEFAULT_GRPC_PORT, metavar="PORT",
                   help="--serve's gRPC port, where the run streams (default %(default)s)")
    p.add_argument("--recorder-timeout", type=float, default=20.0, metavar="S",
                   help="seconds the recorder's start and close may take [s] (default "
                        "%(default)s)")
    _add_limits(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("validate", help="check scenario files without running them",
                       description="Check scenario files as run would, and print the "
                       "warnings run would print.", formatter_class=fmt)
    p.add_argument("files", nargs="+", metavar="FILE",
                   help="scenario files or bundled names")
    _add_set(p)
    p.add_argument("--quiet", action="store_true", help="print problems and warnings only "
                   "(default: one ok line per file too)")
    _add_limits(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("repeat", help="run a scenario over seeds; min / median / max of the summary",
                       description="Run a scenario once per seed in parallel processes (no "
                       "recording) and print min / median / max of every numeric summary key.",
                       formatter_class=fmt)
    p.add_argument("file", help="scenario file, or the name of a bundled one")
    p.add_argument("--seeds", default="0-9", help="seeds, e.g. 0-19 or 1,4,7 (default %(default)s)")
    _add_set(p)
    p.add_argument("--workers", type=int, metavar="N",
                   help="parallel processes (default: one per core)")
    p.add_argument("--json", metavar="FILE", help="also write every summary and the table")
    p.add_argument("--max-seeds", type=int, default=10_000, metavar="N",
                   help="seeds in one call at most (default 10,000)")
    _add_limits(p)
    p.set_defaults(func=cmd_repeat)

    p = sub.add_parser("sweep", help="a study: runs over seeds, a grid and random draws, "
                       "on a process pool or a Dask cluster")
    p.add_argument("study", help="study file (TOML: scenario, seeds, [set], [grid], [random])")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/sweep-NAME)")
    p.add_argument("--resume", action="store_true", help="run only the runs DIR lacks")
    p.add_argument("--record", action="store_true", help="also write each run's run.rrd and "
                   "summary.json to DIR/runs/RUN/ (the workers must see DIR)")
    p.add_argument("--run-log", metavar="FILE", help="each finished run appends a JSON line "
                   "(run, host, pid, start, end) to FILE")
    p.add_argument("--max-runs", type=int, metavar="N", help="runs in one study at most")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no table")
    _add_executor(p)
    _add_limits(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("falsify", help="search a box around a scenario for its worst run "
                       "(CMA-ES)")
    p.add_argument("file", help="scenario file (or the name of a bundled scenario)")
    p.add_argument("--vary", action="append", required=True, metavar="KEY=±DELTA",
                   help="move the numbers at KEY (* over arrays) by at most DELTA (repeatable)")
    p.add_argument("--minimize", metavar="KEY", help="the summary key to minimise")
    p.add_argument("--maximize", metavar="KEY", help="the summary key to maximise")
    p.add_argument("--budget", type=int, default=200, help="runs in all (default 200)")
    p.add_argument("--seed", type=int, default=0, help="the search's seed (default 0)")
    p.add_argument("--popsize", type=_positive, help="runs per generation "
                   "(default 4 + 3 ln d)")
    p.add_argument("--method", choices=("cma", "random"), default="cma",
                   help="CMA-ES (default) or uniform random search of the box")
    p.add_argument("--controller", metavar="NAME", help="the controller to fly")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key by dotted path (repeatable)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/falsify-NAME)")
    p.add_argument("--force", action="store_true", help="overwrite a search in --out")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    _add_executor(p)
    _add_limits(p)
    p.set_defaults(func=cmd_falsify)

    p = sub.add_parser("report", help="the HTML report of a sweep or falsify directory")
    p.add_argument("dir", help="a sweep's or falsify's --out directory (with study.json)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("compare", help="controllers side by side over scenarios and seeds",
                       description="Fly every controller on every scenario and seed (the same "
                       "jittered starts, physics and contact audit) and write compare.json, "
                       "figures and one replay per scenario to --out.", formatter_class=fmt)
    p.add_argument("files", nargs="+", metavar="SCENARIO", help="scenario files or bundled names")
    p.add_argument("--controllers", default="paper,apf,cbf,orca",
                   help="comma-separated: bundled controllers, or CONTROLLER+FILTER such as "
                        "paper+cbf (default %(default)s)")
    p.add_argument("--seeds", default="0-19", help="e.g. 0-19 or 1,4,7 (default %(default)s)")
    _add_set(p)
    p.add_argument("--jitter", type=float, default=0.5, metavar="M",
                   help="start jitter [m] where a scenario sets none (default %(default)s; the "
                        "seeds draw it)")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="parallel processes (default: one per core)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/compare)")
    p.add_argument("--expect", action="append", metavar="CTRL:KEY<=VALUE",
                   help="a summary check every run of one controller must pass (repeatable)")
    p.add_argument("--fused", action="store_true",
                   help="the paper's law on its fused compiled step (faster, the same values; "
                        "its compute time per step is then not measured)")
    p.add_argument("--no-figures", action="store_true", help="no PNG figures (default: drawn)")
    p.add_argument("--no-record", action="store_true", help="no .rrd replays (default: written)")
    _add_limits(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("plot", help="figures (PNG) of an existing run directory",
                       description="Draw the figures of a run written by testbed run.",
                       formatter_class=fmt)
    p.add_argument("dir", help="a run's --out directory (summary.json, series.npz, scenario.json)")
    p.add_argument("--out", metavar="DIR", help="where the PNGs go (default DIR/figures)")
    p.add_argument("--max-read-bytes", type=int, default=2 << 30, metavar="N",
                   help="series.npz's arrays, uncompressed, at most [bytes] (default 2 GiB)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("bench", help="cost per control step against the engine's floor",
                       description="Time the control step on generated swarms against the "
                       "bare engine (see docs/performance.md).", formatter_class=fmt)
    p.add_argument("--n", type=_int_list, default=[5, 100, 1000, 10000], metavar="N[,N...]",
                   help="swarm sizes, comma-separated (default 5,100,1000,10000)")
    p.add_argument("--steps", type=int, metavar="K",
                   help="timed control steps per run (default 1000; 100 above N = 1000)")
    p.add_argument("--repeats", type=int, default=5, metavar="R",
                   help="rounds per size: floor, full, norecord, naive back to back; times are "
                        "the rounds' medians (default %(default)s)")
    p.add_argument("--quick", action="store_true", help="a small, fast version (CI)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--profile", type=_int_list, metavar="N[,N...]",
                   help="also profile the full step at these sizes (cProfile: own time by "
                        "part of the step, top functions)")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("list", help="print the bundled scenarios",
                       description="The bundled scenarios: names to give run, validate, "
                       "repeat.", formatter_class=fmt)
    p.set_defaults(func=cmd_list)
    return ap


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # a run's signal handlers go in first, before the parser and every import
    early = _Signals().install() if argv[:1] == ["run"] else None
    try:
        return _main(argv, early)
    finally:
        if early is not None:
            early.restore()


def _main(argv, early) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    args.signals = early
    try:
        return args.func(args)
    except UsageError as err:
        print(f"testbed: {err}", file=sys.stderr)
        return EXIT_INVALID
    except BrokenPipeError:
        return EXIT_OK
    except KeyboardInterrupt:  # Ctrl-C outside a run (validate, plot, repeat, start-up)
        print(f"testbed {args.command}: interrupted", file=sys.stderr)
        return 128 + signal.SIGINT
    except MemoryError:
        print(f"testbed {args.command}: out of memory", file=sys.stderr)
        return EXIT_FAILED
    except OSError as err:  # a path given on the command line that cannot be used
        where = f" {err.filename}" if err.filename else ""
        print(f"testbed {args.command}:{where}: {err.strerror or err}", file=sys.stderr)
        return EXIT_INVALID


if __name__ == "__main__":
    sys.exit(main())
