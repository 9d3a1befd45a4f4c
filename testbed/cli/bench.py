"""``testbed bench``: the cost of a control step on generated swarms against the bare
engine (testbed.experiments.bench)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from .exits import EXIT_FAILED, UsageError
from .flags import positive


def add_parser(sub, fmt) -> None:
    p = sub.add_parser("bench", help="cost per control step against the engine's floor",
                       description="Time the control step on generated swarms against the "
                       "bare engine (see docs/performance.md).", formatter_class=fmt)
    p.add_argument("--n", type=int_list, default=[5, 100, 1000, 10000], metavar="N[,N...]",
                   help="swarm sizes, comma-separated (default 5,100,1000,10000)")
    p.add_argument("--steps", type=positive, metavar="K",
                   help="timed control steps per run (default 1000; 100 above N = 1000)")
    p.add_argument("--repeats", type=positive, default=5, metavar="R",
                   help="rounds per size: floor, full, norecord, naive back to back; times are "
                        "the rounds' medians (default %(default)s)")
    p.add_argument("--controllers", type=controller_list, default=["paper"],
                   metavar="NAME[,NAME...]",
                   help="the controllers timed, comma-separated: bundled names (paper, apf, "
                        "cbf, orca) or CONTROLLER+FILTER such as paper+cbf (default paper)")
    p.add_argument("--comms", type=comms_table, metavar="KEY=VALUE[,...]",
                   help="also time each run with these links (keys delay, drop, rate, range "
                        "of [comms], e.g. delay=0.2,drop=0.1): the column comms/norec")
    p.add_argument("--quick", action="store_true", help="a small, fast version (CI)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--profile", type=int_list, metavar="N[,N...]",
                   help="also profile the full step at these sizes (cProfile: own time by "
                        "part of the step, top functions)")
    p.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    from ..experiments.bench import main_bench
    from ..io.rundir import OutputError, check_target

    if args.json:
        try:
            check_target(Path(args.json), "--json")
        except OutputError as err:
            raise UsageError(str(err))
    try:
        return main_bench(args)
    except OutputError as err:
        print(f"testbed: {err}", file=sys.stderr)
        return EXIT_FAILED


def int_list(text: str) -> list[int]:
    """An argparse type: comma-separated integers >= 1."""
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers")
    if not vals or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: sizes must be >= 1")
    return vals


def controller_list(text: str) -> list[str]:
    """An argparse type: distinct comma-separated bundled controllers, each optionally
    with a bundled filter (``paper+cbf``)."""
    from ..control.registry import CONTROLLERS, FILTERS

    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"{text!r}: expected distinct names, e.g. "
                                         "paper,apf,cbf,orca")
    for name in names:
        ctrl, _, filt = name.partition("+")
        if ctrl.strip() not in CONTROLLERS or (filt.strip() or "none") not in FILTERS:
            raise argparse.ArgumentTypeError(
                f"{name!r}: not a bundled controller (one of {', '.join(CONTROLLERS)}), "
                f"optionally +filter (one of {', '.join(f for f in FILTERS if f != 'none')})")
    return names


def comms_table(text: str) -> dict:
    """An argparse type: ``delay=0.2,drop=0.1`` -> {"delay": 0.2, "drop": 0.1}, each key one
    of [comms]'s (delay [s] >= 0, drop in [0, 1], rate [Hz] > 0, range [m] > 0)."""
    out = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        key, eq, value = part.partition("=")
        key = key.strip()
        try:
            v = float(value)
        except ValueError:
            v = math.nan
        ok = {"delay": v >= 0.0, "drop": 0.0 <= v <= 1.0, "rate": v > 0.0, "range": v > 0.0}
        if not eq or key not in ok:
            raise argparse.ArgumentTypeError(f"{part!r}: expected KEY=VALUE with KEY one of "
                                             "delay, drop, rate, range")
        if not ok[key]:
            raise argparse.ArgumentTypeError(f"{part!r}: out of range")
        out[key] = v
    if not out:
        raise argparse.ArgumentTypeError(f"{text!r}: expected e.g. delay=0.2,drop=0.1")
    return out
