"""The keys of a scenario file, each with its check (:mod:`testbed.spec.checks`): the
contract of ``shared/spec/scenario-format.md`` as data. :data:`_TOP` checks a whole file's
table key by key; the checks across keys are :mod:`testbed.spec.validate`'s.
"""

from __future__ import annotations

import difflib
import math

from ..control.paper import V0
from ..core import events as events_mod
from .checks import (_INVALID, Check, Problem, _array, _boolean, _edge, _integer, _Key, _kind,
                     _number, _string, _substeps, _table, _valid, _vec2)
from .model import Drop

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


_SWITCH = {
    "at": _Key(_GE0, True),
    "edges": _Key(_array(_edge, "an array of edges [i, j]"), True),
}
MAX_DELAY = 60.0  # [s]: the longest message delay a file may ask for
_PROB = _number(ge=0, le=1)
_DELAY = _number(ge=0, le=MAX_DELAY)
_DELAY_TABLE = _table({"min": _Key(_DELAY, True), "max": _Key(_DELAY, True)})


def _delay_value(value, path, problems):
    """comms.delay [s]: a fixed delay, or { min, max } drawn uniformly per message;
    returns (delay_min, delay_max)."""
    if isinstance(value, dict):
        t = _DELAY_TABLE(value, path, problems)
        if not ({"min", "max"} <= t.keys() and _valid(*t.values())):
            return _INVALID
        if not t["min"] <= t["max"]:
            problems.append(Problem(f"{path}.min", f"must be <= max ({t['max']:g} s), got "
                                    f"{t['min']:g}"))
            return _INVALID
        return (t["min"], t["max"])
    x = _DELAY(value, path, problems)
    return (x, x) if _valid(x) else _INVALID


_delay = Check(_delay_value, "number or table", f">= 0, <= {MAX_DELAY:g}; or {{ min, max }}",
               schema=_DELAY_TABLE.schema)

# the keys each comms.drop model takes (required, optional)
DROP_MODELS = {
    "bernoulli": ({"p"}, set()),
    "gilbert": ({"good_to_bad", "bad_to_good"}, {"loss_good", "loss_bad"}),
    "distance": ({"half_loss_range"}, set()),
}
_DROP_TABLE = _table({
    "model": _Key(_string(choices=tuple(DROP_MODELS))),
    "p": _Key(_PROB),
    "good_to_bad": _Key(_PROB),
    "bad_to_good": _Key(_PROB),
    "loss_good": _Key(_PROB),
    "loss_bad": _Key(_PROB),
    "half_loss_range": _Key(_GT0),
})


def _drop_value(value, path, problems):
    """comms.drop: a loss probability (Bernoulli), or a table of one model's keys
    (:data:`DROP_MODELS`): the Gilbert-Elliott channel { good_to_bad, bad_to_good,
    loss_good, loss_bad }, { model = "distance", half_loss_range } or { p }; ``model`` may
    be left out (the keys given name it). Returns a :class:`~testbed.spec.model.Drop`."""
    if not isinstance(value, dict):
        p = _PROB(value, path, problems)
        return Drop(p=p) if _valid(p) else _INVALID
    t = _DROP_TABLE(value, path, problems)
    if t is _INVALID or not _valid(*t.values()):
        return _INVALID
    model = t.pop("model", "distance" if "half_loss_range" in t else
                  "bernoulli" if "p" in t else "gilbert")
    need, optional = DROP_MODELS[model]
    ok = True
    for key in sorted(need - t.keys()):
        problems.append(Problem(f"{path}.{key}", f"missing required key for model {model!r}"))
        ok = False
    for key in sorted(t.keys() - need - optional):
        problems.append(Problem(f"{path}.{key}", f"does not apply to model {model!r} (it takes: "
                                f"{', '.join(sorted(need | optional))})"))
        ok = False
    if ok and model == "gilbert" and not t["good_to_bad"] + t["bad_to_good"] > 0:
        problems.append(Problem(f"{path}.bad_to_good", "bad_to_good + good_to_bad must be > 0 "
                                "(else the channel never leaves its first state)"))
        ok = False
    return Drop(model=model, **t) if ok else _INVALID


_drop = Check(_drop_value, "number or table", 'in [0, 1]; or a Gilbert-Elliott table; or '
              '{ model = "distance", half_loss_range }', schema=_DROP_TABLE.schema)
_COMMS = _table({
    "delay": _Key(_delay),
    "drop": _Key(_drop),
    "rate": _Key(_number(gt=0, inf=True)),
    "range": _Key(_number(gt=0, inf=True)),
})
_SENSING = _table({"range": _Key(_number(gt=0, inf=True)), "noise": _Key(_number(ge=0))})

_TOPOLOGY_TABLE = _table(
    {
        "edges": _Key(_array(_edge, "an array of edges [i, j]")),  # required unless proximity
        "allow_disconnected": _Key(_boolean),
        "proximity": _Key(_boolean),
        "switch": _Key(_array(_table(_SWITCH), "an array of [[topology.switch]]")),
        "window": _Key(_number(gt=0)),
        "disconnected_fraction": _Key(_number(ge=0)),
    }
)


def _topology_value(value, path, problems):
    """[topology] as a table, or the string "proximity" (the links are the pairs within
    comms.range, as the swarm moves): the string is the table { proximity = true }."""
    if isinstance(value, str):
        if value == "proximity":
            return {"proximity": True}
        hint = " (did you mean 'proximity'?)" if difflib.get_close_matches(
            value, ["proximity"], n=1) else ""
        problems.append(Problem(path, f"expected a [topology] table or \"proximity\", got "
                                f"{_kind(value)}{hint}"))
        return _INVALID
    if not isinstance(value, dict):
        problems.append(Problem(path, "expected a [topology] table or \"proximity\", got "
                                f"{_kind(value)}"))
        return _INVALID
    return _TOPOLOGY_TABLE(value, path, problems)


_topology = Check(_topology_value, 'table or "proximity"',
                  '"proximity": the pairs within comms.range', schema=_TOPOLOGY_TABLE.schema)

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
        "topology": _Key(_topology, True, "table [topology]"),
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
        "comms": _Key(_COMMS),
        "sensing": _Key(_SENSING),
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

