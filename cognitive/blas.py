"""One BLAS thread for the numerical work whose results are parameter sets.

OpenBLAS divides a product, a solve or an eigen-decomposition over its threads differently with
their number (on its Haswell and Zen kernels; its SkylakeX kernels happen not to), so the last
bits of the result depend on how many threads it runs. The iterative designs (the convex-concave
iteration with its bisection, differential evolution, Levenberg-Marquardt) turn such bits into
other parameter sets. And the thread count differs between processes of one machine: a dask
worker runs with one (its nanny sets ``OPENBLAS_NUM_THREADS=1``, and leaves it in the parent's
environment for every process started after it), a plain process with one per core. On an AMD
EPYC, a life run in a process that had run a fleet before and the same life in a fresh one gave
other first designs and so other bytes.

So the design, identification and analysis entry points run on one BLAS thread
(:func:`single_threaded`, with threadpoolctl; numpy's and scipy's OpenBLAS both). Their
matrices are tens of rows, where threads do not pay. Nested calls cost nothing more.
"""

from __future__ import annotations

import functools
import threading

import scipy.linalg  # noqa: F401  (scipy's OpenBLAS loaded beside numpy's before threadpoolctl lists them)
from threadpoolctl import threadpool_limits

__all__ = ["one_thread", "single_threaded", "numpy_avx512_off"]

_local = threading.local()  # per thread: the nesting depth and the outermost limits


class one_thread:
    """Context manager: BLAS on one thread inside (as it was after). Re-entrant, also as one
    instance entered twice: the outermost entry sets the limit and its exit restores it."""

    def __enter__(self):
        depth = getattr(_local, "depth", 0)
        if depth == 0:
            _local.limits = threadpool_limits(limits=1, user_api="blas")
        _local.depth = depth + 1
        return self

    def __exit__(self, *exc):
        _local.depth -= 1
        if _local.depth == 0:
            _local.limits.restore_original_limits()
            _local.limits = None
        return False


def single_threaded(fn):
    """``fn`` run inside :class:`one_thread`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with one_thread():
            return fn(*args, **kwargs)

    return wrapper


def numpy_avx512_off() -> dict[str, str]:
    """The environment that turns numpy's AVX-512 code paths off in a process started with it,
    where this CPU has them (``NPY_DISABLE_CPU_FEATURES``; numpy 2's AVX-512 dispatch level is
    ``X86_V4``): an AVX2 machine's float64 exp, log, power, ... on this one. Empty without them."""
    try:  # numpy 2
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # numpy 1.26
        from numpy.core._multiarray_umath import __cpu_features__
    off = [f for f, on in __cpu_features__.items() if on and (f.startswith("AVX512") or f == "X86_V4")]
    return {"NPY_DISABLE_CPU_FEATURES": " ".join(off)} if off else {}
