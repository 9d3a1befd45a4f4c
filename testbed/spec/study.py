"""Study files: a base scenario and what varies over a sweep (``testbed sweep STUDY.toml``).

A study names a scenario (or a list of them, ``scenario = ["case2", "ring20"]``), seeds,
optional controllers, fixed overrides (``[set]``), a cartesian grid of dotted keys
(``[grid]``) and seeded per-run draws (``[random]``, with ``*`` matching every entry of an
array). Validation is as strict as a scenario's: every
problem is a :class:`~testbed.spec.scenario.Problem` ``FILE: field: what is wrong``, unknown
keys get a "did you mean", and every run's scenario is built (and so validated) before
the first run starts.

Run ``i`` is fully determined by the study and ``i``: runs are ordered scenario (with a
list), then grid point, then controller, then seed; the draws of ``[random]`` depend on
the seed and the key only (``np.random.default_rng([seed, crc32(key)])``), so every grid
point and controller flies the same family member for one seed (common random numbers),
whatever the executor. With a list, each scenario takes the same ``[set]``, grid,
controllers, seeds and draws; its runs' rows carry a ``scenario`` column (the name as
listed) and a problem names the scenario it breaks.
"""

from __future__ import annotations

import difflib
import functools
import hashlib
import itertools
import json
import math
import numbers
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..control.registry import CONTROLLERS
from . import scenario as _sc
from .checks import FILE, Problem, BadValue, _kind, _real, _show
from .model import Limits, Scenario
from .scenario import ScenarioError

__all__ = ["Study", "RunSpec", "load_study", "parse_study", "parse_seeds", "controller_names",
           "MAX_RUNS"]

MAX_RUNS = 100_000  # runs in one study at most (raise with --max-runs)
_KEYS = ("scenario", "name", "description", "seeds", "controllers", "set", "grid", "random")
_RANDOM_KINDS = ("jitter", "uniform")
_MAX_LISTED = 20


def parse_seeds(text) -> list[int]:
    """``"0-19"`` -> [0..19]; ``"1,5,9"``; ``"0-3,10"``; an integer; a list of integers."""
    if isinstance(text, bool):
        raise ValueError("expected seeds such as \"0-19\", got a boolean")
    if isinstance(text, numbers.Integral):
        seeds = [int(text)]
    elif isinstance(text, list):
        if not all(isinstance(s, numbers.Integral) and not isinstance(s, bool) for s in text):
            raise ValueError("a list of seeds must hold integers only")
        seeds = [int(s) for s in text]
    elif isinstance(text, str):
        seeds = []
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            lo, dash, hi = part.partition("-")
            try:
                a = int(lo)
                b = int(hi) if dash else a
            except ValueError:
                raise ValueError(f"{part!r} is not a seed or a range such as 0-19") from None
            if b < a:
                raise ValueError(f"seed range {part!r} is empty")
            if b - a >= MAX_RUNS:
                raise ValueError(f"seed range {part!r} has more than {MAX_RUNS} seeds")
            seeds.extend(range(a, b + 1))
    else:
        raise ValueError(f"expected seeds such as \"0-19\", got {_kind(text)}")
    if not seeds:
        raise ValueError("no seeds")
    if min(seeds) < 0:
        raise ValueError(f"seeds must be >= 0, got {min(seeds)}")
    if len(set(seeds)) != len(seeds):
        raise ValueError("a seed is listed twice")
    return seeds


def controller_names() -> tuple[str, ...]:
    """The bundled controller names (:data:`testbed.control.registry.CONTROLLERS`)."""
    return tuple(CONTROLLERS)


def scenario_controller(sc: Scenario) -> str:
    """The name of the controller a scenario flies (its ``controller.name``)."""
    return sc.controller.name


@dataclass(frozen=True)
class RunSpec:
    """One run of a study: its index, the scenario as it flies, and what was varied."""

    index: int
    point: int  # grid point index
    seed: int
    controller: str
    varied: dict  # {"grid.KEY": value, "random.KEY": value}
    scenario: Scenario
    scenario_name: str | None = None  # the study's name of its scenario (a list only)

    @property
    def run_id(self) -> str:
        return f"{self.index:05d}"


@dataclass(frozen=True)
class Study:
    """A validated study; ``runs()`` builds every :class:`RunSpec` in index order."""

    source: str
    name: str
    description: str
    scenario_path: str
    base: dict  # the scenario in file form, with [set] applied
    seeds: tuple[int, ...]
    controllers: tuple[str, ...] | None  # None: the scenario's own
    fixed: dict  # [set], dotted key -> value
    grid: dict  # dotted key -> tuple of values
    random: dict  # dotted key (with *) -> {"jitter": std} | {"uniform": (lo, hi)}
    raw: dict  # the study file's table
    scenario_names: tuple[str, ...] | None = None  # a list of scenarios: as written
    bases: tuple[dict, ...] = ()  # with a list: each scenario's base (``base`` the first)
    scenario_paths: tuple[str, ...] = ()  # with a list: each scenario's file

    @functools.cached_property
    def points(self) -> list[dict]:
        """Grid points in order: dicts dotted key -> value (one empty dict without a grid)."""
        keys = list(self.grid)
        return [dict(zip(keys, combo, strict=True))
                for combo in itertools.product(*(self.grid[k] for k in keys))]

    @property
    def n_scenarios(self) -> int:
        return len(self.scenario_names or (None,))

    @property
    def n_runs(self) -> int:
        return (self.n_scenarios * math.prod(len(v) for v in self.grid.values())
                * len(self.controllers or (None,)) * len(self.seeds))

    def fingerprint(self) -> str:
        """A hash of everything that determines the runs (the base scenarios included)."""
        doc = {"study": self.raw, "base": self.base} if self.scenario_names is None else \
            {"study": self.raw, "bases": list(self.bases)}
        return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()) \
            .hexdigest()[:16]

    def to_dict(self) -> dict:
        scenario = self.scenario_path if self.scenario_names is None else \
            dict(zip(self.scenario_names, self.scenario_paths, strict=True))
        return {"source": self.source, "name": self.name, "description": self.description,
                "scenario": scenario, "seeds": list(self.seeds),
                "controllers": list(self.controllers) if self.controllers else None,
                "set": self.fixed, "grid": {k: list(v) for k, v in self.grid.items()},
                "random": self.random, "runs": self.n_runs, "fingerprint": self.fingerprint()}

    def run(self, index: int) -> RunSpec:
        """The run with this index (its scenario built and validated)."""
        problems: list[Problem] = []
        spec = self._build(index, problems)
        if spec is None:
            raise ScenarioError(self.source, problems)
        return spec

    def runs(self, limits: Limits = Limits()) -> list[RunSpec]:
        """Every run, validated; :class:`ScenarioError` lists the first problems found."""
        problems: list[Problem] = []
        out = []
        for i in range(self.n_runs):
            spec = self._build(i, problems, limits)
            if spec is not None:
                out.append(spec)
            if len(problems) >= _MAX_LISTED:
                problems.append(Problem(FILE, "... (first problems only)"))
                break
        if problems:
            raise ScenarioError(self.source, problems)
        return out

    # ------------------------------------------------------------------ one run
    def _indices(self, index: int) -> tuple[int, int, int, int]:
        """(scenario, grid point, controller, seed) of a run index."""
        n_s = len(self.seeds)
        n_c = len(self.controllers or (None,))
        n_g = len(self.points)
        return (index // (n_s * n_c * n_g), (index // (n_s * n_c)) % n_g,
                (index // n_s) % n_c, index % n_s)

    def _build(self, index: int, problems: list[Problem], limits: Limits = Limits()):
        f, g, c, s = self._indices(index)
        label = None if self.scenario_names is None else self.scenario_names[f]
        start = len(problems)
        data, varied, where = self._data(index, problems)
        if data is None:
            if label is not None:  # name the scenario the override breaks
                problems[start:] = [Problem(p.path, f"scenario {label}: {p.message}")
                                    for p in problems[start:]]
            return None
        point = self.points[g] if self.grid else {}
        try:
            sc = _sc.parse_scenario(data, source=self.scenario_path if label is None
                                    else self.scenario_paths[f], limits=limits)
        except ScenarioError as err:
            first = err.problems[0].path if err.problems else FILE
            field = (f"controllers.{c}" if self.controllers and first.startswith("controller")
                     else _field_of(first, point, self))
            for p in err.problems[:3]:
                problems.append(Problem(field, f"{where}: scenario {p.path}: {p.message}"))
            return None
        return RunSpec(index, g, self.seeds[s], self.controllers[c] if self.controllers
                       else scenario_controller(sc), varied, sc, label)

    def _data(self, index: int, problems: list[Problem]) -> tuple[dict | None, dict, str]:
        """(the run's scenario in file form, or None after a problem; what it varies; where
        it is, for messages: "run I (scenario S, seed K, KEY = V, controller C)")."""
        f, g, c, s = self._indices(index)
        point = self.points[g] if self.grid else {}
        seed = self.seeds[s]
        label = None if self.scenario_names is None else self.scenario_names[f]
        data = dict(self.base if label is None else self.bases[f])
        varied = {}
        where = f"run {index} (seed {seed}" if label is None else \
            f"run {index} (scenario {label}, seed {seed}"
        for key, value in point.items():
            varied[f"grid.{key}"] = value
            where += f", {key} = {_show(value)}"
            data = _set(data, key, value, f"grid.{key}", problems)
        controller = None
        if self.controllers:
            controller = self.controllers[c]
            where += f", controller {controller}"
            data = _set(data, "controller.name", controller, f"controllers.{c}", problems)
        data = _set(data, "seed", seed, "seeds", problems)
        for pattern, kind in self.random.items():
            for key, value in _draw(data, pattern, kind, seed, problems).items():
                varied[f"random.{key}"] = value
                data = _set(data, key, value, f"random.{pattern}", problems)
        return data, varied, where + ")"


def _field_of(path: str, point: dict, study: Study) -> str:
    """The study field that a scenario problem at ``path`` most likely comes from."""
    for key in point:
        if _sc._related(path, key):
            return f"grid.{key}"
    for pattern in study.random:
        if _match(pattern, path):
            return f"random.{pattern}"
    for key in study.fixed:
        if _sc._related(path, key):
            return f"set.{key}"
    # a problem across keys (an overlap at t = 0, ...): what this run varies
    if study.random:
        return f"random.{next(iter(study.random))}"
    if point:
        return f"grid.{next(iter(point))}"
    return "scenario"


def _match(pattern: str, path: str) -> bool:
    a, b = pattern.split("."), path.split(".")
    return all(x == "*" or x == y for x, y in zip(a, b))


def _set(data, key: str, value, field: str, problems: list[Problem]):
    if data is None:
        return None
    try:
        return _sc.set_in(data, key.split("."), value, [])
    except BadValue as e:
        problems.append(Problem(field, f"{e.path}: {e}"))
        return None


def _expand(data, segs: list[str], done: list[str]) -> list[tuple[str, object]]:
    """(dotted key, value) of every existing path matching segs (``*``: every array entry)."""
    if not segs:
        return [(".".join(done), data)]
    seg, rest = segs[0], segs[1:]
    if seg == "*":
        if not isinstance(data, (list, tuple)):
            raise BadValue(f"'*' needs an array at {'.'.join(done) or 'the file'}, found "
                           f"{_kind(data)}")
        return [m for i, v in enumerate(data) for m in _expand(v, rest, [*done, str(i)])]
    if isinstance(data, dict):
        if seg not in data:
            return [(".".join([*done, seg, *rest]), None)] if "*" not in rest else []
        return _expand(data[seg], rest, [*done, seg])
    if isinstance(data, (list, tuple)):
        try:
            i = int(seg)
        except ValueError:
            raise BadValue(f"{'.'.join(done)} is an array: index it with a number or '*'") \
                from None
        if not 0 <= i < len(data):
            raise BadValue(f"index {i} out of range: {'.'.join(done)} has {len(data)} entries")
        return _expand(data[i], rest, [*done, seg])
    raise BadValue(f"{'.'.join(done)} is {_kind(data)}, not a table")


def _draw(data, pattern: str, kind: dict, seed: int, problems: list[Problem]) -> dict:
    """The values a [random] entry gives one run: {dotted key: value}."""
    if data is None:
        return {}
    field = f"random.{pattern}"
    try:
        matches = _expand(data, pattern.split("."), [])
    except BadValue as e:
        problems.append(Problem(field, str(e)))
        return {}
    if not matches:
        problems.append(Problem(field, "matches no key of the scenario"))
        return {}
    rng = np.random.default_rng([seed, zlib.crc32(pattern.encode())])
    out = {}
    for key, base in matches:
        if "jitter" in kind:
            if base is None:
                problems.append(Problem(field, f"jitter needs a value at {key}, and the "
                                        "scenario has none there (give one in [set])"))
                return {}
            arr = np.asarray(base, dtype=float) if _numeric(base) else None
            if arr is None:
                problems.append(Problem(field, f"jitter needs numbers at {key}, found "
                                        f"{_kind(base)}"))
                return {}
            value = arr + rng.normal(0.0, kind["jitter"], size=arr.shape)
        else:
            lo, hi = kind["uniform"]
            shape = np.shape(base) if base is not None and _numeric(base) else ()
            value = rng.uniform(lo, hi, size=shape)
        out[key] = value.tolist() if isinstance(value, np.ndarray) else float(value)
    return out


def _numeric(v) -> bool:
    if isinstance(v, bool):
        return False
    if isinstance(v, numbers.Real):
        return True
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(_numeric(x) for x in v)


# ============================================================================= loading
def load_study(path: str | Path, resolve=None, limits: Limits = Limits(),
               max_runs: int = MAX_RUNS) -> Study:
    """Read and validate a study file (:class:`ScenarioError` lists every problem).

    resolve: maps the ``scenario`` string to a path (the CLI's bundled-name lookup); a
    relative path is taken from the study file's folder first.
    """
    data = _sc.read_toml(path, "study", limits)
    return parse_study(data, source=str(path), resolve=resolve, limits=limits, max_runs=max_runs,
                       folder=Path(path).parent)


def _flat(table: dict, leaf, prefix: str = "") -> dict:
    """Nested tables -> dotted keys; ``leaf(value)`` says where a value stops being a table."""
    out = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and not leaf(v):
            out.update(_flat(v, leaf, key + "."))
        else:
            out[key] = v
    return out


def parse_study(data: dict, source: str = "<dict>", resolve=None, limits: Limits = Limits(),
                max_runs: int = MAX_RUNS, folder: Path | None = None) -> Study:
    """Validate a study given as a dict; the base scenario is loaded and [set] applied."""
    problems: list[Problem] = []
    _unknown_keys(data, problems)
    scen = _scenario_key(data, problems)
    name = _string_key(data, "name", problems)
    if name is not None and not all(ch.isalnum() or ch in "_-" for ch in name):
        problems.append(Problem("name", f"{_show(name)} is not allowed: use letters, "
                                "digits, '_' and '-'"))
    description = _string_key(data, "description", problems) or ""
    seeds = _seeds(data, problems)
    controllers = _controllers(data, problems)
    fixed = _fixed(_table_key(data, "set", problems), problems)
    grid = _grid(_table_key(data, "grid", problems), fixed, problems)
    random = _random(_table_key(data, "random", problems), grid, fixed, problems)
    if problems or scen is None:
        raise ScenarioError(source, problems)
    n_runs = (len(scen) * math.prod(len(v) for v in grid.values())
              * len(controllers or (None,)) * len(seeds))
    if n_runs > max_runs:
        raise ScenarioError(source, [Problem(FILE, f"{n_runs} runs exceed the limit of "
                                             f"{max_runs} (raise it with --max-runs N)")])
    listed = isinstance(data["scenario"], list)
    paths = [_resolve(s, resolve, folder) for s in scen]
    bases = tuple(_base(p, fixed, source, limits, problems, label if listed else None)
                  for p, label in zip(paths, scen, strict=True))
    if problems:
        raise ScenarioError(source, problems)
    return Study(source=source, name=name or Path(source).stem, description=description,
                 scenario_path=str(paths[0]), base=bases[0], seeds=seeds,
                 controllers=controllers, fixed=fixed, grid=grid, random=random, raw=data,
                 scenario_names=tuple(scen) if listed else None,
                 bases=bases if listed else (),
                 scenario_paths=tuple(str(p) for p in paths) if listed else ())


def _scenario_key(data: dict, problems: list[Problem]) -> tuple[str, ...] | None:
    """``scenario``: one name or path, or a non-empty array of distinct ones."""
    v = data.get("scenario")
    if not isinstance(v, list):
        one = _string_key(data, "scenario", problems, required=True)
        return None if one is None else (one,)
    if not v or not all(isinstance(x, str) and x.strip() for x in v):
        problems.append(Problem("scenario", "expected a scenario or a non-empty array of "
                                f"scenarios, got {_show(v)}"))
        return None
    if len(set(v)) != len(v):
        problems.append(Problem("scenario", "a scenario is listed twice"))
        return None
    return tuple(v)


def _unknown_keys(data: dict, problems: list[Problem]) -> None:
    for key in data:
        if key not in _KEYS:
            close = difflib.get_close_matches(str(key), _KEYS, n=1)
            hint = f"did you mean {close[0]}?" if close else "known: " + ", ".join(_KEYS)
            problems.append(Problem(str(key), f"unknown key ({hint})"))


def _string_key(data: dict, key: str, problems: list[Problem], required: bool = False):
    """The string at ``key`` (None if absent or not a string; required: not blank either)."""
    v = data.get(key)
    if v is None:
        if required:
            problems.append(Problem(key, "missing required key"))
        return None
    if not isinstance(v, str) or (required and not v.strip()):
        problems.append(Problem(key, f"expected a string, got {_kind(v)}"))
        return None
    return v


def _table_key(data: dict, key: str, problems: list[Problem]) -> dict:
    v = data.get(key, {})
    if not isinstance(v, dict):
        problems.append(Problem(key, f"expected a table [{key}], got {_kind(v)}"))
        return {}
    return v


def _seeds(data: dict, problems: list[Problem]) -> tuple[int, ...]:
    """``seeds`` (default: seed 0 alone)."""
    if "seeds" not in data:
        return (0,)
    try:
        return tuple(parse_seeds(data["seeds"]))
    except ValueError as e:
        problems.append(Problem("seeds", f"{e} (use e.g. \"0-19\" or [1, 4, 7])"))
        return (0,)


def _controllers(data: dict, problems: list[Problem]) -> tuple[str, ...] | None:
    """``controllers``: distinct names, each bundled or ``"package.module:factory"`` (None:
    the scenario's own)."""
    if "controllers" not in data:
        return None
    v = data["controllers"]
    if not isinstance(v, list) or not v or not all(isinstance(c, str) and c for c in v):
        problems.append(Problem("controllers", "expected a non-empty array of controller "
                                f"names, got {_kind(v)}"))
        return None
    if len(set(v)) != len(v):
        problems.append(Problem("controllers", "a controller is listed twice"))
        return None
    known = controller_names()
    for i, c in enumerate(v):
        if c not in known and ":" not in c:
            close = difflib.get_close_matches(c, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(known)})"
            problems.append(Problem(f"controllers.{i}", f"unknown controller {c!r}" + hint))
    return tuple(v)


def _fixed(table: dict, problems: list[Problem]) -> dict:
    """[set] as dotted key -> value (the seed is set by ``seeds`` only)."""
    fixed = _flat(table, leaf=lambda v: False)
    for key in fixed:
        if key == "seed":
            problems.append(Problem("set.seed", "the seed is set by `seeds`"))
    return fixed


def _grid(table: dict, fixed: dict, problems: list[Problem]) -> dict:
    """[grid] as dotted key -> tuple of values."""
    grid = {}
    for key, values in _flat(table, leaf=lambda v: False).items():
        if key == "seed":
            problems.append(Problem("grid.seed", "vary the seed with `seeds`"))
        elif not isinstance(values, list) or not values:
            problems.append(Problem(f"grid.{key}", "expected a non-empty array of values, got "
                                    f"{_kind(values)}"))
        elif key in fixed:
            problems.append(Problem(f"grid.{key}", "is also in [set]: give it in one place"))
        else:
            grid[key] = tuple(values)
    return grid


def _random(table: dict, grid: dict, fixed: dict, problems: list[Problem]) -> dict:
    """[random] as dotted key (with ``*``) -> {"jitter": std} | {"uniform": [lo, hi]}."""
    random = {}
    raw = _flat(table, leaf=lambda v: not any(isinstance(x, dict) for x in v.values()))
    for key, spec in raw.items():
        field = f"random.{key}"
        if key == "seed" or key in grid or key in fixed:
            problems.append(Problem(field, "is also in [set], [grid] or seeds: give it in "
                                    "one place"))
            continue
        if not isinstance(spec, dict):
            problems.append(Problem(field, "expected a table such as { jitter = 2.0 } or "
                                    f"{{ uniform = [lo, hi] }}, got {_kind(spec)}"))
            continue
        bad = [k for k in spec if k not in _RANDOM_KINDS]
        if bad or len(spec) != 1:
            what = bad[0] if bad else None
            close = difflib.get_close_matches(str(what), _RANDOM_KINDS, n=1) if what else []
            hint = f" (did you mean {close[0]}?)" if close else ""
            problems.append(Problem(f"{field}.{what}" if what else field,
                                    ("unknown key" + hint) if what else
                                    "expected exactly one of jitter = STD, uniform = [lo, hi]"))
            continue
        kind, v = next(iter(spec.items()))
        draw = _jitter(field, v, problems) if kind == "jitter" else _uniform(field, v, problems)
        if draw is not None:
            random[key] = draw
    return random


def _jitter(field: str, v, problems: list[Problem]) -> dict | None:
    """``{ jitter = STD }``: Gaussian noise of standard deviation STD >= 0."""
    try:
        std = _real(v)
    except BadValue as e:
        problems.append(Problem(f"{field}.jitter", str(e)))
        return None
    if std < 0:
        problems.append(Problem(f"{field}.jitter", f"must be >= 0, got {std:g}"))
        return None
    return {"jitter": std}


def _uniform(field: str, v, problems: list[Problem]) -> dict | None:
    """``{ uniform = [lo, hi] }``: a uniform draw from [lo, hi], hi >= lo."""
    try:
        lo, hi = (_real(x) for x in v) if isinstance(v, list) and len(v) == 2 \
            else (None, None)
    except BadValue as e:
        problems.append(Problem(f"{field}.uniform", str(e)))
        return None
    if lo is None or not hi >= lo:
        problems.append(Problem(f"{field}.uniform", "expected [lo, hi] with hi >= lo, "
                                f"got {_show(v)}"))
        return None
    return {"uniform": [lo, hi]}


def _base(path: Path, fixed: dict, source: str, limits: Limits, problems: list[Problem],
          label: str | None = None):
    """The base scenario at ``path`` in file form with [set] applied (which alone must give
    a valid scenario); a scenario file that does not load is the study's error. label: the
    study's name of the scenario, when it lists several (named in each problem)."""
    try:
        base = _sc.load_scenario(path, limits=limits).to_dict()
    except ScenarioError as err:
        raise ScenarioError(source, [Problem("scenario", f"{err.file}: {p}")
                                     for p in err.problems[:_MAX_LISTED]]) from None
    which = "scenario" if label is None else f"scenario {label}:"
    for key, value in fixed.items():
        base = _set(base, key, value, f"set.{key}", problems)
    if base is not None:
        try:  # [set] alone must give a valid scenario
            _sc.parse_scenario(base, source=str(path), limits=limits)
        except ScenarioError as err:
            for p in err.problems[:_MAX_LISTED]:
                field = next((f"set.{k}" for k in fixed if _sc._related(p.path, k)), "set")
                problems.append(Problem(field, f"{which} {p.path}: {p.message}"))
    return base


def _resolve(scen: str, resolve, folder: Path | None) -> Path:
    p = Path(scen)
    if folder is not None and not p.is_absolute() and (folder / p).exists():
        return folder / p
    return Path(resolve(scen)) if resolve is not None else p
