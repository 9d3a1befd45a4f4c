"""``testbed validate``: check scenario files as run would, without running them."""

from __future__ import annotations

import sys

from .common import load, preflight, refused_controller
from .exits import EXIT_FAILED, EXIT_INVALID, EXIT_OK
from .flags import add_limits, add_set, add_watchdog, debug_logging


def add_parser(sub, fmt) -> None:
    p = sub.add_parser("validate", help="check scenario files without running them",
                       description="Check scenario files as run would, and print the "
                       "warnings run would print.", formatter_class=fmt)
    p.add_argument("files", nargs="+", metavar="FILE",
                   help="scenario files or bundled names")
    add_set(p)
    p.add_argument("--quiet", action="store_true", help="print problems and warnings only "
                   "(default: one ok line per file too)")
    add_limits(p)
    add_watchdog(p)
    p.set_defaults(func=cmd_validate)


def cmd_validate(args) -> int:
    from ..core.verdict import topology_report
    from ..loop.watchdog import UserCodeError
    from ..spec.plausibility import scenario_warnings
    from ..spec.scenario import ScenarioError

    debug_logging(args)
    status = EXIT_OK
    for path in args.files:
        try:
            sc = load(args, path)
        except ScenarioError as err:
            print(err, file=sys.stderr)
            status = EXIT_INVALID
            continue
        try:
            refused = refused_controller(sc, sc.source or path, args.build_timeout or None)
            warnings = None if refused else preflight(args, path, sc, first_step=True)
        except UserCodeError as err:  # a plug-in that raised, exited or blocked: the next file
            print(f"{sc.source or path}: {err}", file=sys.stderr)
            status = max(status, EXIT_FAILED)
            continue
        if refused:
            print(refused, file=sys.stderr)
            status = EXIT_INVALID
            continue
        if warnings is None:
            status = EXIT_INVALID
            continue
        # the warnings `run` prints, and a graph that may not carry consensus: each once
        for w in dict.fromkeys(warnings + scenario_warnings(sc) + topology_report(sc)[1]):
            print(f"{path}: warning: {w}", file=sys.stderr)
        if not args.quiet:
            print(f"{path}: ok ({sc.n_uavs} UAVs, {len(sc.obstacles)} obstacles, "
                  f"{sc.n_steps} steps x {sc.resolved_substeps} substeps)")
    return status
