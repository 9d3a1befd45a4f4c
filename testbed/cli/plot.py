"""``testbed plot``: the figures (PNG) of a finished run directory."""

from __future__ import annotations

from pathlib import Path

from .exits import EXIT_OK, UsageError
from .flags import positive


def add_parser(sub, fmt) -> None:
    p = sub.add_parser("plot", help="figures (PNG) of an existing run directory",
                       description="Draw the figures of a run written by testbed run.",
                       formatter_class=fmt)
    p.add_argument("dir", help="a run's --out directory (summary.json, series.npz, scenario.json)")
    p.add_argument("--out", metavar="DIR", help="where the PNGs go (default DIR/figures)")
    p.add_argument("--max-read-bytes", type=positive, default=2 << 30, metavar="N",
                   help="series.npz's arrays, uncompressed, at most [bytes] (default 2 GiB)")
    p.set_defaults(func=cmd_plot)


def cmd_plot(args) -> int:
    from ..io.plots import FIGURES, write_figures
    from ..io.rundir import OutputError, RunDirError, check_names
    from ..spec.scenario import ScenarioError

    out = Path(args.out) if args.out else Path(args.dir) / "figures"
    where = f"--out {out}" if args.out else str(out)
    try:  # before anything is read or drawn: no link, FIFO or device node written through
        if not args.out:
            check_names(Path(args.dir), (), ("figures",), str(args.dir))
        check_names(out, FIGURES, (), where)
        paths = write_figures(Path(args.dir), out, max_read_bytes=args.max_read_bytes)
    except OutputError as err:
        raise UsageError(str(err))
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
