"""Linear analysis of the damping loop in contact (backlash closed): plant, CAN delay, observer
and G_c(z) as one discrete system; closed-loop poles, damping ratios, the loop transfer at the
controller output and its modulus margin; the observer's error dynamics with the delay line.

Every model here is built by applying the same linear tick map that the real-time kernels
run (seed eq. 2 with the errata; G_c as differencer + DF2T) to unit vectors, so the analysis
cannot drift from the implementation; the plant is the design two-mass model (seed eq. 1)
with its motor torque loop, discretised exactly (zero-order hold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from controller.params import ParameterSet

__all__ = [
    "PlantLinear",
    "plant_linear",
    "LoopModel",
    "loop_model",
    "damping_ratio",
    "mode_frequency_hz",
    "closed_loop_poles",
    "drive_train_mode",
    "modulus_margin",
    "open_loop_response",
    "observer_error_matrix",
    "observer_spectral_radius",
]


@dataclass(frozen=True)
class PlantLinear:
    """The design plant in contact, discretised: x' = A x + B T_ref; x = [w1, w2, dphi, Tm, dTm]."""

    A: np.ndarray
    B: np.ndarray
    ts: float
    f0_hz: float


def plant_linear(J1, J2, C, d, motor_bandwidth_hz, motor_damping_ratio, c1, ts) -> PlantLinear:
    """Exact ZOH discretisation of the two-mass model with backlash closed (linear in contact)."""
    wm = 2.0 * math.pi * motor_bandwidth_hz
    Ac = np.array(
        [
            [-d / J1, d / J1, -C / J1, 1.0 / J1, 0.0],
            [d / J2, -(d + c1) / J2, C / J2, 0.0, 0.0],
            [1.0, -1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 0.0, -wm * wm, -2.0 * motor_damping_ratio * wm],
        ]
    )
    Bc = np.array([0.0, 0.0, 0.0, 0.0, wm * wm])
    M = np.zeros((6, 6))
    M[:5, :5] = Ac * ts
    M[:5, 5] = Bc * ts
    E = expm(M)
    f0 = math.sqrt(C * (1.0 / J1 + 1.0 / J2)) / (2.0 * math.pi)
    return PlantLinear(E[:5, :5], E[:5, 5], ts, f0)


def damping_ratio(z: np.ndarray, ts: float) -> np.ndarray:
    """Damping ratio of discrete poles, via s = ln(z)/ts."""
    s = np.log(np.asarray(z, dtype=complex)) / ts
    return -s.real / np.maximum(np.abs(s), 1e-300)


def mode_frequency_hz(z: np.ndarray, ts: float) -> np.ndarray:
    """Natural frequency of discrete poles, |ln(z)| / (2 pi ts)."""
    return np.abs(np.log(np.asarray(z, dtype=complex))) / (2.0 * math.pi * ts)


# --- the loop as one linear tick map ---------------------------------------------------------


@dataclass(frozen=True)
class LoopModel:
    """ξ' = A ξ + B T_driver (closed loop), and the loop opened at T_ctrl: ξ' = Ao ξ + Bo v,
    T_gear_hat = Co ξ (the controller state is then outside the loop, see Gc)."""

    A: np.ndarray
    B: np.ndarray
    Ao: np.ndarray
    Bo: np.ndarray
    Co: np.ndarray
    ts: float
    f0_hz: float
    n_plant: int
    ps: ParameterSet


def _sizes(N: int):
    nx, nd = 5, N  # plant, plant-side CAN delay line of w2
    no, nr = 3, N  # observer, its ring of past w2_hat
    nc = 4  # controller: u_prev, z1, z2, z3
    return nx, nd, no, nr, nc


def _tick(plant: PlantLinear, ps: ParameterSet, xi: np.ndarray, Tdrv: float, v: float | None, gain: float = 1.0):
    """One tick of the linearised loop (the kernels' order); with ``v`` given, T_ctrl = v
    (loop opened at the controller output) and the controller part is left untouched."""
    o, c = ps.observer, ps.controller
    ts = ps.sample_time_s
    N = o.delay_samples
    nx, nd, no, nr, nc = _sizes(N)
    x = xi[:nx]
    dl = xi[nx : nx + nd]
    w1h, w2h, dph = xi[nx + nd : nx + nd + no]
    ring = xi[nx + nd + no : nx + nd + no + nr]
    u_prev, z1, z2, z3 = xi[nx + nd + no + nr :]
    L = np.asarray(o.L)
    # sensors at tick k: w1, T_mot exact; w2 through the delay line
    w1, Tm = x[0], x[3]
    w2m = dl[-1] if N > 0 else x[1]
    # observer error and ring (w2_hat(k-N) is the oldest ring entry)
    e1 = w1 - w1h
    e2 = w2m - (ring[-1] if N > 0 else w2h)
    u = o.stiffness_Nm_per_rad * dph  # in contact, as a deviation (the backlash offset is a constant)
    n0, n1, n2 = (gain * q for q in c.num)
    a1, a2, a3 = c.den[1:]
    d = u - u_prev
    y = n0 * d + z1
    cz = np.array([u, n1 * d - a1 * y + z2, n2 * d - a2 * y + z3, -a3 * y])
    Tc = y if v is None else v
    w1n = w1h + ts / o.J1_kgm2 * (Tm - u) + L[0, 0] * e1 + L[0, 1] * e2
    w2n = w2h + ts / o.J2_kgm2 * u + L[1, 0] * e1 + L[1, 1] * e2
    dphn = dph + ts / 2.0 * (w1n - w2n + w1h - w2h) + L[2, 0] * e1 + L[2, 1] * e2
    ring_n = np.r_[w2h, ring[:-1]] if N > 0 else ring
    dl_n = np.r_[x[1], dl[:-1]] if N > 0 else dl
    x_n = plant.A @ x + plant.B * (Tdrv + Tc)
    if v is not None:
        cz = xi[nx + nd + no + nr :]
    return np.r_[x_n, dl_n, w1n, w2n, dphn, ring_n, cz], u


def loop_model(plant: PlantLinear, ps: ParameterSet, gain: float = 1.0) -> LoopModel:
    """The loop as matrices, built from the tick map; ``gain`` scales G_c (0: no control)."""
    N = ps.observer.delay_samples
    n = sum(_sizes(N))
    I = np.eye(n)
    A = np.column_stack([_tick(plant, ps, I[:, j], 0.0, None, gain)[0] for j in range(n)])
    B = _tick(plant, ps, np.zeros(n), 1.0, None, gain)[0]
    Ao = np.column_stack([_tick(plant, ps, I[:, j], 0.0, 0.0)[0] for j in range(n)])
    Bo = _tick(plant, ps, np.zeros(n), 0.0, 1.0)[0]
    Co = np.array([_tick(plant, ps, I[:, j], 0.0, 0.0)[1] for j in range(n)])
    return LoopModel(A, B, Ao, Bo, Co, ps.sample_time_s, plant.f0_hz, 5, ps)


def closed_loop_poles(model: LoopModel) -> np.ndarray:
    return np.linalg.eigvals(model.A)


def drive_train_mode(plant: PlantLinear, ps: ParameterSet, steps: int = 60) -> complex:
    """The closed-loop pole of the drive-train mode, followed from the open plant's mode as the
    controller gain goes from 0 to 1 (a root locus)."""
    z_open = np.linalg.eigvals(plant.A)
    target = z_open[np.argmin(np.abs(mode_frequency_hz(z_open, plant.ts) - plant.f0_hz) - 1e-9 * (z_open.imag > 0))]
    if target.imag < 0:
        target = np.conj(target)
    z = target
    for g in np.linspace(0.0, 1.0, steps + 1):
        p = np.linalg.eigvals(loop_model(plant, ps, g).A)
        p = p[(p.imag >= 0) & (np.abs(p) > 1e-12)]
        z = p[np.argmin(np.abs(np.log(p + 0j) - np.log(z + 0j)))]
    return complex(z)


def controller_response(ps: ParameterSet, w: np.ndarray) -> np.ndarray:
    """G_c(e^{jw ts})."""
    q = np.exp(-1j * w * ps.sample_time_s)
    num = (1.0 - q) * (ps.controller.num[0] + ps.controller.num[1] * q + ps.controller.num[2] * q * q)
    den = 1.0 + ps.controller.den[1] * q + ps.controller.den[2] * q**2 + ps.controller.den[3] * q**3
    return num / den


def open_loop_response(model: LoopModel, w: np.ndarray) -> np.ndarray:
    """H(e^{jw ts}): T_ctrl -> T_gear_hat with the loop opened at T_ctrl. It does not depend on
    G_c, so a design computes it once per plant and scores candidates with G_c alone."""
    n = model.Ao.shape[0]
    I = np.eye(n)
    return np.array([model.Co @ np.linalg.solve(z * I - model.Ao, model.Bo) for z in np.exp(1j * w * model.ts)])


def loop_transfer(model: LoopModel, w: np.ndarray) -> np.ndarray:
    """L(e^{jw ts}) = G_c * H with H: T_ctrl -> T_gear_hat (loop opened at T_ctrl)."""
    return controller_response(model.ps, w) * open_loop_response(model, w)


def modulus_margin(model: LoopModel, n_freq: int = 2000) -> float:
    """min over frequency of |1 - L|: T_ctrl is added to the driver's demand (positive
    feedback), so the return difference is 1 - L and the sensitivity 1/(1 - L)."""
    w = np.linspace(1e-3, math.pi / model.ts, n_freq)
    return float(np.min(np.abs(1.0 - loop_transfer(model, w))))


# --- observer error dynamics -----------------------------------------------------------------


def observer_error_matrix(ps: ParameterSet) -> np.ndarray:
    """Error dynamics of the observer as implemented, on the nominal model in contact:
    [e_w1, e_w2, e_dphi, e_w2(k-1), .., e_w2(k-N)] — the ring holds past *estimates*, so the
    delayed error is that of the estimate made N ticks ago, never corrected afterwards."""
    o = ps.observer
    ts, N = ps.sample_time_s, o.delay_samples
    C = o.stiffness_Nm_per_rad
    L = np.asarray(o.L)
    n = 3 + N
    A = np.zeros((n, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1.0
        e1 = e[0]
        e2 = e[2 + N] if N > 0 else e[1]
        w1n = e[0] - ts / o.J1_kgm2 * C * e[2] - L[0, 0] * e1 - L[0, 1] * e2
        w2n = e[1] + ts / o.J2_kgm2 * C * e[2] - L[1, 0] * e1 - L[1, 1] * e2
        dpn = e[2] + ts / 2.0 * (w1n - w2n + e[0] - e[1]) - L[2, 0] * e1 - L[2, 1] * e2
        ring = np.r_[e[1], e[3 : 2 + N]] if N > 0 else np.zeros(0)
        A[:, j] = np.r_[w1n, w2n, dpn, ring]
    return A


def observer_spectral_radius(ps: ParameterSet) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(observer_error_matrix(ps)))))
