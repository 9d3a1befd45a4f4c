"""What the command line shows on a terminal (rich): the help formatter, tables on stdout,
the progress bar on stderr."""

from __future__ import annotations

import sys
import time


def formatter(raw: bool = False):
    """rich-argparse's help formatter (colour on a terminal only)."""
    from rich_argparse import RawDescriptionRichHelpFormatter, RichHelpFormatter

    base = RawDescriptionRichHelpFormatter if raw else RichHelpFormatter
    return type("Formatter", (base,), {"group_name_formatter": staticmethod(str)})


def print_table(title: str | None, columns: list[tuple[str, str]], rows) -> None:
    """A table on stdout (rich): columns are (header, justify). Printed at its full width
    even when that is wider than the terminal, or than rich's 80 columns off one: no cell
    (a summary key's dotted name) is cut."""
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title, box=None, pad_edge=False, show_header=True, header_style="bold")
    for head, justify in columns:
        t.add_column(head, justify=justify, no_wrap=True)
    for row in rows:
        t.add_row(*row)
    console = Console(highlight=False, soft_wrap=False)
    need = console.measure(t, options=console.options.update(width=10_000)).maximum
    if need > console.width:
        console = Console(highlight=False, soft_wrap=False, width=need)
    console.print(t)


class Progress:
    """A progress bar on stderr (rich), shown only on a terminal. It starts at the first
    step reported, so its ETA comes from the steps' own rate (rich's speed estimate over
    the last 30 s), not from the process's start or the kernels' compilation."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr.isatty()
        self._bar = None
        self._next = 0.0

    def __call__(self, k: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self._bar is None:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn
            from rich.progress import Progress as Bar

            self._bar = Bar(TextColumn("  step"), MofNCompleteColumn(), BarColumn(),
                            TextColumn("eta"), TimeRemainingColumn(),
                            console=Console(stderr=True), transient=True, auto_refresh=False)
            self._task = self._bar.add_task("run", total=total, completed=k)
            self._bar.start()
        else:
            self._bar.update(self._task, completed=k)
        if now >= self._next:  # at most 5 redraws a second
            self._bar.refresh()
            self._next = now + 0.2

    def done(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
