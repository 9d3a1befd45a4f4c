"""The flags several commands share: --set, the size and input limits, where the runs go
(--jobs / --dask-local / --scheduler); and what they give the commands."""

from __future__ import annotations

import argparse
import math

LIMIT_FLAGS = ("max_uavs", "max_steps", "max_obstacles", "max_agent_steps", "max_file_bytes",
               "max_nesting", "max_key_segments", "max_key_length", "max_number_digits",
               "max_coordinate")


def _number(convert, floor: float, strict: bool, said: str):
    """An argparse type: ``convert(text)`` (int or float), finite and above ``floor``
    (``strict``) or at least it; refused with "expected ``said``"."""
    def parse(text: str):
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {said}") from None
        if not (math.isfinite(v) and (v > floor if strict else v >= floor)):
            raise argparse.ArgumentTypeError(f"{text!r}: expected {said}")
        return v

    return parse


positive = _number(int, 1, False, "an integer >= 1")
nonnegative = _number(int, 0, False, "an integer >= 0")
positive_float = _number(float, 0.0, True, "a finite number > 0")  # nan, inf, 0, < 0 refused
nonnegative_float = _number(float, 0.0, False, "a finite number >= 0")


def add_set(p) -> None:
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key by its dotted path, VALUE in TOML syntax, "
                        "e.g. protocol.k2=0 or duration=60 (repeatable)")


def add_limits(p) -> None:
    """--max-uavs ... --max-coordinate (``LIMIT_FLAGS``), default None: the Limits' own.
    Each is refused by the parser, before any work, unless it is an integer >= 1 (a
    finite number > 0 for --max-agent-steps and --max-coordinate; --max-obstacles may
    be 0): nan, 0 or a negative limit would switch the check off or refuse everything."""
    from ..spec.model import Limits

    d = Limits()
    g = p.add_argument_group("size limits", "files beyond them are refused before anything "
                             "is built; raise them deliberately")
    g.add_argument("--max-uavs", type=positive, metavar="N",
                   help=f"most UAVs a file may hold (default {d.max_uavs:,})")
    g.add_argument("--max-steps", type=positive, metavar="N",
                   help=f"most control steps, duration / dt (default {d.max_steps:,})")
    g.add_argument("--max-obstacles", type=nonnegative, metavar="N",
                   help=f"most obstacles (default {d.max_obstacles:,})")
    g.add_argument("--max-agent-steps", type=positive_float, metavar="N",
                   help=f"most UAVs x steps x substeps (default {d.max_agent_steps:.3g})")
    g = p.add_argument_group("input limits", "checked before a file is parsed "
                             "(docs/limits.md)")
    g.add_argument("--max-file-bytes", type=positive, metavar="N",
                   help=f"a scenario file's size [bytes] (default {d.max_file_bytes:,})")
    g.add_argument("--max-nesting", type=positive, metavar="N",
                   help=f"arrays / tables open at once (default {d.max_nesting})")
    g.add_argument("--max-key-segments", type=positive, metavar="N",
                   help=f"parts of a dotted key (default {d.max_key_segments})")
    g.add_argument("--max-key-length", type=positive, metavar="N",
                   help=f"characters of a key (default {d.max_key_length})")
    g.add_argument("--max-number-digits", type=positive, metavar="N",
                   help=f"digits of a number (default {d.max_number_digits})")
    g.add_argument("--max-coordinate", type=positive_float, metavar="X",
                   help=f"|coordinate| and lengths [m] (default {d.max_coordinate:g})")


def add_watchdog(p) -> None:
    """--step-timeout, --build-timeout, --debug: the time limits on plug-in code."""
    from ..loop.watchdog import BUILD_TIMEOUT, STEP_TIMEOUT

    g = p.add_argument_group("plug-in code", "a controller or filter named "
                             "'package.module:factory' runs under time limits "
                             "(docs/limits.md); 0 turns a limit off")
    g.add_argument("--step-timeout", type=float, default=STEP_TIMEOUT, metavar="S",
                   help="seconds one call of its controller, filter or summary() may take "
                        "(default %(default)s)")
    g.add_argument("--build-timeout", type=float, default=BUILD_TIMEOUT, metavar="S",
                   help="seconds its factory (and its module's import) may take (default "
                        "%(default)s)")
    g.add_argument("--debug", action="store_true",
                   help="print the traceback of a plug-in's error (default: one line)")


def debug_logging(args) -> None:
    """With --debug, the tracebacks that testbed logs at DEBUG level go to stderr."""
    if args.debug:
        import logging

        logging.basicConfig(level=logging.WARNING, format="%(message)s")
        logging.getLogger("testbed").setLevel(logging.DEBUG)


def limits(args):
    """The Limits of a command with ``add_limits``'s flags: those given, the rest default."""
    from ..spec.model import Limits

    kw = {}
    for name in LIMIT_FLAGS:
        v = getattr(args, name)
        if v is not None:
            kw[name] = v
    return Limits(**kw)


def add_executor(p) -> None:
    g = p.add_argument_group("where the runs go (one of)").add_mutually_exclusive_group()
    g.add_argument("--jobs", type=positive, metavar="N",
                   help="local worker processes (default: one per core)")
    g.add_argument("--dask-local", type=positive, metavar="N",
                   help="a Dask LocalCluster of N worker processes on 127.0.0.1")
    g.add_argument("--scheduler", metavar="ADDR",
                   help="a running Dask scheduler, e.g. tcp://127.0.0.1:8786")


def executor_args(args) -> dict:
    """``make_executor``'s keywords from ``add_executor``'s flags."""
    return {"jobs": args.jobs, "dask_local": args.dask_local, "scheduler": args.scheduler}
