"""What would a compiled step buy? A measurement for the dependency decision of issue 5.

The remaining speed goals at small N (naive/full >= 3 at N = 5, Case 2 at 100x real
time) are bound by the number of numpy calls per step, not by arithmetic. This probe
compiles one law, eq. (14)'s heading-rate and speed limit (``testbed.limits.admissible``),
as a single loop with numba and measures, per call and in one process:

- the time of the numpy function and of the compiled loop, for N = 5 ... 10000;
- whether the two agree bit for bit (velocity, acceleration and both flags) over random
  inputs that include clamped turns, clamped speeds and UAVs at rest.

numba is not a dependency of the testbed: ``pip install numba`` first. Not run in CI.

    python benchmarks/compiled_probe.py
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from testbed.limits import DynamicLimits, admissible

try:
    import numba
except ImportError:  # pragma: no cover - the probe's one requirement
    sys.exit("compiled_probe.py: needs numba (pip install numba); it is not a testbed dependency")


@numba.njit(cache=True)
def admissible_loop(v, u, dt, min_s, max_s, theta, hover, max_acc, vel, acc, hc, sc):
    """eq. (14) per UAV, in the order of the numpy form's operations."""
    for i in range(v.shape[0]):
        vx, vy = v[i, 0], v[i, 1]
        zx, zy = vx + u[i, 0] * dt, vy + u[i, 1] * dt
        s = math.sqrt(vx * vx + vy * vy)
        ex, ey = (vx / s, vy / s) if s > 0.0 else (1.0, 0.0)
        clamped, dpsi = False, 0.0
        if theta[i] != math.inf:
            dpsi = math.atan2(ex * zy - ey * zx, ex * zx + ey * zy)
            clamped = abs(dpsi) > theta[i] and s >= hover[i]
        zn = math.sqrt(zx * zx + zy * zy)
        hx, hy = (zx / zn, zy / zn) if zn > 0.0 else (ex, ey)
        if clamped:
            th = math.copysign(theta[i], dpsi)
            c, sn = math.cos(th), math.sin(th)
            hx, hy = ex * c + -(ey * sn), ey * c + ex * sn
        proj = zx * hx + zy * hy
        s_new = min(max(proj, min_s[i]), max_s[i])
        if max_acc[i] != math.inf:
            s_new = min(max(s_new, s - max_acc[i] * dt), s + max_acc[i] * dt)
        sc[i], hc[i] = s_new != proj, clamped
        vel[i, 0], vel[i, 1] = hx * s_new, hy * s_new
        acc[i, 0], acc[i, 1] = (vel[i, 0] - vx) / dt, (vel[i, 1] - vy) / dt


def _inputs(n: int, seed: int):
    rng = np.random.default_rng(seed)
    v = rng.normal(0.0, 5.0, (n, 2))
    v[rng.uniform(size=n) < 0.05] = 0.0  # some at rest
    u = rng.normal(0.0, 80.0, (n, 2))
    lim = DynamicLimits(np.zeros(n), np.full(n, 15.0), np.full(n, 0.5), np.full(n, 0.5),
                        np.where(rng.uniform(size=n) < 0.5, 300.0, np.inf))
    return v, u, lim


def _compiled(v, u, dt, lim, out):
    theta = lim.max_turn_rate * dt
    admissible_loop(v, u, dt, lim.min_speed, lim.max_speed, theta, lim.hover_speed,
                    lim.max_accel, *out)


def main() -> int:
    dt = 0.01
    t0 = time.perf_counter()
    v, u, lim = _inputs(1, 0)
    _compiled(v, u, dt, lim, (np.empty((1, 2)), np.empty((1, 2)), np.empty(1, bool),
                              np.empty(1, bool)))
    print(f"first call (compile, or load from numba's cache): {time.perf_counter() - t0:.2f} s")
    print(f"{'N':>6} {'numpy us':>9} {'compiled us':>11} {'ratio':>6} {'bit-identical':>14} "
          f"{'turns clamped':>13} {'speeds clamped':>14}")
    for n, reps in ((5, 20000), (100, 5000), (1000, 2000), (10000, 200)):
        out = (np.empty((n, 2)), np.empty((n, 2)), np.empty(n, bool), np.empty(n, bool))
        same = turns = speeds = 0
        for seed in range(20):
            v, u, lim = _inputs(n, seed)
            ref = admissible(v, u, dt, lim)
            _compiled(v, u, dt, lim, out)
            same += all(np.array_equal(a, b) for a, b in zip(
                out, (ref.velocity, ref.accel, ref.heading_clamped, ref.speed_clamped)))
            turns += int(ref.heading_clamped.sum())
            speeds += int(ref.speed_clamped.sum())
        t1 = time.perf_counter()
        for _ in range(reps):
            admissible(v, u, dt, lim)
        t2 = time.perf_counter()
        for _ in range(reps):
            _compiled(v, u, dt, lim, out)
        t3 = time.perf_counter()
        a, b = (t2 - t1) / reps * 1e6, (t3 - t2) / reps * 1e6
        print(f"{n:>6} {a:>9.1f} {b:>11.2f} {a / b:>6.1f} {f'{same}/20 runs':>14} "
              f"{turns:>13} {speeds:>14}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
