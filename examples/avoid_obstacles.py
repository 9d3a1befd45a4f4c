"""A user controller that flies against the obstacles where they are now: a formation
law (consensus of xi_i - r_i over the links in force, damping towards v0) plus a
repulsion from every obstacle within ``reach`` of a UAV's surface, read from the state
the loop hands over each control step (``state.obstacles``: centres (M, 2) [m], radii
(M,) [m], velocities (M, 2) [m/s]; ``state.edges``: the links in force).

    [controller]
    name = "avoid_obstacles:make"          # with examples/ on PYTHONPATH
    [controller.params]
    gain = 1.0
"""

import numpy as np


def make(scenario, gain=1.0, damping=1.0, repulsion=40.0, reach=12.0):
    offsets = scenario.offsets
    v0 = np.asarray(scenario.protocol.v0.at(0.0), dtype=float)
    r_uav = scenario.radii

    def law(state, t):
        x, v = state.positions, state.velocities
        p = x - offsets
        u = -damping * (v - v0)
        for a, b in state.edges:  # consensus over the links in force
            u[a] -= gain * (p[a] - p[b])
            u[b] -= gain * (p[b] - p[a])
        obs = state.obstacles
        rel = x[:, None, :] - obs.centres[None]  # (N, M, 2), UAV minus obstacle
        dist = np.sqrt((rel ** 2).sum(axis=2))
        gap = dist - obs.radii[None] - r_uav[:, None]  # surface gap [m]
        near = gap < reach
        # away from the obstacle, stronger as the gap closes: (1/gap - 1/reach) / gap^2
        g = np.maximum(gap, 0.05)
        mag = np.where(near, repulsion * (1.0 / g - 1.0 / reach) / g ** 2, 0.0)
        u += ((mag / np.maximum(dist, 1e-9))[:, :, None] * rel).sum(axis=1)
        return u

    return law
