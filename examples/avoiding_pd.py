"""The controller of :mod:`consensus_pd` with obstacle and collision avoidance: a
repulsive potential field around every obstacle of the scenario and around every other
UAV, after Khatib (1986).

For UAV i and a disc of centre c and radius R (an obstacle, or UAV j with c = x_j,
R = r_j), with the gap between the surfaces d = |x_i - c| - R - r_i [m] and the unit
normal n = (x_i - c) / |x_i - c|, the disc pushes with

    a_rep = k (1/d - 1/d_inf) / d^2 n          for d < d_inf, else 0      (2)

(d clamped at d_min > 0), k [m^3/s^2] the gain, d_inf [m] the distance of influence. A
tangential push of the same size times ``slide`` turns the UAV round the obstacle rather
than straight back (a field alone has a minimum in front of a disc on the line to the
goal). u_i is eq. (1) of :mod:`consensus_pd` plus the sum of (2) over the obstacles
(``obstacles`` term) and over the other UAVs (``separation`` term).

The obstacles are read from the scenario: ``scenario.obstacle_centers`` (M, 2) [m] and
``scenario.obstacle_radii`` (M,) [m], where they are at t = 0. The controller reports
``weight_on`` (the UAVs an obstacle pushes), so the run's summary has the avoidance keys
(``avoidance_time``, ``reform_time``, ...), and its own keys through ``summary()``.

    PYTHONPATH=examples testbed run case2 --set 'controller.name="avoiding_pd:make"'
"""

import numpy as np

from consensus_pd import laplacian
from testbed import ControlOutput, SwarmState

D_MIN = 0.05  # [m] the smallest gap eq. (2) is evaluated at


def repulsion(gap: np.ndarray, normal: np.ndarray, gain: float, reach: float) -> np.ndarray:
    """Eq. (2) for gaps (N, M) [m] and unit normals (N, M, 2): the (N, 2) sum over M."""
    d = np.maximum(gap, D_MIN)
    size = np.where(gap < reach, gain * (1.0 / d - 1.0 / reach) / d ** 2, 0.0)
    return (size[..., None] * normal).sum(axis=1)


def make(scenario, kp: float = 0.02, kd: float = 0.6, kc: float = 0.2,
         k_obstacle: float = 400.0, reach: float = 25.0, slide: float = 1.0,
         k_uav: float = 20.0, reach_uav: float = 3.0):
    """The controller for ``scenario``: eq. (1) plus eq. (2) over its obstacles
    (gain ``k_obstacle``, influence ``reach`` [m], tangential share ``slide``) and over
    the other UAVs (``k_uav``, ``reach_uav`` [m])."""
    if scenario.target is None:
        raise ValueError("avoiding_pd needs a [target]")
    offsets = scenario.offsets
    slots = np.asarray(scenario.target.position) + offsets
    lap = laplacian(scenario.n_uavs, scenario.topology.edges)
    centres = scenario.obstacle_centers  # (M, 2) [m]
    radii = scenario.obstacle_radii  # (M,) [m]
    r = scenario.radii  # (N,) UAV body radii [m]
    turn = np.array([[0.0, -1.0], [1.0, 0.0]])  # +90 degrees
    seen = {"steps": 0, "gap_min": np.inf}

    def controller(state: SwarmState, t: float) -> ControlOutput:
        x, v = state.positions, state.velocities
        goal = -kp * (x - slots) - kd * v
        consensus = -kc * lap @ (x - offsets)
        rel = x[:, None, :] - centres[None, :, :]  # (N, M, 2)
        dist = np.sqrt((rel ** 2).sum(axis=2))
        gap = dist - radii[None, :] - r[:, None]
        normal = rel / np.maximum(dist, 1e-12)[..., None]
        push = repulsion(gap, normal, k_obstacle, reach)
        obstacles = push + slide * push @ turn.T
        pair = x[:, None, :] - x[None, :, :]  # (N, N, 2)
        pdist = np.sqrt((pair ** 2).sum(axis=2))
        pgap = pdist - r[:, None] - r[None, :]
        np.fill_diagonal(pgap, np.inf)
        separation = repulsion(pgap, pair / np.maximum(pdist, 1e-12)[..., None],
                               k_uav, reach_uav)
        weight_on = (gap < reach).any(axis=1) if len(radii) else np.zeros(len(x), bool)
        if weight_on.any():
            seen["steps"] += 1
        if gap.size:
            seen["gap_min"] = min(seen["gap_min"], float(gap.min()))
        terms = {"goal": goal, "consensus": consensus, "obstacles": obstacles,
                 "separation": separation}
        return ControlOutput(u=goal + consensus + obstacles + separation, terms=terms,
                             weight_on=weight_on)

    controller.summary = lambda: {  # the Summarizes protocol: keys for summary.json
        "repulsion_steps": seen["steps"],
        "repulsion_gap_min": seen["gap_min"] if np.isfinite(seen["gap_min"]) else None}
    return controller
