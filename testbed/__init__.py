"""testbed: a 2-D physics-engine testbed for UAV swarm formation control with obstacle
and collision avoidance (Pymunk bodies, a pure-numpy control law, Rerun recordings).

Python use::

    from testbed import load_scenario, simulate
    result = simulate(load_scenario("scenarios/case2.toml"))
    result.summary["contacts"]
"""

from .scenario import Scenario, ScenarioError, load_scenario, parse_scenario
from .sim import RunResult, simulate, write_outputs

__all__ = [
    "RunResult", "Scenario", "ScenarioError", "load_scenario", "parse_scenario", "simulate",
    "write_outputs",
]
__version__ = "0.1.0"
