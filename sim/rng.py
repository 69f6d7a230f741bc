"""Counter-based random numbers for compiled kernels.

A random value is a pure function of a 64-bit *key* (one per vehicle and stream, derived from
``numpy.random.SeedSequence``) and a *counter* (the absolute tick). So a run gives the same
numbers chunked or straight through, on one thread or many, in a batch or alone; and the
kernels hold no generator state. The mixer is the splitmix64 finaliser (Steele, Lea, Flood 2014).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["mix64", "uniform", "normal_approx", "stream_keys", "key_to_float", "float_to_key"]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_S32 = np.uint64(32)
_LO32 = np.uint64(0xFFFFFFFF)
_INV53 = 1.0 / 9007199254740992.0  # 2**-53
_INV32 = 1.0 / 4294967296.0  # 2**-32
_SQRT3 = 1.7320508075688772


@njit(cache=True)
def mix64(key, counter):
    """splitmix64 of ``key + (counter+1) * golden``; both are uint64."""
    z = key + (counter + np.uint64(1)) * _GOLDEN
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True)
def uniform(key, counter):
    """Uniform in [0, 1) with 53 random bits."""
    return np.float64(mix64(key, counter) >> _S11) * _INV53


@njit(cache=True)
def normal_approx(key, counter):
    """Zero-mean, unit-variance noise: Irwin-Hall sum of four 32-bit uniforms, scaled.

    Bounded at +-2*sqrt(3) (3.46 sigma); no transcendental call, so lane loops stay vectorised.
    """
    a = mix64(key, counter)
    b = mix64(key ^ _M2, counter)
    s = (
        np.float64(a & _LO32)
        + np.float64(a >> _S32)
        + np.float64(b & _LO32)
        + np.float64(b >> _S32)
    ) * _INV32
    return (s - 2.0) * _SQRT3


def stream_keys(seed: int, vehicle_ids, n_streams: int) -> np.ndarray:
    """Keys of shape (n_vehicles, n_streams); vehicle v's come from the v-th child of
    ``SeedSequence(seed)`` (``SeedSequence(seed, spawn_key=(v,))``, the same as ``spawn``)."""
    ids = np.atleast_1d(np.asarray(vehicle_ids, dtype=np.int64))
    return np.array(
        [np.random.SeedSequence(seed, spawn_key=(int(v),)).generate_state(n_streams, np.uint64) for v in ids],
        dtype=np.uint64,
    ).reshape(ids.size, n_streams)


def key_to_float(key: np.ndarray) -> np.ndarray:
    """Store 52-bit keys exactly in a float64 bank (the top 12 bits are dropped)."""
    return (np.asarray(key, dtype=np.uint64) >> np.uint64(12)).astype(np.float64)


@njit(cache=True)
def float_to_key(x):
    return np.uint64(x)
