"""The files of a study directory (what ``testbed sweep``, ``falsify`` and ``compare`` write
to ``--out`` and ``testbed report`` reads).

- ``study.json`` (STUDY_JSON): what the study is (``{"kind": "sweep" | "falsify" |
  "compare", ...}``);
- ``results.jsonl`` (RESULTS_JSONL, :class:`ResultStore`): one JSON line per finished run,
  appended, flushed and synced as runs finish;
- ``results.parquet`` (RESULTS_PARQUET, :func:`write_parquet`): every row at the end, one
  column per key;
- ``stats.json`` (STATS_JSON, :func:`write_stats`): the statistics per grid point and
  controller (``testbed.experiments.sweep.group_stats``; success rates with
  :func:`wilson`'s interval).

A row: the run's coordinates (ROW_FIELDS: run, point, seed, controller, status, success,
failure; and ``scenario`` when the study lists several), its varied values (``grid.KEY``,
``random.KEY``, ``vary.KEY``) and the numeric summary keys by dotted name; :func:`read_rows` reads them back, bounded.

Every file here is written by :func:`testbed.io.rundir.atomic_write` (results.jsonl
appended by ``open_append``): a name that is a link, a FIFO or a device is refused.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

from .rundir import RunDirError, atomic_write, open_append, regular

if TYPE_CHECKING:
    from ..spec.study import Study

RESULTS_JSONL, RESULTS_PARQUET, STATS_JSON, STUDY_JSON = (
    "results.jsonl", "results.parquet", "stats.json", "study.json")
ROW_FIELDS = ("run", "point", "seed", "controller", "status", "success", "failure")


STUDY_FILES = (STUDY_JSON, RESULTS_JSONL, RESULTS_PARQUET, STATS_JSON, "history.json",
               "worst.toml", "compare.json", "report.html")  # a study directory's own files
MAX_LINE_BYTES = 1 << 20  # one line of results.jsonl, read back
MAX_ROWS_BYTES = 256 << 20  # results.jsonl or results.parquet, read back


class ResultStore:
    """``DIR/results.jsonl``: one JSON line per finished run, appended, flushed and synced
    (through :func:`testbed.io.rundir.open_append`: never through a link, a FIFO or a
    device); read back bounded (a regular file, at most ``MAX_ROWS_BYTES``, each line at
    most ``MAX_LINE_BYTES``)."""

    def __init__(self, out: Path):
        self.path = Path(out) / RESULTS_JSONL

    def load(self, truncate: bool = True) -> dict[int, dict]:
        """Rows by run index (the last line of an index wins); a line cut by a kill is
        dropped, and (``truncate``) the file cut back to its last whole line. RunDirError
        naming the file for one that is not a regular file or over a limit; ValueError,
        KeyError or TypeError for a line that is not a row."""
        if not os.path.lexists(self.path):
            return {}
        st = regular(self.path)
        if st.st_size > MAX_ROWS_BYTES:
            raise RunDirError(f"{self.path}: {st.st_size} bytes exceed the limit of "
                              f"{MAX_ROWS_BYTES} bytes")
        rows, end = {}, 0
        with open(self.path, "rb") as f:
            while True:
                line = f.readline(MAX_LINE_BYTES + 1)
                if len(line) > MAX_LINE_BYTES:
                    raise RunDirError(f"{self.path}: a line over {MAX_LINE_BYTES} bytes")
                if not line.endswith(b"\n"):
                    break
                end += len(line)
                if line.strip():
                    row = json.loads(line)
                    rows[int(row["run"])] = row
        if truncate and end < st.st_size:
            with open(self.path, "r+b") as f:
                f.truncate(end)
        return rows

    def append(self, row: dict) -> None:
        """The row as one JSON line (a non-finite number as null: a run that failed with
        a non-finite state has NaN values)."""
        line = json.dumps(_finite(row), allow_nan=False, default=_jsonable) + "\n"
        with open_append(self.path) as f:
            f.write(line.encode())
            f.flush()
            os.fsync(f.fileno())


def _finite(x):
    """``x`` with every non-finite float (in dicts and lists) as None."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _jsonable(x):
    """json.dumps' default: a non-finite float as null (anything else is not JSON)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(f"not JSON: {type(x).__name__}")


def write_parquet(rows: list[dict], path: Path) -> Path:
    """The rows (sorted by run) as a Parquet file (pyarrow): one column per key."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = sorted(rows, key=lambda r: r["run"])
    keys = list(dict.fromkeys(k for r in rows for k in r))
    table = pa.Table.from_pylist([{k: r.get(k) for k in keys} for r in rows])
    atomic_write(path, lambda f: pq.write_table(table, f))
    return path


def read_rows(out: Path) -> list[dict]:
    """The rows of a study directory (results.parquet, else results.jsonl), by run, read
    bounded: regular files only (a FIFO is refused, not opened), at most
    ``MAX_ROWS_BYTES``, a line of results.jsonl at most ``MAX_LINE_BYTES`` (the file is
    not changed). RunDirError naming the file."""
    out = Path(out)
    parquet = out / RESULTS_PARQUET
    if os.path.lexists(parquet):
        import pyarrow as pa
        import pyarrow.parquet as pq

        st = regular(parquet)
        if st.st_size > MAX_ROWS_BYTES:
            raise RunDirError(f"{parquet}: {st.st_size} bytes exceed the limit of "
                              f"{MAX_ROWS_BYTES} bytes")
        try:
            rows = pq.read_table(parquet).to_pylist()
        except (pa.ArrowException, OSError, ValueError) as err:
            raise RunDirError(f"{parquet}: not a readable Parquet file: "
                              f"{str(err).splitlines()[0][:160]}") from None
        return sorted(({k: v for k, v in r.items() if v is not None or k in ROW_FIELDS}
                       for r in rows), key=lambda r: r["run"])
    try:
        return [r for _, r in sorted(ResultStore(out).load(truncate=False).items())]
    except (ValueError, KeyError, TypeError) as err:
        raise RunDirError(f"{out / RESULTS_JSONL}: not a row per line: {err}") from None


def numeric_keys(rows: list[dict]) -> list[str]:
    """The summary keys with a number in some row (not the run's coordinates)."""
    skip = set(ROW_FIELDS) | {"completed"}
    keys = []
    for r in rows:
        for k, v in r.items():
            if (k not in skip and not k.startswith(("grid.", "random.")) and k not in keys
                    and isinstance(v, (int, float)) and not isinstance(v, bool)):
                keys.append(k)
    return keys


Z95 = 1.959963984540054  # the normal 97.5 % quantile


def wilson(k: int, n: int, z: float = Z95) -> tuple[float | None, float | None]:
    """The Wilson score interval of a proportion k / n (95 % by default): the centre
    (p + z^2 / 2n) / (1 + z^2 / n) plus or minus z sqrt(p (1 - p) / n + z^2 / 4n^2) /
    (1 + z^2 / n) (Wilson, 1927); (None, None) for n = 0."""
    if n == 0:
        return None, None
    if k == 0 or k == n:  # the interval's closed form at the ends (no round-off)
        return (0.0, z * z / (n + z * z)) if k == 0 else (n / (n + z * z), 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def write_stats(study: Study, stats: list, out: Path) -> Path:
    """``DIR/stats.json``: the study's name and grid keys, what success means, and the
    statistics ``stats`` (``group_stats``' groups); with a list of scenarios, their names
    (``scenarios``)."""
    listed = {} if study.scenario_names is None else {"scenarios": list(study.scenario_names)}
    doc = {"study": study.name, **listed, "grid": list(study.grid), "success": "completed, no "
           "UAV-UAV or UAV-obstacle contact, goal reached (or no target)", "groups": stats}
    path = Path(out) / STATS_JSON
    atomic_write(path, (json.dumps(doc, indent=1, default=_jsonable) + "\n").encode())
    return path
