"""testbed: fly UAV swarm scenarios in a 2-D physics engine, record them, check the results.

Each command takes a scenario file (TOML) or the name of a bundled scenario (`testbed
list`). A run writes summary.json (the numbers), run.rrd (a Rerun recording) and, with
--plots, PNG figures to its --out directory.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import operator
import signal
import sys
import time
from pathlib import Path

from .bundled import bundled_scenarios, resolve_scenario  # noqa: F401 (used by callers)

EXIT_OK, EXIT_FAILED, EXIT_INVALID = 0, 1, 2

EPILOG = """\
examples:
  testbed list                                   the bundled scenarios
  testbed run case2                              fly the paper's Case 2 -> runs/case2/
  testbed run case2 --plots --set duration=60    a minute of it, with figures
  testbed run case2 --expect contacts.uav_uav==0 --expect goal_time<=250
  testbed run case2 --serve                      watch it in a browser (127.0.0.1:9090)
  testbed validate my.toml                       check a file without running it
  testbed repeat case2 --seeds 0-19 --set jitter=1e-6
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


# ----------------------------------------------------------------------------- helpers
def _limits(args):
    from .scenario import Limits

    kw = {}
    for name in ("max_uavs", "max_steps", "max_obstacles", "max_agent_steps"):
        v = getattr(args, name, None)
        if v is not None:
            kw[name] = v
    return Limits(**kw)


def _load(args, path):
    from .scenario import load_scenario

    return load_scenario(path, overrides=args.set or (), limits=_limits(args))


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
        ("goal time", summary["goal_time"], "s"),
        ("goal reached", summary["goal_reached"], ""),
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
def cmd_validate(args) -> int:
    from .scenario import ScenarioError
    from .sim import scenario_warnings

    status = EXIT_OK
    for path in args.files:
        try:
            sc = _load(args, path)
        except ScenarioError as err:
            print(err, file=sys.stderr)
            status = EXIT_INVALID
            continue
        for w in scenario_warnings(sc):  # the warnings `run` prints
            print(f"{path}: warning: {w}", file=sys.stderr)
        if not args.quiet:
            print(f"{path}: ok ({sc.n_uavs} UAVs, {len(sc.obstacles)} obstacles, "
                  f"{sc.n_steps} steps x {sc.resolved_substeps} substeps)")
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


def _prepare_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any((out / f).exists() for f in ("summary.json", "run.rrd")) and not force:
        raise UsageError(f"--out {out}: already holds a run (summary.json / run.rrd); "
                         f"use --force to overwrite or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    if force:
        for f in ("summary.json", "run.rrd", "contacts.json", "series.npz"):
            (out / f).unlink(missing_ok=True)


def summary_keys(scenario) -> set[str]:
    """The dotted keys of the summary a run of ``scenario`` writes (from a run of one step,
    nothing recorded), and those only some runs add."""
    from dataclasses import replace

    from .sim import simulate
    from .sweep import flatten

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
    from .viewer import check_connect, check_spawn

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


def cmd_run(args) -> int:
    from .fast.kernels import cache_cold
    from .record import NullRecorder, RerunRecorder
    from .scenario import ScenarioError
    from .sim import StopRequest, simulate, write_outputs
    from .viewer import ViewerError, WebViewer, wait_for_spawned

    try:
        sc = _load(args, args.file)
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return EXIT_INVALID
    expects = [(e, parse_expect(e)) for e in (args.expect or [])]
    out = Path(args.out) if args.out else Path("runs") / sc.name
    _prepare_out(out, args.force)
    try:
        connect = _check_viewers(args)
    except ViewerError as err:
        raise UsageError(str(err)) from None
    if cache_cold() and not args.quiet:
        print(COMPILING, file=sys.stderr, flush=True)
    if expects:  # a misspelt key is noticed before the run, not after it
        _check_expect_keys(expects, summary_keys(sc))

    web = None
    try:
        if args.serve:
            web = WebViewer(web_port=args.web_port, grpc_port=args.grpc_port)
            connect = web.grpc
            print(f"  watch in a browser: {web.url}", flush=True)
        if args.no_record and not (args.spawn or connect):
            recorder = NullRecorder()
        else:
            recorder = RerunRecorder(None if args.no_record else out / "run.rrd",
                                     spawn=args.spawn, connect=connect)
            if args.spawn:
                try:
                    wait_for_spawned()
                except ViewerError:
                    recorder.close()
                    raise
    except ViewerError as err:
        if web is not None:
            web.stop()
        raise UsageError(str(err)) from None

    # SIGINT / SIGTERM only record the request; the run stops at the next step boundary
    stop = StopRequest()
    old = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    progress = Progress(not args.quiet)
    # the objects made so far (mostly the libraries' modules, ~150,000) are left out of the
    # collector's full passes during the run: one such pass over them takes 50-70 ms here
    gc.freeze()
    try:
        result = simulate(sc, recorder, progress=progress, stop=stop)
    finally:
        gc.unfreeze()
        for sig, handler in old.items():
            signal.signal(sig, handler)
        progress.done()
    write_outputs(result, out)
    if args.plots and result.positions is not None:
        from .plots import write_figures

        write_figures(result, out / "figures")
    s = result.summary
    for w in result.warnings:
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
    if "interrupted" in s:
        if web is not None:
            web.stop()
        print(f"{args.file}: {s['failure']}", file=sys.stderr)
        return 128 + int(s["interrupted"])
    if web is not None:
        _serve_until_stopped(web)
    if s.get("failure"):
        print(f"{args.file}: run failed: {s['failure']}", file=sys.stderr)
        return EXIT_FAILED
    return status


def cmd_repeat(args) -> int:
    from .scenario import ScenarioError
    from .sweep import describe, parse_seeds, repeat

    try:
        sc = _load(args, args.file)
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return EXIT_INVALID
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as err:
        raise UsageError(f"--seeds {args.seeds}: {err} (use e.g. 0-19 or 1,4,7)")
    t0 = time.perf_counter()
    summaries = repeat(sc, seeds, workers=args.workers)
    wall = time.perf_counter() - t0
    table = describe(summaries)
    print(f"{sc.name}: {len(seeds)} runs (seeds {args.seeds}) in {wall:.1f} s")
    _table(None, [("key", "left"), ("unit", "left"), ("min", "right"), ("median", "right"),
                  ("max", "right"), ("runs", "right")],
           [(k, unit_of(k), _fmt(r["min"]), _fmt(r["median"]), _fmt(r["max"]), str(r["n"]))
            for k, r in table.items() if k not in RUN_FACTS])
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"scenario": sc.name, "seeds": seeds, "summaries": summaries, "table": table},
            indent=1) + "\n")
    return EXIT_OK


def cmd_plot(args) -> int:
    from .plots import write_figures

    try:
        paths = write_figures(Path(args.dir), Path(args.out) if args.out else None)
    except (FileNotFoundError, ValueError) as err:
        raise UsageError(str(err))
    for p in paths:
        print(p)
    return EXIT_OK


def cmd_bench(args) -> int:
    from .bench import main_bench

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
    from .scenario import Limits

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


def _add_set(p):
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key by its dotted path, VALUE in TOML syntax, "
                        "e.g. protocol.k2=0 or duration=60 (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .viewer import DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT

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
    _add_limits(p)
    p.set_defaults(func=cmd_repeat)

    p = sub.add_parser("plot", help="figures (PNG) of an existing run directory",
                       description="Draw the figures of a run written by testbed run.",
                       formatter_class=fmt)
    p.add_argument("dir", help="a run's --out directory (summary.json, series.npz, scenario.json)")
    p.add_argument("--out", metavar="DIR", help="where the PNGs go (default DIR/figures)")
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
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    try:
        return args.func(args)
    except UsageError as err:
        print(f"testbed: {err}", file=sys.stderr)
        return EXIT_INVALID
    except BrokenPipeError:
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
