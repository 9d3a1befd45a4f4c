"""Counter-based random draws: a value fixed by its key alone, whichever path asks for it.

A run's links and sensors draw per message, per link and per step; with a generator
that advances, the values would depend on the order in which a loop visits them, and a
compiled step and the loop's parts could not agree bit for bit. Here a draw is a hash of
its key instead: ``uniform(seed, stream, a, b)`` is the same number wherever and whenever
it is computed. The hash is SplitMix64's finaliser (Steele, Lea and Flood, "Fast
splittable pseudorandom number generators", OOPSLA 2014), applied once per key word.

stream: what the draw is for (the ``S_*`` constants), so two uses of one key differ.
"""

from __future__ import annotations

import math

import numpy as np

from .jit import law

S_DELAY, S_DROP, S_STATE, S_PHASE, S_NOISE_X, S_NOISE_Y = range(1, 7)

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_UNIT = 1.0 / 9007199254740992.0  # 2^-53


@law(inline=True)
def mix(h, word):
    """SplitMix64's step: h advanced by the golden gamma plus ``word``, then finalised."""
    z = h + _GOLDEN + np.uint64(word)
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@law(inline=True)
def uniform(seed, stream, a, b):
    """A uniform draw in [0, 1) fixed by (seed, stream, a, b), all non-negative integers
    below 2^63: 53 bits of the hash of the four words."""
    h = mix(mix(mix(mix(np.uint64(0), seed), stream), a), b)
    return float(h >> _S11) * _UNIT


@law(inline=True)
def gauss(seed, stream, a, b):
    """A standard normal draw fixed by (seed, stream, a, b): Box-Muller on two uniforms
    (keys (a, 2 b) and (a, 2 b + 1)), the cosine branch."""
    u1 = uniform(seed, stream, a, 2 * b)
    u2 = uniform(seed, stream, a, 2 * b + 1)
    return math.sqrt(-2.0 * math.log(1.0 - u1)) * math.cos(2.0 * math.pi * u2)
