"""The HTML report of a study directory (``testbed report DIR``): one self-contained file.

``write_report(dir) -> Path`` writes ``DIR/report.html`` from what the directory holds;
the only plotly importer. A directory is a sweep's or a falsify's ``--out`` (a compare
directory is not: it holds ``compare.json`` and its own ``figures/``); of these files each
is optional but ``study.json``:

- ``study.json``: ``{"kind": "sweep" | "falsify" | "compare" | ..., "name": ...}``, shown
  as the study; its ``grid`` (dotted key -> values) names the 2-D grids for heat maps.
- rows, one per run (``results.parquet`` or ``results.jsonl``, see :mod:`testbed.io.results`;
  each varied key is plotted, with the mean per value for ``grid.`` keys):
  ``run``, (``scenario``: a study of several, each plotted per scenario and controller),
  ``controller``, ``status``, ``success``, the varied values (``grid.KEY``,
  ``random.KEY``, ``vary.KEY``) and the numeric summary keys.
- ``stats.json``: ``{"groups": [...]}`` of :func:`testbed.experiments.sweep.group_stats`, as a table.
- ``history.json``: a search's ``{"generations": [{"generation", "evaluations", "best",
  "best_so_far"}, ...], "objective": KEY, "sense": "min" | "max"}``, plotted.
- ``worst.toml`` / ``worst/``: the worst scenario found and its run (shown and linked).
- ``runs/RUN/run.rrd``: per-run recordings, linked from the runs table.

The page makes no network request: plotly's script is inlined once (``get_plotlyjs``),
no fonts, images or scripts are fetched, and plotly's logo link is off.
"""

from __future__ import annotations

import html
import json
import math
import os
from pathlib import Path

from .results import STATS_JSON, STUDY_JSON, numeric_keys, read_rows
from .rundir import OutputError, RunDirError, atomic_write, read_json, refuse_odd, regular

__all__ = ["write_report", "ReportError", "figures"]

REPORT_HTML = "report.html"
_PLOT_CONFIG = {"displaylogo": False, "responsive": True}
# the keys the plots' menus list first
_FIRST = ("min_separation", "min_clearance", "all_arrived_time", "goal_distance_final",
          "formation_error_final", "contacts.uav_uav", "contacts.uav_obstacle")
_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf")


class ReportError(Exception):
    """A directory that holds nothing to report (exit 2)."""


def _varied_keys(rows: list[dict]) -> list[str]:
    """Columns of varied values with a scalar in every row that has them, varying."""
    keys = []
    for r in rows:
        for k in r:
            if k.startswith(("grid.", "random.", "vary.")) and k not in keys:
                keys.append(k)
    out = []
    for k in keys:
        vals = [r.get(k) for r in rows if r.get(k) is not None]
        if vals and all(isinstance(v, (int, float, str)) and not isinstance(v, bool)
                        for v in vals) and len(set(vals)) > 1:
            out.append(k)
    return out


def _who(r: dict) -> str:
    """A row's line in the plots: its controller, after its scenario when it has one."""
    return f"{r['scenario']} {r['controller']}" if "scenario" in r else r["controller"]


def figures(rows: list[dict], grid: dict | None = None, history: dict | None = None) -> list:
    """The report's plotly figures: (title, figure, number of traces) per plot."""
    import plotly.graph_objects as go

    out = []
    keys = numeric_keys(rows)
    first_keys = [k for k in _FIRST if k in keys]
    keys = first_keys + [k for k in keys if k not in first_keys]
    controllers = list(dict.fromkeys(_who(r) for r in rows))
    xs = _varied_keys(rows) or (["seed"] if len({r.get("seed") for r in rows}) > 1 else [])
    numeric_grid = [k for k, v in (grid or {}).items()
                    if len(v) > 1 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                          for x in v)]
    for i, a in enumerate(numeric_grid):
        for b in numeric_grid[i + 1:]:
            for c in controllers:
                va, vb = sorted(set(grid[a])), sorted(set(grid[b]))
                z = [[_rate([r for r in rows if _who(r) == c
                             and r.get(f"grid.{a}") == x and r.get(f"grid.{b}") == y])
                      for x in va] for y in vb]
                fig = go.Figure(go.Heatmap(x=[str(v) for v in va], y=[str(v) for v in vb], z=z,
                                           zmin=0, zmax=1, colorscale="Viridis",
                                           colorbar={"title": "success"},
                                           texttemplate="%{z:.2f}"))
                fig.update_layout(title=f"success rate, {c}: {b} against {a}", xaxis_title=a,
                                  yaxis_title=b, height=420, margin={"t": 60})
                out.append((f"success {a} x {b} ({c})", fig, 1))
    for xkey in xs:
        fig = go.Figure()
        first = keys[0] if keys else None
        buttons = []
        for ci, c in enumerate(controllers):
            rs = [r for r in rows if _who(r) == c and r.get(xkey) is not None]
            colour = _COLOURS[ci % len(_COLOURS)]
            fig.add_trace(go.Scatter(x=[r[xkey] for r in rs], y=[r.get(first) for r in rs],
                                     mode="markers", name=f"{c}: runs",
                                     marker={"color": colour, "opacity": 0.6},
                                     text=[f"run {r['run']}, seed {r.get('seed')}" for r in rs]))
            if not xkey.startswith("grid."):  # continuous draws: no mean per value
                continue
            mx = sorted({r[xkey] for r in rs}, key=lambda v: (isinstance(v, str), v))
            fig.add_trace(go.Scatter(x=mx, y=_means(rs, xkey, mx, first), mode="lines+markers",
                                     name=f"{c}: mean", line={"color": colour}))
        for key in keys:
            ys = []
            for c in controllers:
                rs = [r for r in rows if _who(r) == c and r.get(xkey) is not None]
                ys.append([r.get(key) for r in rs])
                if xkey.startswith("grid."):
                    mx = sorted({r[xkey] for r in rs}, key=lambda v: (isinstance(v, str), v))
                    ys.append(_means(rs, xkey, mx, key))
            buttons.append({"label": key, "method": "update",
                            "args": [{"y": ys}, {"yaxis.title.text": key}]})
        fig.update_layout(
            title=f"summary key against {xkey}", xaxis_title=xkey, yaxis_title=first,
            height=420, margin={"t": 60, "r": 20},
            updatemenus=[{"buttons": buttons, "x": 1.0, "xanchor": "right", "y": 1.18,
                          "yanchor": "top", "active": 0}] if buttons else [])
        per = 2 if xkey.startswith("grid.") else 1
        out.append((f"vs {xkey}", fig, per * len(controllers)))
    if history and history.get("generations"):
        gens = history["generations"]
        fig = go.Figure()
        fig.add_trace(go.Scatter(x=[g["generation"] for g in gens], y=[g["best"] for g in gens],
                                 mode="markers", name="best of the generation"))
        fig.add_trace(go.Scatter(x=[g["generation"] for g in gens],
                                 y=[g["best_so_far"] for g in gens], mode="lines",
                                 name="best so far"))
        fig.update_layout(title=f"search: {history.get('objective')} "
                          f"({history.get('sense', 'min')}imised) per generation",
                          xaxis_title="generation", yaxis_title=history.get("objective"),
                          height=420, margin={"t": 60})
        out.append(("search history", fig, 2))
    return out


def _means(rs, xkey, xs, key):
    out = []
    for x in xs:
        vals = [r[key] for r in rs if r[xkey] == x and isinstance(r.get(key), (int, float))
                and math.isfinite(r[key])]
        out.append(sum(vals) / len(vals) if vals else None)
    return out


def _rate(rs):
    return sum(bool(r.get("success")) for r in rs) / len(rs) if rs else None


def _stats_table(stats: list, grid_keys: list) -> str:
    show = ("min_separation", "min_clearance", "all_arrived_time", "contacts.uav_uav",
            "contacts.uav_obstacle")
    shown = [k for k in show if any(k in e["keys"] for e in stats)]
    listed = any("scenario" in e for e in stats)
    head = "".join(f"<th>{html.escape(h)}</th>" for h in
                   [*(["scenario"] if listed else []), *grid_keys, "controller", "runs",
                    "failed", "success [95% Wilson]",
                    *[f"{k}: mean ±95% (median)" for k in shown]])
    body = []
    for e in stats:
        s = e["success"]
        cells = [e.get("scenario", "-")] if listed else []
        cells += [_f(e["values"].get(g)) for g in grid_keys]
        cells += [e["controller"], e["runs"], e["failed"],
                  f"{s['rate']:.2f} [{_f(s['lo'], 2)}, {_f(s['hi'], 2)}]"]
        for k in shown:
            v = e["keys"].get(k)
            half = None if v is None or v["ci95"][1] is None else v["ci95"][1] - v["mean"]
            cells.append("-" if v is None else
                         f"{_f(v['mean'])} ±{_f(half, 2)} ({_f(v['median'])})")
        body.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in cells) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _f(v, digits: int = 4) -> str:
    if v is None:
        return "-"
    return f"{v:.{digits}g}" if isinstance(v, float) else str(v)


def _runs_table(rows: list[dict], folder: Path, limit: int = 500) -> str:
    varied = _varied_keys(rows)
    listed = any("scenario" in r for r in rows)
    head = "".join(f"<th>{html.escape(h)}</th>" for h in
                   ["run", *(["scenario"] if listed else []), "seed", "controller", *varied,
                    "status", "success", "min_separation", "recording"])
    body = []
    for r in rows[:limit]:
        rid = f"{int(r['run']):05d}"
        rrd = folder / "runs" / rid / "run.rrd"
        link = (f'<a href="runs/{rid}/run.rrd">runs/{rid}/run.rrd</a>' if rrd.exists()
                else "-")
        cells = [html.escape(str(x)) for x in
                 [r["run"], *([r.get("scenario")] if listed else []), r.get("seed"),
                  r["controller"], *[_f(r.get(k)) for k in varied],
                  r.get("status"), r.get("success"), _f(r.get("min_separation"))]]
        body.append("<tr>" + "".join(f"<td>{c}</td>" for c in [*cells, link]) + "</tr>")
    more = (f"<p>... and {len(rows) - limit} more runs in the results file.</p>"
            if len(rows) > limit else "")
    return (f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"
            + more)


_CSS = """
body { font-family: sans-serif; margin: 1.5em; color: #222; max-width: 1400px; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th { background: #f0f0f0; }
pre { background: #f7f7f7; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
.plot { border: 1px solid #e4e4e4; margin: 0.8em 0; }
"""


def write_report(folder: str | Path, title: str | None = None) -> Path:
    """Write ``folder/report.html`` (see the module for what it reads); its path.

    Every input is read bounded (regular files only, size and line caps:
    ``testbed.io.rundir.read_json``, ``testbed.io.results.read_rows``) and the page is
    written by ``atomic_write``; ReportError (one line naming the file) for an input
    that is missing, not a regular file, over its cap or damaged, or a ``report.html``
    that is a link, a FIFO or a device."""
    import plotly.offline

    folder = Path(folder)
    try:
        refuse_odd(folder / REPORT_HTML, str(folder), REPORT_HTML)
    except OutputError as err:
        raise ReportError(str(err)) from None
    if not os.path.lexists(folder / STUDY_JSON) and (folder / "compare.json").exists():
        raise ReportError(f"{folder}: a compare directory (compare.json): its table and "
                          f"figures are {folder / 'compare.json'} and {folder / 'figures'}/; "
                          "report takes a sweep's or falsify's --out")
    if not os.path.lexists(folder / STUDY_JSON):
        raise ReportError(f"{folder}: no {STUDY_JSON}: not a sweep or falsify directory")
    try:
        study = _read_dict(folder / STUDY_JSON)
        rows = read_rows(folder)
        stats = (_read_dict(folder / STATS_JSON).get("groups", [])
                 if os.path.lexists(folder / STATS_JSON) else [])
        history = (_read_dict(folder / "history.json")
                   if os.path.lexists(folder / "history.json") else None)
        worst = _read_text(folder / "worst.toml")
    except RunDirError as e:
        raise ReportError(str(e)) from None
    kind = study.get("kind", "study")
    name = title or f"{kind} {study.get('name', folder.name)}"
    parts = [f"<h1>{html.escape(name)}</h1>",
             f"<p>{len(rows)} runs, {sum(r.get('status') != 'ok' for r in rows)} failed, "
             f"{sum(bool(r.get('success')) for r in rows)} successful (completed, no contact "
             "of any kind, goal reached, no UAV trapped).</p>",
             "<h2>Study</h2><pre>" + html.escape("\n".join(
                 f"{k} = {json.dumps(v, default=str)}" for k, v in study.items()
                 if k != "base")) + "</pre>"]
    if stats:
        parts.append("<h2>Statistics per grid point and controller"
                     + (" (and scenario)" if any("scenario" in e for e in stats) else "")
                     + "</h2>"
                     + _stats_table(stats, list(study.get("grid") or {})))
    if worst is not None:
        parts.append("<h2>Worst scenario found</h2><p><a href=\"worst.toml\">worst.toml</a>"
                     + (' and its run: <a href="worst/run.rrd">worst/run.rrd</a>'
                        if (folder / "worst" / "run.rrd").exists() else "") + "</p><pre>"
                     + html.escape(worst) + "</pre>")
    figs = figures(rows, study.get("grid"), history) if rows or history else []
    if figs:
        parts.append("<h2>Plots</h2><p>Success rates over the grid, then a summary key "
                     "against each varied key: the menu (top right) picks the key.</p>")
    for i, (label, fig, n_traces) in enumerate(figs):
        div = fig.to_html(full_html=False, include_plotlyjs=False, div_id=f"plot{i}",
                          config=_PLOT_CONFIG)
        parts.append(f'<div class="plot" data-label="{html.escape(label)}" '
                     f'data-traces="{n_traces}">{div}</div>')
    if rows:
        parts.append("<h2>Runs</h2>" + _runs_table(rows, folder))
    page = ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(name)}</title><style>{_CSS}</style>"
            f"<script type=\"text/javascript\">{plotly.offline.get_plotlyjs()}</script>"
            "</head><body>" + "\n".join(parts) + "</body></html>\n")
    path = folder / REPORT_HTML
    atomic_write(path, page.encode("utf-8"))
    return path


MAX_TOML_BYTES = 4 << 20  # worst.toml, read back


def _read_dict(path: Path) -> dict:
    """The JSON object in ``path`` (read bounded); RunDirError naming it otherwise."""
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise RunDirError(f"{path}: not a JSON object")
    return doc


def _read_text(path: Path) -> str | None:
    """``path``'s text (a regular file of at most MAX_TOML_BYTES), None when absent."""
    if not os.path.lexists(path):
        return None
    st = regular(path)
    if st.st_size > MAX_TOML_BYTES:
        raise RunDirError(f"{path}: {st.st_size} bytes exceed the limit of "
                          f"{MAX_TOML_BYTES} bytes")
    with open(path, "rb") as f:
        return f.read(MAX_TOML_BYTES).decode("utf-8", "replace")
