"""What the compiled form of eq. (14) buys, per call (testbed.fast.kernels, numba).

It times ``testbed.core.limits.admissible`` (numpy) and its compiled form
(``testbed.fast.limits``), per call and in one process:

- the time of the numpy function and of the compiled loop, for N = 5 ... 10000;
- whether the two agree bit for bit (velocity, acceleration and both flags) over random
  inputs that include clamped turns, clamped speeds and UAVs at rest.

Needs the ``fast`` extra (numba). Not run in CI (tests/test_compiled.py checks the bits).

    python benchmarks/compiled_probe.py
"""

from __future__ import annotations

import sys
import time

import numpy as np

from testbed.fast import kernels as compiled
from testbed.fast.limits import kernel_constants
from testbed.core.limits import DynamicLimits, admissible

if not compiled.available():  # pragma: no cover - the probe's one requirement
    sys.exit("compiled_probe.py: needs numba (pip install -e '.[fast]')")


def _inputs(n: int, seed: int):
    rng = np.random.default_rng(seed)
    v = rng.normal(0.0, 5.0, (n, 2))
    v[rng.uniform(size=n) < 0.05] = 0.0  # some at rest
    u = rng.normal(0.0, 80.0, (n, 2))
    lim = DynamicLimits(np.zeros(n), np.full(n, 15.0), np.full(n, 0.5), np.full(n, 0.5),
                        np.where(rng.uniform(size=n) < 0.5, 300.0, np.inf))
    return v, u, lim


def _compiled(v, u, dt, lim, out):
    compiled.admissible_kernel()(v, u, *kernel_constants(lim, dt), *out)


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
