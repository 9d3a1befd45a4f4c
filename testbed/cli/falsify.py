"""``testbed falsify``: search a box around a scenario for its worst run (CMA-ES or random
search)."""

from __future__ import annotations

import sys
from pathlib import Path

from .common import load, write_report
from .extras import require_falsify
from .exits import EXIT_FAILED, EXIT_INVALID, EXIT_OK, UsageError
from .flags import add_executor, add_limits, executor_args, positive


def add_parser(sub, fmt) -> None:
    p = sub.add_parser("falsify", help="search a box around a scenario for its worst run "
                       "(CMA-ES)",
                       description="Search the box --vary spans around a scenario for the run "
                       "that minimises or maximises a summary key (CMA-ES, or uniform random "
                       "search), within --budget runs, and write every run's row, the worst "
                       "run's scenario file and outputs, and report.html to --out (see "
                       'docs/sweeps.md). Needs the sweep extra: pip install "testbed\\[sweep]".',
                       formatter_class=fmt)
    p.add_argument("file", help="scenario file (or the name of a bundled scenario)")
    p.add_argument("--vary", action="append", required=True, metavar="KEY=±DELTA",
                   help="move the numbers at KEY (* over arrays) by at most DELTA (repeatable)")
    p.add_argument("--minimize", metavar="KEY", help="the summary key to minimise")
    p.add_argument("--maximize", metavar="KEY", help="the summary key to maximise")
    p.add_argument("--budget", type=positive, default=200, help="runs in all (default 200)")
    p.add_argument("--seed", type=int, default=0, help="the search's seed (default 0)")
    p.add_argument("--popsize", type=positive, help="runs per generation "
                   "(default 4 + 3 ln d)")
    p.add_argument("--method", choices=("cma", "random"), default="cma",
                   help="CMA-ES (default) or uniform random search of the box")
    p.add_argument("--controller", metavar="NAME", help="the controller to fly")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key by dotted path (repeatable)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/falsify-NAME)")
    p.add_argument("--force", action="store_true", help="overwrite a search in --out")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    add_executor(p)
    add_limits(p)
    p.set_defaults(func=cmd_falsify)


def cmd_falsify(args) -> int:
    from ..experiments.executors import make_executor
    from ..experiments.falsify import build_search, falsify, parse_vary
    from ..spec.scenario import ScenarioError

    require_falsify(args)
    if bool(args.minimize) == bool(args.maximize):
        raise UsageError("give one of --minimize KEY or --maximize KEY")
    try:
        vary = [parse_vary(v) for v in args.vary]
    except ValueError as err:
        raise UsageError(str(err))
    args.set = _sets(args)
    try:
        sc = load(args, args.file)
        search = build_search(sc, vary, args.minimize or args.maximize,
                              "min" if args.minimize else "max")
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return EXIT_INVALID
    _check_objective(args, sc, search.objective)
    out = Path(args.out) if args.out else Path("runs") / f"falsify-{sc.name}"
    _check_out(out)
    if (out / "study.json").exists() and not args.force:
        raise UsageError(f"--out {out}: already holds a search; use --force or another --out")
    progress = None
    if not args.quiet and sys.stderr.isatty():
        def progress(done, budget, best):
            sys.stderr.write(f"\r  {done}/{budget} runs, best {search.objective} = {best}   ")
            sys.stderr.flush()
    with make_executor(**executor_args(args)) as ex:
        res = falsify(search, ex, out, budget=args.budget, seed=args.seed,
                      popsize=args.popsize, method=args.method, progress=progress)
    if progress is not None:
        sys.stderr.write("\n")
    write_report(out, args.quiet)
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


def _check_out(out: Path) -> None:
    """--out DIR, before any run: not a file, its study files absent or regular files,
    worst/ a directory whose run outputs are absent or regular files (no link, FIFO or
    device node is written through or replaced)."""
    from ..io.results import STUDY_FILES
    from ..io.rundir import OUTPUT_FILES, OutputError, check_names

    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    try:
        check_names(out, STUDY_FILES, ("worst",), f"--out {out}")
        check_names(out / "worst", OUTPUT_FILES, (), f"--out {out / 'worst'}")
    except OutputError as err:
        raise UsageError(str(err))


def _sets(args) -> list[str]:
    """--set, and --controller's name as one more."""
    sets = list(args.set or [])
    if args.controller:
        from ..spec.study import controller_names

        if controller_names() is None and args.controller != "paper":
            raise UsageError(f"--controller {args.controller}: scenarios of this version fly "
                             "only 'paper'")
        if controller_names() is not None:
            sets.append(f'controller.name="{args.controller}"')
    return sets


def _check_objective(args, sc, objective: str) -> None:
    """--minimize / --maximize must name a numeric summary key of a run of ``sc``."""
    import difflib

    from ..experiments.falsify import summary_keys

    keys = summary_keys(sc)
    if objective not in keys:
        close = difflib.get_close_matches(objective, keys, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise UsageError(f"--{'minimize' if args.minimize else 'maximize'} "
                         f"{objective}: not a numeric summary key{hint}")
