"""The vectorisable sine of the drive's tabulated multisines (sim.sine) against the C library's."""

import math

import numpy as np
import pytest
from numba import njit

from sim.sine import KERNEL_LIMIT, sin_fast, sin_kernel


@njit(cache=True)
def _kernel_of(x, out):
    for i in range(x.size):
        out[i] = sin_kernel(x[i])


@njit(cache=True)
def _fast_of(x, out):
    for i in range(x.size):
        out[i] = sin_fast(x[i])


def _ulps(x, f):
    out = np.empty_like(x)
    f(x, out)
    ref = np.array([math.sin(v) for v in x])
    return out, ref, np.abs(out - ref) / np.spacing(np.abs(ref))


@pytest.mark.parametrize("lo, hi, max_ulp", [(-10.0, 10.0, 1.0), (-1.0e-3, 1.0e-3, 1.0), (0.0, 3.0e4, 2.0),
                                             (-KERNEL_LIMIT, KERNEL_LIMIT, 2.0)])  # fmt: skip
def test_the_kernel_is_within_two_ulp_of_the_c_library(lo, hi, max_ulp):
    x = np.random.default_rng(0).uniform(lo, hi, 400_000)
    out, ref, ulp = _ulps(x, _kernel_of)
    assert ulp.max() <= max_ulp
    assert np.abs(out - ref).max() <= 2.3e-16
    assert np.mean(out == ref) > 0.75  # mostly the very same value


def test_the_kernel_at_the_quadrant_boundaries_and_special_values():
    k = np.arange(-1000, 1001, dtype=float)
    x = np.concatenate([k * (math.pi / 2), np.nextafter(k * (math.pi / 2), np.inf), np.nextafter(k * (math.pi / 2), -np.inf),
                        k * (math.pi / 4), [0.0, -0.0, 1e-300, -1e-300]])  # fmt: skip
    out, ref, _ = _ulps(x, _kernel_of)
    assert np.abs(out - ref).max() <= 2.3e-16
    assert np.all(np.abs(out) <= 1.0)
    out = np.empty(3)
    _fast_of(np.array([np.nan, np.inf, -np.inf]), out)
    assert np.all(np.isnan(out))


def test_sin_fast_is_the_c_library_beyond_the_kernels_range():
    x = np.array([KERNEL_LIMIT, -KERNEL_LIMIT * 3.0, 1.0e9, 1.0e300])
    out = np.empty_like(x)
    _fast_of(x, out)
    assert np.array_equal(out, np.sin(x)) or np.array_equal(out, np.array([math.sin(v) for v in x]))
    y = np.linspace(-KERNEL_LIMIT * 0.99, KERNEL_LIMIT * 0.99, 1001)
    a, b = np.empty_like(y), np.empty_like(y)
    _fast_of(y, a)
    _kernel_of(y, b)
    assert np.array_equal(a, b)
