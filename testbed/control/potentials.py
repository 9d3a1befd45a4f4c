"""Potentials and their forces, as pure vectorised functions over arrays.

Every law names its equation in the paper ("Formation Control and Obstacle/Collision
Avoidance with Dynamic Constraints") and follows ``shared/spec/protocol.md`` where the
paper is wrong. Each potential stands beside its force; a force is minus the gradient of
its potential (``gradients = "exact"``) unless the ``printed`` form is asked for, which
reproduces the paper's misprinted equations for comparison.

Shapes: UAV positions ``(N, 2)`` [m]; pair lists are index arrays ``(P,)``; forces are
returned per pair ``(P, 2)`` and summed per UAV by the caller (``scatter_sum``).
"""

from __future__ import annotations

import numpy as np

from ..core.arrays import div_rows, mul_rows

RHO_MIN = 1e-3  # [m] floor on surface clearance and pair distance inside formulas
COINCIDENT = 1e-6  # [m] below this two UAVs are coincident: fixed direction +-x


_XY = np.array([0, 1], dtype=np.intp)


def scatter_sum(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sum rows of ``values`` (P, 2) into an (n, 2) array by ``index`` (P,).

    One ``bincount`` over the flattened (row, component) bins; each bin accumulates its
    values in order of the rows, from 0, exactly as one ``bincount`` per component does.
    """
    flat = (2 * np.asarray(index, dtype=np.intp))[:, None] + _XY
    return np.bincount(flat.ravel(), weights=np.ascontiguousarray(values, dtype=float).ravel(),
                       minlength=2 * n).reshape(n, 2)


def scatter_difference(i: np.ndarray, j: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """``scatter_sum(i, values, n) - scatter_sum(j, values, n)`` in one ``bincount``: the
    i sums fill bins [0, 2n), the j sums [2n, 4n), each accumulated in order of the rows."""
    flat = np.concatenate((2 * i, 2 * j + 2 * n))[:, None] + _XY
    vals = np.ascontiguousarray(values, dtype=float).ravel()
    both = np.bincount(flat.ravel(), weights=np.concatenate((vals, vals)), minlength=4 * n)
    return (both[: 2 * n] - both[2 * n:]).reshape(n, 2)


def _unit(v: np.ndarray, norm: np.ndarray) -> np.ndarray:
    """Rows of v divided by norm, zero where norm == 0."""
    pos = norm > 0.0
    if np.count_nonzero(pos) == len(pos):  # the usual case: same values, fewer calls
        return div_rows(v, norm)
    safe = np.where(pos, norm, 1.0)
    return np.where(pos[:, None], v / safe[:, None], 0.0)


# --------------------------------------------------------------------- attraction
def attraction_potential(positions: np.ndarray, goals: np.ndarray, epsilon: float) -> np.ndarray:
    """U_att = 0.5 eps |xi_i - g_i|^2, eq. (4). Returns (N,) [m^2/s^2]."""
    d = positions - goals
    return 0.5 * epsilon * np.einsum("ij,ij->i", d, d)


def attraction_force(positions: np.ndarray, goals: np.ndarray, epsilon: float) -> np.ndarray:
    """F_att = -eps (xi_i - g_i), eq. (5). (N, 2). The paper's "reverse proportion" text
    contradicts its formula; the formula is used."""
    return -epsilon * (positions - goals)


# --------------------------------------------------------------------- obstacle repulsion
def repulsion_terms(
    positions: np.ndarray,
    goals: np.ndarray | None,
    centers: np.ndarray,
    radii: np.ndarray,
    d0: np.ndarray,
    eta: float,
    n: float,
):
    """Shared quantities of the improved repulsive field, eqs. (6)-(10), per UAV-obstacle pair.

    positions, goals: (P, 2) the UAV and its goal g_i for each pair (goals None: no target,
    d_G^n = 1, the classic field); centers (P, 2), radii (P,), d0 (P,) the influence
    distance of that pair. Returns (rho, a, inside, n_ov, d_g, n_vg), where rho = |xi - c| - R
    (surface clearance, floored at RHO_MIN), a = 1/rho - 1/d0, inside = rho < d0.
    """
    rel = positions - centers
    dist = np.sqrt(np.einsum("ij,ij->i", rel, rel))
    n_ov = _unit(rel, dist)
    rho = np.maximum(dist - radii, RHO_MIN)
    inside = rho < d0
    a = np.where(inside, 1.0 / rho - 1.0 / d0, 0.0)
    if goals is None:
        d_g = np.ones_like(rho)
        n_vg = np.zeros_like(rel)
    else:
        to_goal = goals - positions
        d_g = np.sqrt(np.einsum("ij,ij->i", to_goal, to_goal))
        n_vg = _unit(to_goal, d_g)
    return rho, a, inside, n_ov, d_g, n_vg


def repulsion(positions, goals, centers, radii, d0, eta, n, gradients="exact"):
    """(F_rep (P, 2), U_rep (P,)) together: :func:`repulsion_force` and
    :func:`repulsion_potential` sharing one evaluation of the geometry."""
    rel = positions - centers
    dist = np.sqrt(np.einsum("ij,ij->i", rel, rel))
    if goals is None:
        to_goal = d_g = None
    else:
        to_goal = goals - positions
        d_g = np.sqrt(np.einsum("ij,ij->i", to_goal, to_goal))
    return repulsion_from_geometry(rel, dist, dist - radii, to_goal, d_g, d0, eta, n, gradients)


def repulsion_from_geometry(rel, dist, surf, to_goal, d_g, d0, eta, n, gradients="exact"):
    """:func:`repulsion` from the pairs' geometry when the caller already has it: rel = xi - c
    (P, 2), dist = |rel|, surf = dist - R, to_goal = g - xi (P, 2) and d_g = |to_goal|
    (both None without a goal). The same operations on the same values, so the same bits."""
    n_ov = _unit(rel, dist)
    rho = np.maximum(surf, RHO_MIN)
    inside = rho < d0
    a = np.where(inside, 1.0 / rho - 1.0 / d0, 0.0)
    if to_goal is None:
        return mul_rows(n_ov, eta * a / rho**2), np.where(inside, 0.5 * eta * a * a, 0.0)
    n_vg = _unit(to_goal, d_g)
    dgn = d_g**n
    f1 = eta * a * dgn / rho**2
    a_pow = a * a if gradients == "exact" else a
    with np.errstate(divide="ignore", invalid="ignore"):
        dgn1 = np.where(d_g > 0.0, d_g ** (n - 1.0), 0.0 if n > 1 else (1.0 if n == 1 else 0.0))
    f2 = 0.5 * n * eta * a_pow * dgn1
    return mul_rows(n_ov, f1) + mul_rows(n_vg, f2), np.where(inside, 0.5 * eta * a * a * dgn, 0.0)


def repulsion_potential(positions, goals, centers, radii, d0, eta, n) -> np.ndarray:
    """U_rep = 0.5 eta (1/rho - 1/d0)^2 d_G^n for rho <= d0, else 0; eq. (6). (P,)."""
    return repulsion(positions, goals, centers, radii, d0, eta, n)[1]


def repulsion_force(positions, goals, centers, radii, d0, eta, n, gradients="exact"):
    """F_rep = F1 n_ov + F2 n_vG, eqs. (8)-(10). (P, 2).

    F1 = eta a d_G^n / rho^2 (eq. 9). F2 = (n/2) eta a^2 d_G^(n-1) (``exact``: the true
    -grad U_rep); the paper's eq. (10) prints ``a`` for ``a^2`` (``printed``), which is no
    gradient at all. Exactly zero at and beyond d0 (a = 0 there in both forms, since the
    printed F2 also carries a factor a). Without a goal (goals None) d_G^n = 1.
    """
    return repulsion(positions, goals, centers, radii, d0, eta, n, gradients)[0]


def repulsion_f1(positions, goals, centers, radii, d0, eta, n) -> np.ndarray:
    """|F1| of eq. (9) per pair (P,), used by the escape rule."""
    rho, a, _, _, d_g, _ = repulsion_terms(positions, goals, centers, radii, d0, eta, n)
    dgn = d_g**n if goals is not None else 1.0
    return eta * a * dgn / rho**2


# --------------------------------------------------------------------- inter-UAV
def pair_geometry(positions: np.ndarray, i: np.ndarray, j: np.ndarray):
    """For pairs (i, j): distance d (P,) floored at RHO_MIN and unit n_ij (P, 2) from j to i.

    Coincident UAVs (d < COINCIDENT) get n_ij = +x (protocol.md: +x for i < j, -x otherwise; the
    pair list has i < j, so the force on j is the opposite).
    """
    rel = positions[i] - positions[j]
    return pair_geometry_from(rel, np.sqrt(np.einsum("ij,ij->i", rel, rel)), i, j)


def pair_geometry_from(rel: np.ndarray, d: np.ndarray, i: np.ndarray, j: np.ndarray):
    """:func:`pair_geometry` from rel = x_i - x_j (P, 2) and d = |rel| (P,) the caller has."""
    coincident = d < COINCIDENT
    n_ij = _unit(rel, d)
    if np.count_nonzero(coincident):
        sign = np.where(i < j, 1.0, -1.0)
        n_ij[coincident] = np.stack([sign[coincident], np.zeros(coincident.sum())], axis=1)
    return np.maximum(d, RHO_MIN), n_ij


def pair_terms(d: np.ndarray, k: float, d_safe: float, gradients="exact"):
    """(:func:`pair_force_magnitude`, :func:`pair_potential`) sharing b = 1/d - 1/d_safe."""
    b = np.where(d < d_safe, 1.0 / d - 1.0 / d_safe, 0.0)
    return k * (b if gradients == "exact" else b * b) / (d * d), 0.5 * k * b * b


def pair_potential(d: np.ndarray, k: float, d_safe: float) -> np.ndarray:
    """U_ij = 0.5 k (1/d - 1/d_safe)^2 for d <= d_safe, else 0; eq. (11). (P,)."""
    b = np.where(d < d_safe, 1.0 / d - 1.0 / d_safe, 0.0)
    return 0.5 * k * b * b


def pair_force_magnitude(d: np.ndarray, k: float, d_safe: float, gradients="exact") -> np.ndarray:
    """|F_ij| along n_ij, eq. (12): ``exact`` k b / d^2 (= -dU/dd); ``printed`` k b^2 / d^2,
    the gradient of (k/3) b^3, weaker by a factor b. Zero at and beyond d_safe."""
    b = np.where(d < d_safe, 1.0 / d - 1.0 / d_safe, 0.0)
    return k * (b if gradients == "exact" else b * b) / (d * d)
