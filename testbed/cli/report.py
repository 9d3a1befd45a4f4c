"""``testbed report``: the HTML report of a sweep or falsify directory."""

from __future__ import annotations

from pathlib import Path

from .exits import EXIT_OK, UsageError
from .extras import require_report


def add_parser(sub, fmt) -> None:
    p = sub.add_parser("report", help="the HTML report of a sweep or falsify directory",
                       description="Write DIR/report.html (one self-contained page: the "
                       "statistics table, a summary key against each varied key per "
                       "controller, success-rate heat maps over the grid, a search's history, "
                       "the runs) from a sweep's or falsify's --out directory, and print its path. Needs "
                       'the sweep extra: pip install "testbed\\[sweep]".', formatter_class=fmt)
    p.add_argument("dir", help="a sweep's or falsify's --out directory (with study.json)")
    p.set_defaults(func=cmd_report)


def cmd_report(args) -> int:
    from ..io.report import ReportError, write_report

    require_report()
    try:
        print(write_report(Path(args.dir)))
    except ReportError as err:
        raise UsageError(str(err))
    return EXIT_OK
