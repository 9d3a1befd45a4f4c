"""The checks of single values and tables of a file: each records a :class:`Problem`
(a dotted path and what is wrong there) instead of raising, and returns the clean value
or :data:`_INVALID`.

A check is a :class:`Check`: ``check(value, path, problems) -> clean value | _INVALID``,
with what it takes (kind, allowed values, a table's schema, an array's item) for the
generated ``docs/scenario-reference.md``.
"""

from __future__ import annotations

import difflib
import math
import numbers
import re
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

FILE = "(file)"  # path of a problem not tied to one key


@dataclass(frozen=True)
class Problem:
    """One fault in a scenario: a dotted path into the file and what is wrong there."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


class BadValue(Exception):
    """A value failed its check; the message says why (path: where, when known)."""

    def __init__(self, message: str, path: str = FILE):
        super().__init__(message)
        self.path = path


_INVALID = object()  # stands for a value that failed its check (the problem is recorded)


@dataclass(frozen=True, eq=False)
class Check:
    """A check of one value, ``check(value, path, problems) -> clean value | _INVALID``
    (``fn`` records a :class:`Problem` per fault), and what it takes, for
    docs/scenario-reference.md: its kind, the values allowed, a table's schema (key ->
    :class:`_Key`), an array's item check."""

    fn: Callable[[object, str, list], object]
    kind: str
    allowed: str = ""
    schema: dict | None = None
    item: Check | None = None

    def __call__(self, value, path: str, problems: list):
        return self.fn(value, path, problems)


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


def _leaf(fn: Callable[[object], object], kind: str, allowed: str = "") -> Check:
    """Turn a raising converter into a Check that records a Problem instead. ``kind`` and
    ``allowed`` describe the values it takes (the generated scenario reference)."""

    def check(value, path, problems):
        try:
            return fn(value)
        except BadValue as e:
            problems.append(Problem(path, str(e)))
            return _INVALID

    return Check(check, kind, allowed)


def _real(v) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise BadValue(f"expected a number, got {_kind(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise BadValue("number too large") from None
    if not math.isfinite(x):
        raise BadValue(f"must be a finite number, got {x}")
    return x


def _int(v) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise BadValue(f"expected an integer, got {_kind(v)}")
    return int(v)


def _number(*, gt: float | None = None, ge: float | None = None, le: float | None = None,
            then=None, inf: bool = False) -> Check:
    """A finite number in (gt, le] or [ge, le]; ``inf``: +inf (TOML ``inf``) allowed too."""

    def fn(v):
        if inf and not isinstance(v, bool) and isinstance(v, float) and v == math.inf:
            return then(v) if then else v
        x = _real(v)
        if gt is not None and not x > gt:
            raise BadValue(f"must be > {gt:g}, got {_num(x)}")
        if ge is not None and not x >= ge:
            raise BadValue(f"must be >= {ge:g}, got {_num(x)}")
        if le is not None and not x <= le:
            raise BadValue(f"must be <= {le:g}, got {_num(x)}")
        return then(x) if then else x

    allowed = f"> {gt:g}" if gt is not None else f">= {ge:g}" if ge is not None else ""
    if le is not None:
        allowed = f"{allowed}, <= {le:g}" if allowed else f"<= {le:g}"
    if inf:
        allowed = f"{allowed}, or inf" if allowed else "inf"
    return _leaf(fn, "number", allowed)


def _integer(*, ge: int) -> Check:
    def fn(v):
        i = _int(v)
        if i < ge:
            raise BadValue(f"must be an integer >= {ge}, got {i}")
        return i

    return _leaf(fn, "integer", f">= {ge}")


def _boolean_py(v):
    if not isinstance(v, bool):
        raise BadValue(f"expected true or false, got {_kind(v)}")
    return v


_boolean = _leaf(_boolean_py, "boolean")


def _string(*, pattern: tuple[str, str] | None = None, choices: tuple[str, ...] = ()) -> Check:
    def fn(v):
        if not isinstance(v, str):
            raise BadValue(f"expected a string, got {_kind(v)}")
        if choices and v not in choices:
            close = difflib.get_close_matches(v, choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise BadValue(f"must be one of {', '.join(map(repr, choices))}, got {v!r}{hint}")
        if pattern and not re.fullmatch(pattern[0], v):
            raise BadValue(f"{_show(v)} is not allowed: use {pattern[1]}")
        return v

    allowed = " / ".join(f'"{c}"' for c in choices) if choices else pattern[1] if pattern else ""
    return _leaf(fn, "string", allowed)


def _pair_of(convert, what: str, kind: str) -> Check:
    """An array of exactly two elements, each converted by `convert`."""

    def fn(v):
        v = v.tolist() if isinstance(v, np.ndarray) else v
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            raise BadValue(f"expected {what}, got {_kind(v)}")
        try:
            return (convert(v[0]), convert(v[1]))
        except BadValue as e:
            raise BadValue(f"expected {what}: {e}") from None

    return _leaf(fn, kind)


_vec2 = _pair_of(_real, "[x, y], an array of 2 finite numbers", "[x, y]")
_edge = _pair_of(_int, "an edge [i, j] of 2 integer UAV indices", "[i, j]")


def _substeps_py(v):
    if v == "auto" and isinstance(v, str):
        return v
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
        raise BadValue(f'expected an integer >= 1 or "auto", got {_kind(v)}')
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

    return Check(check, "table", schema=schema)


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

    return Check(check, "array", f"at least {min_len} entry" if min_len else "", item=item)

