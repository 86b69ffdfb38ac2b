"""Counter-based random numbers: a pure function of (seed, counters), vectorised over arrays.

Every random draw in the simulator is ``uniform(seed, episode, frame, unit, stream)``, so a combat's
trajectory depends on its own seed only: not on the batch it runs in, nor on the order of draws.
The mixer is SplitMix64 (Steele, Lea and Flood 2014), applied once per counter.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _mix(z: np.ndarray) -> np.ndarray:
    z = z + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def hash64(*keys) -> np.ndarray:
    """A 64-bit hash of the broadcast integer arrays ``keys`` (each folded in with SplitMix64)."""
    with np.errstate(over="ignore"):
        z = np.zeros(np.broadcast_shapes(*(np.shape(k) for k in keys)), dtype=np.uint64)
        for k in keys:
            z = _mix(z ^ np.asarray(k).astype(np.uint64))
    return z


def uniform(*keys) -> np.ndarray:
    """Floats in [0, 1), one per element of the broadcast ``keys``."""
    return (hash64(*keys) >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))
