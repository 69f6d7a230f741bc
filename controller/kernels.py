"""Real-time kernels of the seed's damping structure: delayed-measurement observer (seed eq. 2,
with the errata of DESIGN.md) and a third-order DF2T damping controller G_c(z).

Kernels follow :mod:`sim.layout`'s lane convention without importing it: a parameter bank ``P``
(read only), a state bank ``S`` and a ring ``R`` (the observer's delay line of past w2_hat),
each addressed as ``base + field*W + lane``. With ``W = 1`` and base 0 they are plain 1-D
records, which is the per-tick form.

Order inside :func:`seed_step` at tick k (all values belong to tick k unless stated):

1. ``e1 = w1(k) - w1_hat(k)``; the ring yields ``w2_hat(k-N)`` and stores ``w2_hat(k)``;
   ``e2 = w2_meas(k) - w2_hat(k-N)`` if w2 is valid, else 0 (w2 correction off).
2. ``T_gear_hat(k) = C*b(dphi_hat(k))``.
3. Controller, DF2T: ``y = b0*u + z1; z1 = b1*u - a1*y + z2; z2 = b2*u - a2*y + z3;
   z3 = b3*u - a3*y`` with ``u = T_gear_hat(k)``; ``T_ctrl = clip(y, +-T_ctrl_max)`` (the filter
   states use the unsaturated y); ``T_ref(k) = T_driver(k) + T_ctrl(k)``.
4. Observer update to tick k+1 with ``T_mot(k)`` and the e1, e2 of step 1::

       w1_hat += ts/J1*(T_mot - T_gear_hat) + L11*e1 + L12*e2
       w2_hat += ts/J2*T_gear_hat           + L21*e1 + L22*e2
       dphi_hat += ts/2*(w1_hat' - w2_hat' + w1_hat - w2_hat) + L31*e1 + L32*e2
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, types
from numba.extending import intrinsic

__all__ = ["CTRL_FIELDS", "CTRL_STATE_FIELDS", "seed_record", "initial_controller_state", "seed_step"]

CTRL_FIELDS = (
    "ts_J1", "ts_J2", "half_ts", "C", "phiB",
    "L11", "L12", "L21", "L22", "L31", "L32",
    "b0", "b1", "b2", "b3", "a1", "a2", "a3",
    "T_ctrl_max",
)  # fmt: skip
CTRL_STATE_FIELDS = ("w1h", "w2h", "dphih", "z1", "z2", "z3")

(TS_J1, TS_J2, HALF_TS, C_, PHIB, L11, L12, L21, L22, L31, L32,
 B0, B1, B2, B3, A1, A2, A3, TMAX) = range(len(CTRL_FIELDS))  # fmt: skip
W1H, W2H, DPHIH, Z1, Z2, Z3 = range(len(CTRL_STATE_FIELDS))


def _finite(name: str, x: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} must be finite, got {x.tolist()}")
    return x


def seed_record(
    *,
    J1_kgm2: float,
    J2_kgm2: float,
    stiffness_Nm_per_rad: float,
    backlash_half_width_rad: float,
    L: np.ndarray,
    b: np.ndarray,
    a: np.ndarray,
    sample_time_s: float,
    T_ctrl_max_Nm: float,
) -> np.ndarray:
    """Parameter record of the observer and controller (read-only float64 array).

    ``L`` is the 3x2 gain matrix (rows w1_hat, w2_hat, dphi_hat; columns the w1 error and the
    delayed w2 error); ``b`` and ``a`` are the numerator and denominator of G_c(z) in powers of
    z^-1, length 4 each; ``a`` is normalised so that ``a[0] = 1``.
    """
    L = _finite("L", np.asarray(L, dtype=np.float64))
    b = _finite("b", np.asarray(b, dtype=np.float64))
    a = _finite("a", np.asarray(a, dtype=np.float64))
    if L.shape != (3, 2):
        raise ValueError(f"L must have shape (3, 2), got {L.shape}")
    if b.shape != (4,) or a.shape != (4,):
        raise ValueError(f"b and a must have 4 coefficients each (third order), got {b.shape} and {a.shape}")
    if a[0] == 0.0:
        raise ValueError("a[0] must not be 0")
    for name, v in (("J1_kgm2", J1_kgm2), ("J2_kgm2", J2_kgm2), ("sample_time_s", sample_time_s)):
        if not (np.isfinite(v) and v > 0.0):
            raise ValueError(f"{name} must be finite and > 0, got {v}")
    for name, v in (
        ("stiffness_Nm_per_rad", stiffness_Nm_per_rad),
        ("backlash_half_width_rad", backlash_half_width_rad),
        ("T_ctrl_max_Nm", T_ctrl_max_Nm),
    ):
        if not (np.isfinite(v) and v >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {v}")
    if a[0] != 1.0:
        b, a = b / a[0], a / a[0]
    rec = np.array(
        [sample_time_s / J1_kgm2, sample_time_s / J2_kgm2, sample_time_s / 2.0, stiffness_Nm_per_rad,
         backlash_half_width_rad, *L.ravel(), *b, *a[1:], T_ctrl_max_Nm],
        dtype=np.float64,
    )  # fmt: skip
    rec.flags.writeable = False
    return rec


def initial_controller_state() -> np.ndarray:
    return np.zeros(len(CTRL_STATE_FIELDS))


def _at_py(base, field, W, lane):
    return np.uint64(base + field * W + lane)


@intrinsic
def _at_intrinsic(typingctx, base, field, W, lane):
    # The lane addressing of sim.layout.at, emitted in place. A copy because the real-time
    # layer imports no other layer (DESIGN.md); both index the same layout.
    sig = types.uint64(types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        b, f, w, i = args
        return builder.add(builder.add(b, builder.mul(f, w)), i)

    return sig, codegen


lane_at = _at_py if numba.config.DISABLE_JIT else _at_intrinsic


@njit
def dead_zone(x, phiB):
    """Backlash function b(x) of the observer model: x -+ phiB outside the dead zone, else 0."""
    return x - min(max(x, -phiB), phiB)


def _seed_step_py(P, pb, S, sb, R, rb, W, i, oslot, n_delay, w1, w2m, w2_valid, Tmot, Tdrv):
    """One tick of observer and controller for lane i; returns (T_ref, T_ctrl, T_gear_hat).

    ``oslot`` is the ring slot of this tick (k mod n_delay); with ``n_delay = 0`` the w2
    correction compares with the current w2_hat.
    """
    w1h = S[lane_at(sb, W1H, W, i)]
    w2h = S[lane_at(sb, W2H, W, i)]
    dph = S[lane_at(sb, DPHIH, W, i)]
    e1 = w1 - w1h
    if n_delay > 0:
        w2h_del = R[lane_at(rb, oslot, W, i)]
        R[lane_at(rb, oslot, W, i)] = w2h
    else:
        w2h_del = w2h
    e2 = w2m - w2h_del if w2_valid != 0.0 else 0.0
    Tgh = P[lane_at(pb, C_, W, i)] * dead_zone(dph, P[lane_at(pb, PHIB, W, i)])
    # DF2T third order
    y = P[lane_at(pb, B0, W, i)] * Tgh + S[lane_at(sb, Z1, W, i)]
    S[lane_at(sb, Z1, W, i)] = P[lane_at(pb, B1, W, i)] * Tgh - P[lane_at(pb, A1, W, i)] * y + S[lane_at(sb, Z2, W, i)]
    S[lane_at(sb, Z2, W, i)] = P[lane_at(pb, B2, W, i)] * Tgh - P[lane_at(pb, A2, W, i)] * y + S[lane_at(sb, Z3, W, i)]
    S[lane_at(sb, Z3, W, i)] = P[lane_at(pb, B3, W, i)] * Tgh - P[lane_at(pb, A3, W, i)] * y
    tmax = P[lane_at(pb, TMAX, W, i)]
    Tc = min(max(y, -tmax), tmax)
    # observer update
    w1n = w1h + P[lane_at(pb, TS_J1, W, i)] * (Tmot - Tgh) + P[lane_at(pb, L11, W, i)] * e1 + P[lane_at(pb, L12, W, i)] * e2
    w2n = w2h + P[lane_at(pb, TS_J2, W, i)] * Tgh + P[lane_at(pb, L21, W, i)] * e1 + P[lane_at(pb, L22, W, i)] * e2
    S[lane_at(sb, DPHIH, W, i)] = (
        dph
        + P[lane_at(pb, HALF_TS, W, i)] * (w1n - w2n + w1h - w2h)
        + P[lane_at(pb, L31, W, i)] * e1
        + P[lane_at(pb, L32, W, i)] * e2
    )
    S[lane_at(sb, W1H, W, i)] = w1n
    S[lane_at(sb, W2H, W, i)] = w2n
    return Tdrv + Tc, Tc, Tgh


#: for Python callers (tests, debugging; not cached, so it never shares a cache entry with the
#: variant below); compiled code calls the variant below
seed_step = njit(error_model="numpy")(_seed_step_py)
#: compiled-only variant (no CPython wrapper: cheaper to compile; never call it from Python),
#: inlined by LLVM into the loop's runners (``forceinline`` set here, as ``controller.rt.rt_step_kernel``)
seed_step_kernel = njit(cache=True, error_model="numpy", _nrt=False, no_cpython_wrapper=True, forceinline=True)(_seed_step_py)

