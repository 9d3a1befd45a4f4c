"""The controller contract: controllers and safety filters written outside the package fly
from scenario files; their summaries keep the keys that apply and drop the paper's own."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from testbed.cli import main
from testbed.control import ControlOutput
from testbed.control.base import as_output
from testbed.core.metrics import ENERGY_KEYS, WEIGHT_KEYS
from testbed.fast import make_controller
from testbed.io.record import RerunRecorder, read_positions, read_recording
from testbed.spec.scenario import ScenarioError, load_scenario
from testbed.loop.sim import simulate
from testbed.core.state import SwarmState

from conftest import importable_module

USER_MODULE = '''
import numpy as np
from testbed.control import ControlOutput


def proportional(scenario, gain=0.05, damping=1.0):
    """u = -gain (x - g) - damping v toward each UAV's slot: an (N, 2) array."""
    goals = np.asarray(scenario.target.position) + scenario.offsets

    def control(state, t):
        return -gain * (state.positions - goals) - damping * state.velocities

    return control


def with_terms(scenario, gain=0.05):
    goals = np.asarray(scenario.target.position) + scenario.offsets

    def control(state, t):
        pull = -gain * (state.positions - goals)
        brake = -1.0 * state.velocities
        return ControlOutput(u=pull + brake, terms={"pull": pull, "brake": brake})

    return control


def capped(scenario, cap=0.2):
    """A filter: every component of u clipped to [-cap, cap] m/s^2."""
    return lambda state, t, u: np.clip(u, -cap, cap)


def broken(scenario):
    return lambda state, t: np.zeros(3)
'''

APPLIES = ("contacts", "min_separation", "min_clearance", "formation_error_final",
           "goal_distance_final", "goal_reached", "time_to_formation")


@pytest.fixture()
def user_module(tmp_path, monkeypatch):
    yield from importable_module(tmp_path, monkeypatch, "user_laws", USER_MODULE)


def _scenario_file(tmp_path, extra: str) -> str:
    base = open("scenarios/case2.toml").read()
    path = tmp_path / "mine.toml"
    path.write_text(base.replace("duration = 300.0", "duration = 20.0") + "\n"
                    + textwrap.dedent(extra))
    return str(path)


@pytest.mark.parametrize("factory", ["proportional", "with_terms"])
def test_a_controller_outside_the_package_flies_from_a_scenario_file(tmp_path, user_module,
                                                                     factory):
    path = _scenario_file(tmp_path, f'''
        [controller]
        name = "{user_module}:{factory}"
        [controller.params]
        gain = 0.08
        ''')
    out = tmp_path / "run"
    assert main(["run", path, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] and summary["steps"] == 2000
    for key in APPLIES:
        assert key in summary, key
        assert key == "time_to_formation" or summary[key] is not None, key
    for key in (*WEIGHT_KEYS, *ENERGY_KEYS):
        assert key not in summary, key
    # it flew its own law: not the paper's trajectory
    paper = simulate(load_scenario(path, ["controller.name=paper",
                                          "controller.params={}"]), keep_series=False)
    mine = np.load(out / "series.npz")["positions"]
    assert mine.shape == paper.positions.shape
    assert not np.array_equal(mine, paper.positions)
    rows = read_recording(out / "run.rrd")
    if factory == "with_terms":  # its terms are recorded, one row per step
        assert rows["world/terms/pull"] == rows["world/terms/brake"] == 2001  # every sample


def test_a_filter_outside_the_package_changes_u_and_is_recorded_as_a_term(tmp_path,
                                                                          user_module):
    path = _scenario_file(tmp_path, f'''
        [controller]
        filter = "{user_module}:capped"
        [controller.filter_params]
        cap = 0.5
        ''')
    sc = load_scenario(path)
    rrd = tmp_path / "f.rrd"
    filtered = simulate(sc, RerunRecorder(rrd))
    plain = simulate(load_scenario(path, ['controller.filter="none"',
                                          "controller.filter_params={}"]))
    assert filtered.summary["completed"]
    assert not np.array_equal(filtered.positions, plain.positions)
    steps, vectors = read_positions(rrd, "world/terms/filter", "Arrows2D:vectors")
    assert len(steps) == 2001
    # the filter term is u - u_nominal: nonzero where the paper's law asked for more than
    # 0.5 m/s^2 in a component, and never more than the law asked for
    biggest = max(float(np.abs(v).max()) for v in vectors)
    assert biggest > 0.1
    assert "filter_time_per_step" in filtered.summary


def test_the_paper_law_through_the_plain_contract_flies_the_fused_trajectory():
    sc = load_scenario("scenarios/case2.toml", ["duration=30"])
    fused = simulate(sc)
    ctrl = make_controller(sc)
    plain = simulate(sc, controller=lambda state, t: ctrl(state, t))
    np.testing.assert_array_equal(plain.positions, fused.positions)
    np.testing.assert_array_equal(plain.velocities, fused.velocities)
    for name, series in fused.series.items():
        np.testing.assert_array_equal(plain.series[name], series, err_msg=name)
    assert plain.ledger == fused.ledger


@pytest.mark.parametrize("setting, field, says", [
    ('controller.name="papr"', "controller.name", "did you mean 'paper'"),
    ('controller.name="no_such_module_xyz:make"', "controller.name", "cannot import module"),
    ('controller.name="user_laws:nothing"', "controller.name", "no callable 'nothing'"),
    ('controller.filter="cbff"', "controller.filter", "unknown name 'cbff'"),
    ('controller.params={gian = 1.0}', "controller.params.gian", "did you mean 'gain'"),
    ('controller.params={k2 = 1.0}', "controller.params.k2", "the factory takes gain, damping"),
    ('controller.params={gradiants = "printed"}', "controller.params.gradiants",
     "did you mean 'gradients'"),
])
def test_a_controller_that_names_nothing_is_an_input_error(tmp_path, user_module, capsys,
                                                           setting, field, says):
    path = _scenario_file(tmp_path, "")
    name = "paper" if "gradiants" in setting else f"{user_module}:proportional"
    code = main(["validate", path, "--set", f'controller.name="{name}"', "--set", setting])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and field in err[0] and says in err[0], err
    assert "Traceback" not in err[0]


def test_the_paper_as_printed_is_selectable_by_its_params():
    sc = load_scenario("scenarios/case2.toml", ["duration=5"])
    printed = load_scenario("scenarios/case2.toml",
                            ["duration=5", 'controller.params={gradients = "printed"}'])
    assert make_controller(printed).p.gradients == "printed"
    a, b = simulate(sc), simulate(printed)
    assert not np.array_equal(a.positions, b.positions)
    same = load_scenario("scenarios/case2.toml", ["duration=5", 'protocol.gradients="printed"'])
    np.testing.assert_array_equal(simulate(same).positions, b.positions)


def test_a_controller_that_returns_a_wrong_shape_fails_the_run(tmp_path, user_module, capsys):
    path = _scenario_file(tmp_path, f'''
        [controller]
        name = "{user_module}:broken"
        ''')
    res = simulate(load_scenario(path))
    assert not res.summary["completed"]
    assert "the controller" in res.summary["failure"]
    assert "expected a float (5, 2) array" in res.summary["failure"]
    assert res.summary["steps"] == 0
    code = main(["run", path, "--no-record", "--out", str(tmp_path / "r")])
    assert code == 1
    assert "Traceback" not in capsys.readouterr().err


def test_as_output_accepts_arrays_and_outputs_and_refuses_the_rest():
    u = np.zeros((3, 2))
    assert as_output(u, 3, "c").u is u
    out = ControlOutput(u=u, terms={"a": u})
    assert as_output(out, 3, "c") is out
    for bad in (np.zeros((3, 3)), np.zeros((2, 2)), [[0.0, 0.0]] * 3, np.zeros((3, 2), int)):
        with pytest.raises(ValueError, match="c returned"):
            as_output(bad, 3, "c")


def test_old_files_keep_the_paper_law_and_round_trip(tmp_path):
    sc = load_scenario("scenarios/case2.toml")
    assert sc.controller.name == "paper" and sc.controller.filter == "none"
    assert "controller" not in sc.to_dict()
    custom = load_scenario("scenarios/case2.toml", ['controller.params={gradients = "printed"}'])
    assert custom.to_dict()["controller"]["params"] == {"gradients": "printed"}
    with pytest.raises(ScenarioError):
        load_scenario("scenarios/case2.toml", ["controller.color=1"])
    state = SwarmState(sc.positions0, sc.velocities0)
    assert make_controller(sc)(state, 0.0).u.shape == (5, 2)
