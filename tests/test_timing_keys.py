"""``controller_time_per_step``: the controller's own compute time per control step [s],
measured around its calls on the plain paths, None on the fused compiled path (the law
runs inside the compiled step there, called by the loop only at the last sample)."""

from __future__ import annotations

from pathlib import Path

from testbed import load_scenario, simulate
from testbed.fast import stepper as stepper_mod
from testbed.loop.wiring import make_controller

CASE2 = Path(__file__).resolve().parent.parent / "scenarios" / "case2.toml"


def test_the_fused_path_reports_no_controller_time(monkeypatch):
    sc = load_scenario(CASE2, ["duration=1.0"])
    ran = []
    call, chunk = stepper_mod.FusedStep.__call__, stepper_mod.FusedStep.chunk
    monkeypatch.setattr(stepper_mod.FusedStep, "__call__",
                        lambda self, *a: (ran.append(1), call(self, *a))[1])
    monkeypatch.setattr(stepper_mod.FusedStep, "chunk",
                        lambda self, *a: (ran.append(1), chunk(self, *a))[1])
    s = simulate(sc, keep_trajectory=False, keep_series=False).summary
    assert ran, "the default run of the paper's law takes the fused step"
    assert s["controller_time_per_step"] is None
    # negative control: the same law handed to the loop takes the plain step, timed
    ran.clear()
    s = simulate(sc, controller=make_controller(sc), keep_trajectory=False,
                 keep_series=False).summary
    assert not ran
    assert isinstance(s["controller_time_per_step"], float) and s["controller_time_per_step"] > 0


def test_the_plain_python_path_times_the_controller():
    sc = load_scenario(CASE2, ["duration=0.5"])
    s = simulate(sc, compiled=False, keep_trajectory=False, keep_series=False).summary
    assert isinstance(s["controller_time_per_step"], float) and s["controller_time_per_step"] > 0
