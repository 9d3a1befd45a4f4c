"""Control laws as pure functions of arrays (no pymunk, no rerun).

A controller is any callable ``ctrl(state: SwarmState, t: float) -> ControlOutput``;
:class:`PaperProtocol` is the paper's combined protocol. Baselines added later follow the
same interface, and :func:`make_controller` picks one by name.
"""

from .paper import ControlOutput, PaperProtocol, influence_distance, placement_bound

CONTROLLERS = {"paper": PaperProtocol}


def make_controller(scenario, name: str = "paper", compiled: bool | None = None):
    """A fresh controller for one run of ``scenario`` (controllers may hold per-run state).
    compiled: use the compiled step where the controller has one (None: if numba is
    installed; the results are the same bit for bit)."""
    return CONTROLLERS[name].from_scenario(scenario, compiled=compiled)


__all__ = [
    "CONTROLLERS", "ControlOutput", "PaperProtocol", "influence_distance",
    "make_controller", "placement_bound",
]
