"""The files of a study directory (what ``testbed sweep``, ``falsify`` and ``compare`` write
to ``--out`` and ``testbed report`` reads).

- ``study.json`` (STUDY_JSON): what the study is (``{"kind": "sweep" | "falsify" |
  "compare", ...}``);
- ``results.jsonl`` (RESULTS_JSONL, :class:`ResultStore`): one JSON line per finished run,
  appended, flushed and synced as runs finish;
- ``results.parquet`` (RESULTS_PARQUET, :func:`write_parquet`): every row at the end, one
  column per key;
- ``stats.json`` (STATS_JSON, :func:`write_stats`): the statistics per grid point and
  controller (``testbed.experiments.sweep.group_stats``).

A row: the run's coordinates (ROW_FIELDS: run, point, seed, controller, status, success,
failure), its varied values (``grid.KEY``, ``random.KEY``, ``vary.KEY``) and the numeric
summary keys by dotted name; :func:`read_rows` reads them back.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..spec.study import Study

RESULTS_JSONL, RESULTS_PARQUET, STATS_JSON, STUDY_JSON = (
    "results.jsonl", "results.parquet", "stats.json", "study.json")
ROW_FIELDS = ("run", "point", "seed", "controller", "status", "success", "failure")


class ResultStore:
    """``DIR/results.jsonl``: one JSON line per finished run, appended, flushed and synced."""

    def __init__(self, out: Path):
        self.path = Path(out) / RESULTS_JSONL

    def load(self) -> dict[int, dict]:
        """Rows by run index (the last line of an index wins); a line cut by a kill is
        dropped, and the file cut back to its last whole line."""
        if not self.path.exists():
            return {}
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end < len(data):
            with open(self.path, "r+b") as f:
                f.truncate(end)
        rows = {}
        for line in data[:end].splitlines():
            if line.strip():
                row = json.loads(line)
                rows[int(row["run"])] = row
        return rows

    def append(self, row: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(row, allow_nan=False, default=_jsonable) + "\n")
            f.flush()
            os.fsync(f.fileno())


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
    pq.write_table(table, path)
    return path


def read_rows(out: Path) -> list[dict]:
    """The rows of a study directory (results.parquet, else results.jsonl), by run."""
    out = Path(out)
    if (out / RESULTS_PARQUET).exists():
        import pyarrow.parquet as pq

        rows = pq.read_table(out / RESULTS_PARQUET).to_pylist()
        return sorted(({k: v for k, v in r.items() if v is not None or k in ROW_FIELDS}
                       for r in rows), key=lambda r: r["run"])
    return [r for _, r in sorted(ResultStore(out).load().items())]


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


def write_stats(study: Study, stats: list, out: Path) -> Path:
    """``DIR/stats.json``: the study's name and grid keys, what success means, and the
    statistics ``stats`` (``group_stats``' groups)."""
    doc = {"study": study.name, "grid": list(study.grid), "success": "completed, no UAV-UAV "
           "or UAV-obstacle contact, goal reached (or no target)", "groups": stats}
    path = Path(out) / STATS_JSON
    path.write_text(json.dumps(doc, indent=1, default=_jsonable) + "\n")
    return path
