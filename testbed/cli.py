"""The ``testbed`` command line: parse, call, map errors to exit codes; nothing else.

Exit codes: 0 the run finished (and every --expect held); 1 the run failed (non-finite
state) or an --expect check failed; 2 invalid input; 130 / 143 interrupted by SIGINT /
SIGTERM (outputs up to the last finished step are written).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import operator
import os
import signal
import sys
import time
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_INVALID = 0, 1, 2

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"


class UsageError(Exception):
    """Bad command-line input (exit 2)."""


# ----------------------------------------------------------------------------- helpers
def bundled_scenarios() -> list[Path]:
    return sorted(SCENARIO_DIR.glob("*.toml")) if SCENARIO_DIR.is_dir() else []


def resolve_scenario(arg: str) -> Path:
    """A path, or the name of a bundled scenario (``case2`` -> scenarios/case2.toml)."""
    p = Path(arg)
    if p.exists() or p.suffix == ".toml" or os.sep in arg:
        return p
    candidate = SCENARIO_DIR / f"{arg}.toml"
    return candidate if candidate.exists() else p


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

    return load_scenario(resolve_scenario(path), overrides=args.set or (), limits=_limits(args))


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
    return str(v)


def result_table(summary: dict) -> str:
    rows = [
        ("scenario", summary["scenario"]),
        ("completed", summary["completed"]),
        ("steps / sim time", f"{summary['steps']} / {summary['sim_time']:.6g} s"),
        ("contacts uav-obstacle", summary["contacts"]["uav_obstacle"]),
        ("contacts uav-uav", summary["contacts"]["uav_uav"]),
        ("  missed by engine", summary["contacts"]["missed_by_engine"]),
        ("min separation [m]", summary["min_separation"]),
        ("min clearance [m]", summary["min_clearance"]),
        ("formation error final [m]", summary["formation_error_final"]),
        ("time to formation [s]", summary["time_to_formation"]),
        ("goal distance final [m]", summary["goal_distance_final"]),
        ("centre goal time [s]", summary.get("centre_goal_time")),
        ("UAVs arrived", summary.get("arrived_count")),
        ("  all arrived at [s]", summary.get("all_arrived_time")),
        ("goal reached (every UAV)", summary.get("goal_reached")),
        ("UAVs trapped", summary.get("trapped_count")),
        ("wall time [s]", summary.get("wall_time")),
        ("  of which set-up [s]", summary.get("setup_time")),
        ("realtime factor", summary.get("realtime_factor")),
    ]
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"  {k:<{w}}  {_fmt(v)}" for k, v in rows)


class Progress:
    """A one-line progress bar on stderr, shown only on a terminal and after 2 s."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.shown = False

    def __call__(self, k: int, total: int) -> None:
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        if el < 2.0:
            return
        frac = k / max(total, 1)
        bar = "#" * int(30 * frac)
        eta = el / frac - el if frac > 0 else 0.0
        sys.stderr.write(f"\r  [{bar:<30}] {100 * frac:5.1f}%  step {k}/{total}  eta {eta:5.0f} s")
        sys.stderr.flush()
        self.shown = True

    def done(self) -> None:
        if self.shown:
            sys.stderr.write("\r" + " " * 79 + "\r")
            sys.stderr.flush()


# ----------------------------------------------------------------------------- commands
def cmd_validate(args) -> int:
    from .scenario import ScenarioError

    status = EXIT_OK
    for path in args.files:
        try:
            sc = _load(args, path)
        except ScenarioError as err:
            print(err, file=sys.stderr)
            status = EXIT_INVALID
            continue
        if not args.quiet:
            print(f"{path}: ok ({sc.n_uavs} UAVs, {len(sc.obstacles)} obstacles, "
                  f"{sc.n_steps} steps x {sc.resolved_substeps} substeps)")
        from .verdict import topology_report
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


def cmd_run(args) -> int:
    from .record import NullRecorder, RerunRecorder
    from .scenario import ScenarioError
    from .sim import StopRequest, simulate, write_outputs

    try:
        sc = _load(args, args.file)
        expects = [parse_expect(e) and e for e in (args.expect or [])]
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return EXIT_INVALID
    out = Path(args.out) if args.out else Path("runs") / sc.name
    _prepare_out(out, args.force)

    if args.no_record and not (args.spawn or args.connect):
        recorder = NullRecorder()
    else:
        recorder = RerunRecorder(None if args.no_record else out / "run.rrd",
                                 spawn=args.spawn, connect=args.connect)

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
        print(result_table(s))
        print(f"  outputs: {out}/")
    status = EXIT_OK
    if expects:
        for text, ok, detail in check_expectations(s, expects):
            print(f"  expect {text}: {'PASS' if ok else 'FAIL'} ({detail})")
            if not ok:
                status = EXIT_FAILED
    if "interrupted" in s:
        print(f"{args.file}: {s['failure']}", file=sys.stderr)
        return 128 + int(s["interrupted"])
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
    w = max(len(k) for k in table) if table else 10
    print(f"{sc.name}: {len(seeds)} runs (seeds {args.seeds}) in {wall:.1f} s")
    print(f"  {'key':<{w}}  {'min':>12} {'median':>12} {'max':>12}  n")
    for k, row in table.items():
        print(f"  {k:<{w}}  {row['min']:>12.6g} {row['median']:>12.6g} {row['max']:>12.6g}  {row['n']}")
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
def _add_limits(p):
    g = p.add_argument_group("size limits (raise them deliberately)")
    g.add_argument("--max-uavs", type=int, metavar="N")
    g.add_argument("--max-steps", type=int, metavar="N")
    g.add_argument("--max-obstacles", type=int, metavar="N")
    g.add_argument("--max-agent-steps", type=float, metavar="N")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="testbed", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="fly a scenario; writes summary.json and run.rrd")
    p.add_argument("file", help="scenario file (or the name of a bundled scenario)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/NAME)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key by dotted path (repeatable)")
    p.add_argument("--no-record", action="store_true", help="do not write run.rrd")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no table")
    p.add_argument("--force", action="store_true", help="overwrite a run already in --out")
    p.add_argument("--expect", action="append", metavar="KEY<=VALUE",
                   help="check a summary key (<=, >=, ==); exit 1 when one fails (repeatable)")
    p.add_argument("--plots", action="store_true", help="also write figures to DIR/figures/")
    p.add_argument("--spawn", action="store_true", help="stream to a newly spawned Rerun viewer")
    p.add_argument("--connect", metavar="ADDR", help="stream to a running Rerun viewer (gRPC URL)")
    _add_limits(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("validate", help="check scenario files without running them")
    p.add_argument("files", nargs="+")
    p.add_argument("--set", action="append", metavar="KEY=VALUE")
    p.add_argument("--quiet", action="store_true")
    _add_limits(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("repeat", help="run a scenario over seeds; min / median / max of the summary")
    p.add_argument("file")
    p.add_argument("--seeds", default="0-9", help="e.g. 0-19 or 1,4,7 (default 0-9)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE")
    p.add_argument("--workers", type=int, help="parallel processes (default: one per core)")
    p.add_argument("--json", metavar="FILE", help="also write every summary and the table")
    _add_limits(p)
    p.set_defaults(func=cmd_repeat)

    p = sub.add_parser("plot", help="figures (PNG) of an existing run directory")
    p.add_argument("dir", help="a run's --out directory (summary.json, series.npz, scenario.json)")
    p.add_argument("--out", metavar="DIR", help="where the PNGs go (default DIR/figures)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("bench", help="cost per control step against the engine's floor")
    p.add_argument("--n", type=_int_list, default=[5, 100, 1000, 10000],
                   help="swarm sizes, comma-separated (default 5,100,1000,10000)")
    p.add_argument("--steps", type=int, help="timed steps per run (default 1000; 100 above N=1000)")
    p.add_argument("--repeats", type=int, default=5,
                   help="rounds per size: floor, full, norecord, naive back to back (medians)")
    p.add_argument("--quick", action="store_true", help="a small, fast version (CI)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--profile", type=_int_list, metavar="N[,N...]",
                   help="also profile the full step at these sizes (cProfile: own time by "
                        "part of the step, top functions)")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("list", help="print the bundled scenarios")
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
