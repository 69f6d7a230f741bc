"""Drive-train plants: the design two-mass model (seed eq. 1) and the extended validation model.

Sign convention (DESIGN.md): ``dphi = phi1 - phi2``; ``T_gear = C*b(dphi) (+ d*(w1 - w2) in
contact)``; ``J1*dw1 = T_mot - T_gear``; ``J2*dw2 = T_gear - T_load`` with T_load positive when
it resists motion. Everything is motor-referred SI.

The equations exist once, here, as compiled lane kernels (see :mod:`sim.layout`); the
conversion from :class:`sim.config.PlantConfig` to the float64 parameter record is
:func:`plant_record`, the only place where derived constants are computed.

Integration: classical RK4 with step ``h = ts / rk4_substeps``, inputs held over the tick.
Order of one component update: ``x + h6*(k1 + 2*k2 + 2*k3 + k4)``, stages ``x + h2*k1``,
``x + h2*k2``, ``x + h*k3``.

Sign-dependent forces (Coulomb friction, rolling resistance, brakes) are regularised near
standstill as ``clip(w * J/h, -T, T)``: full force once the speed would reverse within one
step, linear below, with a slope that keeps RK4 stable (slope*h/J = 1).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from numba import njit

from sim.config import PlantConfig, TimingConfig
from sim.fields import MODELS, PLANT_FIELDS, STATE_FIELDS
from sim.layout import at
from sim.userplant import N_BASE, user_initial_state, user_parameters

__all__ = [
    "PLANT_FIELDS",
    "STATE_FIELDS",
    "MODELS",
    "plant_record",
    "effective_J2",
    "vehicle_inertia_kgm2",
    "first_mode_hz",
    "initial_plant_state",
    "gear_torque",
    "two_mass_step",
    "two_mass_outputs",
    "extended_step",
    "extended_outputs",
    "spring_energy",
    "drive_train_modes",
    "IntegrationCheck",
    "integration_check",
    "check_integration",
    "IntegrationAccuracyWarning",
    "RK4_MODE_ERROR",
]

G_M_PER_S2 = 9.80665

_F = {name: i for i, name in enumerate(PLANT_FIELDS)}
iJ1, iJ2, C_, D_, PHIB, WM2, ZW2, C0, C1, C2, CC2, SLOPE2 = (_F[n] for n in PLANT_FIELDS[:12])
iJ1X, SLOPE1, TC1, iJ3, SLOPE3, C0_3, C2_3, CC3, TYRE_RATE, SLIP_T, TYRE_MAX, C3, DHC, RIPA, RIPN = (
    _F[n] for n in PLANT_FIELDS[12:]
)
# state fields
W1, W2, DPHI, TM, DTM, W3, Z, THETA = range(8)


def vehicle_inertia_kgm2(load) -> float:
    """The vehicle's inertia referred to the motor, m (r/i)^2, of a road load; 0 for a
    coefficient load (which has no vehicle)."""
    if load.kind != "road":
        return 0.0
    ri = load.wheel_radius_m / load.gear_ratio
    return load.vehicle_mass_kg * ri * ri


def effective_J2(cfg: PlantConfig) -> float:
    """Wheel-side inertia the two-mass model uses: J2 plus the lumped vehicle if so configured."""
    load = cfg.load
    if cfg.model != "extended" and load.kind == "road" and load.lump_vehicle_into_J2:
        return cfg.J2_kgm2 + vehicle_inertia_kgm2(load)
    return cfg.J2_kgm2


def first_mode_hz(cfg: PlantConfig) -> float:
    """In-contact eigenfrequency of the two-mass model, sqrt(C (1/J1 + 1/J2)) / 2 pi."""
    return math.sqrt(cfg.stiffness_Nm_per_rad * (1.0 / cfg.J1_kgm2 + 1.0 / effective_J2(cfg))) / (2.0 * math.pi)


#: the largest relative error of a mode's eigenvalue that one RK4 tick may make before a
#: config is warned about (the error grows as (|s| h)^4 / 120: 1 % at |s| h = 1.05)
RK4_MODE_ERROR = 0.01


class IntegrationAccuracyWarning(UserWarning):
    """The sample time and ``rk4_substeps`` integrate a mode of the drive train or of the torque
    loop with a larger error than :data:`RK4_MODE_ERROR` (stable, but another plant than the
    config's)."""


def drive_train_modes(cfg: PlantConfig) -> np.ndarray:
    """The eigenvalues (1/s) of the two-mass model linearised in contact, with the motor's torque
    loop and the viscous load: the rigid-body mode, the shaft's first mode, the torque loop's
    pair. States (w1, w2, phi, T_mot, dT_mot). (For ``model = "extended"`` the same drive train
    and torque loop; its tyre's modes are not among them.)"""
    J1, J2, C, d = cfg.J1_kgm2, effective_J2(cfg), cfg.stiffness_Nm_per_rad, cfg.damping_Nms_per_rad
    c1 = cfg.load.linear_Nms_per_rad if cfg.load.kind == "coefficients" else cfg.load.driveline_loss_Nms_per_rad
    wm, zm = 2.0 * math.pi * cfg.motor.bandwidth_hz, cfg.motor.damping_ratio
    A = np.array([[-d / J1, d / J1, -C / J1, 1.0 / J1, 0.0],
                  [d / J2, -(d + c1) / J2, C / J2, 0.0, 0.0],
                  [1.0, -1.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 0.0, 1.0],
                  [0.0, 0.0, 0.0, -wm * wm, -2.0 * zm * wm]])  # fmt: skip
    return np.linalg.eigvals(A)


@dataclass(frozen=True)
class IntegrationCheck:
    """How one tick of ``rk4_substeps`` RK4 steps integrates the modes of :func:`drive_train_modes`
    (each mode's one-tick factor against its exact exp(s ts)): ``stable`` (no mode grows that
    decays), ``mode_error`` the largest relative error of a mode's eigenvalue as RK4 makes it,
    ``worst_hz`` that mode's |s| / 2 pi (where a mode grows: the largest growing one's, and
    ``mode_error`` its error), ``substeps_needed`` the fewest RK4 steps per tick, from
    the config's own, that keep every error within :data:`RK4_MODE_ERROR`."""

    stable: bool
    mode_error: float
    worst_hz: float
    substeps_needed: int


def _rk4_modes(modes: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Per mode: whether RK4 makes it grow where it decays, and the relative error of its
    eigenvalue as RK4's factor of one step of ``h`` gives it."""
    z = modes * h
    r = 1.0 + z * (1.0 + z * (0.5 + z * (1.0 / 6.0 + z / 24.0)))  # RK4's factor of one step
    grows = (np.abs(r) > 1.0 + 1e-12) & (modes.real <= 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rigid = np.abs(modes) <= 1e-9 * np.abs(modes).max()  # the free rigid-body mode (0 but for rounding)
        err = np.where(rigid, 0.0, np.abs(np.log(r.astype(complex)) / h - modes) / np.abs(modes))
    return grows, err


def integration_check(cfg: PlantConfig, timing: TimingConfig) -> IntegrationCheck:
    """:class:`IntegrationCheck` of ``cfg``'s modes at ``timing``."""
    modes = drive_train_modes(cfg)
    grows, err = _rk4_modes(modes, timing.sample_time_s / timing.rk4_substeps)
    stable = not grows.any()
    k = int(np.argmax(err) if stable else np.argmax(np.where(grows, np.abs(modes), -1.0)))  # the worst, a growing one first
    need, ok = timing.rk4_substeps, stable and err.max() <= RK4_MODE_ERROR
    while not ok and need < 1000:
        need += 1
        g, e = _rk4_modes(modes, timing.sample_time_s / need)
        ok = not g.any() and e.max() <= RK4_MODE_ERROR
    return IntegrationCheck(stable, float(err[k]), float(abs(modes[k]) / (2.0 * math.pi)), need)


def check_integration(cfg: PlantConfig, timing: TimingConfig, what: str = "[plant]", warn: bool = True) -> IntegrationCheck:
    """Raise ValueError where ``timing`` integrates ``cfg`` (a two-mass or extended plant)
    unstably, warn (:class:`IntegrationAccuracyWarning`) where a mode's error exceeds
    :data:`RK4_MODE_ERROR` (``warn``); both name the keys to change and by how much."""
    chk = integration_check(cfg, timing)
    ts, n = timing.sample_time_s, timing.rk4_substeps
    loop = abs(chk.worst_hz / cfg.motor.bandwidth_hz - 1.0) < 0.02
    mode = f"{'the torque loop' if loop else 'the drive train'}'s {chk.worst_hz:.1f} Hz mode"
    fix = (f"set [timing] rk4_substeps = {chk.substeps_needed} (or a sample_time_s of "
           f"{ts * n / chk.substeps_needed:.3g} s or less)")  # fmt: skip
    if not chk.stable:
        raise ValueError(f"{what}: sample_time_s = {ts:g} s with rk4_substeps = {n} integrates the plant unstably "
                         f"(RK4 makes {mode} grow: |s| h = {2 * math.pi * chk.worst_hz * ts / n:.2f}, "
                         f"RK4 is stable to about 2.8); {fix}")  # fmt: skip
    if warn and chk.mode_error > RK4_MODE_ERROR:
        warnings.warn(f"{what}: sample_time_s = {ts:g} s with rk4_substeps = {n} integrates {mode} "
                      f"with a {100 * chk.mode_error:.1f} % error of its eigenvalue (more than "
                      f"{100 * RK4_MODE_ERROR:g} %: the simulated drive train is not the config's); {fix}",
                      IntegrationAccuracyWarning, stacklevel=2)  # fmt: skip
    return chk


def plant_record(cfg: PlantConfig, timing: TimingConfig) -> np.ndarray:
    """Convert a plant config into its float64 parameter record (read only)."""
    h = timing.sample_time_s / timing.rk4_substeps
    rec = dict.fromkeys(PLANT_FIELDS, 0.0)
    wm = 2.0 * math.pi * cfg.motor.bandwidth_hz
    J2 = effective_J2(cfg)
    rec.update(
        iJ1=1.0 / cfg.J1_kgm2,
        iJ2=1.0 / J2,
        C=cfg.stiffness_Nm_per_rad,
        d=cfg.damping_Nms_per_rad,
        phiB=cfg.backlash_half_width_rad,
        wm2=wm * wm,
        zw2=2.0 * cfg.motor.damping_ratio * wm,
        slope2=J2 / h,
    )
    load = cfg.load
    if load.kind == "coefficients":
        rec.update(c0=load.constant_Nm, c1=load.linear_Nms_per_rad, c2=load.quadratic_Nms2_per_rad2, cc2=load.coulomb_Nm)
    else:
        ri = load.wheel_radius_m / load.gear_ratio
        theta = math.atan(load.grade_percent / 100.0)
        weight = load.vehicle_mass_kg * G_M_PER_S2
        grade = weight * math.sin(theta) * ri
        rolling = weight * math.cos(theta) * load.rolling_resistance_coeff * ri
        aero = 0.5 * load.air_density_kg_per_m3 * load.drag_area_m2 * ri**3
        rec["c1"] = load.driveline_loss_Nms_per_rad
        if cfg.model != "extended":
            rec.update(c0=grade, c2=aero, cc2=rolling)
        else:
            ext = cfg.extended
            J3 = vehicle_inertia_kgm2(load)
            rec.update(
                cc2=ext.wheel_coulomb_Nm,
                iJ1x=1.0 / cfg.J1_kgm2,
                slope1=cfg.J1_kgm2 / h,
                Tc1=ext.motor_coulomb_Nm,
                iJ3=1.0 / J3,
                slope3=J3 / h,
                c0_3=grade,
                c2_3=aero,
                cc3=rolling,
                tyre_rate=ri / ext.tyre_relaxation_length_m,
                slip_torque=ext.tyre_slip_stiffness_N * ri,
                tyre_max=ext.tyre_friction_coeff * weight * math.cos(theta) * ri,
                C3=ext.progressive_stiffness_Nm_per_rad3,
                dHC=ext.impact_damping_Nms_per_rad2,
                ripA=ext.ripple_amplitude_Nm,
                ripN=float(ext.ripple_order),
            )
    out = np.array([rec[n] for n in PLANT_FIELDS], dtype=np.float64)
    if cfg.model == "user":  # the two-mass fields stay (the constant load), then the user's
        p = user_parameters(cfg, timing)
        out[N_BASE:] = 0.0
        out[N_BASE : N_BASE + p.size] = p
    elif cfg.model == "fmu":  # the two-mass fields stay; the FMU instance's slot is filled per loop
        out[N_BASE:] = 0.0
    out.flags.writeable = False
    return out


def initial_plant_state(cfg: PlantConfig, speed_rad_s: float = 0.0) -> np.ndarray:
    """State at rest or rolling at ``speed_rad_s`` (motor side), shaft untwisted, no torque."""
    if cfg.model == "user":
        return user_initial_state(cfg, speed_rad_s)
    if cfg.model == "fmu":  # the FMU starts as it initialises (sim.fmu)
        from sim.fmu import STATE_FIELDS as FMU_STATE

        return np.zeros(len(FMU_STATE))
    x = np.zeros(len(STATE_FIELDS[cfg.model]))
    x[W1] = x[W2] = speed_rad_s
    if cfg.model == "extended":
        x[W3] = speed_rad_s
    return x


def spring_energy(cfg: PlantConfig, dphi: np.ndarray) -> np.ndarray:
    """Potential energy of the shaft spring with backlash (linear stiffness), J."""
    phiB = cfg.backlash_half_width_rad
    e = np.asarray(dphi) - np.clip(dphi, -phiB, phiB)
    return 0.5 * cfg.stiffness_Nm_per_rad * e * e


# ---------------------------------------------------------------------------------------------
# compiled kernels
# ---------------------------------------------------------------------------------------------


@njit(cache=True, no_cpython_wrapper=True)
def _clip(x, lo, hi):
    return min(max(x, lo), hi)


@njit(cache=True)
def gear_torque(dphi, dw, C, d, phiB, W=8):
    """Shaft torque with a dead zone of half width phiB: C*(dphi -+ phiB) + d*dw in contact, else 0.

    Continuous at contact. Two forms with the same bits: branch free (min/max) for tiles of
    several lanes, so that lane loops vectorise, and with branches for single lanes, where
    they are well predicted and shorten the latency chain of RK4.
    """
    if W == 1:
        if dphi > phiB:
            return C * (dphi - phiB) + d * dw
        if dphi < -phiB:
            return C * (dphi + phiB) + d * dw
        return 0.0
    e = dphi - min(max(dphi, -phiB), phiB)
    return C * e + (d * dw if e != 0.0 else 0.0)


@njit(cache=True, no_cpython_wrapper=True)
def _wheel_load(c1, c2, cc, slope, w):
    """Speed-dependent load on an inertia: viscous, quadratic and regularised sign-dependent."""
    return c1 * w + c2 * w * abs(w) + _clip(w * slope, -cc, cc)


@njit(cache=True, no_cpython_wrapper=True)
def _nonlinear_load(c2, cc, slope, w):
    """The quadratic and regularised sign-dependent part of the wheel-side load."""
    return c2 * w * abs(w) + _clip(w * slope, -cc, cc)


# inlined (by LLVM) into the RK4 stages: see sim.profiles._steps_eval
@njit(cache=True, no_cpython_wrapper=True, forceinline=True)
def _tm_deriv(C, d, phiB, c1, c2, cc, slope2, wm2, zw2, ij1, ij2, w1, w2, phi, Tm, dTm, Tref, Tl, W, full):
    T = gear_torque(phi, w1 - w2, C, d, phiB, W)
    dw2 = T - Tl - c1 * w2
    if full:
        dw2 -= _nonlinear_load(c2, cc, slope2, w2)
    return (
        (Tm - T) * ij1,
        dw2 * ij2,
        w1 - w2,
        dTm,
        wm2 * (Tref - Tm) - zw2 * dTm,
    )


@njit(forceinline=True)
def two_mass_step(P, pb, X, xb, W, i, Tref, Tl, Tb, h, full=True):
    """One RK4 step of length h of the two-mass model for lane i, in place on X.

    Tref: torque reference, Tl: held load torque (constant part plus disturbance),
    Tb: brake torque (>= 0, opposes w2). All held over the step. ``full`` (a compile-time
    flag) includes the quadratic, sign-dependent and brake terms; the runners drop them when
    every vehicle has them at zero, which leaves the same bits.
    """
    ij1 = P[at(pb, iJ1, W, i)]
    ij2 = P[at(pb, iJ2, W, i)]
    C = P[at(pb, C_, W, i)]
    d = P[at(pb, D_, W, i)]
    phiB = P[at(pb, PHIB, W, i)]
    wm2 = P[at(pb, WM2, W, i)]
    zw2 = P[at(pb, ZW2, W, i)]
    c1 = P[at(pb, C1, W, i)]
    c2 = P[at(pb, C2, W, i)]
    cc = P[at(pb, CC2, W, i)] + Tb
    s2 = P[at(pb, SLOPE2, W, i)]
    x0 = X[at(xb, W1, W, i)]
    x1 = X[at(xb, W2, W, i)]
    x2 = X[at(xb, DPHI, W, i)]
    x3 = X[at(xb, TM, W, i)]
    x4 = X[at(xb, DTM, W, i)]
    h2 = 0.5 * h
    h6 = h / 6.0
    a0, a1, a2, a3, a4 = _tm_deriv(C, d, phiB, c1, c2, cc, s2, wm2, zw2, ij1, ij2, x0, x1, x2, x3, x4, Tref, Tl, W, full)
    b0, b1, b2, b3, b4 = _tm_deriv(
        C, d, phiB, c1, c2, cc, s2, wm2, zw2, ij1, ij2,
        x0 + h2 * a0, x1 + h2 * a1, x2 + h2 * a2, x3 + h2 * a3, x4 + h2 * a4, Tref, Tl, W, full,
    )  # fmt: skip
    e0, e1, e2, e3, e4 = _tm_deriv(
        C, d, phiB, c1, c2, cc, s2, wm2, zw2, ij1, ij2,
        x0 + h2 * b0, x1 + h2 * b1, x2 + h2 * b2, x3 + h2 * b3, x4 + h2 * b4, Tref, Tl, W, full,
    )  # fmt: skip
    f0, f1, f2, f3, f4 = _tm_deriv(
        C, d, phiB, c1, c2, cc, s2, wm2, zw2, ij1, ij2,
        x0 + h * e0, x1 + h * e1, x2 + h * e2, x3 + h * e3, x4 + h * e4, Tref, Tl, W, full,
    )  # fmt: skip
    X[at(xb, W1, W, i)] = x0 + h6 * (a0 + 2.0 * b0 + 2.0 * e0 + f0)
    X[at(xb, W2, W, i)] = x1 + h6 * (a1 + 2.0 * b1 + 2.0 * e1 + f1)
    X[at(xb, DPHI, W, i)] = x2 + h6 * (a2 + 2.0 * b2 + 2.0 * e2 + f2)
    X[at(xb, TM, W, i)] = x3 + h6 * (a3 + 2.0 * b3 + 2.0 * e3 + f3)
    X[at(xb, DTM, W, i)] = x4 + h6 * (a4 + 2.0 * b4 + 2.0 * e4 + f4)


@njit(forceinline=True)
def two_mass_outputs(P, pb, X, xb, W, i, Tl, Tb, full=True):
    """(T_gear, T_load, T_mot) of lane i at the current state; T_load = everything resisting w2."""
    w1 = X[at(xb, W1, W, i)]
    w2 = X[at(xb, W2, W, i)]
    Tg = gear_torque(
        X[at(xb, DPHI, W, i)], w1 - w2, P[at(pb, C_, W, i)], P[at(pb, D_, W, i)], P[at(pb, PHIB, W, i)], W
    )
    TL = Tl + P[at(pb, C1, W, i)] * w2
    if full:
        TL += _nonlinear_load(P[at(pb, C2, W, i)], P[at(pb, CC2, W, i)] + Tb, P[at(pb, SLOPE2, W, i)], w2)
    return Tg, TL, X[at(xb, TM, W, i)]


# --- extended validation model ---------------------------------------------------------------


@njit(cache=True, no_cpython_wrapper=True)
def _shaft_torque_ext(dphi, dw, C, C3, d, dHC, phiB):
    e = dphi - min(max(dphi, -phiB), phiB)
    return C * e + C3 * e * e * e + ((d + dHC * abs(e)) * dw if e != 0.0 else 0.0)


@njit(cache=True, no_cpython_wrapper=True)
def _tyre_torque(slip_torque, tyre_max, z):
    return _clip(slip_torque * z, -tyre_max, tyre_max)


@njit(no_cpython_wrapper=True)
def _ext_deriv(p, x, Tref, Tl, Tb):
    (C, C3, d, dHC, phiB, wm2, zw2, ij1, ij2, ij3, c1, c2, cc2, s2, s1, Tc1,
     s3, c0_3, c2_3, cc3, rate, slipT, tmax, ripA, ripN) = p  # fmt: skip
    w1, w2, phi, Tm, dTm, w3, z, th = x
    T = _shaft_torque_ext(phi, w1 - w2, C, C3, d, dHC, phiB)
    Tt = _tyre_torque(slipT, tmax, z)
    Tair = Tm + (ripA * math.sin(ripN * th) if ripA != 0.0 else 0.0)
    dw1 = (Tair - T - _clip(w1 * s1, -Tc1, Tc1)) * ij1
    dw2 = (T - Tt - Tl - _wheel_load(c1, c2, cc2 + Tb, s2, w2)) * ij2
    dw3 = (Tt - c0_3 - _wheel_load(0.0, c2_3, cc3, s3, w3)) * ij3
    dz = rate * ((w2 - w3) - abs(w3) * z)
    return (dw1, dw2, w1 - w2, dTm, wm2 * (Tref - Tm) - zw2 * dTm, dw3, dz, w1)


@njit(cache=True, no_cpython_wrapper=True)
def _axpy8(x, a, k):
    return (
        x[0] + a * k[0], x[1] + a * k[1], x[2] + a * k[2], x[3] + a * k[3],
        x[4] + a * k[4], x[5] + a * k[5], x[6] + a * k[6], x[7] + a * k[7],
    )  # fmt: skip


@njit(forceinline=True)
def _ext_params(P, pb, W, i):
    return (
        P[at(pb, C_, W, i)], P[at(pb, C3, W, i)], P[at(pb, D_, W, i)], P[at(pb, DHC, W, i)],
        P[at(pb, PHIB, W, i)], P[at(pb, WM2, W, i)], P[at(pb, ZW2, W, i)], P[at(pb, iJ1X, W, i)],
        P[at(pb, iJ2, W, i)], P[at(pb, iJ3, W, i)], P[at(pb, C1, W, i)], P[at(pb, C2, W, i)],
        P[at(pb, CC2, W, i)], P[at(pb, SLOPE2, W, i)], P[at(pb, SLOPE1, W, i)], P[at(pb, TC1, W, i)],
        P[at(pb, SLOPE3, W, i)], P[at(pb, C0_3, W, i)], P[at(pb, C2_3, W, i)], P[at(pb, CC3, W, i)],
        P[at(pb, TYRE_RATE, W, i)], P[at(pb, SLIP_T, W, i)], P[at(pb, TYRE_MAX, W, i)],
        P[at(pb, RIPA, W, i)], P[at(pb, RIPN, W, i)],
    )  # fmt: skip


def _extended_step_py(P, pb, X, xb, W, i, Tref, Tl, Tb, h):
    """One RK4 step of the extended validation model for lane i (same conventions as two_mass)."""
    p = _ext_params(P, pb, W, i)
    x = (
        X[at(xb, W1, W, i)], X[at(xb, W2, W, i)], X[at(xb, DPHI, W, i)], X[at(xb, TM, W, i)],
        X[at(xb, DTM, W, i)], X[at(xb, W3, W, i)], X[at(xb, Z, W, i)], X[at(xb, THETA, W, i)],
    )  # fmt: skip
    k1 = _ext_deriv(p, x, Tref, Tl, Tb)
    k2 = _ext_deriv(p, _axpy8(x, 0.5 * h, k1), Tref, Tl, Tb)
    k3 = _ext_deriv(p, _axpy8(x, 0.5 * h, k2), Tref, Tl, Tb)
    k4 = _ext_deriv(p, _axpy8(x, h, k3), Tref, Tl, Tb)
    h6 = h / 6.0
    for j in range(7):
        X[at(xb, j, W, i)] = x[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    th = x[7] + h6 * (k1[7] + 2.0 * k2[7] + 2.0 * k3[7] + k4[7])
    # the ripple order is an integer, so wrapping the angle keeps sin(order*theta) continuous
    X[at(xb, THETA, W, i)] = th - 2.0 * math.pi * math.floor(th / (2.0 * math.pi))


#: for Python callers (tests, debugging; not cached, so it never shares a cache entry with the
#: variant below); compiled code calls the variant below
extended_step = njit(error_model="numpy")(_extended_step_py)
#: compiled-only variant (no CPython wrapper: cheaper to compile; never call it from Python)
extended_step_kernel = njit(cache=True, error_model="numpy", _nrt=False, no_cpython_wrapper=True)(_extended_step_py)


def _extended_outputs_py(P, pb, X, xb, W, i, Tl, Tb):
    """(T_gear, T_load, T_mot) of lane i; T_load is everything resisting w2 (tyre torque included)."""
    w1 = X[at(xb, W1, W, i)]
    w2 = X[at(xb, W2, W, i)]
    Tg = _shaft_torque_ext(
        X[at(xb, DPHI, W, i)], w1 - w2, P[at(pb, C_, W, i)], P[at(pb, C3, W, i)], P[at(pb, D_, W, i)],
        P[at(pb, DHC, W, i)], P[at(pb, PHIB, W, i)],
    )  # fmt: skip
    Tt = _tyre_torque(P[at(pb, SLIP_T, W, i)], P[at(pb, TYRE_MAX, W, i)], X[at(xb, Z, W, i)])
    TL = Tt + Tl + _wheel_load(
        P[at(pb, C1, W, i)], P[at(pb, C2, W, i)], P[at(pb, CC2, W, i)] + Tb, P[at(pb, SLOPE2, W, i)], w2
    )
    return Tg, TL, X[at(xb, TM, W, i)]


#: for Python callers (tests, debugging; not cached, so it never shares a cache entry with the
#: variant below); compiled code calls the variant below
extended_outputs = njit(error_model="numpy")(_extended_outputs_py)
#: compiled-only variant (no CPython wrapper: cheaper to compile; never call it from Python)
extended_outputs_kernel = njit(cache=True, error_model="numpy", _nrt=False, no_cpython_wrapper=True)(_extended_outputs_py)

