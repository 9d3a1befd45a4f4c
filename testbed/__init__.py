"""testbed: a 2-D physics-engine testbed for UAV swarm formation control with obstacle
and collision avoidance (Pymunk bodies, a pure-numpy control law, Rerun recordings).

Python use::

    from testbed import load_scenario, simulate
    result = simulate(load_scenario("scenarios/case2.toml"))
    result.summary["contacts"]
"""

import importlib

# loaded on first use, so that `testbed` on the command line starts (and installs its
# signal handlers) before the engine, the recorder and the compiled kernels are imported
_LAZY = {"Scenario": "spec.model", "ScenarioError": "spec.scenario",
         "load_scenario": "spec.scenario", "parse_scenario": "spec.scenario",
         "RunResult": "loop.sim", "simulate": "loop.sim", "write_outputs": "io.rundir",
         # the controller contract: what a controller gets and may return
         "SwarmState": "core.state", "ControlOutput": "control.base",
         "Controller": "control.base", "Filter": "control.base", "Recorder": "core.recorder"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ControlOutput", "Controller", "Filter", "Recorder", "RunResult", "Scenario", "ScenarioError",
    "SwarmState", "load_scenario", "parse_scenario", "simulate", "write_outputs",
]
__version__ = "0.1.0"
