"""Scenario loading and validation: every rejection of scenario-format.md, overrides,
limits, and the to_dict round trip."""

import copy
import math
import pickle

import numpy as np
import pytest

from testbed.control.paper import V0
from testbed.spec import validate
from testbed.spec.checks import Problem
from testbed.spec.model import Limits, Scenario
from testbed.spec.scenario import ScenarioError, load_scenario, parse_scenario

DELETE = object()


@pytest.fixture
def base():
    """3 UAVs on a line, triangle offsets, path graph, one obstacle, a target."""
    return {
        "name": "tri",
        "duration": 10.0,
        "dt": 0.01,
        "uavs": [{"position": [0.0, 0.0]}, {"position": [5.0, 0.0]}, {"position": [10.0, 0.0]}],
        "formation": {"offsets": [[0.0, 0.0], [5.0, -5.0], [5.0, 5.0]]},
        "topology": {"edges": [[0, 1], [1, 2]]},
        "obstacles": [{"center": [50.0, 50.0], "radius": 5.0}],
        "target": {"position": [100.0, 100.0]},
    }


def mutated(data, changes):
    """Copy of data with each (dotted.path, value) applied; value DELETE removes the key."""
    data = copy.deepcopy(data)
    for path, value in changes:
        *parents, last = path.split(".")
        node = data
        for seg in parents:
            node = node[int(seg)] if isinstance(node, list) else node.setdefault(seg, {})
        key = int(last) if isinstance(node, list) else last
        if value is DELETE:
            del node[key]
        else:
            node[key] = value
    return data


def problems_of(data, **kwargs) -> list[Problem]:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, **kwargs)
    assert info.value.problems, "ScenarioError without problems"
    return info.value.problems


def assert_problem(problems, path, word):
    hits = [p for p in problems if p.path == path]
    assert hits, f"no problem at {path!r}; got:\n" + "\n".join(map(str, problems))
    assert any(word.lower() in p.message.lower() for p in hits), (
        f"{word!r} not in messages at {path}: {[p.message for p in hits]}"
    )


def case(changes, path, word, id):
    if isinstance(changes, tuple):
        changes = [changes]
    return pytest.param(changes, path, word, id=id)


# ----------------------------------------------------------------------------- rejections
REJECTIONS = [
    # unknown keys, with a suggestion at every level
    case(("durration", 5.0), "durration", "did you mean duration?", "unknown-top"),
    case(("protocol.k_colision", 1.0), "protocol.k_colision", "did you mean k_collision?",
         "unknown-protocol"),
    case(("protocol.k_rpe", 1.0), "protocol.k_rpe", "unknown key", "unknown-protocol-k_rpe"),
    case(("uav.radus", 1.0), "uav.radus", "did you mean radius?", "unknown-uav-defaults"),
    case(("uavs.1.velocty", [1, 0]), "uavs.1.velocty", "did you mean velocity?",
         "unknown-uavs-entry"),
    case(("formation.offset", []), "formation.offset", "did you mean offsets?",
         "unknown-formation"),
    case(("topology.allow_disconected", True), "topology.allow_disconected",
         "did you mean allow_disconnected?", "unknown-topology"),
    case(("topology.switch", [{"at": 1.0, "edges": [[0, 1], [1, 2]], "edgs": []}]),
         "topology.switch.0.edgs", "did you mean edges?", "unknown-switch"),
    case(("target.tolerence", 1.0), "target.tolerence", "did you mean tolerance?",
         "unknown-target"),
    case(("obstacles.0.centre", [1, 1]), "obstacles.0.centre", "did you mean center?",
         "unknown-obstacle"),
    case(("protocol.v0", {"speed": 1.0, "period": 5.0, "perod": 1}), "protocol.v0.perod",
         "did you mean period?", "unknown-v0-table"),
    case(("metrics.settle", 1.0), "metrics.settle", "did you mean settle_time?",
         "unknown-metrics"),
    case(("zzzz", 1), "zzzz", "known: name", "unknown-no-suggestion-lists-keys"),
    # wrong types
    case(("duration", "10"), "duration", "expected a number", "type-string-for-number"),
    case(("dt", True), "dt", "expected a number, got a boolean", "type-bool-is-not-number"),
    case(("protocol.k1", False), "protocol.k1", "boolean", "type-bool-gain"),
    case(("seed", 1.5), "seed", "expected an integer", "type-seed-float"),
    case(("substeps", 2.0), "substeps", "integer >= 1 or \"auto\"", "type-substeps-float"),
    case(("substeps", "fast"), "substeps", "\"auto\"", "type-substeps-string"),
    case(("name", 3), "name", "expected a string", "type-name"),
    case(("description", ["x"]), "description", "expected a string", "type-description"),
    case(("protocol.d0_clamp", "yes"), "protocol.d0_clamp", "true or false", "type-bool-key"),
    case(("protocol.escape", 1), "protocol.escape", "true or false", "type-int-for-bool"),
    case(("topology.allow_disconnected", "no"), "topology.allow_disconnected", "true or false",
         "type-allow-disconnected"),
    case(("uavs", {"position": [0, 0]}), "uavs", "array of [[uavs]]", "type-uavs-table"),
    case(("uavs.1", 5), "uavs.1", "expected a table", "type-uavs-entry"),
    case(("protocol", [1]), "protocol", "expected a table", "type-protocol"),
    case(("obstacles", {"center": [0, 0]}), "obstacles", "array", "type-obstacles"),
    case(("formation.leader", 1.0), "formation.leader", "expected an integer", "type-leader"),
    case(("uavs.0.position", "origin"), "uavs.0.position", "[x, y]", "vec2-string"),
    case(("uavs.0.position", [1.0, 2.0, 3.0]), "uavs.0.position", "array of 3", "vec2-three"),
    case(("uavs.0.position", [1.0]), "uavs.0.position", "array of 1", "vec2-one"),
    case(("uavs.0.velocity", [1.0, True]), "uavs.0.velocity", "boolean", "vec2-bool"),
    case(("formation.offsets.2", [1.0, "a"]), "formation.offsets.2", "[x, y]", "vec2-offset"),
    case(("topology.edges.1", [1, 2.0]), "topology.edges.1", "integer", "edge-float-index"),
    case(("topology.edges.1", [1]), "topology.edges.1", "edge [i, j]", "edge-one-index"),
    case(("topology.edges", [0, 1]), "topology.edges.0", "edge [i, j]", "edges-flat"),
    case(("protocol.v0", "fast"), "protocol.v0", "[vx, vy] or", "v0-type"),
    case(("protocol.attraction", 1), "protocol.attraction", "expected a string", "type-choice"),
    # missing required keys
    case(("name", DELETE), "name", "missing required", "missing-name"),
    case(("duration", DELETE), "duration", "missing required", "missing-duration"),
    case(("dt", DELETE), "dt", "missing required", "missing-dt"),
    case(("uavs", DELETE), "uavs", "missing required", "missing-uavs"),
    case(("uavs", []), "uavs", "at least 1", "empty-uavs"),
    case(("uavs.1.position", DELETE), "uavs.1.position", "missing required", "missing-position"),
    case(("formation", DELETE), "formation", "missing required table", "missing-formation"),
    case(("formation.offsets", DELETE), "formation.offsets", "missing required",
         "missing-offsets"),
    case(("topology", DELETE), "topology", "missing required table", "missing-topology"),
    case(("topology.edges", DELETE), "topology.edges", "missing required", "missing-edges"),
    case(("obstacles.0.center", DELETE), "obstacles.0.center", "missing required",
         "missing-obstacle-center"),
    case(("obstacles.0.radius", DELETE), "obstacles.0.radius", "missing required",
         "missing-obstacle-radius"),
    case(("target.position", DELETE), "target.position", "missing required", "missing-target"),
    case(("topology.switch", [{"edges": [[0, 1], [1, 2]]}]), "topology.switch.0.at",
         "missing required", "missing-switch-at"),
    case(("topology.switch", [{"at": 1.0}]), "topology.switch.0.edges", "missing required",
         "missing-switch-edges"),
    case(("protocol.v0", {"speed": 1.0}), "protocol.v0.period", "missing required",
         "missing-v0-period"),
    # non-finite numbers
    case(("duration", math.inf), "duration", "finite", "inf-duration"),
    case(("dt", math.nan), "dt", "finite", "nan-dt"),
    case(("protocol.k1", math.nan), "protocol.k1", "finite", "nan-gain"),
    case(("uavs.2.velocity", [math.inf, 0.0]), "uavs.2.velocity", "finite", "inf-velocity"),
    case(("obstacles.0.radius", math.inf), "obstacles.0.radius", "finite", "inf-radius"),
    case(("target.position", [math.nan, 0.0]), "target.position", "finite", "nan-target"),
    case(("jitter", 10**400), "jitter", "too large", "huge-int"),
    # out of range
    case(("duration", 0.0), "duration", "> 0", "duration-zero"),
    case(("duration", -1), "duration", "> 0", "duration-negative"),
    case(("duration", 0.001), "duration", "0 control steps", "duration-under-one-step"),
    case(("dt", 0), "dt", "> 0", "dt-zero"),
    case(("substeps", 0), "substeps", ">= 1", "substeps-zero"),
    case(("seed", -1), "seed", ">= 0", "seed-negative"),
    case(("jitter", -0.1), "jitter", ">= 0", "jitter-negative"),
    case(("uav.radius", 0.0), "uav.radius", "> 0", "radius-zero"),
    case(("uavs.1.radius", -1.0), "uavs.1.radius", "> 0", "radius-per-uav"),
    case(("uav.mass", 0), "uav.mass", "> 0", "mass-zero"),
    case(("uav.min_speed", -0.5), "uav.min_speed", ">= 0", "min-speed-negative"),
    case(("uav.max_speed", 0.0), "uav.max_speed", "> 0", "max-speed-zero"),
    case(("uav.min_speed", 20.0), "uav.min_speed", "max_speed (15) must be > min_speed",
         "min-speed-above-default-max"),
    case([("uav.min_speed", 5.0), ("uav.max_speed", 5.0)], "uav.max_speed",
         "must be > min_speed", "max-speed-equal-min"),
    case([("uavs.1.min_speed", 3.0), ("uavs.1.max_speed", 2.0)], "uavs.1.max_speed",
         "must be > min_speed", "max-speed-below-min-per-uav"),
    case(("uav.hover_speed", -1.0), "uav.hover_speed", ">= 0", "hover-negative"),
    case(("uav.max_accel", 0.0), "uav.max_accel", "> 0", "max-accel-zero"),
    case(("uav.max_turn_rate", 0.0), "uav.max_turn_rate", "> 0", "turn-rate-zero"),
    case(("formation.tolerance", 0.0), "formation.tolerance", "> 0", "formation-tolerance"),
    case(("target.tolerance", -1.0), "target.tolerance", "> 0", "target-tolerance"),
    case(("obstacles.0.radius", 0.0), "obstacles.0.radius", "> 0", "obstacle-radius"),
    *[case((f"protocol.{k}", -1.0), f"protocol.{k}", ">= 0", f"{k}-negative")
      for k in ("k1", "k2", "k3", "k4", "kv", "eta", "epsilon", "n", "k0", "k_escape", "kappa")],
    *[case((f"protocol.{k}", 0.0), f"protocol.{k}", "> 0", f"{k}-zero")
      for k in ("d_safe", "d0_min", "k_collision", "detection_range")],
    case(("protocol.v0", {"speed": -1.0, "period": 10.0}), "protocol.v0.speed", ">= 0",
         "v0-speed-negative"),
    case(("protocol.v0", {"speed": 1.0, "period": 0.0}), "protocol.v0.period", "> 0",
         "v0-period-zero"),
    case(("protocol.v0", [1.0, math.nan]), "protocol.v0", "finite", "v0-constant-nan"),
    case(("name", "bad name"), "name", "letters, digits", "name-space"),
    case(("name", "a/b"), "name", "letters, digits", "name-slash"),
    case(("name", "ok\n"), "name", "letters, digits", "name-trailing-newline"),
    case(("name", ""), "name", "letters, digits", "name-empty"),
    case(("protocol.attraction", "slot"), "protocol.attraction", "did you mean 'slots'?",
         "attraction-choice"),
    case(("protocol.gradients", "approx"), "protocol.gradients", "one of 'exact', 'printed'",
         "gradients-choice"),
    case(("formation.leader", 3), "formation.leader", "out of range", "leader-too-big"),
    case(("formation.leader", -1), "formation.leader", ">= 0", "leader-negative"),
    case(("metrics.settle_time", -1.0), "metrics.settle_time", ">= 0", "settle-negative"),
    case(("metrics.orbit_after", -1.0), "metrics.orbit_after", ">= 0", "orbit-negative"),
    # structure
    case(("formation.offsets", [[0, 0], [1, 1]]), "formation.offsets", "2 offsets for 3 UAVs",
         "offsets-too-few"),
    case(("formation.offsets", [[0, 0], [1, 1], [2, 2], [3, 3]]), "formation.offsets",
         "exactly one per UAV", "offsets-too-many"),
    case(("topology.edges", [[0, 1], [1, 2], [2, 0], [0, 3]]), "topology.edges.3",
         "index 3 out of range", "edge-out-of-range"),
    case(("topology.edges", [[0, 1], [-1, 2]]), "topology.edges.1", "index -1 out of range",
         "edge-negative"),
    case(("topology.edges", [[0, 1], [1, 2], [2, 2]]), "topology.edges.2", "self-loop",
         "edge-self-loop"),
    case(("topology.switch", [{"at": 10.0, "edges": [[0, 1], [1, 2]]}]), "topology.switch.0.at",
         "< duration", "switch-at-duration"),
    case(("topology.switch", [{"at": -1.0, "edges": [[0, 1], [1, 2]]}]), "topology.switch.0.at",
         ">= 0", "switch-at-negative"),
    case(("topology.switch", [{"at": 5.0, "edges": [[0, 1], [1, 2]]},
                              {"at": 5.0, "edges": [[0, 2], [1, 2]]}]),
         "topology.switch.1.at", "later than the previous", "switch-not-increasing"),
    case(("topology.switch", [{"at": 2.0, "edges": [[0, 1], [1, 2]]},
                              {"at": 1.0, "edges": [[0, 2], [1, 2]]}]),
         "topology.switch.1.at", "time order", "switch-decreasing"),
    case(("topology.switch", [{"at": 2.0, "edges": [[0, 5]]}]), "topology.switch.0.edges.0",
         "out of range", "switch-edge-out-of-range"),
    case(("uavs.1.position", [0.6, 0.0]), "uavs.1.position", "overlaps UAV 0", "uav-overlap"),
    case(("uavs.2.radius", 4.6), "uavs.2.position", "overlaps UAV 1", "uav-overlap-big-radius"),
    case(("uavs.0.position", [46.0, 50.0]), "uavs.0.position", "overlaps obstacle 0",
         "uav-in-obstacle-margin"),
    case(("uavs.2.position", [50.0, 50.0]), "uavs.2.position", "overlaps obstacle 0",
         "uav-at-obstacle-centre"),
    case(("target.position", [52.0, 49.0]), "target.position", "inside obstacle 0",
         "target-in-obstacle"),
    case(("topology.edges", [[0, 1]]), "topology.edges", "set allow_disconnected = true",
         "disconnected"),
    case(("topology.edges", []), "topology.edges", "3 components", "no-edges"),
    case([("topology.edges", [[0, 1]]),
          ("topology.switch", [{"at": 5.0, "edges": [[1, 0]]}])],
         "topology.edges", "not jointly connected", "switching-not-jointly-connected"),
]


@pytest.mark.parametrize("changes, path, word", REJECTIONS)
def test_rejection(base, changes, path, word):
    assert_problem(problems_of(mutated(base, changes)), path, word)


def test_base_is_valid(base):
    s = parse_scenario(base)
    assert s.n_uavs == 3 and s.n_steps == 1000
    assert s.topology.edges == ((0, 1), (1, 2))
    assert s.obstacles[0].radius == 5.0 and s.target.tolerance == 2.0
    assert s.source == "<dict>"


@pytest.mark.parametrize(
    "changes, check",
    [
        pytest.param([("dt", 1)], lambda s: s.dt == 1.0 and isinstance(s.dt, float), id="int-dt"),
        pytest.param([("protocol.n", 2.5)], lambda s: s.protocol.n == 2.5, id="float-n"),
        pytest.param([("protocol.k1", 7)], lambda s: s.protocol.k1 == 7.0, id="int-gain"),
        pytest.param([("substeps", "auto")], lambda s: s.resolved_substeps == 2, id="auto"),
        pytest.param([("topology.edges", [[0, 1], [1, 0], [0, 1], [1, 2]])],
                     lambda s: s.topology.edges == ((0, 1), (1, 2)), id="duplicate-edges-dedupe"),
        pytest.param([("topology.edges", [[0, 1]]), ("topology.allow_disconnected", True)],
                     lambda s: s.topology.allow_disconnected, id="disconnected-allowed"),
        pytest.param([("topology.edges", [[0, 1]]),
                      ("topology.switch", [{"at": 5.0, "edges": [[1, 2]]}])],
                     lambda s: s.topology.edges_at(6.0) == ((1, 2),), id="jointly-connected"),
        pytest.param([("uavs.1.position", [1.0, 0.0])], lambda s: True, id="touching-is-ok"),
        pytest.param([("uav.max_turn_rate", 28.6)],
                     lambda s: s.uavs[0].max_turn_rate == pytest.approx(math.radians(28.6)),
                     id="turn-rate-degrees"),
        pytest.param([("uav.radius", 0.2), ("uavs.1.radius", 1.0)],
                     lambda s: s.radii.tolist() == [0.2, 1.0, 0.2], id="per-uav-override"),
        pytest.param([("protocol.v0", {"speed": 10, "period": 100})],
                     lambda s: s.protocol.v0 == V0(speed=10.0, period=100.0), id="v0-rotating"),
        pytest.param([("protocol.v0", [1, 2])],
                     lambda s: s.protocol.v0 == V0(constant=(1.0, 2.0)), id="v0-constant"),
        pytest.param([("target", DELETE), ("obstacles", DELETE)],
                     lambda s: s.target is None and s.obstacles == (), id="optional-tables"),
        pytest.param([("uavs", [{"position": [0, 0]}]), ("formation.offsets", [[0, 0]]),
                      ("topology.edges", [])], lambda s: s.n_uavs == 1, id="single-uav"),
    ],
)
def test_accepted(base, changes, check):
    assert check(parse_scenario(mutated(base, changes)))


def test_all_problems_are_collected(base):
    data = mutated(base, [("dt", -1.0), ("protocol.k_rpe", 1), ("uavs.1.position", [0.1, 0]),
                          ("formation.offsets", [[0, 0]]), ("topology.edges.1", [1, 7])])
    problems = problems_of(data)
    for path in ("dt", "protocol.k_rpe", "uavs.1.position", "formation.offsets",
                 "topology.edges.1"):
        assert_problem(problems, path, "")


def test_error_renders_one_line_per_problem(base):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(mutated(base, [("dt", -1.0), ("protocol.k_rpe", 1)]), source="x.toml")
    err = info.value
    assert err.file == "x.toml"
    lines = str(err).splitlines()
    assert lines == [f"x.toml: {p.path}: {p.message}" for p in err.problems]
    assert "x.toml: dt: must be > 0, got -1" in lines
    assert "x.toml: protocol.k_rpe: unknown key (did you mean k_escape?)" in lines
    again = pickle.loads(pickle.dumps(err))
    assert again.problems == err.problems and str(again) == str(err)


def test_top_level_not_a_table():
    with pytest.raises(ScenarioError, match=r"\(file\): expected a table"):
        parse_scenario([1, 2])


def test_overlap_check_equals_brute_force(monkeypatch):
    monkeypatch.setattr(validate, "_MAX_LISTED", 10**6)
    rng = np.random.default_rng(1)
    n = 300
    pos = rng.uniform(0, 60, (n, 2))
    rad = rng.choice([0.2, 0.5, 2.0], n)
    data = {
        "name": "random", "duration": 1.0, "dt": 0.1,
        "uavs": [{"position": p.tolist(), "radius": float(r)}
                 for p, r in zip(pos, rad, strict=True)],
        "formation": {"offsets": [[0, 0]] * n},
        "topology": {"edges": [], "allow_disconnected": True},
    }
    expected = {
        (j, i) for j in range(n) for i in range(j)
        if math.dist(pos[i], pos[j]) < rad[i] + rad[j]
    }
    assert expected, "the random layout should contain overlaps"
    reported = {
        (int(p.path.split(".")[1]), int(p.message.split()[2]))
        for p in problems_of(data) if "overlaps UAV" in p.message
    }
    assert reported == expected


# ----------------------------------------------------------------------------- overrides
def test_override_changes_values(base):
    s = parse_scenario(base, overrides=[
        "dt=0.02", "protocol.k2=0", "uavs.0.position=[-5, 1]", "obstacles.0.radius=3",
        "name=other", "protocol.v0={speed = 10.0, period = 100.0}", "substeps=auto",
        "target.tolerance = 4",
    ])
    assert s.dt == 0.02 and s.n_steps == 500
    assert s.protocol.k2 == 0.0
    assert s.uavs[0].position == (-5.0, 1.0)
    assert s.obstacles[0].radius == 3.0
    assert s.name == "other"
    assert s.protocol.v0.rotating and s.protocol.v0.period == 100.0
    assert s.substeps == "auto" and s.target.tolerance == 4.0
    assert base["dt"] == 0.01 and base["uavs"][0]["position"] == [0.0, 0.0]  # input untouched


def test_override_creates_missing_tables(base):
    s = parse_scenario(base, overrides=["metrics.settle_time=50", "uav.max_turn_rate=90"])
    assert s.metrics.settle_time == 50.0
    assert s.uavs[2].max_turn_rate == pytest.approx(math.pi / 2)


@pytest.mark.parametrize(
    "override, path, word",
    [
        ("dt=-1", "dt", "must be > 0"),
        ("duration=abc", "duration", "expected a number"),
        ("protocol.k_rpe=1", "protocol.k_rpe", "unknown key (did you mean"),
        ("protokol.k1=1", "protokol", "did you mean protocol?"),
        ("uavs.1.position=[0.2, 0]", "uavs.1.position", "overlaps UAV 0"),
        ("uavs.7.position=[1, 2]", "uavs.7", "index 7 out of range"),
        ("uavs.first.position=[1, 2]", "uavs.first", "index it with a number"),
        ("dt.x=1", "dt.x", "not a table"),
        ("topology.edges=[[0, 1]]", "topology.edges", "not connected"),
        ("no-equals-sign", "(--set)", "KEY=VALUE"),
        ("=3", "(--set)", "KEY=VALUE"),
    ],
)
def test_override_rejected(base, override, path, word):
    problems = problems_of(base, overrides=[override])
    assert_problem(problems, path, word)
    assert_problem(problems, path, "--set")


# ----------------------------------------------------------------------------- limits
def counted(monkeypatch, module, name) -> list:
    """``module.name`` wrapped: the returned list gets one entry (the value) per call."""
    real, calls = getattr(module, name), []

    def wrapper(*args, **kwargs):
        value = real(*args, **kwargs)
        calls.append(value)
        return value

    monkeypatch.setattr(module, name, wrapper)
    return calls


def walk_calls(monkeypatch) -> dict:
    """The stages after the size checks, counted: the bounds scan, the key walk, the checks
    across keys."""
    from testbed.spec import bounds, scenario as scenario_mod

    return {"bounds": counted(monkeypatch, bounds, "check_values"),
            "walk": counted(monkeypatch, scenario_mod, "_TOP"),
            "assemble": counted(monkeypatch, scenario_mod, "_assemble")}


def test_million_uavs_rejected_before_they_are_walked(base, monkeypatch):
    n = 1_000_000
    data = mutated(base, [("uavs", [{"position": [0.0, 0.0]}] * n),
                          ("formation.offsets", [[0.0, 0.0]] * n)])
    calls = walk_calls(monkeypatch)
    problems = problems_of(data)
    assert {k: len(v) for k, v in calls.items()} == {"bounds": 0, "walk": 0, "assemble": 0}
    assert_problem(problems, "uavs", "--max-uavs N")
    assert_problem(problems, "formation.offsets", "limit of 20000")
    parse_scenario(base)  # control: a file within the limits is walked and assembled
    assert {k: len(v) for k, v in calls.items()} == {"bounds": 1, "walk": 1, "assemble": 1}


@pytest.mark.parametrize("key, value", [("duration", 1e12), ("dt", 1e-12), ("duration", 1e308)])
def test_absurd_step_counts_rejected_without_building_the_scenario(base, key, value,
                                                                   monkeypatch):
    built = counted(monkeypatch, validate, "Scenario")
    problems = problems_of(mutated(base, [(key, value)]))
    assert built == []  # nothing sized by the step count was made
    assert_problem(problems, "duration", "--max-steps N")
    parse_scenario(base)  # control: a run of a sane length is built
    assert len(built) == 1


def test_limits_are_configurable(base):
    assert_problem(problems_of(base, limits=Limits(max_uavs=2)), "uavs", "--max-uavs")
    assert_problem(problems_of(base, limits=Limits(max_obstacles=0)), "obstacles",
                   "--max-obstacles N")
    assert_problem(problems_of(base, limits=Limits(max_steps=999)), "duration", "limit of 999")
    assert_problem(problems_of(base, limits=Limits(max_agent_steps=2999)), "(file)",
                   "--max-agent-steps N")
    parse_scenario(base, limits=Limits(max_agent_steps=3000))  # 3 UAVs x 1000 steps x 1
    tiny = mutated(base, [("substeps", "auto"), ("uav.radius", 1e-300)])
    assert_problem(problems_of(tiny), "(file)", "agent-steps")
    big = mutated(base, [("duration", 1e6)])
    assert parse_scenario(big, limits=Limits(max_steps=10**9)).n_steps == 10**8


def test_many_uavs_validate_with_neighbour_queries_linear_in_n(base, monkeypatch):
    n = 20_000
    data = mutated(base, [
        ("uavs", [{"position": [3.0 * (i % 150), 3.0 * (i // 150)]} for i in range(n)]),
        ("formation.offsets", [[0.0, 0.0]] * n),
        ("topology.edges", [[i, i + 1] for i in range(n - 1)]),
        ("obstacles", [{"center": [-50.0, -50.0], "radius": 5.0}] * 1000),
        ("target", DELETE),
    ])
    queries = counted(monkeypatch, validate, "_flat_neighbours")
    assert parse_scenario(data).n_uavs == n
    data["uavs"][n - 1] = {"position": [3.0 * ((n - 2) % 150) + 0.1, 3.0 * ((n - 2) // 150)]}
    assert_problem(problems_of(data), f"uavs.{n - 1}.position", f"overlaps UAV {n - 2}")
    # the k-d trees' candidate pairs (the UAVs' and the obstacles', both validations): each
    # UAV meets itself and hardly another (3 m apart), not the n^2 = 4e8 of all pairs
    assert len(queries) == 4 and None not in queries
    assert sum(len(rows) for rows, _ in queries) < 2 * 2 * n


def test_crowded_uavs_listed_briefly(base, monkeypatch):
    n = 20_000
    data = mutated(base, [("uavs", [{"position": [0.0, 0.0]}] * n),
                          ("formation.offsets", [[0.0, 0.0]] * n),
                          ("topology.edges", [[i, i + 1] for i in range(n - 1)]),
                          ("obstacles", [{"center": [0.0, 0.0], "radius": 5.0}] * 50),
                          ("target", DELETE)])
    queries = counted(monkeypatch, validate, "_flat_neighbours")
    problems = problems_of(data)
    # the UAV pairs, n^2 = 4e8 candidates, are over the budget: counted, never listed (the
    # short path); no check lists more candidates than the budget
    assert len(queries) == 2 and queries[0] is None
    assert all(q is None or len(q[0]) <= validate._MAX_CANDIDATES for q in queries)
    assert len(problems) < 50
    assert_problem(problems, "uavs.1.position", "overlaps UAV 0")
    assert_problem(problems, "uavs", "more overlapping UAV pairs")
    assert_problem(problems, "uavs", "more UAV-obstacle overlaps")


# ----------------------------------------------------------------------------- files
GOOD_TOML = """\
name = "tri"
duration = 10.0
dt = 0.01

[uav]
max_turn_rate = 28.6

[[uavs]]
position = [0.0, 0.0]
[[uavs]]
position = [5.0, 0.0]
[[uavs]]
position = [10.0, 0.0]

[formation]
offsets = [[0.0, 0.0], [5.0, -5.0], [5.0, 5.0]]

[topology]
edges = [[0, 1], [1, 2]]
"""


def test_load_good_file(tmp_path):
    f = tmp_path / "tri.toml"
    f.write_text(GOOD_TOML)
    s = load_scenario(f)
    assert s.source == str(f) and s.n_uavs == 3
    assert s.uavs[1].max_turn_rate == pytest.approx(math.radians(28.6))
    assert load_scenario(str(f), overrides=["dt=0.1"]).n_steps == 100


def test_load_accepts_utf8_bom(tmp_path):
    f = tmp_path / "bom.toml"
    f.write_bytes(b"\xef\xbb\xbf" + GOOD_TOML.encode())
    assert load_scenario(f).name == "tri"


@pytest.mark.parametrize(
    "content, word",
    [
        pytest.param(b"", "empty", id="empty"),
        pytest.param(b"  \n\n", "empty", id="whitespace-only"),
        pytest.param(b"name = 'x'\n\x00\x01\x02", "NUL byte at offset 11", id="binary"),
        pytest.param(b"name = 'caf\xe9'\n", "offset 11", id="latin-1"),
        pytest.param(b"a = 1\nb = \xff\n", "line 2", id="bad-byte-line"),
        pytest.param(b"name = 'x'\nduration = 10.0\ndt = = 1\n", "line 3", id="syntax-error"),
        pytest.param(b"name = 'x'\nname = 'y'\n", "line 2", id="duplicate-key"),
        pytest.param(b"name = 'x'\nuavs = [", "end of file", id="unterminated"),
        pytest.param(b"a = " + b"[" * 5000 + b"]" * 5000, "", id="deep-nesting"),
    ],
)
def test_load_rejects_bad_files(tmp_path, content, word):
    f = tmp_path / "bad.toml"
    f.write_bytes(content)
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    assert info.value.file == str(f)
    assert_problem(info.value.problems, "(file)", word)


def test_load_syntax_error_message(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('name = "x"\n\n[uav\nradius = 1\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    assert str(info.value).startswith(f"{f}: (file): TOML syntax error at line 3, column")


def test_load_reports_nan_and_inf_from_toml(tmp_path):
    f = tmp_path / "nan.toml"
    f.write_text(GOOD_TOML.replace("dt = 0.01", "dt = nan").replace(
        "max_turn_rate = 28.6", "max_turn_rate = inf"))
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    assert_problem(info.value.problems, "dt", "finite")
    assert_problem(info.value.problems, "uav.max_turn_rate", "finite")


def test_load_missing_path_and_directory(tmp_path):
    with pytest.raises(ScenarioError) as info:
        load_scenario(tmp_path / "nope.toml")
    assert_problem(info.value.problems, "(file)", "no such file")
    with pytest.raises(ScenarioError) as info:
        load_scenario(tmp_path)
    assert_problem(info.value.problems, "(file)", "directory")


# ----------------------------------------------------------------------------- round trip
def rich(base):
    return mutated(base, [
        ("description", "everything set"),
        ("substeps", 4), ("seed", 7), ("jitter", 0.01),
        ("uav.max_turn_rate", 28.6), ("uav.max_accel", 20.0), ("uav.hover_speed", 0.0),
        ("uavs.1.radius", 0.3), ("uavs.1.max_turn_rate", 45.0), ("uavs.2.velocity", [5.0, 1.0]),
        ("uavs.2.min_speed", 1.0),
        ("formation.leader", 1), ("formation.tolerance", 0.25),
        ("topology.switch", [{"at": 2.0, "edges": [[0, 2], [2, 1]]},
                             {"at": 7.5, "edges": [[1, 0], [2, 0]]}]),
        ("target.tolerance", 3.0),
        ("obstacles", [{"center": [50.0, 50.0], "radius": 5.0},
                       {"center": [-30.0, 20.0], "radius": 2.5}]),
        ("protocol", {"k1": 7.5, "n": 1.5, "detection_range": 12.0, "attraction": "leader",
                      "gradients": "printed", "escape": True, "right_hand_rule": True,
                      "d0_clamp": False, "v0": {"speed": 10.0, "period": 100.0},
                      "k_escape": 2.0, "kappa": 0.5}),
        ("metrics", {"settle_time": 5.0}),
    ])


def _file_types_only(value):
    if isinstance(value, dict):
        return all(isinstance(k, str) and _file_types_only(v) for k, v in value.items())
    if isinstance(value, list):
        return all(_file_types_only(v) for v in value)
    return isinstance(value, (str, int, float, bool))


def links(base):
    """rich, with every [comms] and [sensing] key and a proximity topology."""
    return mutated(rich(base), [
        ("topology", {"proximity": True, "disconnected_fraction": 0.25}),
        ("comms", {"delay": {"min": 0.05, "max": 0.2}, "rate": 25.0, "range": 80.0,
                   "drop": {"good_to_bad": 0.02, "bad_to_good": 0.4, "loss_good": 0.01}}),
        ("sensing", {"range": 30.0, "noise": 0.2}),
    ])


@pytest.mark.parametrize("make", [lambda b: b, rich, links], ids=["base", "rich", "links"])
def test_to_dict_round_trip(base, make):
    s = parse_scenario(make(base))
    d = s.to_dict()
    assert _file_types_only(d), "to_dict must hold only TOML types (no None, no tuples)"
    assert parse_scenario(d) == s
    assert pickle.loads(pickle.dumps(s)) == s


def test_to_dict_uses_file_units(base):
    d = parse_scenario(rich(base)).to_dict()
    assert [u["max_turn_rate"] for u in d["uavs"]] == [28.6, 45.0, 28.6]  # UAV 1 differs
    assert d["uav"]["max_accel"] == 20.0  # shared values go to [uav]
    assert d["protocol"]["v0"] == {"speed": 10.0, "period": 100.0}
    assert d["topology"]["switch"][1]["at"] == 7.5


def test_to_dict_round_trip_keeps_source(tmp_path):
    f = tmp_path / "tri.toml"
    f.write_text(GOOD_TOML)
    s = load_scenario(f)
    assert parse_scenario(s.to_dict(), source=s.source) == s


def test_turn_rate_round_trip_is_exact(base):
    rng = np.random.default_rng(2)
    for deg in rng.uniform(0.1, 1000.0, 300):
        s = parse_scenario(mutated(base, [("uav.max_turn_rate", float(deg))]))
        assert parse_scenario(s.to_dict()) == s


def test_scenario_built_in_code_round_trips(base):
    s = parse_scenario(base)
    changed = Scenario(**{**s.__dict__, "name": "copy"})
    assert parse_scenario(changed.to_dict()).name == "copy"


def test_a_scenario_repr_gives_units_and_the_turn_rate_as_the_file_has_it(base):
    import re

    data = mutated(base, [("uav.max_turn_rate", 28.65)])
    u = parse_scenario(data).uavs[0]
    assert u.max_turn_rate == pytest.approx(math.radians(28.65))  # held in rad/s
    text = repr(parse_scenario(data))
    rate = re.search(r"max_turn_rate=([0-9.e+-]+) rad/s \(([0-9.e+-]+) deg/s in the file\)",
                     text)
    assert rate, text[:400]
    assert float(rate.group(1)) == u.max_turn_rate and float(rate.group(2)) == 28.65
    assert "max_speed=15.0 m/s" in text and "radius=0.5 m" in text
    # control: without a turn limit (the base sets none), no unit on the None
    assert "max_turn_rate=None," in repr(parse_scenario(base))
