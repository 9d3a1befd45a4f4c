"""What several commands do with their inputs and outputs: load a scenario with --set and
the limits, check its controller and the checks before step 0, read --expect, write a
study's report."""

from __future__ import annotations

import sys
from pathlib import Path

from ..loop.expectations import ExpectError, parse_expect
from ..spec.bundled import resolve_scenario
from .exits import UsageError
from ..loop.watchdog import BUILD_TIMEOUT, build
from .flags import limits


def load(args, path):
    """The scenario at ``path`` (a file or a bundled name) with ``--set`` and the limits."""
    from ..spec.scenario import load_scenario

    return load_scenario(resolve_scenario(path), overrides=args.set or (), limits=limits(args))


def refused_controller(sc, file, build_timeout: float | None = BUILD_TIMEOUT) -> str | None:
    """The one-line error of a controller or filter whose factory refuses its params
    (``FILE: controller.params.KEY: why``), built once before anything is written; None
    when they build (the paper's own law is not built here: its params are [protocol]'s,
    already checked). A plug-in's factory runs under ``build_timeout`` [s]; one that
    raises, exits or blocks is a :class:`testbed.loop.watchdog.UserCodeError`."""
    from ..control import ChoiceError, make_filter
    from ..control.registry import CONTROLLERS, FILTERS
    from ..loop.wiring import make_controller

    spec = sc.controller
    try:
        if not spec.is_paper:
            _built("controller.name", spec.name, CONTROLLERS, build_timeout,
                   lambda: make_controller(sc))
        _built("controller.filter", spec.filter, FILTERS, build_timeout,
               lambda: make_filter(sc))
    except ChoiceError as err:
        return f"{file}: {err.field}: {err.message}"
    return None


def _built(field: str, name: str, bundled: dict, limit, make):
    """``make()``: as it is for a bundled name, under ``limit`` [s] for a plug-in's."""
    return make() if name in bundled else build(limit, field, name, make)


def preflight(args, path, sc, first_step: bool = False) -> list[str] | None:
    """The checks run makes before step 0 (testbed.loop.preflight): the warnings, or None
    after printing the problems (one line each)."""
    from ..loop.preflight import first_step as fly_first_step, preflight as checks
    from ..spec.scenario import ScenarioError

    problems, warnings = checks(sc, limits(args))
    if not problems and first_step:
        problems = fly_first_step(sc, args.step_timeout or None, args.build_timeout or None)
    if problems:
        print(ScenarioError(str(path), problems), file=sys.stderr)
        return None
    return warnings


def expect(text: str) -> tuple[str, str, float | bool | None]:
    """``parse_expect`` of an --expect value; a bad one is a UsageError."""
    try:
        return parse_expect(text)
    except ExpectError as err:
        raise UsageError(f"--expect {err}") from None


def write_report(out: Path, quiet: bool) -> None:
    """The HTML report of a sweep or falsify directory, when plotly is installed."""
    try:
        from ..io.report import ReportError, write_report as write
    except ImportError:  # plotly is in the [sweep] extra
        return
    try:
        path = write(out)
    except ReportError as err:  # the study's files stand; only the page is missing
        print(f"testbed: no report: {err}", file=sys.stderr)
        return
    if not quiet:
        print(f"  report: {path}", file=sys.stderr)
