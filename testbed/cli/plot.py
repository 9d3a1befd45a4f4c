"""``testbed plot``: the figures (PNG) of a finished run directory, or the success figure
of a sweep directory (one that holds ``study.json``)."""

from __future__ import annotations

from pathlib import Path

from .exits import EXIT_OK, UsageError
from .flags import positive


def add_parser(sub, fmt) -> None:
    p = sub.add_parser("plot", help="figures (PNG) of an existing run or sweep directory",
                       description="Draw the figures of a run written by testbed run; of a "
                       "sweep's --out, success.png: the success rate (Wilson 95 % band) "
                       "against --x per controller, a line style per value of --lines, a "
                       "panel per scenario.", formatter_class=fmt)
    p.add_argument("dir", help="a run's --out directory (summary.json, series.npz, "
                   "scenario.json) or a sweep's (study.json, results.parquet)")
    p.add_argument("--out", metavar="DIR", help="where the PNGs go (default DIR/figures)")
    p.add_argument("--max-read-bytes", type=positive, default=2 << 30, metavar="N",
                   help="series.npz's arrays, uncompressed, at most [bytes] (default 2 GiB)")
    p.add_argument("--x", metavar="KEY", help="a sweep: the varied key on the x axis, e.g. "
                   "grid.comms.delay (default: the study's first grid key)")
    p.add_argument("--lines", metavar="KEY", help="a sweep: a line style per value of this "
                   "key, e.g. grid.comms.drop (default: the second grid key, if any)")
    p.set_defaults(func=cmd_plot)


def _study_figure(args, out: Path) -> list[Path]:
    """success.png of a sweep directory."""
    from ..io.plots import SUCCESS_PNG, success_figure
    from ..io.results import STUDY_JSON, read_rows
    from ..io.rundir import read_json

    study = read_json(Path(args.dir) / STUDY_JSON)
    grid = list(study.get("grid") or {}) if isinstance(study, dict) else []
    x = args.x or (f"grid.{grid[0]}" if grid else None)
    if x is None:
        raise UsageError(f"{args.dir}: the study has no grid: name the x axis with --x KEY")
    lines = args.lines or (f"grid.{grid[1]}" if len(grid) > 1 and args.x is None else None)
    rows = read_rows(Path(args.dir))
    if not rows:
        raise UsageError(f"{args.dir}: no rows yet (results.parquet, results.jsonl)")
    try:
        path, _ = success_figure(rows, out / SUCCESS_PNG, x, lines,
                                 title=str(study.get("name", "")) if isinstance(study, dict)
                                 else None)
    except ValueError as err:  # a key that is not a column
        raise UsageError(f"{args.dir}: --x / --lines: {err}") from None
    return [path]


def cmd_plot(args) -> int:
    from ..io.plots import FIGURES, SUCCESS_PNG, write_figures
    from ..io.results import STUDY_JSON
    from ..io.rundir import OutputError, RunDirError, check_names
    from ..spec.scenario import ScenarioError

    out = Path(args.out) if args.out else Path(args.dir) / "figures"
    where = f"--out {out}" if args.out else str(out)
    study = (Path(args.dir) / STUDY_JSON).is_file()
    if not study and (args.x or args.lines):
        raise UsageError(f"{args.dir}: --x and --lines take a sweep directory (with "
                         f"{STUDY_JSON})")
    try:  # before anything is read or drawn: no link, FIFO or device node written through
        if not args.out:
            check_names(Path(args.dir), (), ("figures",), str(args.dir))
        check_names(out, (SUCCESS_PNG,) if study else FIGURES, (), where)
        if study:
            out.mkdir(parents=True, exist_ok=True)
            paths = _study_figure(args, out)
        else:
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
