"""A plain double-loop reference of the combined protocol, written from shared/spec/protocol.md.

Two uses: the tests' reference (tests/test_protocol.py checks the vectorised law against
it) and the benchmark's ``naive`` baseline (``testbed bench``: :class:`NaiveProtocol`
plugged into the same loop as the package's controller). Kept out of the package.

Deliberately naive: Python loops over UAVs i, j and obstacles k, scalar ``math`` only, no
numpy in the law itself and nothing imported from ``testbed.control``. The vectorised
:class:`testbed.control.PaperProtocol` must agree with it.

Sections follow protocol.md:
- attraction eqs. (4)-(5): g_i = xi_G + r_i ("slots"/"leader"), xi_G ("common");
- influence distance eq. (7) d0_i = d0_min + k0 s_i, clamp d0_ik = min(d0_i, d1, d2);
- improved repulsion eqs. (6)-(10), exact F2 = (n/2) eta a^2 d_G^(n-1), printed uses a;
- inter-UAV eqs. (11)-(12), exact k b / d^2, printed k b^2 / d^2; coincident -> +-x;
- variable weight (Remark 2); combined protocol eqs. (15)-(17); energy eq. (20) corrected.
"""

from __future__ import annotations

import math

RHO_MIN = 1e-3  # protocol.md: clamp rho (and pair distance) at >= 1e-3 m inside formulas
COINCIDENT = 1e-6


def _norm(x, y):
    return math.sqrt(x * x + y * y)


def v0_at(v0, t):
    """v0(t): constant, or rotating V0 [-sin wt, cos wt], w = 2 pi / period."""
    if v0.speed is None:
        return float(v0.constant[0]), float(v0.constant[1])
    w = 2.0 * math.pi / v0.period
    return -v0.speed * math.sin(w * t), v0.speed * math.cos(w * t)


def placement_bound_ref(centers, radii, target):
    """min(d1, d2): d1 = half the smallest surface gap between obstacles, d2 = the smallest
    surface distance from the target to an obstacle; inf where undefined."""
    m = len(radii)
    bound = math.inf
    for k in range(m):
        for l in range(k + 1, m):
            gap = _norm(centers[k][0] - centers[l][0], centers[k][1] - centers[l][1])
            gap -= radii[k] + radii[l]
            if gap > 0.0:  # touching or overlapping discs are no passage
                bound = min(bound, 0.5 * gap)
    if target is not None:
        for k in range(m):
            surface = _norm(target[0] - centers[k][0], target[1] - centers[k][1]) - radii[k]
            if surface > 0.0:
                bound = min(bound, surface)
    return bound


def repulsion_pair_ref(x, g, c, radius, d0, eta, n, gradients="exact"):
    """(Fx, Fy, U) of obstacle (c, radius) on a UAV at x with goal g (None: no target)."""
    dx, dy = x[0] - c[0], x[1] - c[1]
    dist = _norm(dx, dy)
    rho = max(dist - radius, RHO_MIN)
    if not rho < d0:
        return 0.0, 0.0, 0.0
    a = 1.0 / rho - 1.0 / d0
    nox, noy = (dx / dist, dy / dist) if dist > 0 else (0.0, 0.0)
    if g is None:
        f1 = eta * a / (rho * rho)
        return f1 * nox, f1 * noy, 0.5 * eta * a * a
    gx, gy = g[0] - x[0], g[1] - x[1]
    dg = _norm(gx, gy)
    ngx, ngy = (gx / dg, gy / dg) if dg > 0 else (0.0, 0.0)
    f1 = eta * a * dg**n / (rho * rho)
    apow = a * a if gradients == "exact" else a
    f2 = 0.5 * n * eta * apow * (dg ** (n - 1.0) if dg > 0 else 0.0)
    return f1 * nox + f2 * ngx, f1 * noy + f2 * ngy, 0.5 * eta * a * a * dg**n


def pair_ref(xi, xj, i, j, k, d_safe, gradients="exact"):
    """(Fx, Fy, U) of UAV j on UAV i (force on i; the force on j is its negative)."""
    dx, dy = xi[0] - xj[0], xi[1] - xj[1]
    d = _norm(dx, dy)
    if d < COINCIDENT:
        nx, ny = (1.0, 0.0) if i < j else (-1.0, 0.0)
    else:
        nx, ny = dx / d, dy / d
    d = max(d, RHO_MIN)
    if not d < d_safe:
        return 0.0, 0.0, 0.0
    b = 1.0 / d - 1.0 / d_safe
    mag = k * (b if gradients == "exact" else b * b) / (d * d)
    return mag * nx, mag * ny, 0.5 * k * b * b


def reference_control(positions, velocities, offsets, params, *, target=None, centers=(),
                      radii=(), edges=(), leader=None, t=0.0):
    """The combined protocol (15)-(17) by loops. Returns a dict with u, terms (name -> list of
    [x, y]), weight_on, d0 (before the clamp), d0_eff, pairs (i < j with d <= d_safe), energy."""
    p = params
    N = len(positions)
    X = [(float(a), float(b)) for a, b in positions]
    Z = [(float(a), float(b)) for a, b in velocities]
    R = [(float(a), float(b)) for a, b in offsets]
    C = [(float(a), float(b)) for a, b in centers]
    RAD = [float(r) for r in radii]
    M = len(RAD)
    G = None if target is None else (float(target[0]), float(target[1]))
    v0 = v0_at(p.v0, t)

    zero = lambda: [[0.0, 0.0] for _ in range(N)]  # noqa: E731
    terms = {name: zero() for name in
             ("consensus", "repulsion", "attraction", "collision", "damping", "escape")}
    energy = 0.0

    # goals
    goals = None
    if G is not None:
        if p.attraction == "common":
            goals = [G for _ in range(N)]
        else:
            goals = [(G[0] + R[i][0], G[1] + R[i][1]) for i in range(N)]
    attracted = [p.attraction != "leader" or i == leader for i in range(N)]

    # consensus over undirected edges (each listed once), and its energy
    for (a, b) in edges:
        for i, j in ((a, b), (b, a)):
            terms["consensus"][i][0] += p.k1 * ((X[j][0] - R[j][0]) - (X[i][0] - R[i][0]))
            terms["consensus"][i][1] += p.k1 * ((X[j][1] - R[j][1]) - (X[i][1] - R[i][1]))
        ex = (X[a][0] - R[a][0]) - (X[b][0] - R[b][0])
        ey = (X[a][1] - R[a][1]) - (X[b][1] - R[b][1])
        energy += 0.5 * p.k1 * (ex * ex + ey * ey)

    # attraction
    if goals is not None:
        for i in range(N):
            if attracted[i]:
                dx, dy = X[i][0] - goals[i][0], X[i][1] - goals[i][1]
                terms["attraction"][i][0] = -p.k3 * p.epsilon * dx
                terms["attraction"][i][1] = -p.k3 * p.epsilon * dy
                energy += p.k3 * 0.5 * p.epsilon * (dx * dx + dy * dy)

    # influence distance, clamp, variable weight, repulsion
    cap = placement_bound_ref(C, RAD, G) if p.d0_clamp else math.inf
    d0 = [p.d0_min + p.k0 * _norm(*Z[i]) for i in range(N)]
    d0_eff = [min(d0[i], cap) for i in range(N)]
    weight_on = [False] * N
    for i in range(N):
        det = d0_eff[i] if p.detection_range is None else p.detection_range
        for k in range(M):
            surf = _norm(X[i][0] - C[k][0], X[i][1] - C[k][1]) - RAD[k]
            if surf <= det:
                weight_on[i] = True
        if weight_on[i]:
            for k in range(M):
                g = None if goals is None else goals[i]
                fx, fy, u_rep = repulsion_pair_ref(X[i], g, C[k], RAD[k], d0_eff[i], p.eta, p.n,
                                                   p.gradients)
                terms["repulsion"][i][0] += p.k2 * fx
                terms["repulsion"][i][1] += p.k2 * fy
                energy += p.k2 * u_rep

    # other UAVs within d_safe (sensed, not the graph)
    pairs = []
    for i in range(N):
        for j in range(i + 1, N):
            if _norm(X[i][0] - X[j][0], X[i][1] - X[j][1]) <= p.d_safe:
                pairs.append((i, j))
                fx, fy, u_ij = pair_ref(X[i], X[j], i, j, p.k_collision, p.d_safe, p.gradients)
                terms["collision"][i][0] += p.k4 * fx
                terms["collision"][i][1] += p.k4 * fy
                terms["collision"][j][0] -= p.k4 * fx
                terms["collision"][j][1] -= p.k4 * fy
                energy += p.k4 * u_ij

    # damping toward v0
    for i in range(N):
        dvx, dvy = Z[i][0] - v0[0], Z[i][1] - v0[1]
        terms["damping"][i][0] = -p.kv * dvx
        terms["damping"][i][1] = -p.kv * dvy
        energy += 0.5 * (dvx * dvx + dvy * dvy)

    u = zero()
    for name in terms:
        for i in range(N):
            u[i][0] += terms[name][i][0]
            u[i][1] += terms[name][i][1]
    return {"u": u, "terms": terms, "weight_on": weight_on, "d0": d0, "d0_eff": d0_eff,
            "pairs": pairs, "energy": energy}


class NaiveProtocol:
    """:func:`reference_control` as a controller for ``testbed.simulate``: the same protocol,
    one Python loop per UAV, pair and obstacle. Output converted to the package's
    ControlOutput at the boundary."""

    def __init__(self, scenario):
        self.sc = scenario
        self.offsets = [tuple(r) for r in scenario.formation.offsets]
        self.target = None if scenario.target is None else scenario.target.position
        self.centers = [tuple(o.center) for o in scenario.obstacles]
        self.radii = [o.radius for o in scenario.obstacles]

    @classmethod
    def from_scenario(cls, scenario):
        return cls(scenario)

    def __call__(self, state, t):
        import numpy as np

        from testbed.control import ControlOutput, MetricHints

        edges = self.sc.topology.edges_at(t)
        out = reference_control(
            state.positions.tolist(), state.velocities.tolist(), self.offsets, self.sc.protocol,
            target=self.target, centers=self.centers, radii=self.radii, edges=edges,
            leader=self.sc.formation.leader, t=t)
        pairs = out["pairs"]
        pos = state.positions
        pi = np.array([p[0] for p in pairs], dtype=np.intp)
        pj = np.array([p[1] for p in pairs], dtype=np.intp)
        return ControlOutput(
            u=np.array(out["u"]), terms={k: np.array(v) for k, v in out["terms"].items()},
            weight_on=np.array(out["weight_on"]), d0=np.array(out["d0"]),
            edges=np.array(edges, dtype=np.intp).reshape(-1, 2), energy=out["energy"],
            hints=MetricHints(
                pair_i=pi, pair_j=pj,
                pair_d=np.linalg.norm(pos[pi] - pos[pj], axis=1) if len(pairs) else np.empty(0),
                obstacle_i=np.zeros(0, dtype=np.intp), obstacle_surf=np.zeros(0)))
