"""The keys of a scenario file, each with its check (:mod:`testbed.spec.checks`): the
contract of ``shared/spec/scenario-format.md`` as data. :data:`_TOP` checks a whole file's
table key by key; the checks across keys are :mod:`testbed.spec.validate`'s.
"""

from __future__ import annotations

import math

from ..control.paper import V0
from ..core import events as events_mod
from .checks import (_INVALID, Check, Problem, _array, _boolean, _edge, _integer, _Key, _kind,
                     _number, _string, _substeps, _table, _valid, _vec2)

_V0_TABLE = _table(
    {"speed": _Key(_number(ge=0), True), "period": _Key(_number(gt=0), True)}
)


def _v0_value(value, path, problems):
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


_v0 = Check(_v0_value, "[vx, vy] or table", "constant, or { speed, period }: rotating",
            schema=_V0_TABLE.schema)


_GE0, _GT0 = _number(ge=0), _number(gt=0)


def _params_value(value, path, problems):
    """A factory's keyword arguments: a table of keys that are Python identifiers."""
    if not isinstance(value, dict):
        problems.append(Problem(path, f"expected a table, got {_kind(value)}"))
        return _INVALID
    for key in value:
        if not str(key).isidentifier():
            problems.append(Problem(f"{path}.{key}", "not a keyword argument name"))
            return _INVALID
    return dict(value)


_params = Check(_params_value, "table", "keys that are Python identifiers")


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

