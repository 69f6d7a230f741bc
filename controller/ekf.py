"""Extended Kalman variant of the observer: time-varying gains from the same model (seed eq. 2
with the errata, backlash included), linearised explicitly at every tick.

State ``x = [w1, w2, dphi, w2(k-1), ..., w2(k-N)]``: the CAN delay line is part of the state,
so the delayed measurement is ``y2 = x[2 + N]`` (``x[1]`` for N = 0) and the covariance knows
how old it is. Order at tick k (filter form): *update* with y(k) = [w1(k), w2_meas(k)] (the w2
row only when w2 is valid and finite; nothing at all when w1 is not finite), then *predict* to
k+1 with T_mot(k). ``T_gear_hat(k)`` is taken from the updated state. The Jacobian of the
backlash is 1 outside the dead zone and 0 inside.

Compiled, allocation-free: covariance and work arrays live in the state record. The kernel is
checked against filterpy's ExtendedKalmanFilter in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["EKFParams", "EKFState", "make_ekf", "initial_ekf_state", "ekf_step", "f_model", "jacobian"]


@dataclass(frozen=True)
class EKFParams:
    """Model and noise of the EKF observer (read only)."""

    J1_kgm2: float
    J2_kgm2: float
    stiffness_Nm_per_rad: float
    backlash_half_width_rad: float
    sample_time_s: float
    delay_samples: int
    Q: np.ndarray  # process noise covariance, (n, n)
    R: np.ndarray  # measurement noise covariance, (2, 2)

    @property
    def n(self) -> int:
        return 3 + self.delay_samples

    def record(self) -> np.ndarray:
        return np.array([self.sample_time_s / self.J1_kgm2, self.sample_time_s / self.J2_kgm2,
                         self.sample_time_s / 2.0, self.stiffness_Nm_per_rad, self.backlash_half_width_rad])


@dataclass
class EKFState:
    """x (n), P (n, n) and work arrays; advanced in place by :func:`ekf_step`."""

    x: np.ndarray
    P: np.ndarray
    work: np.ndarray


def make_ekf(J1_kgm2, J2_kgm2, stiffness_Nm_per_rad, backlash_half_width_rad, sample_time_s, delay_samples,
             torque_noise_Nm=1.0, w1_noise_rad_s=0.05, w2_noise_rad_s=0.5 / np.sqrt(12.0),
             load_noise_Nm=None) -> EKFParams:
    """EKF parameters; process noise is a torque on each inertia (std per tick): ``torque_noise_Nm``
    on J1 and ``load_noise_Nm`` (default: the same) on J2, where the load the model omits
    acts; as in :func:`cognitive.design.kalman_observer_gains`."""
    n = 3 + delay_samples
    ts = sample_time_s
    G = np.zeros((n, 2))
    G[0, 0] = ts / J1_kgm2
    G[1, 1] = ts / J2_kgm2
    G[2] = ts / 2.0 * (G[0] - G[1])
    tl = torque_noise_Nm if load_noise_Nm is None else load_noise_Nm
    Q = G @ np.diag([torque_noise_Nm**2, tl**2]) @ G.T + 1e-12 * np.eye(n)
    R = np.diag([w1_noise_rad_s**2, w2_noise_rad_s**2])
    Q.flags.writeable = False
    R.flags.writeable = False
    return EKFParams(J1_kgm2, J2_kgm2, stiffness_Nm_per_rad, backlash_half_width_rad, sample_time_s, delay_samples, Q, R)


def initial_ekf_state(p: EKFParams, x0: np.ndarray | None = None, P0: float = 1.0) -> EKFState:
    n = p.n
    x = np.zeros(n) if x0 is None else np.array(x0, dtype=float)
    return EKFState(x, np.eye(n) * P0, np.zeros(3 * n * n + 8 * n))


@njit(cache=True)
def f_model(rec, x, Tm, out):
    """x(k+1) = f(x(k), T_mot(k)) of the observer model (seed eq. 2 without gains)."""
    a1, a2, h, C, phiB = rec[0], rec[1], rec[2], rec[3], rec[4]
    n = x.size
    N = n - 3
    e = x[2] - min(max(x[2], -phiB), phiB)
    Tg = C * e
    w1n = x[0] + a1 * (Tm - Tg)
    w2n = x[1] + a2 * Tg
    out[2] = x[2] + h * (w1n - w2n + x[0] - x[1])
    for j in range(N - 1, 0, -1):
        out[3 + j] = x[2 + j]
    if N > 0:
        out[3] = x[1]
    out[0] = w1n
    out[1] = w2n


@njit(cache=True)
def jacobian(rec, x, F):
    """df/dx at x (the backlash's slope: 1 in contact, 0 in the dead zone)."""
    a1, a2, h, C, phiB = rec[0], rec[1], rec[2], rec[3], rec[4]
    n = x.size
    F[:, :] = 0.0
    g = C if (x[2] > phiB or x[2] < -phiB) else 0.0
    F[0, 0] = 1.0
    F[0, 2] = -a1 * g
    F[1, 1] = 1.0
    F[1, 2] = a2 * g
    # dphi' = dphi + h*(w1' - w2' + w1 - w2)
    F[2, 0] = h * (F[0, 0] + 1.0)
    F[2, 1] = h * (-F[1, 1] - 1.0)
    F[2, 2] = 1.0 + h * (F[0, 2] - F[1, 2])
    if n > 3:
        F[3, 1] = 1.0
        for j in range(1, n - 3):
            F[3 + j, 2 + j] = 1.0


@njit(cache=True)
def _update_row(x, P, r, idx, z, tmp):
    """Scalar measurement update with y = x[idx], noise variance r (sequential processing)."""
    n = x.size
    s = P[idx, idx] + r
    innov = z - x[idx]
    for a in range(n):
        tmp[a] = P[a, idx] / s  # Kalman gain column
    for a in range(n):
        x[a] += tmp[a] * innov
    for a in range(n):
        pa = P[idx, a]
        tmp[n + a] = pa
    for a in range(n):
        for b in range(n):
            P[a, b] -= tmp[a] * tmp[n + b]


@njit(cache=True)
def ekf_step(rec, Q, R, x, P, work, w1, w2m, w2_valid, Tm):
    """One tick; returns T_gear_hat(k) from the updated state. x, P, work are updated in place.

    The two measurements are processed one after the other (their noises are uncorrelated: R
    is diagonal), which equals the joint update.
    """
    n = x.size
    N = n - 3
    tmp = work[: 2 * n]
    ok1 = w1 - w1 == 0.0
    if ok1:
        _update_row(x, P, R[0, 0], 0, w1, tmp)
        if w2_valid != 0.0 and w2m - w2m == 0.0:
            _update_row(x, P, R[1, 1], 2 + N if N > 0 else 1, w2m, tmp)
    phiB = rec[4]
    Tgh = rec[3] * (x[2] - min(max(x[2], -phiB), phiB))
    if not (Tm - Tm == 0.0):
        return Tgh  # no prediction without T_mot: hold
    F = work[2 * n : 2 * n + n * n].reshape(n, n)
    FP = work[2 * n + n * n : 2 * n + 2 * n * n].reshape(n, n)
    xn = work[2 * n + 2 * n * n : 3 * n + 2 * n * n]
    jacobian(rec, x, F)
    f_model(rec, x, Tm, xn)
    for a in range(n):
        x[a] = xn[a]
    for a in range(n):
        for b in range(n):
            acc = 0.0
            for c in range(n):
                acc += F[a, c] * P[c, b]
            FP[a, b] = acc
    for a in range(n):
        for b in range(n):
            acc = Q[a, b]
            for c in range(n):
                acc += FP[a, c] * F[b, c]
            P[a, b] = acc
    return Tgh


def step(p: EKFParams, state: EKFState, w1: float, w2m: float, w2_valid: float, Tm: float) -> float:
    """Per-tick API: T_gear_hat(k); the state is advanced in place."""
    return ekf_step(p.record(), p.Q, p.R, state.x, state.P, state.work, w1, w2m, w2_valid, Tm)
