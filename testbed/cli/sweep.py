"""``testbed sweep``: a study's runs (seeds, a grid, random draws) on a process pool or a
Dask cluster; its table, its report."""

from __future__ import annotations

import sys
from pathlib import Path

from ..spec.bundled import resolve_scenario
from .common import write_report
from .extras import require_sweep
from .exits import EXIT_FAILED, EXIT_INVALID, EXIT_OK, UsageError
from .flags import add_executor, add_limits, executor_args, limits, positive
from .signals import install, restore


def add_parser(sub, fmt) -> None:
    p = sub.add_parser("sweep", help="a study: runs over seeds, a grid and random draws, "
                       "on a process pool or a Dask cluster",
                       description="Run a study file's runs (its scenario over seeds, a grid "
                       "of values and random draws) on a process pool or a Dask cluster and "
                       "write study.json, results.parquet (one row per run), stats.json (mean "
                       "and 95% CI per grid point and controller) and report.html to --out; --resume runs "
                       "only the runs the directory lacks (see docs/sweeps.md). Needs the "
                       'sweep extra: pip install "testbed\\[sweep]".', formatter_class=fmt)
    p.add_argument("study", help="study file (TOML: scenario, seeds, [set], [grid], [random])")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/sweep-NAME)")
    p.add_argument("--resume", action="store_true", help="run only the runs DIR lacks")
    p.add_argument("--record", action="store_true", help="also write each run's run.rrd and "
                   "summary.json to DIR/runs/RUN/ (the workers must see DIR)")
    p.add_argument("--run-log", metavar="FILE", help="each finished run appends a JSON line "
                   "(run, host, pid, start, end) to FILE")
    p.add_argument("--max-runs", type=positive, metavar="N", help="runs in one study at most")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no table")
    p.add_argument("--run-timeout", type=float, metavar="S", help="seconds one run may take; "
                   "a run past it is killed and is a failed row (default: no limit; a "
                   "plug-in controller's call has its own limit of 10 s)")
    add_executor(p)
    add_limits(p)
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args) -> int:
    from ..experiments.executors import make_executor
    from ..experiments.sweep import Stop, SweepError, prepare_dir, run_sweep, stats_table
    from ..io.rundir import OutputError, check_target
    from ..spec.scenario import ScenarioError
    from ..spec.study import MAX_RUNS, load_study

    require_sweep(args)
    try:
        study = load_study(args.study, resolve=resolve_scenario, limits=limits(args),
                           max_runs=MAX_RUNS if args.max_runs is None else args.max_runs)
        specs = study.runs(limits(args))
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return EXIT_INVALID
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{study.name}"
    try:
        if args.run_log:  # before the first run: a bad log would fail every run
            check_target(Path(args.run_log), "--run-log")
        done = prepare_dir(study, out, args.resume)
    except (SweepError, OutputError) as err:
        raise UsageError(str(err))
    stop = Stop()
    old = install(stop)
    ex = None
    try:
        ex = make_executor(**executor_args(args))
        if not args.quiet:
            print(f"{study.name}: {study.n_runs} runs ({len(done)} done) on {ex.describe()} "
                  f"-> {out}/", file=sys.stderr)
        outcome = run_sweep(study, out, ex, specs=specs, resume=args.resume, done=done,
                            record=args.record, run_log=args.run_log, stop=stop,
                            progress=not args.quiet, run_timeout=args.run_timeout or None)
    except OSError as err:  # a scheduler that cannot be reached, a directory not writable
        print(f"testbed sweep: {err}", file=sys.stderr)
        return EXIT_FAILED
    except OutputError as err:  # a study file that could not be written
        print(f"testbed: {err}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        if ex is not None:
            ex.close(kill=bool(stop.count))
        restore(old)
    failed = sum(r.get("status") != "ok" for r in outcome.rows)
    if not args.quiet:
        print(stats_table(outcome.stats, list(study.grid)))
    write_report(out, args.quiet)
    print(f"{study.name}: {len(outcome.rows)}/{study.n_runs} runs ({outcome.ran} now, "
          f"{outcome.skipped} before), {failed} failed, {outcome.wall:.1f} s; {out}/",
          file=sys.stderr)
    if outcome.interrupted:
        print(f"{args.study}: interrupted by signal {outcome.interrupted}; "
              "finish with --resume", file=sys.stderr)
        return 128 + outcome.interrupted
    if failed:  # the counts are on the line above
        print(f"{args.study}: {failed} of {len(outcome.rows)} runs failed", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK
