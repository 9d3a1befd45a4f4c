"""The checks across keys of a scenario file, on the values each key's check cleaned
(:mod:`testbed.spec.schema`), and the :class:`~testbed.spec.model.Scenario` built from
them: counts and indices against the number of UAVs, overlaps at t = 0 (k-d trees), the
graph's connectivity (not for topology = "proximity": its links follow the positions),
switch and event times, the controller's names and params, the [comms] and [sensing]
tables, sizes.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import fields

import numpy as np
from scipy.spatial import cKDTree

from ..control.base import ChoiceError, check_params, resolve
from ..control.paper import ProtocolParams
from ..control.registry import CONTROLLERS, FILTERS
from ..core import events as events_mod
from ..core import graph
from .checks import FILE, _INVALID, Problem, BadValue, _num, _real, _valid
from .model import (UAV_KEYS, Comms, ControllerSpec, Drop, Formation, Limits, MetricsParams,
                    Obstacle, Scenario, Sensing, Target, Topology, TopologySwitch, UAVSpec)

_MAX_LISTED = 20  # overlap problems listed per kind before "... and K more"
_MAX_CANDIDATES = 1_000_000  # neighbour pairs examined by the overlap checks at most
MAX_PROXIMITY_UAVS = 2_000  # UAVs of a topology = "proximity" at most
_PROXIMITY = ('a proximity topology (its links are the pairs within comms.range, decided by '
              'the positions at run time)')


def _check_controller(spec: dict, problems: list[Problem]) -> None:
    """The controller and filter names resolve, and their factories take the params."""
    for key, params_key, bundled in (("name", "params", CONTROLLERS),
                                     ("filter", "filter_params", FILTERS)):
        name = spec.get(key, "paper" if key == "name" else "none")
        params = spec.get(params_key, {})
        if not isinstance(name, str) or params is _INVALID:
            continue
        try:
            factory = resolve(name, bundled, f"controller.{key}")
            if factory is not None:
                check_params(factory, params, f"controller.{params_key}")
            elif params:
                raise ChoiceError(f"controller.{params_key}", f"filter {name!r} takes no "
                                  "parameters")
        except ChoiceError as exc:
            problems.append(Problem(exc.field, exc.message))


# ----------------------------------------------------------------------------- cross-key checks
def _check_sizes(data: dict, limits: Limits, problems: list[Problem]) -> bool:
    """Refuse absurd sizes from raw lengths, before anything is walked or built.

    Returns True if validation must stop here (a list too long to examine)."""
    stop = False
    formation = data.get("formation")
    offsets = formation.get("offsets") if isinstance(formation, dict) else None
    for path, items, limit, flag in (
        ("uavs", data.get("uavs"), limits.max_uavs, "--max-uavs"),
        ("formation.offsets", offsets, limits.max_uavs, "--max-uavs"),
        ("obstacles", data.get("obstacles"), limits.max_obstacles, "--max-obstacles"),
    ):
        if isinstance(items, (list, tuple)) and len(items) > limit:
            problems.append(
                Problem(path, f"{len(items)} entries exceed the limit of {limit} "
                        f"(raise it with {flag} N)")
            )
            stop = True
    try:
        steps = _real(data.get("duration")) / _real(data.get("dt"))
    except (BadValue, ZeroDivisionError):
        return stop  # the walk reports bad values
    if steps <= 0.5:  # Scenario.n_steps = round(duration / dt) would be 0
        problems.append(Problem("duration", f"duration / dt = {steps:.3g}: the run would have "
                                "0 control steps (duration must be at least dt)"))
    if steps > limits.max_steps:
        problems.append(
            Problem("duration", f"duration / dt = {steps:.3g} control steps exceed the limit of "
                    f"{limits.max_steps} (raise it with --max-steps N)")
        )
    return stop


def _check_speeds(merged: dict, given: dict, path: str, problems: list[Problem]) -> None:
    lo, hi = merged["min_speed"], merged["max_speed"]
    if ("min_speed" in given or "max_speed" in given) and _valid(lo, hi) and not hi > lo:
        key = "max_speed" if "max_speed" in given else "min_speed"
        problems.append(
            Problem(f"{path}.{key}", f"max_speed ({_num(hi)}) must be > min_speed ({_num(lo)})")
        )


def _edge_set(edges, path: str, n: int | None, problems: list[Problem],
              duplicates: list[str] | None = None):
    """Edges checked against N (range, self-loops), duplicates dropped (a warning each in
    ``duplicates``: ``path.k: edge [i, j] repeats path.m (ignored)``); None if unusable."""
    if not isinstance(edges, list):
        return None
    out, seen, ok = [], {}, n is not None
    for k, e in enumerate(edges):
        if e is _INVALID:
            ok = False
            continue
        if n is not None:
            bad = [v for v in e if not 0 <= v < n]
            if bad:
                problems.append(Problem(f"{path}.{k}", f"UAV index {bad[0]} out of range: "
                                        f"there are {n} UAVs (0..{n - 1})"))
                ok = False
                continue
        if e[0] == e[1]:
            problems.append(Problem(f"{path}.{k}", f"self-loop: UAV {e[0]} linked to itself"))
            ok = False
            continue
        key = (min(e), max(e))
        if key not in seen:
            seen[key] = k
            out.append(e)
        elif duplicates is not None:
            duplicates.append(f"{path}.{k}: edge [{e[0]}, {e[1]}] repeats {path}.{seen[key]} "
                              "(ignored)")
    return tuple(out) if ok else None


def _check_connected(n: int, edges, switch_edges: list, problems: list[Problem]) -> None:
    labels = graph.component_labels(n, [e for s in (edges, *switch_edges) for e in s])
    count = int(labels.max()) + 1
    if count > 1:
        what = ("communication graph is not jointly connected over the run (union of "
                "topology.edges and every topology.switch edge set)" if switch_edges
                else "communication graph is not connected")
        lone = int(np.flatnonzero(labels != 0)[0])
        problems.append(Problem("topology.edges", f"{what}: {count} components, UAV {lone} "
                                "cannot reach UAV 0; set allow_disconnected = true if intended"))


def _report(problems: list[Problem], found: list[Problem], total: int | None, kind: str) -> None:
    """The first few of `total` (None: unknown, many) problems, then one line for the rest."""
    problems.extend(found)
    if total is None or total > len(found):
        more = "more" if total is None else f"{total - len(found)} more"
        problems.append(Problem("uavs", f"... and {more} {kind} at t = 0"))


def _flat_neighbours(tree: cKDTree, points: np.ndarray, radius: np.ndarray):
    """(query row, tree row) index arrays of all pairs within radius, or None if too many."""
    counts = tree.query_ball_point(points, radius, return_length=True)
    total = int(counts.sum())
    if total > _MAX_CANDIDATES:
        return None
    rows = np.repeat(np.arange(len(points)), counts)
    near = tree.query_ball_point(points, radius)
    return rows, np.fromiter(itertools.chain.from_iterable(near), dtype=np.int64, count=total)


def _check_uav_overlaps(p: np.ndarray, r: np.ndarray, problems: list[Problem]) -> None:
    """UAV pairs with centre distance < r_i + r_j, found with a k-d tree (rows with NaN skipped).

    An overlapping pair lies within 2 max(r_i, r_j) of the larger body, so each body is
    queried with radius 2 r_i and keeps the partners not larger than itself."""
    idx = np.flatnonzero(np.isfinite(r) & np.isfinite(p).all(axis=1))
    if idx.size < 2:
        return
    p, r = p[idx], r[idx]
    tree = cKDTree(p)
    pairs = _flat_neighbours(tree, p, 2.0 * r)
    if pairs is not None:
        a, b = pairs
        keep = (r[b] < r[a]) | ((r[b] == r[a]) & (b > a))
        a, b = a[keep], b[keep]
    else:  # pathological crowding: UAVs at one same point, else nearest neighbours only
        _, first, inverse = np.unique(p, axis=0, return_index=True, return_inverse=True)
        b = first[inverse.reshape(-1)]
        a = np.arange(len(p))
        if np.all(a == b):  # no duplicates (a k-d tree query degenerates on them)
            b = tree.query(p, k=2)[1][:, 1]
        a, b = a[a != b], b[a != b]
    dist = np.linalg.norm(p[a] - p[b], axis=1)
    hit = dist < r[a] + r[b]
    lo, hi = np.minimum(a[hit], b[hit]), np.maximum(a[hit], b[hit])
    order = np.unique(hi * len(p) + lo)  # sorted by the later UAV, then the earlier; unique
    found = [
        Problem(f"uavs.{idx[j]}.position", f"overlaps UAV {idx[i]} at t = 0: centre distance "
                f"{_num(np.linalg.norm(p[j] - p[i]))} m < {_num(r[i] + r[j])} m (sum of radii)")
        for j, i in (divmod(int(code), len(p)) for code in order[:_MAX_LISTED])
    ]
    _report(problems, found, order.size if pairs is not None else None, "overlapping UAV pairs")


def _check_obstacle_overlaps(p, r, centers, radii, names, problems: list[Problem]) -> None:
    """UAVs whose centre is nearer than R + r to an obstacle centre (k-d tree of UAVs,
    queried from every obstacle with R + max r). ``names``: the obstacles' file indices."""
    idx = np.flatnonzero(np.isfinite(r) & np.isfinite(p).all(axis=1))
    if idx.size == 0 or len(centers) == 0:
        return
    p, r = p[idx], r[idx]
    tree = cKDTree(p)
    reach = radii + r.max()
    pairs = _flat_neighbours(tree, centers, reach)
    if pairs is None:  # crowded: obstacle by obstacle, stop once enough are found
        ks, us = [], []
        for k in range(len(centers)):
            near = np.asarray(tree.query_ball_point(centers[k], reach[k]), dtype=np.int64)
            near = near[np.linalg.norm(p[near] - centers[k], axis=1) < radii[k] + r[near]]
            ks.append(np.full(near.size, k))
            us.append(near)
            if sum(u.size for u in us) > _MAX_LISTED:
                break
        pairs = (np.concatenate(ks), np.concatenate(us))
        complete = False
    else:
        complete = True
    k, u = pairs
    d = np.linalg.norm(p[u] - centers[k], axis=1)
    hit = np.flatnonzero(d < radii[k] + r[u])
    hit = hit[np.lexsort((k[hit], u[hit]))]
    found = [
        Problem(f"uavs.{idx[u[h]]}.position", f"overlaps obstacle {names[k[h]]} at t = 0: "
                f"distance to its centre {_num(d[h])} m < {_num(radii[k[h]] + r[u[h]])} m "
                "(obstacle radius + UAV radius)")
        for h in hit[:_MAX_LISTED].tolist()
    ]
    _report(problems, found, hit.size if complete else None, "UAV-obstacle overlaps")


def _assemble(c: dict, source: str, limits: Limits, problems: list[Problem]) -> Scenario | None:
    """Checks across keys on the clean values, then the Scenario (None if any problem)."""
    if c is _INVALID:
        return None
    duration = c.get("duration", _INVALID)
    uavs = _merged_uavs(c, problems)
    n = len(uavs) if isinstance(c.get("uavs"), list) else None
    pos = _vec2s([u.get("position") if u else None for u in uavs])
    rad = _floats([u["radius"] if u else None for u in uavs])
    _check_uav_overlaps(pos, rad, problems)

    obstacles = c.get("obstacles", [])
    obstacles = obstacles if isinstance(obstacles, list) else []
    usable = [k for k, o in enumerate(obstacles)
              if o is not _INVALID and {"center", "radius"} <= o.keys() and _valid(*o.values())]
    centers = _vec2s([obstacles[k]["center"] for k in usable])
    radii = _floats([obstacles[k]["radius"] for k in usable])
    _check_obstacle_overlaps(pos, rad, centers, radii, usable, problems)
    target = c.get("target")
    _check_target(target, centers, radii, usable, problems)
    formation = c.get("formation")
    _check_formation(formation, n, problems)
    topology = c.get("topology")
    duplicates: list[str] = []
    edges, switches = _check_topology(topology, duration, n, problems, duplicates)
    proximity = isinstance(topology, dict) and topology.get("proximity") is True
    known = None if proximity or edges is None or any(e is None for _, e in switches) else {
        (min(e), max(e)) for s in (edges, *(e for _, e in switches)) for e in s}
    comms, sensing = _check_links(c, proximity, n, problems)
    event_list = _check_events(c.get("events"), duration, n, formation, problems, known)
    _check_moving(obstacles, problems)
    controller = c.get("controller")
    if isinstance(controller, dict):
        _check_controller(controller, problems)
    if problems:
        return None
    scenario = Scenario(
        **{k: c[k] for k in ("name", "duration", "dt", "substeps", "seed", "jitter",
                             "description") if k in c},
        uavs=tuple(UAVSpec(**u) for u in uavs),
        formation=Formation(**(formation | {"offsets": tuple(formation["offsets"])})),
        topology=Topology(
            edges=edges,
            allow_disconnected=topology.get("allow_disconnected", proximity),
            proximity=proximity,
            switches=tuple(TopologySwitch(at, e) for at, e in switches),
            duplicates=tuple(duplicates),
            **{k: topology[k] for k in ("window", "disconnected_fraction") if k in topology},
        ),
        protocol=ProtocolParams(**c.get("protocol", {})),
        target=Target(**target) if target is not None else None,
        obstacles=tuple(Obstacle(**(o | ({"path": tuple(o["path"])} if "path" in o else {})))
                        for o in obstacles),
        metrics=MetricsParams(**c.get("metrics", {})),
        controller=ControllerSpec(**c.get("controller", {})),
        source=source,
        events=event_list,
        comms=comms,
        sensing=sensing,
    )
    return scenario if _within_agent_steps(scenario, limits, problems) else None


def _floats(values) -> np.ndarray:
    """(n,) floats, NaN where a value is not a clean float."""
    return np.array([v if isinstance(v, float) else np.nan for v in values]).reshape(-1)


def _vec2s(values) -> np.ndarray:
    """(n, 2) floats, NaN rows where a value is not a clean [x, y]."""
    return np.array([v if isinstance(v, tuple) else (np.nan, np.nan) for v in values],
                    dtype=float).reshape(-1, 2)


def _merged_uavs(c: dict, problems: list[Problem]) -> list[dict | None]:
    """Each [[uavs]] entry's keys over contract defaults < [uav] < the entry (None for an
    entry that failed its check), with max_speed > min_speed checked where given."""
    given = c.get("uav", {}) if isinstance(c.get("uav"), dict) else {}
    defaults = {f.name: f.default for f in fields(UAVSpec) if f.name in UAV_KEYS} | given
    _check_speeds(defaults, given, "uav", problems)
    entries = c.get("uavs") if isinstance(c.get("uavs"), list) else None
    uavs = []
    for i, entry in enumerate(entries or []):
        if entry is _INVALID:
            uavs.append(None)
            continue
        uavs.append(defaults | entry)
        _check_speeds(uavs[-1], entry, f"uavs.{i}", problems)
        _check_initial_speed(uavs[-1], f"uavs.{i}", problems)
    return uavs


def _check_initial_speed(merged: dict, path: str, problems: list[Problem]) -> None:
    """An initial velocity no faster than max_speed [m/s]: eq. (14) bounds the change of
    speed per control step (max_accel dt), so a start far above max_speed stays above it
    for as many steps as that takes, the UAV flying faster than it can."""
    v, hi = merged.get("velocity"), merged["max_speed"]
    if isinstance(v, tuple) and isinstance(hi, float) and math.isfinite(hi):
        speed = math.hypot(*v)
        if speed > hi * (1 + 1e-12):
            problems.append(Problem(f"{path}.velocity", f"initial speed {_num(speed)} m/s is "
                                    f"above max_speed ({_num(hi)} m/s)"))


def _check_target(target, centers, radii, usable: list[int], problems: list[Problem]) -> None:
    """The target lies outside every obstacle (``usable``: the obstacles' file indices)."""
    if isinstance(target, dict) and isinstance(target.get("position"), tuple) and len(centers):
        d = np.linalg.norm(centers - np.array(target["position"]), axis=1)
        for k in np.flatnonzero(d < radii)[:_MAX_LISTED].tolist():
            problems.append(Problem("target.position", f"inside obstacle {usable[k]} (distance to "
                                    f"its centre {_num(d[k])} m < radius {_num(radii[k])} m)"))


def _check_formation(formation, n: int | None, problems: list[Problem]) -> None:
    """One offset per UAV; the leader's index in range."""
    if isinstance(formation, dict) and n is not None:
        offsets = formation.get("offsets")
        if isinstance(offsets, list) and len(offsets) != n:
            problems.append(Problem("formation.offsets", f"{len(offsets)} offsets for {n} UAVs: "
                                    "exactly one per UAV is required"))
        leader = formation.get("leader")
        if isinstance(leader, int) and leader >= n:
            problems.append(Problem("formation.leader", f"index {leader} out of range: there are "
                                    f"{n} UAVs (0..{n - 1})"))


def _check_topology(topology, duration, n: int | None, problems: list[Problem],
                    duplicates: list[str] | None = None):
    """(edges, [(at, edges), ...] of the switches) checked against N and in time order, and
    the (joint) connectivity unless allow_disconnected; edges None where unusable. Edges
    listed twice in one set: a warning each in ``duplicates``. A proximity topology gives
    ((), []) and takes no edges, switches or allow_disconnected = false."""
    edges, switches = None, []
    if not isinstance(topology, dict):
        return edges, switches
    if topology.get("proximity") is True:
        for key in ("edges", "switch"):
            if key in topology:
                problems.append(Problem(f"topology.{key}", f"does not apply to {_PROXIMITY}: "
                                        'leave it out (topology = "proximity" is the whole '
                                        "table)"))
        if topology.get("allow_disconnected") is False:
            problems.append(Problem("topology.allow_disconnected", "must be true (or left out) "
                                    f"for {_PROXIMITY}: its connectivity is not known before"))
        return (), []
    if "edges" not in topology:
        problems.append(Problem("topology.edges", "missing required key (or use "
                                'topology = "proximity")'))
        return edges, switches
    edges = _edge_set(topology.get("edges"), "topology.edges", n, problems, duplicates)
    raw_switches = topology.get("switch", [])
    previous = None
    for k, sw in enumerate(raw_switches if isinstance(raw_switches, list) else []):
        path = f"topology.switch.{k}"
        sw = sw if isinstance(sw, dict) else {}
        at = sw.get("at", _INVALID)
        if _valid(at, duration) and at >= duration:
            problems.append(Problem(f"{path}.at", f"must be < duration ({_num(duration)}), "
                                    f"got {_num(at)}"))
        if _valid(at) and previous is not None and not at > previous:
            problems.append(Problem(f"{path}.at", f"must be later than the previous switch "
                                    f"(at = {_num(previous)}): list switches in time order"))
        previous = at if _valid(at) else previous
        switches.append((at, _edge_set(sw.get("edges"), f"{path}.edges", n, problems,
                                       duplicates)))
    if (topology.get("allow_disconnected", False) is False and edges is not None
            and all(e is not None for _, e in switches)):
        _check_connected(n, edges, [e for _, e in switches], problems)
    return edges, switches


def _check_links(c: dict, proximity: bool, n: int | None, problems: list[Problem]):
    """(Comms | None, Sensing | None) of the clean [comms] and [sensing] tables; a proximity
    topology needs a finite comms.range, at most MAX_PROXIMITY_UAVS UAVs and no link events
    (its links are not listed)."""
    raw, comms = c.get("comms"), None
    if isinstance(raw, dict) and _valid(*raw.values()):
        lo, hi = raw.get("delay", (0.0, 0.0))
        comms = Comms(delay_min=lo, delay_max=hi, drop=raw.get("drop", Drop()),
                      **{k: raw[k] for k in ("rate", "range") if k in raw})
    raw = c.get("sensing")
    sensing = Sensing(**raw) if isinstance(raw, dict) and _valid(*raw.values()) else None
    if not proximity:
        return comms, sensing
    given = c.get("comms")
    given = given.get("range") if isinstance(given, dict) else None
    if given is None or (_valid(given) and given == math.inf):
        what = "missing" if given is None else "is inf"
        problems.append(Problem("comms.range", f'{what}: topology = "proximity" needs a finite '
                                "comms.range [m] (its links are the pairs within it)"))
    if n is not None and n > MAX_PROXIMITY_UAVS:
        problems.append(Problem("topology", f"{n} UAVs exceed the limit of "
                                f"{MAX_PROXIMITY_UAVS} for {_PROXIMITY}; list the edges "
                                "in a [topology] table instead"))
    events = c.get("events")
    for k, ev in enumerate(events if isinstance(events, list) else []):
        if isinstance(ev, dict) and ev.get("kind") in ("link_down", "link_up"):
            problems.append(Problem(f"events.{k}.kind", f"{ev['kind']} does not apply to "
                                    f"{_PROXIMITY}"))
    return comms, sensing


def _within_agent_steps(scenario: Scenario, limits: Limits, problems: list[Problem]) -> bool:
    """N x steps x substeps within ``limits.max_agent_steps`` (else a problem, False)."""
    agent_steps = scenario.n_uavs * scenario.n_steps * _substeps_bound(scenario)
    if agent_steps > limits.max_agent_steps:
        problems.append(Problem(FILE, f"{scenario.n_uavs} UAVs x {scenario.n_steps} steps x "
                                f"substeps = {agent_steps:.3g} agent-steps exceed the limit of "
                                f"{limits.max_agent_steps:.3g} "
                                "(raise it with --max-agent-steps N)"))
        return False
    return True


def _check_events(raw, duration, n, formation, problems: list[Problem],
                  known: set | None = None) -> tuple:
    """[[events]]: each kind's keys (required, not applicable), times within the run,
    UAV indices and edges in range, a link_down's edge one that can be up (``known``: every
    edge of topology.edges and of the switches, None when those are unusable; or one a
    link_up brings up): else it would change nothing. A link_up may add a new edge. The
    events in order of `at` (stable)."""
    if not isinstance(raw, list):
        return ()
    leader = formation.get("leader") if isinstance(formation, dict) else None
    if known is not None:
        known = known | {(min(ev["edge"]), max(ev["edge"])) for ev in raw
                         if isinstance(ev, dict) and ev.get("kind") == "link_up"
                         and isinstance(ev.get("edge"), (list, tuple)) and len(ev["edge"]) == 2
                         and _valid(*ev["edge"])}
    out = []
    for k, ev in enumerate(raw):
        path = f"events.{k}"
        if ev is _INVALID or not isinstance(ev, dict) or not _valid(*ev.values()):
            continue
        kind = ev.get("kind")
        if kind is None or "at" not in ev:
            continue
        need, allowed = events_mod.KIND_KEYS[kind]
        bad = False
        for key in sorted(need - ev.keys()):
            problems.append(Problem(f"{path}.{key}", f"missing required key for kind {kind!r}"))
            bad = True
        for key in sorted(ev.keys() - allowed - {"at", "kind"}):
            problems.append(Problem(f"{path}.{key}", f"does not apply to kind {kind!r} "
                                    f"(it takes: {', '.join(sorted(allowed)) or 'only at'})"))
            bad = True
        if _valid(duration) and not ev["at"] < duration:
            problems.append(Problem(f"{path}.at", f"must be < duration ({_num(duration)}), "
                                    f"got {_num(ev['at'])}"))
            bad = True
        if "uav" in ev and n is not None and not ev["uav"] < n:
            problems.append(Problem(f"{path}.uav", f"UAV index {ev['uav']} out of range: "
                                    f"there are {n} UAVs (0..{n - 1})"))
            bad = True
        if "edge" in ev and n is not None:
            e = ev["edge"]
            out_of = [v for v in e if not 0 <= v < n]
            if out_of:
                problems.append(Problem(f"{path}.edge", f"UAV index {out_of[0]} out of range: "
                                        f"there are {n} UAVs (0..{n - 1})"))
                bad = True
            elif e[0] == e[1]:
                problems.append(Problem(f"{path}.edge", f"self-loop: UAV {e[0]} linked to itself"))
                bad = True
            elif kind == "link_down" and known is not None and (min(e), max(e)) not in known:
                problems.append(Problem(f"{path}.edge", f"[{e[0]}, {e[1]}] is not an edge of "
                                        "the topology (topology.edges, a topology.switch or "
                                        "a link_up): link_down would change nothing"))
                bad = True
        if kind == "leader_lost" and not isinstance(leader, int):
            problems.append(Problem(f"{path}.kind", "leader_lost needs formation.leader"))
            bad = True
        if not bad:
            out.append(events_mod.make_event(ev, leader))
    return tuple(sorted(out, key=lambda e: e.at))


def _check_moving(obstacles: list, problems: list[Problem]) -> None:
    """A path needs a velocity (its speed)."""
    for k, o in enumerate(obstacles):
        if o is not _INVALID and isinstance(o, dict) and "path" in o and "velocity" not in o:
            problems.append(Problem(f"obstacles.{k}.path", "needs obstacles.velocity (the "
                                    "speed |velocity| it flies the path at)"))


def _substeps_bound(s: Scenario) -> float:
    """Substeps per control step as a float (``resolved_substeps`` without overflow)."""
    if s.substeps != "auto":
        return float(s.substeps)
    vmax = max(u.max_speed for u in s.uavs)
    quarter = 0.25 * min(u.radius for u in s.uavs)
    return max(1.0, vmax * s.dt / quarter) if quarter > 0 else math.inf

