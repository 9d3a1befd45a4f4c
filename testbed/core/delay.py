"""The delay margin of the paper's consensus term when each UAV hears its neighbours late.

The linear part of the paper's law about a formation at rest (docs/comms.md), per UAV i
and per axis, with e_i the UAV's formation error (its position minus its slot), tau [s]
the age of the neighbours' positions and the UAV's own state exact:

    e_i'' = k1 sum_j a_ij (e_j(t - tau) - e_i(t)) - kv e_i' - g_i e_i          (C1)

g_i = k3 epsilon for a UAV the target attracts (0 for the others). Stacked, with
D = diag(d_i), G = diag(g_i), the characteristic equation is

    det((s^2 + kv s) I + k1 D + G - k1 e^{-s tau} A) = 0.                     (C2)

A root on the imaginary axis s = j w (w > 0) with e^{-j w tau} = e^{-j theta} needs an
eigenvalue kappa of K(theta) = k1 D + G - e^{-j theta} k1 A on the parabola

    kappa = w^2 - j kv w,  i.e.  Re kappa = (Im kappa / kv)^2, w = -Im kappa / kv,   (C3)

since (s^2 + kv s) multiplies the identity. (C3) is exact for every graph: the margin
is the least tau = theta / w over theta in (0, 2 pi) and the eigenvalues meeting (C3),
when (C1) is stable at tau = 0 (every eigenvalue of k1 L + G >= 0). For a d-regular
graph with one g the eigenvalues are kappa = k1 d + g - e^{-j theta} k1 mu (mu those of
A), the per-mode equation s^2 + kv s + k1 d + g - k1 mu e^{-s tau} = 0 (C4).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq, linear_sum_assignment

from .graph import adjacency

__all__ = ["delay_margin", "crossings", "attraction_gains", "delay_independent_bound"]

SAMPLES = 4096  # theta in (0, 2 pi) scanned at this many points


def attraction_gains(n: int, mode: str, leader: int | None, k3: float,
                     epsilon: float) -> np.ndarray:
    """g_i of (C1) [1/s^2]: k3 epsilon for each UAV the target attracts ("slots" and
    "common": all; "leader": the leader alone), else 0; shape (n,)."""
    g = np.zeros(n)
    if mode == "leader":
        if leader is not None:
            g[leader] = k3 * epsilon
    else:
        g[:] = k3 * epsilon
    return g


def _k_matrices(n: int, edges, k1: float, attract) -> tuple[np.ndarray, np.ndarray]:
    """(k1 D + G, k1 A) of (C2)."""
    a = adjacency(n, edges)
    g = np.broadcast_to(np.asarray(attract, dtype=float), (n,))
    return np.diag(k1 * a.sum(axis=1) + g), k1 * a


def _residual(kappa: np.ndarray, kv: float) -> tuple[np.ndarray, np.ndarray]:
    """(Re kappa - (Im kappa / kv)^2, w = -Im kappa / kv) of (C3): zero residual with w > 0
    is a root j w of (C2)."""
    w = -kappa.imag / kv
    return kappa.real - w * w, w


def _tracked(base: np.ndarray, ka: np.ndarray, thetas: np.ndarray) -> np.ndarray:
    """The eigenvalues of K(theta) at each theta, (T, n), each column one eigenvalue
    followed along theta (matched to the previous theta's by least total distance)."""
    out = np.empty((thetas.size, base.shape[0]), dtype=complex)
    prev = None
    for t, th in enumerate(thetas):
        ev = np.linalg.eigvals(base - np.exp(-1j * th) * ka)
        if prev is not None:
            _, col = linear_sum_assignment(np.abs(prev[:, None] - ev[None, :]))
            ev = ev[col]
        out[t] = prev = ev
    return out


def _refine(base, ka, kv, th0, th1, k0, k1_):
    """theta in [th0, th1] where the eigenvalue near the segment k0 -> k1_ meets (C3)."""
    def f(th):
        ref = k0 + (k1_ - k0) * (th - th0) / (th1 - th0)
        ev = np.linalg.eigvals(base - np.exp(-1j * th) * ka)
        kappa = ev[np.argmin(np.abs(ev - ref))]
        return float(_residual(np.array([kappa]), kv)[0][0]), kappa

    th = brentq(lambda x: f(x)[0], th0, th1, xtol=1e-14, rtol=1e-13)
    return th, f(th)[1]


def crossings(n: int, edges, k1: float, kv: float, attract=0.0,
              samples: int = SAMPLES) -> list[tuple[float, float]]:
    """Every (tau [s], w [rad/s]) with tau in (0, 2 pi / w) at which (C2) has the roots
    +-j w, sorted by tau (the smallest is the delay margin). kv > 0."""
    if not kv > 0:
        raise ValueError(f"kv must be > 0, got {kv}")
    base, ka = _k_matrices(n, edges, k1, attract)
    thetas = 2 * math.pi * (np.arange(samples) + 0.5) / samples
    ev = _tracked(base, ka, thetas)
    r, w = _residual(ev, kv)
    out = []
    for t, c in zip(*np.nonzero(np.sign(r[:-1]) != np.sign(r[1:])), strict=True):
        if w[t, c] <= 0 and w[t + 1, c] <= 0:
            continue  # the mirror roots -j w
        th, kappa = _refine(base, ka, kv, thetas[t], thetas[t + 1], ev[t, c], ev[t + 1, c])
        wc = -kappa.imag / kv
        if wc > 0:
            out.append((th / wc, wc))
    return sorted(out)


def delay_margin(n: int, edges, k1: float, kv: float, attract=0.0,
                 samples: int = SAMPLES) -> float:
    """The least neighbour delay tau* [s] at which (C1) has a root on the imaginary axis
    (the loss of stability as tau grows from 0): inf when there is none for any tau (delay
    independent), 0 when (C1) is unstable without delay. attract: g_i [1/s^2], a number
    or one per UAV (:func:`attraction_gains`)."""
    base, ka = _k_matrices(n, edges, k1, attract)
    if np.linalg.eigvalsh(base - ka).min() < -1e-12 * max(1.0, np.abs(base).max()):
        return 0.0
    found = crossings(n, edges, k1, kv, attract, samples)
    return found[0][0] if found else math.inf


def delay_independent_bound(n: int, edges, k1: float, kv: float, attract=0.0) -> bool:
    """The sufficient condition for a margin of inf: for every UAV i and w > 0,
    k1 d_i < |P_i(j w)| with P_i(s) = s^2 + kv s + k1 d_i + g_i (then the row sums bound
    the spectral radius of k1 P(j w)^-1 A below 1). min_w |P_i(j w)| is c_i = k1 d_i + g_i
    when kv^2 >= 2 c_i (reached at w = 0 only), else kv sqrt(c_i - kv^2 / 4)."""
    a = adjacency(n, edges)
    d = a.sum(axis=1)
    c = k1 * d + np.broadcast_to(np.asarray(attract, dtype=float), (n,))
    wide = kv * kv >= 2 * c
    low = np.where(wide, c, kv * np.sqrt(np.maximum(c - kv * kv / 4, 0.0)))
    return bool(np.all(np.where(wide, k1 * d <= low, k1 * d < low)))
