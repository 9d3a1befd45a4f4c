"""A run's summary as table rows (quantity, value, unit) and the unit of every summary key:
the numbers ``testbed run`` and ``testbed repeat`` print, as strings, for any front end.

Python use::

    from testbed.io.tables import result_table, unit_of
    for quantity, value, unit in result_table(result.summary): ...
    unit_of("min_separation")                  # 'm'

It sits in ``io`` with the other outputs of a finished run: it reads only a summary (a
dict) and imports nothing of the package.
"""

from __future__ import annotations

__all__ = ["RUN_FACTS", "fmt", "result_table", "spread_rows", "unit_of"]

# summary keys that describe how a run was made, not what it did (left out of repeat's table)
RUN_FACTS = {"seed", "substeps", "wall_time", "setup_time", "realtime_factor",
             "realtime_factor_wall", "interrupted"}


def fmt(v) -> str:
    """A table cell: floats to 6 significant digits, None as "-"."""
    if isinstance(v, float):
        return f"{v:.6g}"
    if v is None:
        return "-"
    return str(v)


def unit_of(key: str) -> str:
    """The unit of a summary key (dotted), "" for counts, flags and names."""
    leaf = key.rsplit(".", 1)[-1]
    if leaf.startswith("energy_") and leaf not in ("energy_initial", "energy_final"):
        return ""  # counts and ratios
    if leaf in ("energy_initial", "energy_final"):
        return "m^2/s^2"
    if leaf.endswith("_time") or leaf == "sim_time":
        return "s"
    if leaf.startswith(("realtime_factor",)):
        return "x real time"
    if "speed" in leaf or leaf.startswith("velocity_error"):
        return "m/s"
    if leaf.startswith(("min_separation", "min_clearance", "formation_error", "goal_distance",
                        "centre_orbit_radius")):
        return "m"
    return ""


def result_table(summary: dict) -> list[tuple[str, str, str]]:
    """The rows (quantity, value, unit) of a run's result table."""
    c = summary["contacts"]
    rows = [
        ("scenario", summary["scenario"], ""),
        ("completed", summary["completed"], ""),
        ("steps", summary["steps"], ""),
        ("sim time", summary["sim_time"], "s"),
        ("contacts uav-obstacle", c["uav_obstacle"], "episodes"),
        ("contacts uav-uav", c["uav_uav"], "episodes"),
        ("  missed by engine", c["missed_by_engine"], "episodes"),
        ("min separation", summary["min_separation"], "m"),
        ("min clearance", summary["min_clearance"], "m"),
        ("formation error final", summary["formation_error_final"], "m"),
        ("time to formation", summary["time_to_formation"], "s"),
        ("goal distance final", summary["goal_distance_final"], "m"),
        ("centre goal time", summary.get("centre_goal_time"), "s"),
        ("UAVs arrived", summary.get("arrived_count"), ""),
        ("  all arrived at", summary.get("all_arrived_time"), "s"),
        ("goal reached (every UAV)", summary.get("goal_reached"), ""),
        ("UAVs trapped", summary.get("trapped_count"), ""),
        ("success", summary.get("success"), ""),
    ]
    if "comms.sent" in summary:  # a run with [comms]: what its links did
        rows += [
            ("messages sent", summary["comms.sent"], ""),
            ("  dropped", summary["comms.dropped"], ""),
            ("  out of range", summary["comms.out_of_range"], ""),
            ("message age mean", summary["comms.age_mean"], "s"),
            ("  max", summary["comms.age_max"], "s"),
            ("links stale (mean)", summary["comms.stale_fraction"], "of steps"),
            ("links' graph disconnected", summary.get("comms.disconnected_fraction"),
             "of samples"),
        ]
    rows += [
        ("wall time", summary.get("wall_time"), "s"),
        ("  of which set-up", summary.get("setup_time"), "s"),
        ("realtime factor (steps)", summary.get("realtime_factor"), "x"),
        ("realtime factor (wall)", summary.get("realtime_factor_wall"), "x"),
    ]
    return [(k, fmt(v), u) for k, v, u in rows]


SPREAD_COLUMNS = ("key", "unit", "min", "median", "max", "runs")


def spread_rows(table: dict) -> list[tuple[str, ...]]:
    """The rows (``SPREAD_COLUMNS``) of a spread over runs (``testbed.experiments.sweep
    .describe``: key -> min / median / max / n), the run facts (``RUN_FACTS``) left out."""
    return [(k, unit_of(k), fmt(r["min"]), fmt(r["median"]), fmt(r["max"]), str(r["n"]))
            for k, r in table.items() if k not in RUN_FACTS]
