"""A sine the compiler can vectorise, for the tabulated multisines of the drive.

Why it is written here: a drive's uneven pedal is a multisine of 24 (up to 512) components,
tabulated over the whole drive once per drive record (:mod:`sim.profiles`); a vehicle's life
builds one per epoch, because each epoch's drive has its own seed. With the C library's
``sin`` that table is a call per component and tick (1.44 M calls for 60 s at 1 kHz, 15 - 17
ms an epoch, a fifth of the life's epoch); numba cannot vectorise a call to it (no vector
math library is installed with it). :func:`sin_kernel` is plain arithmetic that LLVM
vectorises: a three-part Cody-Waite reduction by pi/2 (each part's product with the quadrant
exact for quadrants below 2**20) and the minimax polynomials of sine and cosine on
[-pi/4, pi/4] (the coefficients of FreeBSD's msun ``k_sin.c`` / ``k_cos.c``, the standard
ones), the quadrant chosen by selects. Measured: 60 000 ticks of 24 components in 1.9 ms
against 14.8 ms with ``math.sin`` (AVX-512 EPYC); within 2 ulp of ``math.sin`` (1 ulp for
|x| < 10; absolute error <= 2.3e-16; ``tests/sim/test_sine.py``). It is plain IEEE arithmetic
without fast-math, so it gives the same bits on every x86-64 (the C library's variant depends
on the CPU's FMA).

:func:`sin_fast` is the same for any argument: the kernel below :data:`KERNEL_LIMIT`, the C
library's ``sin`` beyond (a drive's argument ``omega t + phase`` reaches that after 36 hours at
2 Hz).
"""

from __future__ import annotations

import math

from numba import njit

__all__ = ["sin_kernel", "sin_fast", "KERNEL_LIMIT"]

#: |x| below which :func:`sin_kernel` holds (its quadrant index below 2**20)
KERNEL_LIMIT = 1.6e6

_INV_PIO2 = 6.36619772367581382433e-01  # 2 / pi
# pi / 2 in three parts of 33 significant bits each (and the rest, 8.5e-32, left out)
_PIO2_1 = 1.57079632673412561417e00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_3 = 2.02226624871116645580e-21
# sin(r) = r + r^3 (S1 + r^2 (S2 + ...)), cos(r) = 1 - r^2 / 2 + r^4 (C1 + r^2 (C2 + ...)) on |r| <= pi/4
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True, forceinline=True)
def sin_kernel(x):
    """sin(x) for |x| < :data:`KERNEL_LIMIT`, branch-free (selects only)."""
    n = math.floor(x * _INV_PIO2 + 0.5)  # the nearest quadrant
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_3
    q = n - 4.0 * math.floor(n * 0.25)  # n mod 4, as a float (0, 1, 2, 3)
    z = r * r
    s = r + (z * r) * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    c = 1.0 - (0.5 * z - z * (z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))))
    v = c if (q == 1.0 or q == 3.0) else s
    return -v if q >= 2.0 else v


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True, forceinline=True)
def sin_fast(x):
    """sin(x) for any x: :func:`sin_kernel` below :data:`KERNEL_LIMIT`, ``math.sin`` beyond."""
    if abs(x) < KERNEL_LIMIT:
        return sin_kernel(x)
    return math.sin(x)
