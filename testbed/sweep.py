"""Repeated runs of one scenario over seeds, on any executor (Monte Carlo).

A scenario and a summary are plain picklable data, so the work is a pure function
``run_seed(scenario, seed) -> summary`` mapped over seeds by a
``concurrent.futures``-style executor: a process pool here, a Dask client's executor
later. Results come back in seed order whatever the executor's completion order.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
from concurrent.futures import Executor, ProcessPoolExecutor


def run_seed(scenario, seed: int) -> dict:
    """Fly ``scenario`` with ``seed`` (no recording, no trajectory kept); its summary."""
    from .sim import simulate

    sc = dataclasses.replace(scenario, seed=int(seed))
    return simulate(sc, keep_trajectory=False, keep_series=False).summary


SEED_MAX = 2**63 - 1  # a scenario's seed is a TOML (64-bit) integer


def parse_seeds(text: str, limit: int = 10_000) -> list[int]:
    """``"0-19"`` -> [0..19]; ``"1,5,9"``; ``"0-3,10"``. At most ``limit`` seeds (counted
    before any list is made), each in 0..2^63-1."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if len(part) > 41:
            raise ValueError(f"{part[:20]!r}...: not a seed or a range of seeds")
        lo, dash, hi = part.partition("-")
        a, b = int(lo), int(hi) if dash else int(lo)
        for v in (a, b):
            if not 0 <= v <= SEED_MAX:
                raise ValueError(f"seed {v} is outside 0..{SEED_MAX}")
        if b < a:
            raise ValueError(f"seed range {part!r} is empty")
        if len(seeds) + (b - a + 1) > limit:
            raise ValueError(f"{len(seeds) + (b - a + 1)} seeds or more exceed the limit of "
                             f"{limit} (raise it with --max-seeds N)")
        seeds.extend(range(a, b + 1))
    if not seeds:
        raise ValueError("no seeds")
    return seeds


def repeat(scenario, seeds, executor: Executor | None = None, workers: int | None = None) -> list[dict]:
    """Summaries of ``scenario`` for each seed, in seed order.

    executor: any object with ``map`` (concurrent.futures). Default: a process pool with
    one worker per core (none when there is one seed or one core).
    """
    seeds = list(seeds)
    if executor is not None:
        return list(executor.map(run_seed, [scenario] * len(seeds), seeds))
    workers = workers or min(len(seeds), os.cpu_count() or 1)
    if workers <= 1:
        return [run_seed(scenario, s) for s in seeds]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(run_seed, [scenario] * len(seeds), seeds))


def flatten(summary: dict, prefix: str = "") -> dict:
    """Numeric leaves of a summary by dotted key (booleans count as 0/1)."""
    out = {}
    for k, v in summary.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        elif isinstance(v, bool):
            out[key] = float(v)
        elif isinstance(v, (int, float)) and v is not None:
            out[key] = float(v)
    return out


def describe(summaries: list[dict]) -> dict[str, dict]:
    """min / median / max (and how many runs had a value) of every numeric summary key."""
    flat = [flatten(s) for s in summaries]
    keys = sorted({k for f in flat for k in f})
    table = {}
    for k in keys:
        vals = [f[k] for f in flat if k in f and not math.isnan(f[k])]
        if not vals:
            continue
        table[k] = {"min": min(vals), "median": statistics.median(vals), "max": max(vals),
                    "n": len(vals)}
    return table
