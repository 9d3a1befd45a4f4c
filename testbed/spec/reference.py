"""The generated documentation: ``docs/scenario-reference.md`` from the scenario schema.

Every key, its type and allowed values come from the checks of ``testbed/spec/schema.py``
(the same ones that validate files), its default from the dataclass field it fills, and
its unit and meaning from :data:`MEANINGS` below. Regenerate after changing the schema::

    python -m testbed.spec.reference            # writes docs/scenario-reference.md
    python -m testbed.spec.reference --check    # exit 1 if the file is stale (a test runs this)
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

from ..control.paper import V0, ProtocolParams
from ..control.registry import CONTROLLERS, FILTERS
from . import model as _m
from .schema import _TOP
from .validate import MAX_PROXIMITY_UAVS

__all__ = ["MEANINGS", "scenario_keys", "scenario_reference"]

REFERENCE = Path("docs") / "scenario-reference.md"

# dotted key ([] for an array's entries) -> (unit, meaning)
MEANINGS: dict[str, tuple[str, str]] = {
    "name": ("", "the scenario's name: the default output directory runs/NAME, the recording's name"),
    "description": ("", "free text shown by `testbed list`"),
    "duration": ("s", "simulated time of the run"),
    "dt": ("s", "control period: the laws are evaluated every dt; the run has round(duration / dt) control steps"),
    "substeps": ("", "physics steps per control step; \"auto\": the fewest with which no UAV moves more than a quarter of its radius per substep at max_speed"),
    "seed": ("", "seed of the run's one random generator (the jitter)"),
    "jitter": ("m", "standard deviation of Gaussian noise added to every initial position coordinate"),
    "uav": ("", "defaults for every UAV; a [[uavs]] entry may override any of them"),
    "uav.radius": ("m", "body radius (the physics engine's circle)"),
    "uav.mass": ("kg", "body mass"),
    "uav.min_speed": ("m/s", "lowest admissible speed (eq. 14; > 0 for a fixed-wing vehicle)"),
    "uav.max_speed": ("m/s", "highest admissible speed (eq. 14); must exceed min_speed"),
    "uav.max_turn_rate": ("deg/s", "largest heading change per second (eq. 14); absent: no heading limit"),
    "uav.hover_speed": ("m/s", "below this speed the heading is free (0: the heading limit always acts, a fixed-wing vehicle)"),
    "uav.max_accel": ("m/s^2", "largest speed change per second; absent: none"),
    "uavs": ("", "one table per UAV, in index order (UAV1 is index 0)"),
    "uavs[].position": ("m", "initial position"),
    "uavs[].velocity": ("m/s", "initial velocity (Cartesian); its speed at most the UAV's max_speed"),
    "formation": ("", "the formation to hold"),
    "formation.offsets": ("m", "the offset r_i of each UAV's slot from the formation centre, one [x, y] per UAV"),
    "formation.leader": ("", "index of the leader UAV (drawn orange; the target of attraction = \"leader\")"),
    "formation.tolerance": ("m", "\"formed\" means a formation error at most this (time_to_formation, reform_time)"),
    "topology": ("", "the communication graph of the consensus term: a table, or \"proximity\""),
    "topology.edges": ("", "undirected links [i, j] between UAV indices"),
    "topology.proximity": ("", "true: the links are the pairs of UAVs within comms.range, as the swarm moves (topology = \"proximity\" is the same table); it takes no edges or switches, needs a finite comms.range and at most MAX_PROXIMITY UAVs, and its connectivity is not checked before the run (allow_disconnected is true)"),
    "topology.allow_disconnected": ("", "true: run a graph that is not (jointly) connected on purpose; otherwise it is an error"),
    "topology.switch": ("", "[[topology.switch]] tables: another edge set from time `at` on, in time order"),
    "topology.switch[].at": ("s", "when this edge set comes into force; before duration, later than the previous switch"),
    "topology.switch[].edges": ("", "the edge set in force from `at` on"),
    "target": ("", "the formation centre's goal; absent: no attraction and no goal metrics"),
    "target.position": ("m", "the goal xi_G of the formation centre"),
    "target.tolerance": ("m", "\"reached\" means a goal distance at most this (centre_goal_time, goal_reached, arrived_count)"),
    "obstacles": ("", "[[obstacles]] tables: static discs"),
    "obstacles[].center": ("m", "the disc's centre"),
    "obstacles[].radius": ("m", "the disc's radius"),
    "protocol": ("", "gains and options of the control law (see docs/protocol.md)"),
    "protocol.k1": ("1/s^2", "formation consensus gain (eq. 15)"),
    "protocol.k2": ("", "obstacle repulsion weight while the UAV detects an obstacle (Remark 2)"),
    "protocol.k3": ("", "attraction weight (eq. 15)"),
    "protocol.k4": ("", "inter-UAV collision weight (eq. 15)"),
    "protocol.kv": ("1/s", "velocity damping toward v0 (eq. 15)"),
    "protocol.epsilon": ("1/s^2", "attractive gain eps of eq. (4)-(5)"),
    "protocol.eta": ("", "repulsive gain eta of eq. (6)"),
    "protocol.n": ("", "exponent of the goal distance in the repulsive potential, eq. (6)"),
    "protocol.k0": ("s", "speed term of the influence distance d0 = d0_min + k0 * speed, eq. (7)"),
    "protocol.k_collision": ("m^4/s^2", "k of the inter-UAV potential, eq. (11)"),
    "protocol.d_safe": ("m", "range of the inter-UAV potential (centre distance), eq. (11)"),
    "protocol.d0_min": ("m", "smallest influence distance of an obstacle, eq. (7)"),
    "protocol.detection_range": ("m", "surface distance at which a UAV detects an obstacle (the weight k2 on); absent: its own d0"),
    "protocol.d0_clamp": ("", "clamp d0 to half the narrowest gap between obstacles and to the target's clearance (the paper's placement rule as a clamp)"),
    "protocol.escape": ("", "the escape rule for a UAV stalled before an obstacle (a local rule; off in the paper's cases)"),
    "protocol.right_hand_rule": ("", "a sideways push for UAV pairs closing head-on (a local rule; off in the paper's cases)"),
    "protocol.attraction": ("", "what attracts: \"slots\" each UAV to target + its offset; \"common\" all to the target; \"leader\" the leader only"),
    "protocol.gradients": ("", "\"exact\": the gradients of the paper's potentials; \"printed\": its misprinted eqs. (10) and (12)"),
    "protocol.v0": ("m/s", "reference velocity: a constant [vx, vy], or rotating V0 [-sin wt, cos wt] with w = 2 pi / period"),
    "protocol.v0.speed": ("m/s", "V0 of the rotating reference velocity"),
    "protocol.v0.period": ("s", "period of the rotating reference velocity"),
    "protocol.k_escape": ("", "gain of the escape rule's sideways force"),
    "protocol.kappa": ("", "gain of the right-hand rule's sideways force"),
    "metrics": ("", "windows of the summary's checks"),
    "metrics.settle_time": ("s", "start of the window of formation_error_max_after and speed_spread_max_after"),
    "metrics.orbit_after": ("s", "start of the window of centre_orbit_radius"),
    "controller": ("", "the controller and the safety filter the run flies"),
    "controller.name": ("", "a bundled controller (BUNDLED_CONTROLLERS) or \"package.module:factory\", a factory on the Python path"),
    "controller.filter": ("", "\"none\", BUNDLED_FILTERS or \"package.module:factory\"; it runs after the controller, before the heading and speed limits"),
    "controller.params": ("", "keyword arguments of the controller's factory"),
    "controller.filter_params": ("", "keyword arguments of the filter's factory"),
    "topology.window": ("s", "length of the windows whose union of graphs must be connected (default: the longest time one graph is in force)"),
    "topology.disconnected_fraction": ("", "share of the run the graph may be disconnected before a warning"),
    "obstacles[].velocity": ("m/s", "a moving (kinematic) obstacle's velocity; with path, its speed is the norm"),
    "obstacles[].path": ("m", "waypoints [[x, y], ...] the moving obstacle follows from its centre, stopping at the last"),
    "events": ("", "faults and disturbances applied between control steps, in order of at"),
    "events[].at": ("s", "when the event applies (0 <= at < duration)"),
    "events[].kind": ("", "uav_lost, uav_frozen, link_down, link_up, leader_lost, sensor_noise or gust"),
    "events[].uav": ("", "the UAV's index (uav_lost, uav_frozen)"),
    "events[].edge": ("", "the link [i, j]: for link_down an edge of topology.edges, a "
                      "topology.switch or a link_up; link_up may add a new one"),
    "events[].std": ("m", "standard deviation of the noise on the positions the controller sees (sensor_noise)"),
    "events[].force": ("N", "the force [fx, fy] on every UAV still flying (gust)"),
    "events[].duration": ("s", "how long the gust blows"),
    "comms": ("", "what a link between two UAVs carries, and when; absent: the exact, instant exchange of positions and velocities every control step"),
    "comms.delay": ("s", "a message's delay from send to arrival: a number (fixed), or { min, max } (drawn uniformly per message)"),
    "comms.delay.min": ("s", "the shortest delay (at most max)"),
    "comms.delay.max": ("s", "the longest delay"),
    "comms.drop": ("", "message loss, drawn per directed link and send: a probability (each message lost independently), or a table: the Gilbert-Elliott channel { good_to_bad, bad_to_good, loss_good, loss_bad }, or { model = \"distance\", half_loss_range }"),
    "comms.drop.model": ("", "\"bernoulli\" (takes p), \"gilbert\" (good_to_bad, bad_to_good, loss_good, loss_bad) or \"distance\" (half_loss_range); left out: the model whose keys are given"),
    "comms.drop.p": ("", "probability that a message is lost (bernoulli)"),
    "comms.drop.good_to_bad": ("", "probability per send that a link's channel goes from the good state to the bad (gilbert); good_to_bad + bad_to_good > 0"),
    "comms.drop.bad_to_good": ("", "probability per send that it goes from bad back to good (gilbert)"),
    "comms.drop.loss_good": ("", "probability that a message is lost in the good state (gilbert)"),
    "comms.drop.loss_bad": ("", "probability that a message is lost in the bad state (gilbert)"),
    "comms.drop.half_loss_range": ("m", "distance at which half the messages are lost: a message over d m is lost with probability 1 - 2^(-(d / half_loss_range)^2) (distance)"),
    "comms.rate": ("Hz", "messages each UAV sends each neighbour per second; inf: one every control step"),
    "comms.range": ("m", "a message between UAVs farther apart than this when it is sent is lost; the link range of topology = \"proximity\""),
    "sensing": ("", "what each UAV's own sensors give its avoidance terms; absent: exact relative positions at any range"),
    "sensing.range": ("m", "an obstacle (by its surface) or another UAV farther than this does not exist for the UAV"),
    "sensing.noise": ("m", "standard deviation of the Gaussian error on each sensed relative position, drawn per pair and control step"),
    "metrics.trap_window": ("s", "window of the stall classifier (trapped): a UAV stalls when over two consecutive windows its best distance to its slot did not improve by trap_progress, however far it moved"),
    "metrics.trap_speed": ("m/s", "... while the later window stayed inside the earlier window's box (x and y ranges) grown by trap_speed x trap_window"),
    "metrics.trap_progress": ("m", "the least improvement of the best distance to the slot, window on window, that is progress"),
}

# the dataclass a table's keys fill (for their defaults)
_DATACLASSES = {
    "": _m.Scenario, "uav": _m.UAVSpec, "uavs[]": _m.UAVSpec, "formation": _m.Formation,
    "topology": _m.Topology, "topology.switch[]": _m.TopologySwitch, "target": _m.Target,
    "obstacles[]": _m.Obstacle, "protocol": ProtocolParams, "metrics": _m.MetricsParams,
    "controller": _m.ControllerSpec, "comms": _m.Comms, "comms.drop": _m.Drop,
    "sensing": _m.Sensing,
}
# defaults that are not one dataclass field's
_DEFAULT_TEXT = {
    "topology.edges": "required unless proximity", "comms.delay": "0", "comms.drop": "0",
    "comms.drop.model": "from the keys given", "comms.drop.good_to_bad": "required (gilbert)",
    "comms.drop.bad_to_good": "required (gilbert)",
    "comms.drop.half_loss_range": "required (distance)",
}
_FIELD = {"switch": "switches"}  # file key -> field name where they differ


@dataclasses.dataclass(frozen=True)
class KeyDoc:
    key: str  # dotted, [] for an array's entries
    kind: str
    allowed: str
    required: bool
    default: str
    unit: str
    meaning: str


def _default(table: str, leaf: str) -> str:
    cls = _DATACLASSES.get(table)
    if cls is None:
        return ""
    fld = {f.name: f for f in dataclasses.fields(cls)}.get(_FIELD.get(leaf, leaf))
    if fld is None:
        return ""
    if fld.default is not dataclasses.MISSING:
        v = fld.default
    elif fld.default_factory is not dataclasses.MISSING:
        v = fld.default_factory()
        if isinstance(v, V0):
            return "[0, 0]"
        if dataclasses.is_dataclass(v):
            return ""
    else:
        return ""
    if v is None:
        return "none"
    if leaf == "max_turn_rate":
        v = math.degrees(v)
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "[" + ", ".join(f"{x:g}" for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


def scenario_keys() -> list[KeyDoc]:
    """Every key of the scenario format, in the schema's order."""
    out: list[KeyDoc] = []

    def names(registry) -> str:
        return ", ".join(f'"{n}"' for n in registry if n != "none")

    def filters() -> str:
        bundled = names(FILTERS)
        return f"a bundled safety filter ({bundled})" if bundled else "(no filter is bundled)"

    def walk(schema, prefix: str, table: str) -> None:
        for name, key in schema.items():
            dotted = f"{prefix}{name}"
            check = key.check
            unit, meaning = MEANINGS.get(dotted, ("", ""))
            meaning = meaning.replace("BUNDLED_CONTROLLERS", names(CONTROLLERS)).replace(
                "BUNDLED_FILTERS", filters()).replace("MAX_PROXIMITY",
                                                      f"{MAX_PROXIMITY_UAVS:,}")
            default = "" if key.required else _DEFAULT_TEXT.get(dotted, _default(table, name))
            if table == "uavs[]" and f"uav.{name}" in MEANINGS:  # a [uav] key, per UAV
                unit, meaning = MEANINGS[f"uav.{name}"][0], f"this UAV's uav.{name}"
                default = f"uav.{name}"
            kind = check.kind
            item = check.item
            if item is not None:
                kind = f"array of {'tables' if item.schema else item.kind}"
            out.append(KeyDoc(dotted, kind, check.allowed, key.required, default, unit,
                              meaning))
            if check.schema:
                walk(check.schema, dotted + ".", dotted)
            if item is not None and item.schema:
                walk(item.schema, dotted + "[].", dotted + "[]")

    walk(_TOP.schema, "", "")
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|") if text else ""


def scenario_reference() -> str:
    """The text of docs/scenario-reference.md."""
    lines = [
        "# Scenario file reference",
        "",
        "<!-- generated by `python -m testbed.spec.reference` from testbed/spec/schema.py: do not "
        "edit -->",
        "",
        "A scenario is a TOML file. Units are metres, seconds and kilograms; angles are in",
        "degrees in files. UAV indices are 0-based, in the order of the `[[uavs]]` tables",
        "(labels are 1-based: UAV1 is index 0). Every key not listed here is an error (with a",
        "suggestion for a misspelt one); so is a value of the wrong type or out of its range.",
        "`key[]` stands for each entry of an array of tables, e.g. `uavs[].position` is",
        "`position` in each `[[uavs]]` table. Any key can be overridden on the command line",
        "by its dotted path with the array index as a number: `--set uavs.0.position=[1, 2]`.",
        "",
        "| key | type | allowed | default | unit | meaning |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for k in scenario_keys():
        default = "required" if k.required else k.default
        lines.append(f"| `{k.key}` | {_cell(k.kind)} | {_cell(k.allowed)} | {_cell(default)} "
                     f"| {_cell(k.unit)} | {_cell(k.meaning)} |")
    lines += [
        "",
        "Checks across keys, also errors: `formation.offsets` has exactly one entry per UAV;",
        "edge indices exist and no edge links a UAV to itself; no two UAVs overlap and no",
        "UAV overlaps an obstacle at t = 0; the target is outside every obstacle; the",
        "communication graph is connected (with switches: jointly connected over the run)",
        "unless `allow_disconnected = true`; `max_speed > min_speed`; switches are in time",
        "order and before `duration`; the sizes stay within the command line's size limits.",
        "`topology = \"proximity\"` needs a finite `comms.range`, takes no edges, switches,",
        "`link_down` or `link_up` events, and at most "
        f"{MAX_PROXIMITY_UAVS:,} UAVs; its connectivity is decided",
        "by the positions at run time (a graph disconnected at t = 0 is a warning, not an error).",
        "",
        "Values far outside their usual range (a turn rate of 0.5 deg/s, a control period of",
        "seconds, a message delay longer than a tenth of the run) are allowed but warned about",
        "by `testbed validate` and `testbed run`.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m testbed.spec.reference",
                                 description="Write docs/scenario-reference.md from the schema.")
    ap.add_argument("--root", type=Path, default=Path("."),
                    help="the project directory (default: the working directory)")
    ap.add_argument("--check", action="store_true",
                    help="write nothing; exit 1 if the file differs from the schema's text")
    args = ap.parse_args(argv)
    path = args.root / REFERENCE
    text = scenario_reference()
    if args.check:
        if not path.is_file() or path.read_text() != text:
            print(f"{path}: stale; regenerate with `python -m testbed.spec.reference`", file=sys.stderr)
            return 1
        return 0
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
