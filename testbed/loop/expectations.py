"""Expectations on a run's summary (``KEY<=VALUE``, ``KEY>=VALUE``, ``KEY==VALUE``) and the
summary keys a scenario's run will have, to check them against before it runs.

Python use::

    from testbed.loop.expectations import check_expectations, check_keys, summary_keys
    check_keys(["contacts.uav_uav==0"], summary_keys(sc))      # before the run
    check_expectations(result.summary, ["contacts.uav_uav==0"]) # [(text, passed, detail)]

It sits in ``loop`` beside ``simulate``: ``summary_keys`` flies one control step to learn
the keys, so it needs the step loop, and the experiments and the command line above use it.
"""

from __future__ import annotations

import difflib
import math
import operator

__all__ = ["ExpectError", "check_expectations", "check_keys", "lookup", "parse_expect",
           "summary_keys"]

_OPS = {"<=": operator.le, ">=": operator.ge, "==": operator.eq}

# summary keys only some runs add (a failed, an interrupted, a warned run)
OPTIONAL_KEYS = {"failure", "interrupted", "warnings"}


class ExpectError(ValueError):
    """An expectation that cannot be read or names no summary key: ``TEXT: what is wrong``."""


def parse_expect(text: str) -> tuple[str, str, float | bool | None]:
    """``KEY<=VALUE`` / ``KEY>=VALUE`` / ``KEY==VALUE`` -> (key, op, value); VALUE a number,
    true/false or null."""
    for op in ("<=", ">=", "=="):
        if op in text:
            key, _, raw = text.partition(op)
            key, raw = key.strip(), raw.strip()
            if not key or not raw:
                break
            low = raw.lower()
            if low in ("true", "false"):
                return key, op, low == "true"
            if low in ("null", "none"):
                return key, op, None
            try:
                return key, op, float(raw)
            except ValueError:
                raise ExpectError(f"{text}: value {raw!r} is not a number, true/false or null")
    raise ExpectError(f"{text}: expected KEY<=VALUE, KEY>=VALUE or KEY==VALUE")


def lookup(summary: dict, key: str):
    """The value at a dotted key of a summary; KeyError when it has none."""
    cur = summary
    for part in key.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise KeyError(key)
        cur = cur[part]
    return cur


def check_expectations(summary: dict, expects: list[str]) -> list[tuple[str, bool, str]]:
    """Evaluate each expectation against the summary: [(text, passed, detail)]. ``==`` of
    numbers holds to a relative 1e-9; ``<=`` / ``>=`` of null, a table or a list fails."""
    results = []
    for text in expects:
        key, op, want = parse_expect(text)
        try:
            got = lookup(summary, key)
        except KeyError:
            results.append((text, False, f"no summary key {key!r}"))
            continue
        if op != "==" and (got is None or want is None or isinstance(got, (dict, list))):
            ok = False
        elif op == "==" and isinstance(want, float) and isinstance(got, (int, float)) \
                and not isinstance(got, bool):
            ok = math.isclose(float(got), want, rel_tol=1e-9, abs_tol=1e-12)
        else:
            ok = bool(_OPS[op](got, want))
        results.append((text, ok, f"measured {got!r}"))
    return results


def check_keys(expects: list[str], keys: set[str]) -> None:
    """ExpectError for the first expectation whose key is not in ``keys`` (with the closest
    key as a hint)."""
    for text in expects:
        key = parse_expect(text)[0]
        if key not in keys:
            close = difflib.get_close_matches(key, sorted(keys), n=1)
            hint = f"did you mean {close[0]}?" if close else "see summary.json of a run"
            raise ExpectError(f"{text}: no summary key {key!r} ({hint})")


def _numeric_leaves(summary: dict, prefix: str = ""):
    """The dotted keys of a summary's numbers and booleans, at any depth."""
    for k, v in summary.items():
        if isinstance(v, dict):
            yield from _numeric_leaves(v, f"{prefix}{k}.")
        elif isinstance(v, (int, float)):
            yield f"{prefix}{k}"


def summary_keys(scenario) -> set[str]:
    """The dotted keys of the summary a run of ``scenario`` writes (from a run of one step,
    nothing recorded): every top-level key, the keys of its tables, every number and
    boolean at any depth; and those only some runs add (``OPTIONAL_KEYS``)."""
    from dataclasses import replace

    from .sim import simulate

    s = simulate(replace(scenario, duration=scenario.dt), None, keep_trajectory=False,
                 keep_series=False).summary
    keys = set()
    for k, v in s.items():
        keys |= {f"{k}.{sub}" for sub in v} | {k} if isinstance(v, dict) else {k}
    return keys | set(_numeric_leaves(s)) | OPTIONAL_KEYS
