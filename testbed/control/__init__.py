"""Control laws as pure functions of arrays (no pymunk, no rerun), and the names that pick them.

The contract is in :mod:`testbed.control.base`: a controller is ``factory(scenario,
**params)`` called as ``controller(state, t) -> (N, 2) array | ControlOutput``; a safety
filter is ``filter_factory(scenario, **params)`` called as ``filter(state, t, u_nominal)``.
:data:`CONTROLLERS` and :data:`FILTERS` map the bundled names to their factories; any other
name is ``"package.module:factory"``.
"""

from __future__ import annotations

import dataclasses
import inspect

from .base import ChoiceError, ControlOutput, MetricHints, as_output, check_params, resolve
from ..spec.scenario import ProtocolParams
from .paper import PaperProtocol, influence_distance, placement_bound


def paper(scenario, *, compiled: bool | None = None, **protocol):
    """The paper's combined protocol, eqs. (15)-(17), with the gains of ``[protocol]``;
    keyword arguments override them (e.g. ``gradients = "printed"`` flies the paper's law as
    printed). Its compiled form (the same values) where numba is installed; compiled=False:
    the numpy law."""
    sc = scenario
    if protocol:
        sc = dataclasses.replace(scenario, protocol=dataclasses.replace(scenario.protocol,
                                                                        **protocol))
    from ..fast.paper import make_paper  # the one place the law's compiled form is chosen

    return make_paper(sc, compiled)


paper.__signature__ = inspect.Signature(
    [inspect.Parameter("scenario", inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    + [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=None)
       for f in dataclasses.fields(ProtocolParams)])

from . import apf, cbf, orca  # noqa: E402  (the baselines; they import paper's helpers)

CONTROLLERS = {"paper": paper, "apf": apf.make, "cbf": cbf.make, "orca": orca.make}
FILTERS = {"none": None, "cbf": cbf.make_filter, "orca": orca.make_filter}


def make_controller(scenario, compiled: bool | None = None):
    """A fresh controller for one run of ``scenario`` (controllers may hold per-run state),
    as its ``[controller]`` table names it. compiled: for the paper's law, use its compiled
    forms (None: if numba is installed; the results are the same bit for bit)."""
    spec = scenario.controller
    if spec.name == "paper":
        return paper(scenario, compiled=compiled, **spec.params)
    factory = resolve(spec.name, CONTROLLERS, "controller.name")
    return factory(scenario, **spec.params)


def make_filter(scenario):
    """A fresh safety filter for one run of ``scenario``, or None for ``filter = "none"``."""
    spec = scenario.controller
    factory = resolve(spec.filter, FILTERS, "controller.filter")
    return None if factory is None else factory(scenario, **spec.filter_params)


__all__ = [
    "CONTROLLERS", "ChoiceError", "ControlOutput", "FILTERS", "MetricHints", "PaperProtocol",
    "as_output", "check_params", "influence_distance", "make_controller", "make_filter",
    "paper", "placement_bound", "resolve",
]
