"""Input bounded before it is parsed: file size, nesting, dotted keys, key and number sizes.

A scenario file (and every ``--set`` value) is read and scanned here before the TOML
parser sees it, so that a small or endless input cannot make the parse itself run
without bound (a dotted key of tens of thousands of segments costs the parser memory
quadratic in its length; an integer of thousands of digits fails inside the parser).
Every check is linear in the input and runs in C (regular expressions, numpy).

The limits are :class:`testbed.spec.scenario.Limits` fields, each with a command-line flag;
``docs/limits.md`` lists them. The functions return messages; the caller turns them into
``FILE: where: what`` problems.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import stat
from pathlib import Path

import numpy as np

__all__ = ["InputTooLarge", "read_bounded", "scan_toml", "check_set_key", "check_values",
           "INT64_MIN", "INT64_MAX"]

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1  # TOML's integers are 64-bit (its spec)

# TOML's strings and comments, longest forms first. The scan replaces each with one bare
# character (a quoted key still counts as a segment) plus its newlines (line numbers stay).
_STRINGS = re.compile(
    r'"""(?:[^"\\]|\\[\s\S]|"(?!""))*"{3,5}'  # multi-line basic
    r"|'''[\s\S]*?'{3,5}"  # multi-line literal
    r'|"(?:[^"\\\n]|\\.)*"'  # basic
    r"|'[^'\n]*'"  # literal
    r"|#[^\n]*"  # comment
)
_AROUND_DOTS = re.compile(r"[ \t]*\.[ \t]*")
_BARE = r"[A-Za-z0-9_+-]"


class InputTooLarge(Exception):
    """An input over a size limit (the message says which and how to raise it)."""


def read_bounded(path: Path, max_bytes: int) -> bytes:
    """The bytes of ``path``, reading at most ``max_bytes + 1`` (so an endless file or a
    device is refused after that much). Only regular files and character devices are
    opened (a FIFO or socket could block before any byte arrives).

    Raises :class:`InputTooLarge`, IsADirectoryError, FileNotFoundError, OSError."""
    st = os.stat(path)
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(path)
    if not (stat.S_ISREG(st.st_mode) or stat.S_ISCHR(st.st_mode)):
        raise InputTooLarge("not a regular file (a pipe, socket or block device is refused)")
    if stat.S_ISREG(st.st_mode) and st.st_size > max_bytes:
        raise InputTooLarge(f"{st.st_size} bytes exceed the limit of {max_bytes} bytes "
                            "(raise it with --max-file-bytes N)")
    with open(path, "rb") as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise InputTooLarge(f"more than {max_bytes} bytes (an endless file or a device?): "
                            "the limit is --max-file-bytes N")
    return data


def _strip(text: str) -> str:
    """text with its strings and comments replaced by ``Q`` (plus their newlines)."""
    return _STRINGS.sub(lambda m: ("" if m[0][0] == "#" else "Q") + "\n" * m[0].count("\n"),
                        text)


def _line(text: str, pos: int) -> int:
    return text.count("\n", 0, pos) + 1


def scan_toml(text: str, limits, where: str | None = None) -> tuple[str, str] | None:
    """The first reason to refuse TOML ``text`` before parsing it: (place, message), the
    place ``line L`` (or ``where`` when given), or None."""
    bare = _strip(text)
    place: list[str] = []

    def at(pos: int) -> str:
        place.append(where or f"line {_line(bare, pos)}")
        return ""

    message = _scan(bare, limits, at)
    return None if message is None else (place[-1], message)


def _scan(bare: str, limits, at) -> str | None:

    # nesting: [ and { outside strings, open at once
    b = np.frombuffer(bare.encode("utf-8", "surrogatepass"), dtype=np.uint8)
    if b.size:
        step = ((b == ord("[")) | (b == ord("{"))).view(np.int8) \
            - ((b == ord("]")) | (b == ord("}"))).view(np.int8)
        depth = np.cumsum(step, dtype=np.int32)  # (int8 steps, int32 sums: 5 bytes a byte)
        deepest = int(depth.max())
        if deepest > limits.max_nesting:
            pos = int(np.argmax(depth > limits.max_nesting))
            # the byte offset maps to a character offset through the prefix's decoding
            pos = len(b[:pos].tobytes().decode("utf-8", "ignore"))
            return (f"{at(pos)}arrays or tables nested {deepest} deep exceed the limit of "
                    f"{limits.max_nesting} (raise it with --max-nesting N)")
        counted = _count_entries(bare, b, depth, limits, at)
        if counted:
            return counted
    # dotted keys: a chain of more than max_key_segments parts (a float has one dot)
    joined = _AROUND_DOTS.sub(".", bare)
    # (anchored at a run's start, possessive: linear however long the run)
    m = re.search(r"(?<![A-Za-z0-9_+.-])%s*+(?:\.%s*+){%d}" % (_BARE, _BARE,
                                                              limits.max_key_segments), joined)
    if m:
        chain = re.match(r"%s*+(?:\.%s*+)*+" % (_BARE, _BARE), joined[m.start():])[0]
        parts = chain.count(".") + 1
        return (f"{at(_char_pos(joined, bare, m.start()))}a dotted key of {parts} segments "
                f"({chain[:24]}...) exceeds the limit of {limits.max_key_segments} "
                "(raise it with --max-key-segments N)")
    # bare keys and numbers: lengths
    longest = max(limits.max_key_length, limits.max_number_digits)
    for m in re.finditer(r"%s{%d,}" % (_BARE, min(limits.max_key_length,
                                                  limits.max_number_digits) + 1), bare):
        tok = m[0]
        digits = sum(c.isdigit() for c in tok)
        if tok.lstrip("+-")[:1].isdigit() and digits > limits.max_number_digits:
            return (f"{at(m.start())}a number of {digits} digits ({tok[:16]}...) exceeds the "
                    f"limit of {limits.max_number_digits} digits "
                    "(raise it with --max-number-digits N)")
        if len(tok) > limits.max_key_length and not tok.lstrip("+-")[:1].isdigit():
            return (f"{at(m.start())}a key of {len(tok)} characters ({tok[:16]}...) exceeds "
                    f"the limit of {limits.max_key_length} "
                    "(raise it with --max-key-length N)")
        if len(tok) > longest:
            return (f"{at(m.start())}a bare token of {len(tok)} characters ({tok[:16]}...) "
                    f"exceeds the limits (--max-key-length, --max-number-digits)")
    return None


# the lists whose length a limit bounds: (key, limit field, flag)
_COUNTED = (("uavs", "max_uavs", "--max-uavs"), ("offsets", "max_uavs", "--max-uavs"),
            ("obstacles", "max_obstacles", "--max-obstacles"))


def _count_entries(bare: str, b: np.ndarray, depth: np.ndarray, limits, at) -> str | None:
    """The UAVs and obstacles counted before the parse: ``[[uavs]]`` / ``[[obstacles]]``
    headers, and the top-level entries of an inline ``uavs = [...]``, ``offsets = [...]``
    or ``obstacles = [...]`` (its commas at its own depth), each against its limit (a
    file of a million UAVs is refused in a scan of its bytes, not after a parse of them).
    ``b``: the bytes of ``bare``, ``depth``: the brackets open after each byte."""
    for key, field, flag in _COUNTED:
        limit = getattr(limits, field)
        if key != "offsets" and bare.count(key) > limit:  # (a bound on the headers, in C)
            header = re.compile(r"^[ \t]*\[\[[ \t]*%s[ \t]*\]\]" % key, re.M)
            heads = len(header.findall(bare))
            if heads > limit:
                m = next(itertools.islice(header.finditer(bare), limit, None))
                return (f"{at(m.start())}{key}: {heads} [[{key}]] entries exceed the "
                        f"limit of {limit} (raise it with {flag} N)")
        for m in re.finditer(r"(?<![A-Za-z0-9_-])%s[ \t]*=[ \t]*\[" % key, bare):
            start = len(bare[:m.end() - 1].encode("utf-8", "surrogatepass"))
            level = depth[start]
            after = depth[start + 1:]
            closed = after < level
            end = start + 1 + (int(np.argmax(closed)) if closed.any() else after.size)
            inside = slice(start + 1, end)
            commas = int(np.count_nonzero((b[inside] == ord(",")) & (depth[inside] == level)))
            if commas >= limit + 1:  # at least limit + 1 entries, a trailing comma or not
                return (f"{at(m.start())}{key}: {commas} or more entries exceed the limit of "
                        f"{limit} (raise it with {flag} N)")
    return None


def _char_pos(joined: str, bare: str, pos: int) -> int:
    """A position in ``joined`` (``bare`` with blanks around dots removed) as one in
    ``bare`` for its line number: the same line, since newlines are never removed."""
    line = joined.count("\n", 0, pos)
    if line == 0:
        return 0
    k = -1
    for _ in range(line):
        k = bare.index("\n", k + 1)
    return k + 1


def check_set_key(segments: list[str], limits) -> str | None:
    """Why a ``--set`` key's dotted path is refused, or None."""
    if len(segments) > limits.max_key_segments:
        return (f"a key of {len(segments)} segments exceeds the limit of "
                f"{limits.max_key_segments} (raise it with --max-key-segments N)")
    longest = max((len(s) for s in segments), default=0)
    if longest > limits.max_key_length:
        return (f"a key segment of {longest} characters exceeds the limit of "
                f"{limits.max_key_length} (raise it with --max-key-length N)")
    return None


# coordinates and lengths [m] bounded by --max-coordinate (dotted paths, * = any index)
_COORDINATE_PATHS = (
    ("uavs", "*", "position"), ("uavs", "*", "radius"), ("uav", "radius"),
    ("obstacles", "*", "center"), ("obstacles", "*", "radius"),
    ("target", "position"), ("target", "tolerance"), ("formation", "offsets", "*"),
)


def check_values(data, limits, max_problems: int = 20) -> list[tuple[str, str]]:
    """(dotted path, message) for parsed values out of bounds: integers outside TOML's
    64-bit range, keys longer than ``max_key_length``, nesting deeper than
    ``max_nesting``, coordinates and lengths beyond ``max_coordinate`` (every value out of
    bounds here would overflow or be refused later with a traceback: distances of
    coordinates near 1e300 overflow). One fast pass; paths are made only for a finding."""
    found: list[tuple[str, str]] = []
    if not _clean(data, limits, 0):
        _find(data, "", limits, 0, found, max_problems)
    found += _check_coordinates(data, limits, max_problems - len(found))
    return found


def _clean(v, limits, depth: int) -> bool:
    """True if nothing under v is out of bounds (no paths built)."""
    if depth > limits.max_nesting:
        return False
    t = type(v)
    if t is float or t is bool or t is str:
        return True
    if t is int:
        return INT64_MIN <= v <= INT64_MAX
    if t is dict:
        cap = limits.max_key_length
        return all(len(str(k)) <= cap and _clean(x, limits, depth + 1) for k, x in v.items())
    if t is list or t is tuple:
        if all(type(x) is float for x in v):
            return True
        return all(_clean(x, limits, depth + 1) for x in v)
    if isinstance(v, int) and not isinstance(v, bool):
        return INT64_MIN <= int(v) <= INT64_MAX
    return True


def _find(v, path: str, limits, depth: int, found: list, room: int) -> None:
    if len(found) >= room:
        return
    if depth > limits.max_nesting:
        found.append((path or "(file)", f"nested deeper than the limit of "
                      f"{limits.max_nesting} (raise it with --max-nesting N)"))
    elif isinstance(v, dict):
        for key, item in v.items():
            key = str(key)
            if len(key) > limits.max_key_length:
                found.append((path or "(file)", f"a key of {len(key)} characters exceeds the "
                              f"limit of {limits.max_key_length} "
                              "(raise it with --max-key-length N)"))
            else:
                _find(item, f"{path}.{key}" if path else key, limits, depth + 1, found, room)
    elif isinstance(v, (list, tuple)):
        for i, item in enumerate(v):
            if not _clean(item, limits, depth + 1):
                _find(item, f"{path}.{i}", limits, depth + 1, found, room)
    elif isinstance(v, int) and not isinstance(v, bool) and not INT64_MIN <= v <= INT64_MAX:
        found.append((path, "integer too large: out of the 64-bit range of TOML "
                            f"({'-' if v < 0 else ''}about 10^{_digits(v) - 1})"))


def _digits(v: int) -> int:
    """Decimal digits of |v| without converting it to a string (no int-string limit)."""
    return max(1, int(abs(v).bit_length() * 0.30102999566398120) + 1)


def _check_coordinates(data, limits, room: int) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    bound = limits.max_coordinate

    def visit(v, pattern, path):
        if len(out) >= room:
            return
        if not pattern:
            values = v if isinstance(v, (list, tuple)) else [v]
            for x in values:
                if isinstance(x, (int, float)) and not isinstance(x, bool):
                    try:  # non-finite values are the schema's to refuse ("must be finite")
                        big = math.isfinite(float(x)) and abs(float(x)) > bound
                    except OverflowError:
                        big = True
                    if big:
                        shown = (f"{x:.6g}" if isinstance(x, float)
                                 else str(x) if abs(x) < 10**30 else "an integer")
                        out.append((path, f"{shown} m is beyond the limit of {bound:g} m "
                                    "for coordinates and lengths "
                                    "(raise it with --max-coordinate X)"))
                        return
            return
        head, rest = pattern[0], pattern[1:]
        if head == "*":
            if isinstance(v, (list, tuple)):
                for i, item in enumerate(v):
                    if not _small(item, rest, bound):
                        visit(item, rest, f"{path}.{i}")
        elif isinstance(v, dict) and head in v:
            visit(v[head], rest, f"{path}.{head}" if path else head)

    for pattern in _COORDINATE_PATHS:
        visit(data, pattern, "")
    return out


def _small(v, pattern: tuple, bound: float) -> bool:
    """True if every number at ``pattern`` under v is within bound (or not finite)."""
    for key in pattern:
        if key == "*":
            return not isinstance(v, (list, tuple)) or all(_small(x, (), bound) for x in v)
        if not isinstance(v, dict) or key not in v:
            return True
        v = v[key]
    values = v if isinstance(v, (list, tuple)) else (v,)
    for x in values:
        if type(x) is float:
            if abs(x) > bound and math.isfinite(x):
                return False
        elif isinstance(x, int) and not isinstance(x, bool) and abs(x) > bound:
            return False
    return True
