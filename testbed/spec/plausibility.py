"""Warnings for valid scenarios whose values lie far outside their usual range.

A value here is allowed (the file is valid) but is more likely a slip than an intent:
a turn rate of 0.5 deg/s (12 minutes for a full turn), a control period of seconds
(the UAVs move tens of metres between two control steps), and the like. ``testbed run``
and ``testbed validate`` print them; the run's summary lists them under ``warnings``.
The ranges are generous: the bundled scenarios raise none.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["RANGES", "link_warnings", "plausibility_warnings", "scale_warnings", "scenario_warnings",
           "scene_size", "substep_warnings"]

# (dotted key, low, high, unit, the usual range in words): warn outside [low, high]
RANGES = (
    ("dt", 1e-4, None, "s", "a control period of 1-50 ms"),
    ("duration", None, 1e5, "s", "minutes to hours"),
    ("uav.max_turn_rate", 1.0, 3600.0, "deg/s", "10-360 deg/s"),
    ("uav.max_speed", None, 100.0, "m/s", "1-50 m/s"),
    ("uav.radius", 0.01, 10.0, "m", "0.05-2 m"),
    ("uav.mass", 0.01, 1000.0, "kg", "0.1-50 kg"),
    ("uav.max_accel", 0.1, None, "m/s^2", "1-50 m/s^2"),
    ("protocol.d_safe", None, 1000.0, "m", "a few body radii to tens of metres"),
    ("protocol.d0_min", None, 1000.0, "m", "metres to tens of metres"),
)


def _values(scenario, key: str) -> list[tuple[str, float]]:
    """(where, value in file units) of a key: uav.* per UAV (the first differing one named)."""
    table, _, leaf = key.partition(".")
    if table == "uav":
        out = []
        for i, u in enumerate(scenario.uavs):
            v = getattr(u, leaf)
            if v is None:
                continue
            out.append((f"uavs.{i}.{leaf}", math.degrees(v) if leaf == "max_turn_rate" else v))
        return out
    if table == "protocol":
        return [(key, getattr(scenario.protocol, leaf))]
    return [(key, getattr(scenario, key))]


def plausibility_warnings(scenario) -> list[str]:
    """One line per key with a value outside its usual range (the first UAV for uav.*)."""
    out = []
    for key, lo, hi, unit, usual in RANGES:
        for where, v in _values(scenario, key):
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                out.append(f"{where} = {v:g} {unit} is far outside the usual range "
                           f"({usual}); intended?")
                break
    dt = scenario.dt
    vmax = max(u.max_speed for u in scenario.uavs)
    if dt > 0.1:
        out.append(f"dt = {dt:g} s is far outside the usual range (a control period of 1-50 "
                   f"ms): the UAVs can move up to {vmax * dt:.3g} m between two control steps "
                   "(max_speed x dt); intended?")
    rmax = max(u.radius for u in scenario.uavs)
    if scenario.n_uavs > 1 and scenario.protocol.d_safe < 2 * rmax:
        out.append(f"protocol.d_safe = {scenario.protocol.d_safe:g} m is below two body radii "
                   f"({2 * rmax:g} m): the collision potential acts only after contact")
    return out


def scenario_warnings(scenario) -> list[str]:
    """What a run of ``scenario`` warns about before its first step (``testbed validate``
    prints the same): substeps too few for the speeds, values far outside their range or
    the scene's scale, edges listed twice (``Topology.duplicates``)."""
    return (substep_warnings(scenario) + plausibility_warnings(scenario)
            + scale_warnings(scenario) + link_warnings(scenario)
            + list(scenario.topology.duplicates))


def link_warnings(scenario) -> list[str]:
    """[comms], [sensing] and proximity values valid but likely slips: a message delay
    longer than a tenth of the run, a sensing range below the influence distance of
    obstacles (d0_min) or the inter-UAV potential's range (d_safe), so that the repulsion
    starts with a jump at the sensing range, sensing noise larger than the scene, and a
    proximity graph disconnected at t = 0 (the pairs within comms.range at the initial
    positions, before jitter)."""
    from ..core import graph, spatial

    out, c, se, p = [], scenario.comms, scenario.sensing, scenario.protocol
    if c is not None and c.delay_max > 0.1 * scenario.duration:
        out.append(f"comms.delay = {c.delay_max:g} s is longer than a tenth of the run "
                   f"(duration {scenario.duration:g} s): the UAVs act on neighbours' "
                   "positions that old; intended?")
    if se is not None:
        for key, v in (("protocol.d0_min", p.d0_min), ("protocol.d_safe", p.d_safe)):
            if se.range < v:
                out.append(f"sensing.range = {se.range:g} m is below {key} ({v:g} m): the "
                           "repulsion starts with a jump where a body comes into range; "
                           "intended?")
        size = scene_size(scenario)
        if se.noise > size:
            out.append(f"sensing.noise = {se.noise:g} m is larger than the scene "
                       f"({size:.3g} m): the sensed positions carry no information; intended?")
    if scenario.topology.proximity and c is not None and math.isfinite(c.range):
        n = scenario.n_uavs
        labels = graph.component_labels(n, list(zip(*(a.tolist() for a in spatial.uav_pairs(
            scenario.positions0, c.range)))))
        count = int(labels.max()) + 1 if n else 0
        if count > 1:
            lone = int(np.flatnonzero(labels != 0)[0])
            out.append(f'topology = "proximity": at t = 0 the pairs within comms.range = '
                       f"{c.range:g} m form {count} components (UAV {lone} cannot reach UAV "
                       "0); the links follow the positions as the swarm moves")
    return out


GAIN_FACTOR = 1e6  # a gain beyond this many times its default is far outside its scale
SPEED_FACTOR = 100.0  # an obstacle beyond this many times the fastest UAV's max_speed
GAINS = ("k1", "k2", "k3", "k4", "kv", "eta", "k_collision", "k0", "k_escape", "kappa")


def scene_size(scenario) -> float:
    """The scene's size [m]: the diagonal of the box holding the UAVs, the target and the
    obstacles (at least 1 m and ten body radii)."""
    pts = [tuple(u.position) for u in scenario.uavs]
    if scenario.target is not None:
        pts.append(tuple(scenario.target.position))
    pts += [tuple(o.center) for o in scenario.obstacles]
    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
    rmax = max(u.radius for u in scenario.uavs)
    return max(1.0, 10.0 * rmax, math.hypot(max(xs) - min(xs), max(ys) - min(ys)))


def scale_warnings(scenario) -> list[str]:
    """Values valid but far outside the scene's scale: sensor noise larger than the scene,
    obstacles far faster than the UAVs, gains ``GAIN_FACTOR`` times their defaults, a
    rotating v0 whose period is shorter than dt. Each can make the metrics or the forces
    meaningless without making a state non-finite."""
    from ..control.paper import ProtocolParams

    out, size = [], scene_size(scenario)
    vmax = max(u.max_speed for u in scenario.uavs)
    for k, e in enumerate(scenario.events):
        if e.kind == "sensor_noise" and e.std > size:
            out.append(f"events.{k}.std = {e.std:g} m is larger than the scene ({size:.3g} m): "
                       "the positions the controller sees carry no information; intended?")
    for k, o in enumerate(scenario.obstacles):
        if o.velocity is not None and math.hypot(*o.velocity) > SPEED_FACTOR * vmax:
            out.append(f"obstacles.{k}.velocity: {math.hypot(*o.velocity):g} m/s is over "
                       f"{SPEED_FACTOR:g} times the fastest UAV's max_speed ({vmax:g} m/s); "
                       "intended?")
    p, d = scenario.protocol, ProtocolParams()
    for g in GAINS:
        v, v_default = getattr(p, g), getattr(d, g)
        if v_default and abs(v) > GAIN_FACTOR * abs(v_default):
            out.append(f"protocol.{g} = {v:g} is over {GAIN_FACTOR:g} times its default "
                       f"({v_default:g}): its forces may overflow or swamp every other term; "
                       "intended?")
    period = p.v0.period
    if p.v0.rotating and period is not None and abs(period) < scenario.dt:
        out.append(f"protocol.v0.period = {period:g} s is shorter than dt ({scenario.dt:g} s): "
                   "v0 turns more than once between two control steps; intended?")
    return out


def substep_warnings(scenario) -> list[str]:
    """Warn when a fixed substep count lets a UAV move more than its radius per substep."""
    if scenario.substeps == "auto":
        return []
    s = scenario.resolved_substeps
    out = []
    for i, u in enumerate(scenario.uavs):
        move = u.max_speed * scenario.dt / s
        if move > u.radius:
            need = u.max_speed * scenario.dt / u.radius
            fix = f'substeps = "auto" or >= {math.ceil(need)}' if need < 1e6 else "a smaller dt"
            out.append(
                f"substeps = {s}: UAV{i + 1} may move {move:.3g} m per substep at max_speed, "
                f"more than its radius {u.radius:g} m; contacts rely on the swept audit "
                f"(use {fix})"
            )
            break
    return out
