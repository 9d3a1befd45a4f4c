"""testbed: fly UAV swarm scenarios in a 2-D physics engine, record them, check the results.

Each command takes a scenario file (TOML) or the name of a bundled scenario (`testbed
list`). A run writes summary.json (the numbers), run.rrd (a Rerun recording) and, with
--plots, PNG figures to its --out directory.
"""

from __future__ import annotations

import argparse
import signal
import sys

from . import bench, compare, falsify, listing, plot, repeat, report, run, sweep, validate
from ..loop.watchdog import UserCodeError
from .display import formatter
from .exits import EXIT_FAILED, EXIT_INVALID, EXIT_OK, UsageError
from .signals import Signals

EPILOG = """\
examples:
  testbed list                                   the bundled scenarios
  testbed run case2                              fly the paper's Case 2 -> runs/case2/
  testbed run case2 --plots --set duration=60    a minute of it, with figures
  testbed run case2 --expect contacts.uav_uav==0 --expect 'all_arrived_time<=250'
  testbed run case2 --serve                      watch it in a browser (127.0.0.1:9090)
  testbed validate my.toml                       check a file without running it
  testbed repeat case2 --seeds 0-19 --set jitter=1e-6
  testbed compare case2 swap --controllers paper,apf,cbf,orca --seeds 0-4
  testbed plot runs/case2                        figures of a finished run
  testbed bench --quick                          cost per control step

exit codes:
  0    the run finished (and every --expect held)
  1    the run failed (a non-finite state, a plug-in controller that raised or
       blocked) or an --expect did not hold
  2    invalid input: one line per problem, FILE: dotted.path: what is wrong
  130  stopped by Ctrl-C, 143 by SIGTERM (outputs written up to the last step)
"""

# the sub-commands in the order of the help: each module's add_parser(sub, fmt) adds its
# sub-command, its flags and its function (args.func)
COMMANDS = (run, validate, repeat, sweep, falsify, report, compare, plot, bench, listing)


class Parser(argparse.ArgumentParser):
    """argparse's parser whose usage error is one line (``PROG: error: what (see PROG
    --help)``, exit 2) instead of the usage text and the error; its sub-parsers too."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """``testbed``'s parser: --version and one sub-command per module of ``COMMANDS``."""
    from .. import __version__

    ap = Parser(prog="testbed", description=__doc__, epilog=EPILOG,
                                 formatter_class=formatter(raw=True))
    ap.add_argument("--version", action="version", version=f"testbed {__version__}",
                    help="print the version and exit")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    fmt = formatter()
    for command in COMMANDS:
        command.add_parser(sub, fmt)
    return ap


def main(argv=None) -> int:
    """``testbed``'s exit code for ``argv``; a Ctrl-C at any point of the start-up (before
    a command's own handling) is exit 130 with one line, no traceback."""
    argv = sys.argv[1:] if argv is None else list(argv)
    early = None
    try:
        # a run's signal handlers go in first, before the parser and every import
        early = Signals().install() if argv[:1] == ["run"] else None
        return _main(argv, early)
    except KeyboardInterrupt:
        print("testbed: interrupted", file=sys.stderr)
        return 128 + signal.SIGINT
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
    from ..io.rundir import OutputError

    try:
        return args.func(args)
    except OutputError as err:  # an output that could not be written after the work
        print(f"testbed: {err}", file=sys.stderr)
        return EXIT_FAILED
    except UsageError as err:
        print(f"testbed: {err}", file=sys.stderr)
        return EXIT_INVALID
    except UserCodeError as err:  # a plug-in's factory that raised, exited or blocked
        print(f"testbed {args.command}: {err}", file=sys.stderr)
        return EXIT_FAILED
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
