"""A formation controller of one's own: each UAV flies to its slot by a PD law, and the
formation holds together by consensus over the scenario's communication links.

For UAV i with slot s_i = g + r_i (g the target's position, r_i its formation offset):

    u_i = -kp (x_i - s_i) - kd v_i - kc sum_{j in N_i} ((x_i - r_i) - (x_j - r_j))   (1)

x_i [m] and v_i [m/s] the state's rows, N_i the UAVs linked to i at t = 0, kp [1/s^2],
kd [1/s] and kc [1/s^2] gains. The first two terms are a damped spring to the slot; the
third pulls the formation points x_i - r_i together (a graph Laplacian). Nothing here
avoids an obstacle: :mod:`avoiding_pd` adds that.

Fly it (from the repository's root, with this folder on the Python path):

    PYTHONPATH=examples testbed run case2 --set 'controller.name="consensus_pd:make"'

or name it in a scenario file's ``[controller]`` table (``name = "consensus_pd:make"``,
the gains in ``[controller.params]``).
"""

import numpy as np

from testbed import ControlOutput, SwarmState


def laplacian(n: int, edges) -> np.ndarray:
    """The (n, n) graph Laplacian of undirected ``edges`` (pairs of UAV indices)."""
    lap = np.zeros((n, n))
    for i, j in edges:
        lap[i, j] -= 1.0
        lap[j, i] -= 1.0
        lap[i, i] += 1.0
        lap[j, j] += 1.0
    return lap


def make(scenario, kp: float = 0.02, kd: float = 0.6, kc: float = 0.2):
    """The controller of eq. (1) for ``scenario``: its target, offsets and links."""
    if scenario.target is None:
        raise ValueError("consensus_pd needs a [target]")
    offsets = scenario.offsets  # (N, 2) r_i [m]
    slots = np.asarray(scenario.target.position) + offsets  # (N, 2) s_i [m]
    lap = laplacian(scenario.n_uavs, scenario.topology.edges)

    def controller(state: SwarmState, t: float) -> ControlOutput:
        goal = -kp * (state.positions - slots) - kd * state.velocities
        consensus = -kc * lap @ (state.positions - offsets)
        return ControlOutput(u=goal + consensus, terms={"goal": goal, "consensus": consensus})

    return controller
