"""Scenario files: TOML -> frozen dataclasses, with strict validation.

The file format is the contract in ``shared/spec/scenario-format.md``. Files use degrees
for angles; these dataclasses hold radians (``max_turn_rate`` is rad/s). Every rejection
is a :class:`ScenarioError` carrying one :class:`Problem` per fault, each rendered as
``FILE: dotted.path: what is wrong``.

Everything here is plain data (tuples of floats), so a scenario pickles and serialises
(:meth:`Scenario.to_dict`); arrays are derived on demand by properties.
"""

from __future__ import annotations

import difflib
import itertools
import math
import numbers
import re
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from . import bounds
from ..core import graph
from ..core import events as events_mod
from .bundled import bundled_scenarios, is_scenario_name, resolve_scenario

# ----------------------------------------------------------------------------- types
Vec2 = tuple[float, float]


@dataclass(frozen=True)
class UAVSpec:
    """One UAV. Units: m, m/s, kg, rad/s, m/s^2."""

    position: Vec2
    velocity: Vec2 = (0.0, 0.0)
    radius: float = 0.5
    mass: float = 1.0
    min_speed: float = 0.0
    max_speed: float = 15.0
    max_turn_rate: float | None = None  # rad/s; None = no heading limit
    hover_speed: float = 0.5
    max_accel: float | None = None


@dataclass(frozen=True)
class Formation:
    offsets: tuple[Vec2, ...]  # r_i [m], one per UAV
    leader: int | None = None
    tolerance: float = 0.5  # [m]


@dataclass(frozen=True)
class TopologySwitch:
    at: float  # [s]: this edge set is in force from `at` on
    edges: tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class Topology:
    edges: tuple[tuple[int, int], ...]
    allow_disconnected: bool = False
    switches: tuple[TopologySwitch, ...] = ()
    window: float | None = None  # [s] joint-connectivity window (None: the longest gap)
    disconnected_fraction: float = 0.5  # warn when disconnected longer than this of the run

    def edges_at(self, t: float) -> tuple[tuple[int, int], ...]:
        """The edge set in force at time t (the last switch with at <= t)."""
        current = self.edges
        for sw in self.switches:
            if sw.at <= t:
                current = sw.edges
            else:
                break
        return current


@dataclass(frozen=True)
class Target:
    position: Vec2
    tolerance: float = 2.0


@dataclass(frozen=True)
class Obstacle:
    center: Vec2
    radius: float
    velocity: Vec2 | None = None  # [m/s]: a moving (kinematic) obstacle (testbed.core.events)
    path: tuple[Vec2, ...] = ()  # waypoints flown at |velocity| after the centre


@dataclass(frozen=True)
class V0:
    """Reference velocity v0(t): constant, or rotating V0 [-sin wt, cos wt], w = 2 pi / period."""

    constant: Vec2 = (0.0, 0.0)
    speed: float | None = None  # rotating when set
    period: float | None = None

    @property
    def rotating(self) -> bool:
        return self.speed is not None

    def at(self, t: float) -> np.ndarray:
        if self.speed is None:
            return np.array(self.constant, dtype=float)
        w = 2.0 * math.pi / self.period
        return self.speed * np.array([-math.sin(w * t), math.cos(w * t)])


@dataclass(frozen=True)
class ProtocolParams:
    """Gains of the combined protocol eq. (15)-(17); names as in scenario-format.md."""

    k1: float = 7.6
    k2: float = 18.0
    k3: float = 2.0
    k4: float = 1.0
    kv: float = 1.0
    epsilon: float = 0.03
    eta: float = 10.2
    n: float = 2.0
    k_collision: float = 3000.0
    d_safe: float = 10.0
    d0_min: float = 10.0
    k0: float = 1.0
    d0_clamp: bool = True
    detection_range: float | None = None  # None: each UAV's own d0
    attraction: str = "slots"  # "slots" | "common" | "leader"
    gradients: str = "exact"  # "exact" | "printed"
    escape: bool = False
    right_hand_rule: bool = False
    v0: V0 = field(default_factory=V0)
    # local-rule gains (project additions, documented in README)
    k_escape: float = 1.0
    kappa: float = 1.0


@dataclass(frozen=True)
class MetricsParams:
    """Optional `[metrics]` table (project addition): windows for summary checks."""

    settle_time: float | None = None  # formation_error_max_after / speed_spread_max_after from here
    orbit_after: float | None = None  # centre_orbit_radius fitted over t >= this
    # the stall ("trapped") classifier of testbed.core.verdict: over every window of
    # trap_window [s], mean speed < trap_speed [m/s] and progress toward the slot
    # < trap_progress [m], outside the target's tolerance
    trap_window: float = 10.0
    trap_speed: float = 0.2
    trap_progress: float = 0.5


@dataclass(frozen=True)
class ControllerSpec:
    """Optional `[controller]` table: the controller and safety filter a run flies.

    name: a bundled controller (``testbed.control.CONTROLLERS``) or "package.module:factory";
    filter: "none", a bundled filter (``testbed.control.FILTERS``) or "package.module:factory";
    params, filter_params: keyword arguments of their factories."""

    name: str = "paper"
    filter: str = "none"
    params: dict = field(default_factory=dict)
    filter_params: dict = field(default_factory=dict)

    @property
    def is_paper(self) -> bool:
        """The paper's own law, unfiltered."""
        return self.name == "paper" and self.filter == "none"


@dataclass(frozen=True)
class Scenario:
    name: str
    duration: float  # [s]
    dt: float  # control period [s]
    uavs: tuple[UAVSpec, ...]
    formation: Formation
    topology: Topology
    protocol: ProtocolParams = field(default_factory=ProtocolParams)
    target: Target | None = None
    obstacles: tuple[Obstacle, ...] = ()
    substeps: int | str = 1  # integer >= 1 or "auto"
    seed: int = 0
    jitter: float = 0.0  # [m]
    description: str = ""
    metrics: MetricsParams = field(default_factory=MetricsParams)
    controller: ControllerSpec = field(default_factory=ControllerSpec)
    source: str = ""  # file it came from ("" when built in code)
    events: tuple = ()  # testbed.core.events dataclasses, in order of `at`

    def to_dict(self) -> dict:
        """This scenario as a plain dict in file format (degrees, lists);
        ``parse_scenario(s.to_dict(), source=s.source) == s``."""
        return _scenario_to_dict(self)

    # ---- derived values (never stored)
    @property
    def n_uavs(self) -> int:
        return len(self.uavs)

    @property
    def n_steps(self) -> int:
        """Number of control steps K = round(duration / dt)."""
        return int(round(self.duration / self.dt))

    @property
    def positions0(self) -> np.ndarray:
        """(N, 2) initial positions [m], before jitter."""
        return np.array([u.position for u in self.uavs], dtype=float).reshape(-1, 2)

    @property
    def velocities0(self) -> np.ndarray:
        return np.array([u.velocity for u in self.uavs], dtype=float).reshape(-1, 2)

    @property
    def offsets(self) -> np.ndarray:
        return np.array(self.formation.offsets, dtype=float).reshape(-1, 2)

    @property
    def radii(self) -> np.ndarray:
        return np.array([u.radius for u in self.uavs], dtype=float)

    @property
    def masses(self) -> np.ndarray:
        return np.array([u.mass for u in self.uavs], dtype=float)

    @property
    def obstacle_centers(self) -> np.ndarray:
        return np.array([o.center for o in self.obstacles], dtype=float).reshape(-1, 2)

    @property
    def obstacle_radii(self) -> np.ndarray:
        return np.array([o.radius for o in self.obstacles], dtype=float)

    @property
    def resolved_substeps(self) -> int:
        """Substeps per control step; "auto" = smallest S with max_speed*dt/S <= r_min/4."""
        if self.substeps != "auto":
            return int(self.substeps)
        vmax = max(u.max_speed for u in self.uavs)
        rmin = min(u.radius for u in self.uavs)
        return max(1, math.ceil(vmax * self.dt / (0.25 * rmin) - 1e-12))


# ============================================================================= loading
__all__ = [
    "UAVSpec",
    "Formation",
    "TopologySwitch",
    "Topology",
    "Target",
    "Obstacle",
    "V0",
    "ProtocolParams",
    "MetricsParams",
    "Scenario",
    "Problem",
    "ScenarioError",
    "Limits",
    "load_scenario",
    "parse_scenario",
]

FILE = "(file)"  # path of a problem not tied to one key
_MAX_LISTED = 20  # overlap problems listed per kind before "... and K more"
_MAX_CANDIDATES = 1_000_000  # neighbour pairs examined by the overlap checks at most


@dataclass(frozen=True)
class Problem:
    """One fault in a scenario: a dotted path into the file and what is wrong there."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


class ScenarioError(Exception):
    """A rejected scenario; ``str(err)`` is one ``FILE: dotted.path: message`` line per problem."""

    def __init__(self, file: str, problems: Sequence[Problem]):
        self.file = file
        self.problems = list(problems)
        super().__init__(file, self.problems)

    def __str__(self) -> str:
        return "\n".join(f"{self.file}: {p}" for p in self.problems)


@dataclass(frozen=True)
class Limits:
    """Sizes refused before anything large is built; the CLI flags named in messages raise them."""

    max_uavs: int = 20_000
    max_steps: int = 20_000_000  # control steps, duration / dt
    max_obstacles: int = 100_000
    max_agent_steps: float = 5e10  # N * n_steps * substeps
    # the input itself, checked before it is parsed (testbed.spec.bounds; docs/limits.md)
    max_file_bytes: int = 2 << 20  # a scenario file's size [bytes]
    max_nesting: int = 32  # arrays / tables open at once
    max_key_segments: int = 32  # parts of one dotted key
    max_key_length: int = 256  # characters of one key (segment)
    max_number_digits: int = 100  # digits of one number
    max_coordinate: float = 1e9  # |coordinate| and lengths [m]: positions, centres, radii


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
    except (OSError, ValueError) as e:
        raise fail(f"cannot read: {getattr(e, 'strerror', None) or e}") from None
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
            data = _set_in(data, segs, _parse_value(raw.strip()), [])
        except _Bad as e:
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


def _set_in(container, segs: list[str], value, done: list[str]):
    """Copy of container with the dotted path segs set to value (copies only along the path)."""
    seg, rest = segs[0], segs[1:]
    here, parent = ".".join([*done, seg]), ".".join(done) or "the file"
    if isinstance(container, dict):
        new = dict(container)
        new[seg] = _set_in(container.get(seg, {}), rest, value, [*done, seg]) if rest else value
        return new
    if isinstance(container, (list, tuple)):
        try:
            i = int(seg)
        except ValueError:
            raise _Bad(f"{parent} is an array: index it with a number", here) from None
        if not 0 <= i < len(container):
            raise _Bad(f"index {i} out of range: {parent} has {len(container)} entries", here)
        new = list(container)
        new[i] = _set_in(container[i], rest, value, [*done, seg]) if rest else value
        return new
    raise _Bad(f"cannot set a key inside {parent}: it is {_kind(container)}, not a table", here)


def _related(path: str, key: str) -> bool:
    """True if one dotted path is the other or lies inside it."""
    return path == key or path.startswith(key + ".") or key.startswith(path + ".")


# ----------------------------------------------------------------------------- leaf checks
class _Bad(Exception):
    """A value failed its check; the message says why (path: where, when known)."""

    def __init__(self, message: str, path: str = FILE):
        super().__init__(message)
        self.path = path


_INVALID = object()  # stands for a value that failed its check (the problem is recorded)
Check = Callable[[object, str, list], object]  # (value, path, problems) -> clean value | _INVALID


def _valid(*values) -> bool:
    return all(v is not _INVALID for v in values)


def _kind(v) -> str:
    if isinstance(v, bool):
        return f"a boolean ({str(v).lower()})"
    if isinstance(v, numbers.Integral):
        return f"an integer ({v})" if abs(v) < 10**15 else "an integer"
    if isinstance(v, numbers.Real):
        return f"a float ({v})"
    if isinstance(v, str):
        return f"a string ({_show(v)})"
    if isinstance(v, (list, tuple)):
        return f"an array of {len(v)} element{'s' * (len(v) != 1)}"
    if isinstance(v, dict):
        return "a table"
    return f"a {type(v).__name__}"


def _show(v) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


def _num(x: float) -> str:
    return f"{x:.6g}"


def _leaf(fn: Callable[[object], object], kind: str = "", allowed: str = "") -> Check:
    """Turn a raising converter into a Check that records a Problem instead. ``kind`` and
    ``allowed`` describe the values it takes (the generated scenario reference)."""

    def check(value, path, problems):
        try:
            return fn(value)
        except _Bad as e:
            problems.append(Problem(path, str(e)))
            return _INVALID

    return _described(check, kind or getattr(fn, "kind", ""), allowed)


def _described(check: Check, kind: str, allowed: str = "", **more) -> Check:
    """Attach what a check takes to it (``check.info``), for docs/scenario-reference.md."""
    check.info = {"kind": kind, "allowed": allowed, **more}
    return check


def _real(v) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise _Bad(f"expected a number, got {_kind(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise _Bad("number too large") from None
    if not math.isfinite(x):
        raise _Bad(f"must be a finite number, got {x}")
    return x


def _int(v) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise _Bad(f"expected an integer, got {_kind(v)}")
    return int(v)


def _number(*, gt: float | None = None, ge: float | None = None, then=None) -> Check:
    def fn(v):
        x = _real(v)
        if gt is not None and not x > gt:
            raise _Bad(f"must be > {gt:g}, got {_num(x)}")
        if ge is not None and not x >= ge:
            raise _Bad(f"must be >= {ge:g}, got {_num(x)}")
        return then(x) if then else x

    allowed = f"> {gt:g}" if gt is not None else f">= {ge:g}" if ge is not None else ""
    return _leaf(fn, "number", allowed)


def _integer(*, ge: int) -> Check:
    def fn(v):
        i = _int(v)
        if i < ge:
            raise _Bad(f"must be an integer >= {ge}, got {i}")
        return i

    return _leaf(fn, "integer", f">= {ge}")


def _boolean_py(v):
    if not isinstance(v, bool):
        raise _Bad(f"expected true or false, got {_kind(v)}")
    return v


_boolean = _leaf(_boolean_py, "boolean")


def _string(*, pattern: tuple[str, str] | None = None, choices: tuple[str, ...] = ()) -> Check:
    def fn(v):
        if not isinstance(v, str):
            raise _Bad(f"expected a string, got {_kind(v)}")
        if choices and v not in choices:
            close = difflib.get_close_matches(v, choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise _Bad(f"must be one of {', '.join(map(repr, choices))}, got {v!r}{hint}")
        if pattern and not re.fullmatch(pattern[0], v):
            raise _Bad(f"{_show(v)} is not allowed: use {pattern[1]}")
        return v

    allowed = " / ".join(f'"{c}"' for c in choices) if choices else pattern[1] if pattern else ""
    return _leaf(fn, "string", allowed)


def _pair_of(convert, what: str, kind: str) -> Check:
    """An array of exactly two elements, each converted by `convert`."""

    def fn(v):
        v = v.tolist() if isinstance(v, np.ndarray) else v
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            raise _Bad(f"expected {what}, got {_kind(v)}")
        try:
            return (convert(v[0]), convert(v[1]))
        except _Bad as e:
            raise _Bad(f"expected {what}: {e}") from None

    return _leaf(fn, kind)


_vec2 = _pair_of(_real, "[x, y], an array of 2 finite numbers", "[x, y]")
_edge = _pair_of(_int, "an edge [i, j] of 2 integer UAV indices", "[i, j]")


def _substeps_py(v):
    if v == "auto" and isinstance(v, str):
        return v
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
        raise _Bad(f'expected an integer >= 1 or "auto", got {_kind(v)}')
    return int(v)


_substeps = _leaf(_substeps_py, 'integer or "auto"', '>= 1, or "auto"')


# ----------------------------------------------------------------------------- tables
@dataclass(frozen=True)
class _Key:
    check: Check
    required: bool = False
    noun: str = "key"  # "missing required <noun>"


def _table(schema: dict[str, _Key]) -> Check:
    """A table: unknown keys (with a suggestion), missing required keys, each value checked.

    Returns a dict of the keys present mapped to clean values (or _INVALID)."""

    def check(value, path, problems):
        if not isinstance(value, dict):
            problems.append(Problem(path or FILE, f"expected a table, got {_kind(value)}"))
            return _INVALID
        out = {}
        for key, v in value.items():
            sub = f"{path}.{key}" if path else str(key)
            spec = schema.get(key)
            if spec is None:
                close = difflib.get_close_matches(str(key), schema, n=1)
                hint = f"did you mean {close[0]}?" if close else "known: " + ", ".join(schema)
                problems.append(Problem(sub, f"unknown key ({hint})"))
            else:
                out[key] = spec.check(v, sub, problems)
        for key, spec in schema.items():
            if spec.required and key not in value:
                sub = f"{path}.{key}" if path else key
                problems.append(Problem(sub, f"missing required {spec.noun}"))
        return out

    return _described(check, "table", schema=schema)


def _array(item: Check, what: str, min_len: int = 0) -> Check:
    """An array; every element checked at path.INDEX. Returns a list (elements may be _INVALID)."""

    def check(value, path, problems):
        value = list(value) if isinstance(value, np.ndarray) else value
        if not isinstance(value, (list, tuple)):
            problems.append(Problem(path, f"expected {what}, got {_kind(value)}"))
            return _INVALID
        if len(value) < min_len:
            problems.append(Problem(path, f"expected {what} with at least {min_len} entry"))
            return _INVALID
        return [item(v, f"{path}.{i}", problems) for i, v in enumerate(value)]

    return _described(check, "array", f"at least {min_len} entry" if min_len else "", item=item)


_V0_TABLE = _table(
    {"speed": _Key(_number(ge=0), True), "period": _Key(_number(gt=0), True)}
)


def _v0(value, path, problems):
    """v0: a constant [vx, vy], or a rotating { speed, period }."""
    if isinstance(value, dict):
        t = _V0_TABLE(value, path, problems)
        ok = {"speed", "period"} <= t.keys() and _valid(*t.values())
        return V0(speed=t["speed"], period=t["period"]) if ok else _INVALID
    if isinstance(value, (list, tuple)):
        c = _vec2(value, path, problems)
        return V0(constant=c) if _valid(c) else _INVALID
    problems.append(
        Problem(path, f"expected [vx, vy] or {{ speed = ..., period = ... }}, got {_kind(value)}")
    )
    return _INVALID


_described(_v0, "[vx, vy] or table", "constant, or { speed, period }: rotating",
           schema=_V0_TABLE.info["schema"])


_GE0, _GT0 = _number(ge=0), _number(gt=0)


def _params(value, path, problems):
    """A factory's keyword arguments: a table of keys that are Python identifiers."""
    if not isinstance(value, dict):
        problems.append(Problem(path, f"expected a table, got {_kind(value)}"))
        return _INVALID
    for key in value:
        if not str(key).isidentifier():
            problems.append(Problem(f"{path}.{key}", "not a keyword argument name"))
            return _INVALID
    return dict(value)


_described(_params, "table", "keys that are Python identifiers")


def _check_controller(spec: dict, problems: list[Problem]) -> None:
    """The controller and filter names resolve, and their factories take the params."""
    from ..control import CONTROLLERS, FILTERS
    from ..control.base import ChoiceError, check_params, resolve

    for key, params_key, bundled in (("name", "params", CONTROLLERS),
                                     ("filter", "filter_params", FILTERS)):
        name = spec.get(key, "paper" if key == "name" else "none")
        params = spec.get(params_key, {})
        if not isinstance(name, str) or params is _INVALID:
            continue
        try:
            factory = resolve(name, bundled, f"controller.{key}")
            if factory is not None:
                check_params(factory, params, f"controller.{params_key}")
            elif params:
                raise ChoiceError(f"controller.{params_key}", f"filter {name!r} takes no "
                                  "parameters")
        except ChoiceError as exc:
            problems.append(Problem(exc.field, exc.message))

# keys of [uav] and of every [[uavs]] entry; names are UAVSpec fields
_UAV_KEYS = {
    "radius": _Key(_GT0),
    "mass": _Key(_GT0),
    "min_speed": _Key(_GE0),
    "max_speed": _Key(_GT0),  # and > min_speed: checked across keys
    "max_turn_rate": _Key(_number(gt=0, then=math.radians)),  # deg/s in files, rad/s inside
    "hover_speed": _Key(_GE0),
    "max_accel": _Key(_GT0),
}
_UAV_ENTRY = {"position": _Key(_vec2, True), "velocity": _Key(_vec2), **_UAV_KEYS}
_SWITCH = {
    "at": _Key(_GE0, True),
    "edges": _Key(_array(_edge, "an array of edges [i, j]"), True),
}
# names are ProtocolParams fields
_PROTOCOL = {
    **{k: _Key(_GE0) for k in ("k1", "k2", "k3", "k4", "kv", "epsilon", "eta", "n", "k0")},
    **{k: _Key(_GT0) for k in ("k_collision", "d_safe", "d0_min", "detection_range")},
    **{k: _Key(_boolean) for k in ("d0_clamp", "escape", "right_hand_rule")},
    "attraction": _Key(_string(choices=("slots", "common", "leader"))),
    "gradients": _Key(_string(choices=("exact", "printed"))),
    "v0": _Key(_v0),
    "k_escape": _Key(_GE0),
    "kappa": _Key(_GE0),
}
# [[events]] (testbed.core.events): the keys of every kind; which kind takes which is checked
# across keys (_check_events)
_EVENT = {
    "at": _Key(_GE0, True),
    "kind": _Key(_string(choices=events_mod.KINDS), True),
    "uav": _Key(_integer(ge=0)),
    "edge": _Key(_edge),
    "std": _Key(_GE0),
    "force": _Key(_vec2),
    "duration": _Key(_GT0),
}
_TOP = _table(
    {
        "name": _Key(_string(pattern=(r"[A-Za-z0-9_-]+", "letters, digits, '_' and '-'")), True),
        "description": _Key(_string()),
        "duration": _Key(_GT0, True),
        "dt": _Key(_GT0, True),
        "substeps": _Key(_substeps),
        "seed": _Key(_integer(ge=0)),
        "jitter": _Key(_GE0),
        "uav": _Key(_table(_UAV_KEYS)),
        "uavs": _Key(_array(_table(_UAV_ENTRY), "an array of [[uavs]] tables", 1), True),
        "formation": _Key(
            _table(
                {
                    "offsets": _Key(_array(_vec2, "an array of offsets [x, y]"), True),
                    "leader": _Key(_integer(ge=0)),
                    "tolerance": _Key(_GT0),
                }
            ),
            True,
            "table [formation]",
        ),
        "topology": _Key(
            _table(
                {
                    "edges": _Key(_array(_edge, "an array of edges [i, j]"), True),
                    "allow_disconnected": _Key(_boolean),
                    "switch": _Key(_array(_table(_SWITCH), "an array of [[topology.switch]]")),
                    "window": _Key(_GT0),
                    "disconnected_fraction": _Key(_GE0),
                }
            ),
            True,
            "table [topology]",
        ),
        "target": _Key(_table({"position": _Key(_vec2, True), "tolerance": _Key(_GT0)})),
        "obstacles": _Key(
            _array(
                _table({"center": _Key(_vec2, True), "radius": _Key(_GT0, True),
                        "velocity": _Key(_vec2),
                        "path": _Key(_array(_vec2, "an array of waypoints [x, y]", 1))}),
                "an array of [[obstacles]] tables",
            )
        ),
        "events": _Key(_array(_table(_EVENT), "an array of [[events]] tables")),
        "protocol": _Key(_table(_PROTOCOL)),
        "metrics": _Key(_table({"settle_time": _Key(_GE0), "orbit_after": _Key(_GE0),
                                "trap_window": _Key(_GT0), "trap_speed": _Key(_GE0),
                                "trap_progress": _Key(_GE0)})),
        "controller": _Key(_table({
            "name": _Key(_string()),
            "filter": _Key(_string()),
            "params": _Key(_params),
            "filter_params": _Key(_params),
        })),
    }
)


# ----------------------------------------------------------------------------- cross-key checks
def _check_sizes(data: dict, limits: Limits, problems: list[Problem]) -> bool:
    """Refuse absurd sizes from raw lengths, before anything is walked or built.

    Returns True if validation must stop here (a list too long to examine)."""
    stop = False
    formation = data.get("formation")
    offsets = formation.get("offsets") if isinstance(formation, dict) else None
    for path, items, limit, flag in (
        ("uavs", data.get("uavs"), limits.max_uavs, "--max-uavs"),
        ("formation.offsets", offsets, limits.max_uavs, "--max-uavs"),
        ("obstacles", data.get("obstacles"), limits.max_obstacles, "--max-obstacles"),
    ):
        if isinstance(items, (list, tuple)) and len(items) > limit:
            problems.append(
                Problem(path, f"{len(items)} entries exceed the limit of {limit} "
                        f"(raise it with {flag} N)")
            )
            stop = True
    try:
        steps = _real(data.get("duration")) / _real(data.get("dt"))
    except (_Bad, ZeroDivisionError):
        return stop  # the walk reports bad values
    if steps <= 0.5:  # Scenario.n_steps = round(duration / dt) would be 0
        problems.append(Problem("duration", f"duration / dt = {steps:.3g}: the run would have "
                                "0 control steps (duration must be at least dt)"))
    if steps > limits.max_steps:
        problems.append(
            Problem("duration", f"duration / dt = {steps:.3g} control steps exceed the limit of "
                    f"{limits.max_steps} (raise it with --max-steps N)")
        )
    return stop


def _check_speeds(merged: dict, given: dict, path: str, problems: list[Problem]) -> None:
    lo, hi = merged["min_speed"], merged["max_speed"]
    if ("min_speed" in given or "max_speed" in given) and _valid(lo, hi) and not hi > lo:
        key = "max_speed" if "max_speed" in given else "min_speed"
        problems.append(
            Problem(f"{path}.{key}", f"max_speed ({_num(hi)}) must be > min_speed ({_num(lo)})")
        )


def _edge_set(edges, path: str, n: int | None, problems: list[Problem]):
    """Edges checked against N (range, self-loops), duplicates dropped; None if unusable."""
    if not isinstance(edges, list):
        return None
    out, seen, ok = [], set(), n is not None
    for k, e in enumerate(edges):
        if e is _INVALID:
            ok = False
            continue
        if n is not None:
            bad = [v for v in e if not 0 <= v < n]
            if bad:
                problems.append(Problem(f"{path}.{k}", f"UAV index {bad[0]} out of range: "
                                        f"there are {n} UAVs (0..{n - 1})"))
                ok = False
                continue
        if e[0] == e[1]:
            problems.append(Problem(f"{path}.{k}", f"self-loop: UAV {e[0]} linked to itself"))
            ok = False
            continue
        key = (min(e), max(e))
        if key not in seen:
            seen.add(key)
            out.append(e)
    return tuple(out) if ok else None


def _check_connected(n: int, edges, switch_edges: list, problems: list[Problem]) -> None:
    labels = graph.component_labels(n, [e for s in (edges, *switch_edges) for e in s])
    count = int(labels.max()) + 1
    if count > 1:
        what = ("communication graph is not jointly connected over the run (union of "
                "topology.edges and every topology.switch edge set)" if switch_edges
                else "communication graph is not connected")
        lone = int(np.flatnonzero(labels != 0)[0])
        problems.append(Problem("topology.edges", f"{what}: {count} components, UAV {lone} "
                                "cannot reach UAV 0; set allow_disconnected = true if intended"))


def _report(problems: list[Problem], found: list[Problem], total: int | None, kind: str) -> None:
    """The first few of `total` (None: unknown, many) problems, then one line for the rest."""
    problems.extend(found)
    if total is None or total > len(found):
        more = "more" if total is None else f"{total - len(found)} more"
        problems.append(Problem("uavs", f"... and {more} {kind} at t = 0"))


def _flat_neighbours(tree: cKDTree, points: np.ndarray, radius: np.ndarray):
    """(query row, tree row) index arrays of all pairs within radius, or None if too many."""
    counts = tree.query_ball_point(points, radius, return_length=True)
    total = int(counts.sum())
    if total > _MAX_CANDIDATES:
        return None
    rows = np.repeat(np.arange(len(points)), counts)
    near = tree.query_ball_point(points, radius)
    return rows, np.fromiter(itertools.chain.from_iterable(near), dtype=np.int64, count=total)


def _check_uav_overlaps(p: np.ndarray, r: np.ndarray, problems: list[Problem]) -> None:
    """UAV pairs with centre distance < r_i + r_j, found with a k-d tree (rows with NaN skipped).

    An overlapping pair lies within 2 max(r_i, r_j) of the larger body, so each body is
    queried with radius 2 r_i and keeps the partners not larger than itself."""
    idx = np.flatnonzero(np.isfinite(r) & np.isfinite(p).all(axis=1))
    if idx.size < 2:
        return
    p, r = p[idx], r[idx]
    tree = cKDTree(p)
    pairs = _flat_neighbours(tree, p, 2.0 * r)
    if pairs is not None:
        a, b = pairs
        keep = (r[b] < r[a]) | ((r[b] == r[a]) & (b > a))
        a, b = a[keep], b[keep]
    else:  # pathological crowding: UAVs at one same point, else nearest neighbours only
        _, first, inverse = np.unique(p, axis=0, return_index=True, return_inverse=True)
        b = first[inverse.reshape(-1)]
        a = np.arange(len(p))
        if np.all(a == b):  # no duplicates (a k-d tree query degenerates on them)
            b = tree.query(p, k=2)[1][:, 1]
        a, b = a[a != b], b[a != b]
    dist = np.linalg.norm(p[a] - p[b], axis=1)
    hit = dist < r[a] + r[b]
    lo, hi = np.minimum(a[hit], b[hit]), np.maximum(a[hit], b[hit])
    order = np.unique(hi * len(p) + lo)  # sorted by the later UAV, then the earlier; unique
    found = [
        Problem(f"uavs.{idx[j]}.position", f"overlaps UAV {idx[i]} at t = 0: centre distance "
                f"{_num(np.linalg.norm(p[j] - p[i]))} m < {_num(r[i] + r[j])} m (sum of radii)")
        for j, i in (divmod(int(code), len(p)) for code in order[:_MAX_LISTED])
    ]
    _report(problems, found, order.size if pairs is not None else None, "overlapping UAV pairs")


def _check_obstacle_overlaps(p, r, centers, radii, names, problems: list[Problem]) -> None:
    """UAVs whose centre is nearer than R + r to an obstacle centre (k-d tree of UAVs,
    queried from every obstacle with R + max r). ``names``: the obstacles' file indices."""
    idx = np.flatnonzero(np.isfinite(r) & np.isfinite(p).all(axis=1))
    if idx.size == 0 or len(centers) == 0:
        return
    p, r = p[idx], r[idx]
    tree = cKDTree(p)
    reach = radii + r.max()
    pairs = _flat_neighbours(tree, centers, reach)
    if pairs is None:  # crowded: obstacle by obstacle, stop once enough are found
        ks, us = [], []
        for k in range(len(centers)):
            near = np.asarray(tree.query_ball_point(centers[k], reach[k]), dtype=np.int64)
            near = near[np.linalg.norm(p[near] - centers[k], axis=1) < radii[k] + r[near]]
            ks.append(np.full(near.size, k))
            us.append(near)
            if sum(u.size for u in us) > _MAX_LISTED:
                break
        pairs = (np.concatenate(ks), np.concatenate(us))
        complete = False
    else:
        complete = True
    k, u = pairs
    d = np.linalg.norm(p[u] - centers[k], axis=1)
    hit = np.flatnonzero(d < radii[k] + r[u])
    hit = hit[np.lexsort((k[hit], u[hit]))]
    found = [
        Problem(f"uavs.{idx[u[h]]}.position", f"overlaps obstacle {names[k[h]]} at t = 0: "
                f"distance to its centre {_num(d[h])} m < {_num(radii[k[h]] + r[u[h]])} m "
                "(obstacle radius + UAV radius)")
        for h in hit[:_MAX_LISTED].tolist()
    ]
    _report(problems, found, hit.size if complete else None, "UAV-obstacle overlaps")


def _assemble(c: dict, source: str, limits: Limits, problems: list[Problem]) -> Scenario | None:
    """Checks across keys on the clean values, then the Scenario (None if any problem)."""
    if c is _INVALID:
        return None
    duration = c.get("duration", _INVALID)

    # UAVs: contract defaults < [uav] < [[uavs]] entry
    given = c.get("uav", {}) if isinstance(c.get("uav"), dict) else {}
    defaults = {f.name: f.default for f in fields(UAVSpec) if f.name in _UAV_KEYS} | given
    _check_speeds(defaults, given, "uav", problems)
    entries = c.get("uavs") if isinstance(c.get("uavs"), list) else None
    n = len(entries) if entries is not None else None
    uavs = []
    for i, entry in enumerate(entries or []):
        if entry is _INVALID:
            uavs.append(None)
            continue
        uavs.append(defaults | entry)
        _check_speeds(uavs[-1], entry, f"uavs.{i}", problems)

    def floats(values) -> np.ndarray:
        return np.array([v if isinstance(v, float) else np.nan for v in values]).reshape(-1)

    def vec2s(values) -> np.ndarray:
        return np.array([v if isinstance(v, tuple) else (np.nan, np.nan) for v in values],
                        dtype=float).reshape(-1, 2)

    pos = vec2s([u.get("position") if u else None for u in uavs])
    rad = floats([u["radius"] if u else None for u in uavs])
    _check_uav_overlaps(pos, rad, problems)

    obstacles = c.get("obstacles", [])
    obstacles = obstacles if isinstance(obstacles, list) else []
    usable = [k for k, o in enumerate(obstacles)
              if o is not _INVALID and {"center", "radius"} <= o.keys() and _valid(*o.values())]
    centers = vec2s([obstacles[k]["center"] for k in usable])
    radii = floats([obstacles[k]["radius"] for k in usable])
    _check_obstacle_overlaps(pos, rad, centers, radii, usable, problems)

    target = c.get("target")
    if isinstance(target, dict) and isinstance(target.get("position"), tuple) and len(centers):
        d = np.linalg.norm(centers - np.array(target["position"]), axis=1)
        for k in np.flatnonzero(d < radii)[:_MAX_LISTED].tolist():
            problems.append(Problem("target.position", f"inside obstacle {usable[k]} (distance to "
                                    f"its centre {_num(d[k])} m < radius {_num(radii[k])} m)"))

    formation = c.get("formation")
    if isinstance(formation, dict) and n is not None:
        offsets = formation.get("offsets")
        if isinstance(offsets, list) and len(offsets) != n:
            problems.append(Problem("formation.offsets", f"{len(offsets)} offsets for {n} UAVs: "
                                    "exactly one per UAV is required"))
        leader = formation.get("leader")
        if isinstance(leader, int) and leader >= n:
            problems.append(Problem("formation.leader", f"index {leader} out of range: there are "
                                    f"{n} UAVs (0..{n - 1})"))

    topology = c.get("topology")
    edges, switches = None, []
    if isinstance(topology, dict):
        edges = _edge_set(topology.get("edges"), "topology.edges", n, problems)
        raw_switches = topology.get("switch", [])
        previous = None
        for k, sw in enumerate(raw_switches if isinstance(raw_switches, list) else []):
            path = f"topology.switch.{k}"
            sw = sw if isinstance(sw, dict) else {}
            at = sw.get("at", _INVALID)
            if _valid(at, duration) and at >= duration:
                problems.append(Problem(f"{path}.at", f"must be < duration ({_num(duration)}), "
                                        f"got {_num(at)}"))
            if _valid(at) and previous is not None and not at > previous:
                problems.append(Problem(f"{path}.at", f"must be later than the previous switch "
                                        f"(at = {_num(previous)}): list switches in time order"))
            previous = at if _valid(at) else previous
            switches.append((at, _edge_set(sw.get("edges"), f"{path}.edges", n, problems)))
        if (topology.get("allow_disconnected", False) is False and edges is not None
                and all(e is not None for _, e in switches)):
            _check_connected(n, edges, [e for _, e in switches], problems)

    event_list = _check_events(c.get("events"), duration, n, formation, problems)
    _check_moving(obstacles, problems)
    controller = c.get("controller")
    if isinstance(controller, dict):
        _check_controller(controller, problems)

    if problems:
        return None
    scenario = Scenario(
        **{k: c[k] for k in ("name", "duration", "dt", "substeps", "seed", "jitter",
                             "description") if k in c},
        uavs=tuple(UAVSpec(**u) for u in uavs),
        formation=Formation(**(formation | {"offsets": tuple(formation["offsets"])})),
        topology=Topology(
            edges=edges,
            allow_disconnected=topology.get("allow_disconnected", False),
            switches=tuple(TopologySwitch(at, e) for at, e in switches),
            **{k: topology[k] for k in ("window", "disconnected_fraction") if k in topology},
        ),
        protocol=ProtocolParams(**c.get("protocol", {})),
        target=Target(**target) if target is not None else None,
        obstacles=tuple(Obstacle(**(o | ({"path": tuple(o["path"])} if "path" in o else {})))
                        for o in obstacles),
        metrics=MetricsParams(**c.get("metrics", {})),
        controller=ControllerSpec(**c.get("controller", {})),
        source=source,
        events=event_list,
    )
    agent_steps = scenario.n_uavs * scenario.n_steps * _substeps_bound(scenario)
    if agent_steps > limits.max_agent_steps:
        problems.append(Problem(FILE, f"{scenario.n_uavs} UAVs x {scenario.n_steps} steps x "
                                f"substeps = {agent_steps:.3g} agent-steps exceed the limit of "
                                f"{limits.max_agent_steps:.3g} "
                                "(raise it with --max-agent-steps N)"))
        return None
    return scenario


def _check_events(raw, duration, n, formation, problems: list[Problem]) -> tuple:
    """[[events]]: each kind's keys (required, not applicable), times within the run,
    UAV indices and edges in range; the events in order of `at` (stable)."""
    if not isinstance(raw, list):
        return ()
    leader = formation.get("leader") if isinstance(formation, dict) else None
    out = []
    for k, ev in enumerate(raw):
        path = f"events.{k}"
        if ev is _INVALID or not isinstance(ev, dict) or not _valid(*ev.values()):
            continue
        kind = ev.get("kind")
        if kind is None or "at" not in ev:
            continue
        need, allowed = events_mod.KIND_KEYS[kind]
        bad = False
        for key in sorted(need - ev.keys()):
            problems.append(Problem(f"{path}.{key}", f"missing required key for kind {kind!r}"))
            bad = True
        for key in sorted(ev.keys() - allowed - {"at", "kind"}):
            problems.append(Problem(f"{path}.{key}", f"does not apply to kind {kind!r} "
                                    f"(it takes: {', '.join(sorted(allowed)) or 'only at'})"))
            bad = True
        if _valid(duration) and not ev["at"] < duration:
            problems.append(Problem(f"{path}.at", f"must be < duration ({_num(duration)}), "
                                    f"got {_num(ev['at'])}"))
            bad = True
        if "uav" in ev and n is not None and not ev["uav"] < n:
            problems.append(Problem(f"{path}.uav", f"UAV index {ev['uav']} out of range: "
                                    f"there are {n} UAVs (0..{n - 1})"))
            bad = True
        if "edge" in ev and n is not None:
            e = ev["edge"]
            out_of = [v for v in e if not 0 <= v < n]
            if out_of:
                problems.append(Problem(f"{path}.edge", f"UAV index {out_of[0]} out of range: "
                                        f"there are {n} UAVs (0..{n - 1})"))
                bad = True
            elif e[0] == e[1]:
                problems.append(Problem(f"{path}.edge", f"self-loop: UAV {e[0]} linked to itself"))
                bad = True
        if kind == "leader_lost" and not isinstance(leader, int):
            problems.append(Problem(f"{path}.kind", "leader_lost needs formation.leader"))
            bad = True
        if not bad:
            out.append(events_mod.make_event(ev, leader))
    return tuple(sorted(out, key=lambda e: e.at))


def _check_moving(obstacles: list, problems: list[Problem]) -> None:
    """A path needs a velocity (its speed)."""
    for k, o in enumerate(obstacles):
        if o is not _INVALID and isinstance(o, dict) and "path" in o and "velocity" not in o:
            problems.append(Problem(f"obstacles.{k}.path", "needs obstacles.velocity (the "
                                    "speed |velocity| it flies the path at)"))


def _substeps_bound(s: Scenario) -> float:
    """Substeps per control step as a float (``resolved_substeps`` without overflow)."""
    if s.substeps != "auto":
        return float(s.substeps)
    vmax = max(u.max_speed for u in s.uavs)
    quarter = 0.25 * min(u.radius for u in s.uavs)
    return max(1.0, vmax * s.dt / quarter) if quarter > 0 else math.inf


# ----------------------------------------------------------------------------- to_dict
def _degrees_exact(rad: float) -> float:
    """Degrees d with math.radians(d) == rad where one exists (so file round-trips are exact)."""
    d = math.degrees(rad)
    for toward in (math.inf, -math.inf):
        x = d
        for _ in range(4):
            if math.radians(x) == rad:
                return x
            x = math.nextafter(x, toward)
    return d


def _scenario_to_dict(s: Scenario) -> dict:
    """Scenario -> plain dict in file format (see Scenario.to_dict)."""

    def vec(v) -> list[float]:
        return [float(v[0]), float(v[1])]

    def file_value(key: str, v):
        return _degrees_exact(v) if key == "max_turn_rate" else v

    d = {"name": s.name}
    if s.description:
        d["description"] = s.description
    d |= {"duration": s.duration, "dt": s.dt, "substeps": s.substeps, "seed": s.seed,
          "jitter": s.jitter}
    common: dict = {}
    entries = [{"position": vec(u.position)} for u in s.uavs]
    for e, u in zip(entries, s.uavs, strict=True):
        if tuple(u.velocity) != (0.0, 0.0):
            e["velocity"] = vec(u.velocity)
    for key in _UAV_KEYS:  # shared values go to [uav], differing ones to each entry
        values = [getattr(u, key) for u in s.uavs]
        if all(v == values[0] for v in values):
            if values and values[0] is not None:
                common[key] = file_value(key, values[0])
        else:
            for e, v in zip(entries, values, strict=True):
                if v is not None:
                    e[key] = file_value(key, v)
    d["uav"], d["uavs"] = common, entries

    f = s.formation
    d["formation"] = {"offsets": [vec(o) for o in f.offsets], "tolerance": f.tolerance}
    if f.leader is not None:
        d["formation"]["leader"] = f.leader
    t = s.topology
    d["topology"] = {"edges": [list(e) for e in t.edges],
                     "allow_disconnected": t.allow_disconnected}
    if t.window is not None:
        d["topology"]["window"] = t.window
    if t.disconnected_fraction != Topology.disconnected_fraction:
        d["topology"]["disconnected_fraction"] = t.disconnected_fraction
    if t.switches:
        d["topology"]["switch"] = [{"at": w.at, "edges": [list(e) for e in w.edges]}
                                   for w in t.switches]
    if s.target is not None:
        d["target"] = {"position": vec(s.target.position), "tolerance": s.target.tolerance}
    if s.obstacles:
        d["obstacles"] = [{"center": vec(o.center), "radius": o.radius} for o in s.obstacles]
        for o, e in zip(s.obstacles, d["obstacles"]):
            if o.velocity is not None:
                e["velocity"] = vec(o.velocity)
            if o.path:
                e["path"] = [vec(p) for p in o.path]
    if s.events:
        d["events"] = [events_mod.event_to_dict(e) for e in s.events]
    protocol = {}
    for fld in fields(ProtocolParams):
        v = getattr(s.protocol, fld.name)
        if isinstance(v, V0):
            v = {"speed": v.speed, "period": v.period} if v.rotating else vec(v.constant)
        if v is not None:
            protocol[fld.name] = v
    d["protocol"] = protocol
    metrics = {fld.name: getattr(s.metrics, fld.name) for fld in fields(MetricsParams)
               if getattr(s.metrics, fld.name) != fld.default}
    if metrics:
        d["metrics"] = metrics
    if s.controller != ControllerSpec():
        c = s.controller
        d["controller"] = {"name": c.name, "filter": c.filter, "params": dict(c.params),
                           "filter_params": dict(c.filter_params)}
    return d
