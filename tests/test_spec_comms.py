"""The [comms] and [sensing] tables and topology = "proximity" in scenario files: every
form parses to its values, every bad value is one line naming its field (exit 2 from
``testbed validate``), the forms round-trip through ``to_dict``, dotted overrides and
study keys create the tables, and scenarios without them write the dict they always did."""

import copy
import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import tomli_w

from testbed.spec.bundled import bundled_scenarios, resolve_scenario
from testbed.spec.model import Comms, Drop, Scenario, Sensing, Topology
from testbed.spec.plausibility import scenario_warnings
from testbed.spec.scenario import ScenarioError, load_scenario, parse_scenario
from testbed.spec.study import parse_study
from testbed.spec.validate import MAX_PROXIMITY_UAVS

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def base():
    """3 UAVs 5 m apart on a line, a path graph."""
    return {
        "name": "tri", "duration": 10.0, "dt": 0.01,
        "uavs": [{"position": [0.0, 0.0]}, {"position": [5.0, 0.0]}, {"position": [10.0, 0.0]}],
        "formation": {"offsets": [[0.0, 0.0], [5.0, -5.0], [5.0, 5.0]]},
        "topology": {"edges": [[0, 1], [1, 2]]},
    }


def with_(data, **tables):
    out = copy.deepcopy(data)
    out.update(copy.deepcopy(tables))
    return out


def problems_of(data, **kwargs):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, **kwargs)
    return info.value.problems


# ----------------------------------------------------------------------------- good forms
GOOD_COMMS = [
    pytest.param({"delay": 0.2, "drop": 0.1, "rate": 20.0, "range": 150.0},
                 Comms(delay_min=0.2, delay_max=0.2, drop=Drop(p=0.1), rate=20.0, range=150.0),
                 id="brief-example"),
    pytest.param({"delay": 1}, Comms(delay_min=1.0, delay_max=1.0), id="integer-delay"),
    pytest.param({"delay": {"min": 0.1, "max": 0.4}}, Comms(delay_min=0.1, delay_max=0.4),
                 id="delay-range"),
    pytest.param({"delay": {"min": 0.3, "max": 0.3}}, Comms(delay_min=0.3, delay_max=0.3),
                 id="delay-range-equal"),
    pytest.param({"drop": {"good_to_bad": 0.05, "bad_to_good": 0.3}},
                 Comms(drop=Drop(model="gilbert", good_to_bad=0.05, bad_to_good=0.3,
                                 loss_good=0.0, loss_bad=1.0)), id="gilbert-defaults"),
    pytest.param({"drop": {"model": "gilbert", "good_to_bad": 0.0, "bad_to_good": 0.5,
                           "loss_good": 0.01, "loss_bad": 0.7}},
                 Comms(drop=Drop(model="gilbert", good_to_bad=0.0, bad_to_good=0.5,
                                 loss_good=0.01, loss_bad=0.7)), id="gilbert-full"),
    pytest.param({"drop": {"model": "distance", "half_loss_range": 120.0}},
                 Comms(drop=Drop(model="distance", half_loss_range=120.0)), id="distance"),
    pytest.param({"drop": {"half_loss_range": 80}},
                 Comms(drop=Drop(model="distance", half_loss_range=80.0)),
                 id="distance-model-from-keys"),
    pytest.param({"drop": {"model": "bernoulli", "p": 0.25}}, Comms(drop=Drop(p=0.25)),
                 id="bernoulli-table"),
    pytest.param({"drop": 1}, Comms(drop=Drop(p=1.0)), id="drop-all"),
    pytest.param({"rate": math.inf, "range": math.inf}, Comms(), id="inf-explicit"),
    pytest.param({}, Comms(), id="empty-table"),
]


@pytest.mark.parametrize("table, expected", GOOD_COMMS)
def test_comms_forms_parse_to_their_values(base, table, expected):
    s = parse_scenario(with_(base, comms=table))
    assert s.comms == expected
    assert s.sensing is None


def test_a_perfect_comms_table_is_kept_and_says_so(base):
    s = parse_scenario(with_(base, comms={"delay": 0, "drop": 0, "rate": math.inf,
                                          "range": math.inf}))
    assert s.comms is not None and s.comms.perfect
    # controls: each imperfection alone makes it imperfect
    for table in ({"delay": 0.01}, {"drop": 0.01}, {"rate": 100.0}, {"range": 1e4},
                  {"drop": {"model": "distance", "half_loss_range": 1e4}}):
        assert not parse_scenario(with_(base, comms=table)).comms.perfect, table
    assert parse_scenario(base).comms is None  # no table: None, as before


@pytest.mark.parametrize("table, expected", [
    ({"range": 40.0, "noise": 0.5}, Sensing(range=40.0, noise=0.5)),
    ({"range": 12}, Sensing(range=12.0)),
    ({"noise": 0}, Sensing()),
    ({"range": math.inf}, Sensing()),
    ({}, Sensing()),
])
def test_sensing_forms_parse_to_their_values(base, table, expected):
    s = parse_scenario(with_(base, sensing=table))
    assert s.sensing == expected and s.comms is None


def test_proximity_string_and_table_forms_are_the_same_topology(base):
    a = parse_scenario(with_(base, topology="proximity", comms={"range": 50.0}))
    b = parse_scenario(with_(base, topology={"proximity": True}, comms={"range": 50.0}))
    assert a == b
    assert a.topology == Topology(edges=(), proximity=True, allow_disconnected=True)
    c = parse_scenario(with_(base, topology={"proximity": True, "disconnected_fraction": 0.2,
                                             "allow_disconnected": True},
                             comms={"range": 50.0}))
    assert c.topology.proximity and c.topology.disconnected_fraction == 0.2
    # control: proximity = false is an ordinary edge table
    d = parse_scenario(with_(base, topology={"proximity": False, "edges": [[0, 1], [1, 2]]}))
    assert not d.topology.proximity and d.topology.edges == ((0, 1), (1, 2))


LINKS_TOML = """
name = "links"
duration = 10.0
dt = 0.01
topology = "proximity"
[[uavs]]
position = [0.0, 0.0]
[[uavs]]
position = [5.0, 0.0]
[formation]
offsets = [[0.0, 0.0], [5.0, 0.0]]
[comms]
delay = { min = 0.1, max = 0.4 }
drop = { good_to_bad = 0.1, bad_to_good = 0.5, loss_bad = 0.9 }
rate = 20.0
range = 150.0
[sensing]
range = 40.0
noise = 0.5
"""


def test_a_file_with_every_table_loads(tmp_path):
    f = tmp_path / "links.toml"
    f.write_text(LINKS_TOML)
    s = load_scenario(f)
    assert s.topology.proximity and s.comms.range == 150.0 and s.comms.rate == 20.0
    assert (s.comms.delay_min, s.comms.delay_max) == (0.1, 0.4)
    assert s.comms.drop == Drop(model="gilbert", good_to_bad=0.1, bad_to_good=0.5,
                                loss_bad=0.9)
    assert s.sensing == Sensing(range=40.0, noise=0.5)
    # the same file written back by tomli_w loads to the same scenario
    g = tmp_path / "again.toml"
    g.write_text(tomli_w.dumps(s.to_dict()))
    assert load_scenario(g) == Scenario(**{**s.__dict__, "source": str(g)})


# ----------------------------------------------------------------------------- bad input
def cfg(tables, path, word, id):
    return pytest.param(tables, path, word, id=id)


BAD = [
    cfg({"comms": {"dealy": 0.1}}, "comms.dealy", "did you mean delay?", "unknown-comms"),
    cfg({"sensing": {"nosie": 0.1}}, "sensing.nosie", "did you mean noise?", "unknown-sensing"),
    cfg({"comms": {"delay": {"min": 0.1, "max": 0.2, "mx": 0.2}}}, "comms.delay.mx", "did you mean max?",
        "unknown-delay-key"),
    cfg({"comms": {"drop": {"good_to_bad": 0.1, "good_to_bda": 0.1, "bad_to_good": 0.1}}},
        "comms.drop.good_to_bda", "did you mean good_to_bad?", "unknown-drop-key"),
    cfg({"comms": {"delay": -0.1}}, "comms.delay", "must be >= 0", "delay-negative"),
    cfg({"comms": {"delay": 61.0}}, "comms.delay", "must be <= 60", "delay-over-60"),
    cfg({"comms": {"delay": math.inf}}, "comms.delay", "finite", "delay-inf"),
    cfg({"comms": {"delay": "0.1"}}, "comms.delay", "expected a number", "delay-string"),
    cfg({"comms": {"delay": {"min": 0.5, "max": 0.4}}}, "comms.delay.min", "must be <= max",
        "delay-min-over-max"),
    cfg({"comms": {"delay": {"min": -0.1, "max": 0.4}}}, "comms.delay.min", "must be >= 0",
        "delay-min-negative"),
    cfg({"comms": {"delay": {"min": 0.1, "max": 90}}}, "comms.delay.max", "must be <= 60",
        "delay-max-over-60"),
    cfg({"comms": {"delay": {"min": 0.1}}}, "comms.delay.max", "missing required",
        "delay-max-missing"),
    cfg({"comms": {"drop": 1.5}}, "comms.drop", "must be <= 1", "drop-over-1"),
    cfg({"comms": {"drop": -0.5}}, "comms.drop", "must be >= 0", "drop-negative"),
    cfg({"comms": {"drop": True}}, "comms.drop", "expected a number", "drop-boolean"),
    cfg({"comms": {"drop": {"good_to_bad": 1.2, "bad_to_good": 0.1}}},
        "comms.drop.good_to_bad", "must be <= 1", "gilbert-over-1"),
    cfg({"comms": {"drop": {"good_to_bad": 0.1, "bad_to_good": 0.1, "loss_bad": -1}}},
        "comms.drop.loss_bad", "must be >= 0", "gilbert-loss-negative"),
    cfg({"comms": {"drop": {"good_to_bad": 0.0, "bad_to_good": 0.0}}},
        "comms.drop.bad_to_good", "> 0", "gilbert-stuck"),
    cfg({"comms": {"drop": {"good_to_bad": 0.1}}}, "comms.drop.bad_to_good",
        "missing required key for model 'gilbert'", "gilbert-missing"),
    cfg({"comms": {"drop": {"model": "distance"}}}, "comms.drop.half_loss_range",
        "missing required key for model 'distance'", "distance-missing"),
    cfg({"comms": {"drop": {"model": "distance", "half_loss_range": 0.0}}},
        "comms.drop.half_loss_range", "must be > 0", "distance-zero"),
    cfg({"comms": {"drop": {"model": "distance", "half_loss_range": 100.0, "loss_bad": 1.0}}},
        "comms.drop.loss_bad", "does not apply to model 'distance'", "distance-foreign-key"),
    cfg({"comms": {"drop": {"model": "distnace", "half_loss_range": 100.0}}},
        "comms.drop.model", "did you mean 'distance'", "model-misspelt"),
    cfg({"comms": {"rate": 0.0}}, "comms.rate", "must be > 0", "rate-zero"),
    cfg({"comms": {"rate": -math.inf}}, "comms.rate", "finite", "rate-minus-inf"),
    cfg({"comms": {"rate": math.nan}}, "comms.rate", "finite", "rate-nan"),
    cfg({"comms": {"range": -1.0}}, "comms.range", "must be > 0", "range-negative"),
    cfg({"comms": 3}, "comms", "expected a table", "comms-not-a-table"),
    cfg({"sensing": {"range": 0.0}}, "sensing.range", "must be > 0", "sensing-range-zero"),
    cfg({"sensing": {"noise": -0.1}}, "sensing.noise", "must be >= 0", "noise-negative"),
    cfg({"sensing": {"noise": math.inf}}, "sensing.noise", "finite", "noise-inf"),
    cfg({"topology": "proximty", "comms": {"range": 50.0}}, "topology",
        "did you mean 'proximity'", "proximity-misspelt"),
    cfg({"topology": 7}, "topology", "expected a [topology] table", "topology-number"),
    cfg({"topology": "proximity"}, "comms.range", "needs a finite comms.range",
        "proximity-without-comms"),
    cfg({"topology": "proximity", "comms": {"delay": 0.1}}, "comms.range",
        "needs a finite comms.range", "proximity-without-range"),
    cfg({"topology": "proximity", "comms": {"range": math.inf}}, "comms.range",
        "needs a finite comms.range", "proximity-inf-range"),
    cfg({"topology": {"proximity": True, "edges": [[0, 1]]}, "comms": {"range": 50.0}},
        "topology.edges", "does not apply to a proximity topology", "proximity-with-edges"),
    cfg({"topology": {"proximity": True, "switch": [{"at": 1.0, "edges": [[0, 1]]}]},
         "comms": {"range": 50.0}},
        "topology.switch", "does not apply to a proximity topology", "proximity-with-switch"),
    cfg({"topology": {"proximity": True, "allow_disconnected": False},
         "comms": {"range": 50.0}},
        "topology.allow_disconnected", "must be true", "proximity-connected-demanded"),
    cfg({"topology": {"proximity": True, "prximity": 1}, "comms": {"range": 50.0}},
        "topology.prximity", "did you mean proximity?", "topology-key-misspelt"),
    cfg({"topology": {}}, "topology.edges", "missing required key", "no-edges-no-proximity"),
    cfg({"topology": "proximity", "comms": {"range": 50.0},
         "events": [{"at": 1.0, "kind": "link_down", "edge": [0, 1]}]},
        "events.0.kind", "does not apply to a proximity topology", "proximity-link-event"),
]


@pytest.mark.parametrize("tables, path, word", BAD)
def test_each_bad_value_is_one_problem_naming_its_field(base, tables, path, word):
    problems = problems_of(with_(base, **tables))
    assert len(problems) == 1, "\n".join(map(str, problems))
    assert problems[0].path == path, str(problems[0])
    assert word.lower() in problems[0].message.lower(), str(problems[0])
    assert "\n" not in problems[0].message


def test_proximity_is_bounded_in_size(base):
    def swarm(n):
        side = math.ceil(math.sqrt(n))
        pos = [[3.0 * (k % side), 3.0 * (k // side)] for k in range(n)]
        return with_(base, uavs=[{"position": p} for p in pos],
                     formation={"offsets": pos}, topology="proximity",
                     comms={"range": 10.0})

    problems = problems_of(swarm(MAX_PROXIMITY_UAVS + 1))
    assert [p.path for p in problems] == ["topology"]
    assert f"exceed the limit of {MAX_PROXIMITY_UAVS}" in problems[0].message
    # control: at the limit it is accepted
    assert parse_scenario(swarm(MAX_PROXIMITY_UAVS)).n_uavs == MAX_PROXIMITY_UAVS


def test_proximity_is_not_refused_for_a_graph_disconnected_at_t0(base):
    far = with_(base, uavs=[{"position": [0.0, 0.0]}, {"position": [5.0, 0.0]},
                            {"position": [60.0, 0.0]}])
    s = parse_scenario(with_(far, topology="proximity", comms={"range": 10.0}))
    warned = [w for w in scenario_warnings(s) if w.startswith('topology = "proximity"')]
    assert len(warned) == 1 and "2 components" in warned[0] and "UAV 2" in warned[0]
    # control: the same positions, range covering them: no warning
    near = parse_scenario(with_(far, topology="proximity", comms={"range": 60.0}))
    assert not [w for w in scenario_warnings(near) if "proximity" in w]
    # control: the same disconnection as listed edges is refused
    problems = problems_of(with_(far, topology={"edges": [[0, 1]]}))
    assert [p.path for p in problems] == ["topology.edges"]
    assert "not connected" in problems[0].message


def _validate(tmp_path, name, extra, command=("validate",)):
    text = (ROOT / "scenarios" / "case2.toml").read_text() + extra
    f = tmp_path / name
    f.write_text(text)
    return f, subprocess.run([sys.executable, "-m", "testbed", *command, str(f)],
                             capture_output=True, text=True, cwd=ROOT, timeout=120)


@pytest.mark.parametrize("extra, field", [
    ("\n[comms]\ndelay = 70.0\n", "comms.delay"),
    ("\n[comms]\ndrop = { good_to_bad = 0.0, bad_to_good = 0.0 }\n", "comms.drop.bad_to_good"),
    ("\n[sensing]\nnosie = 0.5\n", "sensing.nosie"),
])
def test_validate_refuses_bad_tables_with_one_line_and_exit_2(tmp_path, extra, field):
    f, proc = _validate(tmp_path, "bad.toml", extra)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{f}: {field}: "), proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout


def test_run_refuses_a_bad_table_before_flying(tmp_path):
    f, proc = _validate(tmp_path, "bad.toml", "\n[sensing]\nnoise = -1.0\n",
                        ("run", "--no-record", "--quiet", "--out", str(tmp_path / "out")))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [f"{f}: sensing.noise: must be >= 0, got -1"]
    assert not (tmp_path / "out").exists()


def test_validate_accepts_a_good_comms_table(tmp_path):
    """The control of the case above: the same file with good values validates."""
    _, proc = _validate(tmp_path, "good.toml", "\n[comms]\ndelay = 0.2\ndrop = 0.1\n"
                        "[sensing]\nrange = 40.0\n")
    assert proc.returncode == 0, proc.stderr


# ----------------------------------------------------------------------------- round trips
ROUND_TRIPS = [pytest.param({"comms": p.values[0]}, id=p.id) for p in GOOD_COMMS] + [
    pytest.param({"sensing": {"range": 40.0, "noise": 0.5}}, id="sensing"),
    pytest.param({"sensing": {}}, id="sensing-empty"),
    pytest.param({"topology": "proximity", "comms": {"range": 50.0, "delay": 0.1}},
                 id="proximity"),
    pytest.param({"topology": {"proximity": True, "disconnected_fraction": 0.1,
                               "window": 2.0}, "comms": {"range": 50.0}},
                 id="proximity-table"),
]


@pytest.mark.parametrize("tables", ROUND_TRIPS)
def test_to_dict_round_trips(base, tables):
    s = parse_scenario(with_(base, **tables))
    d = s.to_dict()
    assert parse_scenario(d) == s
    json.dumps(d, allow_nan=False)  # no inf written (defaults are left out): scenario.json
    assert parse_scenario(tomllib.loads(tomli_w.dumps(d))) == s  # and as TOML text


def test_to_dict_writes_the_forms_a_user_writes(base):
    d = parse_scenario(with_(base, topology="proximity",
                             comms={"range": 50.0, "delay": {"min": 0.1, "max": 0.4},
                                    "drop": 0.2}, sensing={"noise": 0.5})).to_dict()
    assert d["topology"] == "proximity"
    assert d["comms"] == {"delay": {"min": 0.1, "max": 0.4}, "drop": 0.2, "range": 50.0}
    assert d["sensing"] == {"noise": 0.5}


def test_scenarios_without_the_tables_write_no_new_keys(base):
    for data in [base] + [tomllib.loads(f.read_text()) for f in bundled_scenarios()]:
        d = parse_scenario(data).to_dict()
        assert "comms" not in d and "sensing" not in d
        assert isinstance(d["topology"], dict) and "proximity" not in d["topology"]
        assert list(d["topology"])[:2] == ["edges", "allow_disconnected"]
    # control: the tables, once given, are written
    d = parse_scenario(with_(base, comms={}, sensing={})).to_dict()
    assert d["comms"] == {} and d["sensing"] == {}


# ----------------------------------------------------------------------------- overrides
def test_dotted_overrides_create_the_tables():
    """--set on a bundled scenario that has no [comms] or [sensing] (load_scenario is what
    the CLI's --set calls)."""
    s = load_scenario("case2", overrides=["comms.delay=0.5", "comms.drop=0.1",
                                          "sensing.range=40"])
    assert s.comms == Comms(delay_min=0.5, delay_max=0.5, drop=Drop(p=0.1))
    assert s.sensing == Sensing(range=40.0)
    s = load_scenario("case2", overrides=["comms.delay={min = 0.1, max = 0.2}",
                                          "comms.drop.good_to_bad=0.1",
                                          "comms.drop.bad_to_good=0.4"])
    assert (s.comms.delay_min, s.comms.delay_max) == (0.1, 0.2)
    assert s.comms.drop.model == "gilbert" and s.comms.drop.bad_to_good == 0.4
    s = load_scenario("case2", overrides=["topology=proximity", "comms.range=150"])
    assert s.topology.proximity and s.topology.edges == () and s.comms.range == 150.0
    # control: without the overrides, none of it
    plain = load_scenario("case2")
    assert plain.comms is None and plain.sensing is None and not plain.topology.proximity


def test_a_bad_override_names_its_field_and_the_set():
    with pytest.raises(ScenarioError) as info:
        load_scenario("case2", overrides=["comms.delay=-1"])
    assert len(info.value.problems) == 1
    p = info.value.problems[0]
    assert p.path == "comms.delay" and "(from --set comms.delay=-1)" in p.message
    with pytest.raises(ScenarioError) as info:
        load_scenario("case2", overrides=["topology=proximity"])
    assert [p.path for p in info.value.problems] == ["comms.range"]


def test_study_keys_on_a_scenario_without_the_tables():
    study = parse_study({"scenario": "case2", "seeds": [0],
                         "set": {"duration": 20.0},
                         "grid": {"comms.delay": [0.0, 0.5], "comms.drop": [0.0, 0.2],
                                  "sensing.range": [40.0, math.inf]},
                         "random": {"sensing.noise": {"uniform": [0.0, 0.3]}}},
                        resolve=resolve_scenario)
    runs = study.runs()
    assert len(runs) == 8
    seen = {(r.scenario.comms.delay_max, r.scenario.comms.drop.p, r.scenario.sensing.range)
            for r in runs}
    assert seen == {(d, p, rng) for d in (0.0, 0.5) for p in (0.0, 0.2)
                    for rng in (40.0, math.inf)}
    noise = {r.scenario.sensing.noise for r in runs}
    assert len(noise) == 1 and 0.0 <= noise.pop() <= 0.3  # one seed: one draw
    assert runs[0].scenario.comms.perfect  # delay 0, drop 0 sets a perfect table
    # control: a bad grid value names the grid key
    bad = parse_study({"scenario": "case2", "seeds": [0], "grid": {"comms.delay": [90.0]}},
                      resolve=resolve_scenario)
    with pytest.raises(ScenarioError) as info:
        bad.runs()
    assert info.value.problems[0].path == "grid.comms.delay"
    assert "must be <= 60" in info.value.problems[0].message


# ----------------------------------------------------------------------------- warnings
def test_plausibility_warns_about_long_delays_and_short_sensing(base):
    s = parse_scenario(with_(base, comms={"delay": 2.0}, sensing={"range": 1.0}))
    w = scenario_warnings(s)
    assert any(x.startswith("comms.delay = 2 s is longer than a tenth") for x in w), w
    assert any(x.startswith("sensing.range = 1 m is below protocol.d0_min") for x in w), w
    # controls: a short delay and a long range raise none of them
    ok = parse_scenario(with_(base, comms={"delay": 0.5}, sensing={"range": 50.0}))
    assert not [x for x in scenario_warnings(ok) if x.startswith(("comms.", "sensing."))]
