"""Observer design: steady-state Kalman gains with the CAN delay line appended to the state,
their grid for the controller search, the default gains, and gains by a direct search of the
error dynamics' spectral radius."""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov
from scipy.optimize import differential_evolution, minimize

from cognitive import linear as lin
from cognitive.blas import single_threaded
from cognitive.design.records import NominalPlant, template_set, with_parts
from controller.ekf import make_ekf
from controller.params import ParameterSet

__all__ = ["observer_model", "kalman_observer_gains", "observer_noise_Nm", "design_observer_gains",
           "kalman_observer_candidates", "default_kalman_gains"]  # fmt: skip


def observer_model(p: NominalPlant, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, G) of the observer's own prediction model (seed eq. 2 without gains, in contact):
    [w1, w2, dphi]' = F [w1, w2, dphi] + G T_mot."""
    a1 = ts / p.J1_kgm2
    a2 = ts / p.J2_kgm2
    C = p.stiffness_Nm_per_rad
    w1 = np.array([1.0, 0.0, -a1 * C])
    w2 = np.array([0.0, 1.0, a2 * C])
    dp = np.array([0.0, 0.0, 1.0]) + ts / 2 * (w1 - w2 + np.array([1.0, -1.0, 0.0]))
    F = np.vstack([w1, w2, dp])
    G = np.array([a1, 0.0, ts / 2 * a1])
    return F, G


@single_threaded
def kalman_observer_gains(
    p: NominalPlant,
    ts: float,
    delay_samples: int,
    torque_noise_Nm: float = 1.0,
    w1_noise_rad_s: float = 0.05,
    w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
    load_noise_Nm: float | None = None,
    load_walk_Nm: float = 0.0,
    frame_period_samples: int = 1,
) -> tuple[np.ndarray, float]:
    """Steady-state Kalman gains for the observer with the CAN delay line appended to the state.

    The process noise is a torque on each inertia (std ``torque_noise_Nm`` on J1 and
    ``load_noise_Nm``, default the same, on J2, where the load the model omits acts; per tick), the
    measurement noise that of w1 and of w2 (default: the quantisation of 0.5 rad/s as uniform
    noise). With ``load_walk_Nm > 0`` the observer has a load estimate, a random walk of that
    std per tick acting on J2, and the gains have a 4th row (``L_load``). The Riccati equation
    is solved by scipy; the gains of the delay-line rows are then dropped (the kernel keeps a
    ring of past *estimates*), so the error dynamics of the gains actually used are checked, and
    their spectral radius is returned beside the 3x2 (or 4x2) gains.

    ``frame_period_samples`` P > 1: the wheel speed arrives in frames every P ticks and the
    observer corrects with it only then (``ObserverParams.w2_frame_period_samples``). The
    filter is then periodic: the Riccati recursion is run over the period (w1 every tick, w2 at
    the arrivals) to its periodic steady state; the w2 gains are those of the arrival tick (the
    estimate's uncertainty grown over a period: larger than for a fresh value every tick) and the
    w1 gains their mean over the period's ticks (the kernel has one set), the spectral radius
    that of the period's error map, per tick.
    """
    F3, _ = observer_model(p, ts)
    N = delay_samples
    m = 4 if load_walk_Nm > 0.0 else 3
    n = m + N
    F = np.zeros((n, n))
    F[:3, :3] = F3
    if m == 4:
        a2 = ts / p.J2_kgm2
        F[1, 3] = -a2  # w2' = w2 + ts/J2 (T_gear - T_load)
        F[2, 3] = ts / 2.0 * a2  # and dphi's trapezoid sees it
        F[3, 3] = 1.0
    if N:
        F[m, 1] = 1.0
        for j in range(1, N):
            F[m + j, m - 1 + j] = 1.0
    H = np.zeros((2, n))
    H[0, 0] = 1.0
    H[1, m - 1 + N if N else 1] = 1.0
    # the same noise model as the EKF variant of the observer
    noise = make_ekf(p.J1_kgm2, p.J2_kgm2, p.stiffness_Nm_per_rad, p.backlash_half_width_rad, ts, N,
                     torque_noise_Nm, w1_noise_rad_s, w2_noise_rad_s, load_noise_Nm)  # fmt: skip
    R = noise.R
    Q = np.zeros((n, n))
    keep = [0, 1, 2] + list(range(m, n))
    Q[np.ix_(keep, keep)] = noise.Q
    if m == 4:
        Q[3, 3] = load_walk_Nm**2
    Pf = int(frame_period_samples)
    if Pf < 1:
        raise ValueError(f"frame_period_samples must be >= 1, got {frame_period_samples}")
    if Pf == 1:
        P = solve_discrete_are(F.T, H.T, Q, R)
        K = F @ P @ H.T @ np.linalg.inv(H @ P @ H.T + R)  # predictor form: x' = F x + G u + K (y - H x)
        L = K[:m]
    else:
        L = _periodic_kalman(F, H, Q, R, Pf)[:m]
    ps = with_parts(template_set(p, ts, N, frames=Pf), L=L)
    return L, lin.observer_spectral_radius(ps)


def _periodic_kalman(F, H, Q, R, P_frames: int, tol: float = 1e-9, max_periods: int = 2000) -> np.ndarray:
    """Gains (n x 2) of the periodic steady-state Kalman predictor with both measurements at
    the arrival tick and the first (w1) alone on the P - 1 ticks between: the w2 column of the
    arrival tick, the w1 column averaged over the period. The recursion starts from the
    stationary solution with the w2 noise variance times P (the same information per unit of
    time, spread over the ticks) and runs period by period until the covariance at the arrival
    tick settles (relative change < ``tol``)."""
    H1, R1 = H[:1], R[:1, :1]
    R_avg = R.copy()
    R_avg[1, 1] *= P_frames
    Pc = solve_discrete_are(F.T, H.T, Q, R_avg)

    FT = F.T.copy()
    i1 = int(np.flatnonzero(H1[0])[0])  # w1 is a state: H1 P = P[i1] (a scalar innovation)
    r1 = float(R1[0, 0])

    for _ in range(max_periods):
        P0 = Pc
        S = H @ Pc @ H.T + R
        K0 = F @ Pc @ H.T @ np.linalg.inv(S)
        Pc = F @ Pc @ FT + Q - K0 @ S @ K0.T
        k1 = np.zeros(F.shape[0])
        for _ in range(P_frames - 1):
            s1 = Pc[i1, i1] + r1
            K = F @ Pc[:, i1] / s1
            Pc = F @ Pc @ FT + Q - s1 * np.outer(K, K)
            k1 += K
        Pc = 0.5 * (Pc + Pc.T)
        if np.max(np.abs(Pc - P0)) <= tol * np.max(np.abs(Pc)):
            break
    return np.column_stack([(K0[:, 0] + k1) / P_frames, K0[:, 1]])


def observer_noise_Nm(ps: ParameterSet, w2_noise_rad_s: float) -> float:
    """Standard deviation of the T_gear_hat error caused by white noise of the given std on the
    delayed w2 measurement (e.g. its quantisation, Q/sqrt(12)), from the error dynamics actually
    run (a discrete Lyapunov equation); inf if those dynamics are unstable."""
    A = lin.observer_error_matrix(ps)
    if np.max(np.abs(np.linalg.eigvals(A))) >= 1.0:
        return math.inf
    L = np.asarray(ps.observer.L)
    Bv = np.zeros(A.shape[0])
    Bv[:3] = -L[:, 1]
    if lin.has_load_estimate(ps):
        Bv[3] = -ps.observer.L_load[1]
    X = solve_discrete_lyapunov(A, np.outer(Bv, Bv))
    return math.sqrt(max(X[2, 2], 0.0)) * ps.observer.stiffness_Nm_per_rad * w2_noise_rad_s


@single_threaded
def design_observer_gains(
    p: NominalPlant,
    ts: float,
    delay_samples: int,
    seed: int = 0,
    noise_weight_per_Nm: float = 0.0,
    w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
) -> tuple[np.ndarray, float]:
    """Observer gains that minimise the spectral radius of the error dynamics actually run
    (ring of past estimates included), with a small penalty on the gains' size, plus
    ``noise_weight_per_Nm`` times the T_gear_hat noise of :func:`observer_noise_Nm` (a faster
    observer passes more of the w2 quantisation on; this weight trades the two).

    Differential evolution over gains scaled to the plant (the dphi rows by 1/omega_0), seeded
    with the Kalman gains of :func:`kalman_observer_gains`, then Nelder-Mead. Returns the 3x2
    gains and the spectral radius they reach.
    """
    base = template_set(p, ts, delay_samples)
    w0 = 2.0 * math.pi * p.f0_hz
    scale = np.array([1.0, 1.0, 1.0, 1.0, 1.0 / w0, 1.0 / w0])

    def with_gains(y):
        x = y * scale
        L = ((x[0], x[1]), (x[2], x[3]), (x[4], x[5]))
        return base.model_copy(update={"observer": base.observer.model_copy(update={"L": L})})

    def rho(y):
        return lin.observer_spectral_radius(with_gains(y))

    def cost(y):
        r = rho(y) + 1e-4 * float(np.sum(y * y))
        if noise_weight_per_Nm > 0.0 and r < 1.0:
            r += noise_weight_per_Nm * observer_noise_Nm(with_gains(y), w2_noise_rad_s)
        return r

    bounds = [(-2.0, 2.0)] * 4 + [(-5.0, 5.0)] * 2
    rng = np.random.default_rng(seed)
    init = rng.uniform([b[0] for b in bounds], [b[1] for b in bounds], size=(90, 6))
    Lk, _ = kalman_observer_gains(p, ts, delay_samples)
    init[0] = np.clip(Lk.ravel() / scale, [b[0] for b in bounds], [b[1] for b in bounds])
    res = differential_evolution(cost, bounds, init=init, seed=seed, maxiter=200, tol=1e-8, polish=False)
    res = minimize(cost, res.x, method="Nelder-Mead", options=dict(maxiter=3000, xatol=1e-7, fatol=1e-10))
    L = (res.x * scale).reshape(3, 2)
    return L, rho(res.x)


#: the grid of the Kalman candidates (:func:`kalman_observer_candidates`) and of the default
#: gains' fallback (:func:`default_kalman_gains`): decades of process noise on J1 (scaled to the
#: plant), the J2 torque noise's ratio to it, the w2 noise's factor
KALMAN_DECADES = (-0.5, 0.0, 0.5, 1.0, 1.5, 2.0)
KALMAN_LOAD_RATIOS = (1.0, 10.0, 100.0)
KALMAN_W2_DISTRUST = (1.0, 4.0, 16.0)


def kalman_observer_candidates(p: NominalPlant, ts: float, delay_samples: int,
                               w1_noise_rad_s: float = 0.05, w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
                               decades: tuple[float, ...] = KALMAN_DECADES,
                               load_ratio: tuple[float, ...] = KALMAN_LOAD_RATIOS,
                               w2_distrust: tuple[float, ...] = KALMAN_W2_DISTRUST,
                               load_walk: tuple[float, ...] = (0.01, 0.1, 1.0),
                               max_load_bias: float | None = None, frame_period_samples: int = 1) -> list[np.ndarray]:
    """Steady-state Kalman gains over a grid: the process-noise torque on J1 (scaled to the
    plant: J1 w0 times the w1 noise, times 10**decades), that on J2 (times ``load_ratio``: the
    load the observer's model omits acts there) and the w2 noise std (times ``w2_distrust``);
    and, for observers with a load estimate (4x2 gains), the std of its random walk per tick
    (the same scale times ``load_walk``, with the J2 torque noise equal to J1's);
    those whose error dynamics as run (delay rows dropped) are stable and whose steady-state
    T_gear_hat error under a constant load (:func:`cognitive.linear.observer_load_bias`) is at
    most ``max_load_bias`` per Nm (a biased estimate puts the observer's backlash model on the
    wrong side of the gap at a zero crossing).

    A slower observer passes less of the model's high-frequency mismatch (the T_mot sample is
    held over a tick the motor torque moves in) on to T_gear_hat; one that trusts w2 less passes
    less of its quantisation (not white when the speed moves slowly: every change of the
    quantised value is a step); a faster one tracks plant changes better. The controller
    design picks among them."""
    w0 = 2.0 * math.pi * p.f0_hz
    scale = p.J1_kgm2 * w0 * max(w1_noise_rad_s, 1e-6)
    out = []
    options = [(r, 0.0) for r in load_ratio] + [(1.0, q) for q in load_walk]
    for m in w2_distrust:
        for r, q in options:
            for d in decades:
                tn = scale * 10.0**d
                L, rho = kalman_observer_gains(p, ts, delay_samples, tn, w1_noise_rad_s,
                                               max(w2_noise_rad_s, 1e-6) * m, tn * r, scale * q, frame_period_samples)
                if rho >= 0.999:
                    continue
                if max_load_bias is not None:
                    ps = with_parts(template_set(p, ts, delay_samples, frames=frame_period_samples), L=L)
                    if lin.observer_load_bias(ps) > max_load_bias:
                        continue
                out.append(L)
    return out


def default_kalman_gains(p: NominalPlant, ts: float, delay_samples: int, w1_noise_rad_s: float = 0.05,
                         w2_noise_rad_s: float = 0.5 / math.sqrt(12.0), frame_period_samples: int = 1) -> np.ndarray:
    """Steady-state Kalman gains with the delay line for a plant family: process-noise torque
    J1 w0 sigma_w1 sqrt(10) on each inertia (the middle of the grid of
    :func:`kalman_observer_candidates`, the point of the grid that served the convex design
    best over the first modes of benchmarks/cognitive.py). Where those gains are unstable as
    run (the kernel drops the delay line's rows: a heavy motor with a light wheel side leaves
    the mode to the delayed w2), the stable point of that grid nearest its middle (by the
    decades of process noise, then less w2 distrust, then less load noise); a ValueError where
    none of the grid is stable."""
    scale = p.J1_kgm2 * 2.0 * math.pi * p.f0_hz * max(w1_noise_rad_s, 1e-6)
    grid = sorted(((d, m, r) for d in KALMAN_DECADES for m in KALMAN_W2_DISTRUST for r in KALMAN_LOAD_RATIOS),
                  key=lambda g: (abs(g[0] - 0.5), g[0], g[1], g[2]))  # the middle (0.5, 1, 1) first
    for d, m, r in grid:
        tn = scale * 10.0**d
        L, rho = kalman_observer_gains(p, ts, delay_samples, tn, w1_noise_rad_s, max(w2_noise_rad_s, 1e-6) * m, tn * r,
                                       frame_period_samples=frame_period_samples)  # fmt: skip
        if rho < 1.0:
            return L
    raise ValueError(f"no Kalman observer of the default grid for {p} with a delay of {delay_samples} ticks is stable "
                     "as run (the kernel's observer drops the delay line's gains)")
