"""Counter-based draws in plain Python: the independent reference of
``testbed.core.draws``. SplitMix64 (Steele, Lea and Flood, OOPSLA 2014) on Python ints
masked to 64 bits: h <- finalise(h + gamma + word) for each key word (seed, stream, a,
b); 53 bits of the result as a uniform in [0, 1); Box-Muller's cosine branch on the
uniforms of keys (a, 2 b) and (a, 2 b + 1) as a standard normal.
"""

from __future__ import annotations

import math

MASK = (1 << 64) - 1
GOLDEN, M1, M2 = 0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB
S_DELAY, S_DROP, S_STATE, S_PHASE, S_NOISE_X, S_NOISE_Y = 1, 2, 3, 4, 5, 6


def mix(h: int, word: int) -> int:
    """SplitMix64: h plus the golden gamma plus word, then the finaliser (mod 2^64)."""
    z = (h + GOLDEN + word) & MASK
    z = ((z ^ (z >> 30)) * M1) & MASK
    z = ((z ^ (z >> 27)) * M2) & MASK
    return z ^ (z >> 31)


def uniform(seed: int, stream: int, a: int, b: int) -> float:
    """The top 53 bits of the hash of (seed, stream, a, b), times 2^-53: in [0, 1)."""
    h = mix(mix(mix(mix(0, seed), stream), a), b)
    return (h >> 11) * 2.0 ** -53


def gauss(seed: int, stream: int, a: int, b: int) -> float:
    """A standard normal fixed by (seed, stream, a, b)."""
    u1, u2 = uniform(seed, stream, a, 2 * b), uniform(seed, stream, a, 2 * b + 1)
    return math.sqrt(-2.0 * math.log(1.0 - u1)) * math.cos(2.0 * math.pi * u2)
