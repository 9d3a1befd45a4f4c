"""eq. (14)'s compiled form (``kernels._admissible_step``): the same bits as
:func:`testbed.core.limits.admissible`, and its constant arguments for the kernels that run it
inside a control step (:mod:`testbed.fast.stepper`)."""

from __future__ import annotations

import numpy as np

from ..core.limits import Admissible, DynamicLimits, step_constants
from ..core.state import built
from . import kernels as _compiled


def kernel_constants(lim: DynamicLimits, dt: float) -> tuple:
    """eq. (14)'s constant arguments of its compiled form (``kernels._admissible_step``'s
    after v and u, before the outputs) for one (limits, dt), once: (dt, min_speed,
    max_speed, the turns' kind, tan, cos, sin, hover_speed, max_accel)."""
    c = lim.memo.get(("kernel", dt))
    if c is None:
        turns = step_constants(lim, dt)[0]
        c = lim.memo[("kernel", dt)] = (
            float(dt), lim.min_speed, lim.max_speed, turns.kind, turns.tan, turns.cos,
            turns.sin, lim.hover_speed, lim.max_accel)
    return c


def admissible(velocities: np.ndarray, u: np.ndarray, dt: float, lim: DynamicLimits,
               speed=None, speed_min=None) -> Admissible:
    """:func:`testbed.core.limits.admissible` compiled (``speed`` and ``speed_min`` are taken
    for the same call and not needed)."""
    kernel = _compiled.admissible_kernel()
    n = len(velocities)
    va, flags = np.empty((2, n, 2)), np.empty((2, n), dtype=bool)  # [vel, acc], [hc, sc]
    vel, acc, hc, sc = va[0], va[1], flags[0], flags[1]
    u = np.asarray(u, dtype=np.float64)  # (a float32 law's u: as numpy would promote it)
    kernel(velocities, u, *kernel_constants(lim, dt), vel, acc, hc, sc)
    return built(Admissible, velocity=vel, accel=acc, heading_clamped=hc, speed_clamped=sc)


def admissible_for(compiled: bool | None):
    """eq. (14) as a run takes it: the compiled form where numba is installed (None) or
    asked for (True), else the numpy form."""
    from ..core.limits import admissible as numpy_admissible

    return admissible if _compiled.use(compiled) else numpy_admissible
