"""Scenario files: TOML -> a validated :class:`~testbed.spec.model.Scenario`.

The file format is the contract in ``shared/spec/scenario-format.md``. Every rejection is
a :class:`ScenarioError` carrying one :class:`~testbed.spec.checks.Problem` per fault, each
rendered as ``FILE: dotted.path: what is wrong``. A file is read within the size limits
(:mod:`testbed.spec.bounds`), ``--set`` overrides are applied, each key is checked
(:mod:`testbed.spec.schema`), then the checks across keys build the scenario
(:mod:`testbed.spec.validate`).
"""

from __future__ import annotations

import difflib
import re
import tomllib
from collections.abc import Sequence
from pathlib import Path

from . import bounds
from .bundled import bundled_scenarios, is_scenario_name, resolve_scenario
from .checks import FILE, Problem, BadValue, _kind, _show
from .model import Limits, Scenario
from .schema import _TOP
from .validate import _assemble, _check_sizes

__all__ = ["ScenarioError", "load_scenario", "parse_scenario", "read_toml"]


class ScenarioError(Exception):
    """A rejected scenario; ``str(err)`` is one ``FILE: dotted.path: message`` line per problem."""

    def __init__(self, file: str, problems: Sequence[Problem]):
        self.file = file
        self.problems = list(problems)
        super().__init__(file, self.problems)

    def __str__(self) -> str:
        return "\n".join(f"{self.file}: {p}" for p in self.problems)



def load_scenario(
    path: str | Path, overrides: Sequence[str] = (), limits: Limits = Limits()
) -> Scenario:
    """Read, validate and build a scenario file; :class:`ScenarioError` lists every problem.

    ``path`` is a file, or the name of a bundled scenario (``"case2"``: see
    ``testbed list``), as the command line takes it. ``overrides`` are ``--set`` strings
    ``"dotted.key=VALUE"`` (VALUE in TOML syntax, else a plain string), applied before
    validation.
    """
    p = resolve_scenario(path)
    data = read_toml(p, "scenario", limits, missing=_not_found(path))
    return parse_scenario(data, source=str(p), overrides=overrides, limits=limits)


def read_toml(path: str | Path, what: str = "scenario", limits: Limits = Limits(),
              missing: str = "no such file") -> dict:
    """A TOML file's table, read within ``limits``; :class:`ScenarioError` (one problem) for
    a file that cannot be read or is not TOML text. what: the kind of file, for messages."""
    p = Path(path)
    name = str(p)

    def fail(message: str) -> ScenarioError:
        return ScenarioError(name, [Problem(FILE, message)])

    try:
        if p.is_dir():
            raise fail(f"is a directory, not a {what} file")
        raw = bounds.read_bounded(p, limits.max_file_bytes)
    except FileNotFoundError:
        raise fail(missing) from None
    except IsADirectoryError:
        raise fail(f"is a directory, not a {what} file") from None
    except bounds.InputTooLarge as e:
        raise fail(str(e)) from None
    except OSError as e:
        raise fail(f"cannot read: {e.strerror or e}") from None
    except ValueError as e:
        raise fail(f"cannot read: {e}") from None
    if not raw.strip():
        raise fail("file is empty")
    nul = raw.find(b"\0")
    if nul >= 0:
        raise fail(f"binary file (NUL byte at offset {nul}), not TOML text")
    try:
        text = raw.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise fail(
            f"not UTF-8 text: invalid byte 0x{raw[e.start]:02x} at offset {e.start} (line {line})"
        ) from None
    refused = bounds.scan_toml(text, limits)
    if refused:
        raise fail(f"{refused[0]}: {refused[1]}")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise fail(_syntax_message(str(e), text)) from None
    except (RecursionError, ValueError) as e:  # ValueError: an integer the scan let through
        raise fail(f"TOML value refused: {e}"[:200]) from None


def _not_found(path) -> str:
    """'no such file', and for what could be a bundled name, the names there are."""
    if not is_scenario_name(path):
        return "no such file"
    names = [f.stem for f in bundled_scenarios()]
    close = difflib.get_close_matches(str(path), names, n=1)
    hint = f"did you mean {close[0]}? " if close else ""
    return f"no such file or bundled scenario ({hint}bundled: {', '.join(names) or 'none'})"


def _syntax_message(message: str, text: str) -> str:
    """tomllib's 'What (at line L, column C)' as 'TOML syntax error at line L, column C: What'."""
    m = re.search(r"\s*\((?:at line (\d+), column (\d+)|at end of document)\)$", message)
    if not m:
        return f"TOML syntax error: {message}"
    last = len(text.splitlines())
    where = f"line {m[1]}, column {m[2]}" if m[1] else f"line {last} (end of file)"
    return f"TOML syntax error at {where}: {message[: m.start()]}"


def parse_scenario(
    data: dict,
    source: str = "<dict>",
    overrides: Sequence[str] = (),
    limits: Limits = Limits(),
) -> Scenario:
    """Validate a scenario given as a dict in file format (degrees) and build it.

    Every problem is collected (not just the first) and raised together as a
    :class:`ScenarioError`; ``source`` names the file in the messages and is stored in
    ``Scenario.source``. Sizes beyond ``limits`` are refused before anything is built.
    """
    if not isinstance(data, dict):
        raise ScenarioError(source, [Problem(FILE, f"expected a table, got {_kind(data)}")])
    problems: list[Problem] = []
    data, applied = _apply_overrides(data, overrides, problems, limits)
    scenario = None
    stop = _check_sizes(data, limits, problems)
    # values the checks below could not take (huge integers, coordinates that overflow)
    out_of_bounds = [] if stop else [Problem(*p) for p in bounds.check_values(data, limits)]
    problems += out_of_bounds
    if not stop and not out_of_bounds:
        clean = _TOP(data, "", problems)
        scenario = _assemble(clean, source, limits, problems)
    for k, p in enumerate(problems):
        text = next((t for key, t in applied if _related(p.path, key)), None)
        if text is not None:
            problems[k] = Problem(p.path, f"{p.message} (from --set {text})")
    if problems or scenario is None:
        raise ScenarioError(source, problems)
    return scenario


# ----------------------------------------------------------------------------- overrides
def _apply_overrides(
    data: dict, overrides: Sequence[str], problems: list[Problem], limits: Limits = Limits()
) -> tuple[dict, list[tuple[str, str]]]:
    """Apply ``--set KEY=VALUE`` strings to a copy of data; returns it and the (key, text) used."""
    applied = []
    if isinstance(overrides, str):
        overrides = [overrides]
    for text in overrides:
        key, sep, raw = str(text).partition("=")
        segs = [s.strip() for s in key.split(".")]
        key = ".".join(segs)
        if not sep or "" in segs:
            problems.append(
                Problem("(--set)", f"--set {text!r}: expected KEY=VALUE, e.g. protocol.k2=0")
            )
            continue
        refused = bounds.check_set_key(segs, limits) or next(
            (f"value: {m}" for m in (bounds.scan_toml(raw, limits, where="-") or ())[1:]), None)
        if refused:
            problems.append(Problem("(--set)", f"--set {_show(text)}: {refused}"))
            continue
        try:
            data = set_in(data, segs, _parse_value(raw.strip()), [])
        except BadValue as e:
            problems.append(Problem(e.path, f"{e} (from --set {text})"))
            continue
        applied.append((key, text))
    return data, applied


def _parse_value(raw: str):
    """A --set VALUE as a TOML value (1, 2.5, true, [1, 2], "s", {a = 1}); else the plain string."""
    try:
        doc = tomllib.loads("v = " + raw)
    except (tomllib.TOMLDecodeError, RecursionError, ValueError):
        return raw
    return doc["v"] if doc.keys() == {"v"} else raw


def set_in(container, segs: list[str], value, done: list[str]):
    """Copy of container with the dotted path segs set to value (copies only along the path)."""
    seg, rest = segs[0], segs[1:]
    here, parent = ".".join([*done, seg]), ".".join(done) or "the file"
    if isinstance(container, dict):
        new = dict(container)
        new[seg] = set_in(container.get(seg, {}), rest, value, [*done, seg]) if rest else value
        return new
    if isinstance(container, (list, tuple)):
        try:
            i = int(seg)
        except ValueError:
            raise BadValue(f"{parent} is an array: index it with a number", here) from None
        if not 0 <= i < len(container):
            raise BadValue(f"index {i} out of range: {parent} has {len(container)} entries", here)
        new = list(container)
        new[i] = set_in(container[i], rest, value, [*done, seg]) if rest else value
        return new
    raise BadValue(f"cannot set a key inside {parent}: it is {_kind(container)}, not a table", here)


def _related(path: str, key: str) -> bool:
    """True if one dotted path is the other or lies inside it."""
    return path == key or path.startswith(key + ".") or key.startswith(path + ".")

