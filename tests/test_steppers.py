"""The two steppers fly the same runs bit for bit: the fused compiled step of the paper's
law (testbed.fast) and the plain step of the controller contract (sim._PlainControl)."""

from __future__ import annotations

import pytest

import numpy as np

from testbed.experiments.bench import bench_scenario_dict
from testbed.fast import make_controller
from testbed.io.record import RerunRecorder
from testbed.spec.scenario import load_scenario, parse_scenario
from testbed.loop.sim import TIMING_KEYS, simulate, simulate_timed

from test_compiled import _recording

SWITCH = ("topology.switch=[{at = 4.0, edges = [[0, 1], [0, 2], [1, 3], [2, 4]]}, "
          "{at = 9.0, edges = [[0, 1], [0, 2], [0, 3], [0, 4], [1, 3], [3, 2], [2, 4], [4, 1]]}]")
RUNS = {
    "case1": lambda: load_scenario("scenarios/case1.toml", ["duration=15"]),
    "case2": lambda: load_scenario("scenarios/case2.toml", ["duration=25"]),
    "corridor": lambda: load_scenario("scenarios/corridor.toml", ["duration=12"]),
    "ring20": lambda: load_scenario("scenarios/ring20.toml", ["duration=10"]),
    "bench100": lambda: parse_scenario(bench_scenario_dict(100, 150), source="<bench 100>"),
    "case2_switch": lambda: load_scenario("scenarios/case2.toml", ["duration=12", SWITCH]),
}


def _same_run(a, b) -> None:
    """Two runs equal bit for bit: trajectory, every series, the ledger, the summary (its
    wall-clock keys left out)."""
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.velocities, b.velocities)
    assert set(a.series) == set(b.series)
    for key, series in b.series.items():
        np.testing.assert_array_equal(a.series[key], series, err_msg=key)
    assert a.ledger == b.ledger
    strip = set(TIMING_KEYS)
    assert ({k: v for k, v in a.summary.items() if k not in strip}
            == {k: v for k, v in b.summary.items() if k not in strip})


@pytest.mark.parametrize("name", list(RUNS))
def test_the_plain_contract_and_the_fused_stepper_fly_the_same_run(name, tmp_path):
    sc = RUNS[name]()
    fused = simulate(sc, RerunRecorder(tmp_path / "fused.rrd"))
    ctrl = make_controller(sc)
    plain = simulate(sc, RerunRecorder(tmp_path / "plain.rrd"),
                     controller=lambda state, t: ctrl(state, t))
    assert fused.summary["completed"] and plain.summary["completed"]
    _same_run(plain, fused)
    a, b = _recording(tmp_path / "fused.rrd"), _recording(tmp_path / "plain.rrd")
    terms = {k for k in b if k != "rows" and k[0].strip("/").startswith("world/terms/")}
    assert terms  # the plain step records the law's terms besides
    assert set(a) == set(b) - terms
    for key in a:
        if key == "rows":
            assert {e: c for e, c in b["rows"].items() if not e.startswith("world/terms/")} \
                == a["rows"]
        else:
            assert a[key] == b[key], key


@pytest.mark.parametrize("name", ["case2", "bench100"])
def test_a_plain_controller_takes_the_world_step_with_the_parts_values(name, tmp_path,
                                                                     monkeypatch):
    # a controller by the contract flies on the world step every control step (eq. (14),
    # the substeps, the audit and the next read as one compiled call; its samples recorded
    # in batches); the same run through the loop's parts one by one (a run timed part by
    # part takes no stepper) gives the same trajectory, series, ledger and recording
    from testbed.fast import stepper as stepper_mod

    calls = []
    world_step = stepper_mod.WorldStep.world_step

    def counted(self, *args):
        calls.append(args[2])
        return world_step(self, *args)

    monkeypatch.setattr(stepper_mod.WorldStep, "world_step", counted)
    sc = RUNS[name]()
    runs = []
    for rec, timed in (("world.rrd", None), ("parts.rrd", {})):
        ctrl = make_controller(sc)
        rec, law = RerunRecorder(tmp_path / rec), lambda state, t, ctrl=ctrl: ctrl(state, t)
        runs.append(simulate(sc, rec, controller=law) if timed is None
                    else simulate_timed(sc, timed, rec, controller=law))
    fast, parts = runs
    assert calls == list(range(fast.summary["steps"]))  # every step, none in the parts' run
    _same_run(fast, parts)
    assert _recording(tmp_path / "world.rrd") == _recording(tmp_path / "parts.rrd")
