"""Design of the real-time layer's parameters: observer gains (steady-state Kalman with the CAN
delay line), the damping controller G_c(z) with its structural zero at z = 1 (numerical
fixed-order design on the linearised loop, over the nominal plant and an uncertainty set), and
the design report. Design functions return data (records), never runtime objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov
from scipy.optimize import differential_evolution, minimize

from cognitive import linear as lin
from cognitive.blas import single_threaded
from controller.ekf import make_ekf
from controller.params import DampingController, Envelope, ObserverParams, ParameterSet
from sim.analysis import decay_time, mode_filter_sos, peak_envelope

__all__ = [
    "NominalPlant",
    "observer_model",
    "kalman_observer_gains",
    "observer_noise_Nm",
    "design_observer_gains",
    "DesignReport",
    "design_report",
    "design_controller",
    "DesignTargets",
    "controller_from_vector",
    "controller_bounds",
    "kalman_observer_candidates",
    "parameter_set_id",
    "uncertainty_corners",
    "design_parameter_set",
    "controller_matched",
    "design_root_locus",
    "design_convex",
    "design_best",
    "tip_in_grid",
    "grid_response",
    "default_kalman_gains",
    "loop_margins",
    "reference_weight",
    "control_noise_rms",
]


@dataclass(frozen=True)
class NominalPlant:
    """The model the design believes (motor-referred SI); backlash is ignored by the linear design."""

    J1_kgm2: float
    J2_kgm2: float
    stiffness_Nm_per_rad: float
    damping_Nms_per_rad: float = 0.0
    backlash_half_width_rad: float = 0.0
    motor_bandwidth_hz: float = 40.0
    motor_damping_ratio: float = 0.7
    viscous_load_Nms_per_rad: float = 0.0

    @property
    def f0_hz(self) -> float:
        return math.sqrt(self.stiffness_Nm_per_rad * (1 / self.J1_kgm2 + 1 / self.J2_kgm2)) / (2 * math.pi)

    def linear(self, ts: float) -> lin.PlantLinear:
        return lin.plant_linear(self.J1_kgm2, self.J2_kgm2, self.stiffness_Nm_per_rad, self.damping_Nms_per_rad,
                                self.motor_bandwidth_hz, self.motor_damping_ratio, self.viscous_load_Nms_per_rad, ts)

    @classmethod
    def from_plant(cls, plant) -> "NominalPlant":
        """The design model of a :class:`sim.config.PlantConfig`: J2 with the vehicle of a road
        load lumped in, the plant's stiffness, damping, backlash and motor loop."""
        from sim.plant import effective_J2

        return cls(plant.J1_kgm2, effective_J2(plant), plant.stiffness_Nm_per_rad, plant.damping_Nms_per_rad,
                   plant.backlash_half_width_rad, plant.motor.bandwidth_hz, plant.motor.damping_ratio)

    def scaled(self, J2: float = 1.0, C: float = 1.0, backlash: float = 1.0) -> "NominalPlant":
        from dataclasses import replace

        return replace(self, J2_kgm2=self.J2_kgm2 * J2, stiffness_Nm_per_rad=self.stiffness_Nm_per_rad * C,
                       backlash_half_width_rad=self.backlash_half_width_rad * backlash)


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
    P = solve_discrete_are(F.T, H.T, Q, R)
    K = F @ P @ H.T @ np.linalg.inv(H @ P @ H.T + R)  # predictor form: x' = F x + G u + K (y - H x)
    L = K[:m]
    ps = _with(_dummy_set(p, ts, N), L=L)
    return L, lin.observer_spectral_radius(ps)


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
    base = _dummy_set(p, ts, delay_samples)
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


def _gains(L) -> dict:
    """ObserverParams fields from 3x2 gains (the seed's observer) or 4x2 (with a load estimate)."""
    L = np.asarray(L, dtype=float)
    if L.shape not in ((3, 2), (4, 2)):
        raise ValueError(f"observer gains must be 3x2 or 4x2, got shape {L.shape}")
    out = {"L": tuple(tuple(float(v) for v in r) for r in L[:3])}
    out["L_load"] = (float(L[3, 0]), float(L[3, 1])) if L.shape[0] == 4 else (0.0, 0.0)
    return out


def _dummy_set(p: NominalPlant, ts: float, N: int, L=((0, 0), (0, 0), (0, 0)), num=(0.0, 0.0, 0.0),
               den=(1.0, 0.0, 0.0, 0.0)) -> ParameterSet:
    return ParameterSet(
        id="design",
        sample_time_s=ts,
        observer=ObserverParams(J1_kgm2=p.J1_kgm2, J2_kgm2=p.J2_kgm2, stiffness_Nm_per_rad=p.stiffness_Nm_per_rad,
                                backlash_half_width_rad=p.backlash_half_width_rad, delay_samples=N, **_gains(L)),
        controller=DampingController(num=tuple(float(v) for v in num), den=tuple(float(v) for v in den)),
    )


def _with(ps: ParameterSet, L=None, controller: DampingController | None = None) -> ParameterSet:
    obs = ps.observer if L is None else ps.observer.model_copy(update=_gains(L))
    return ps.model_copy(update={"observer": obs, "controller": controller or ps.controller})


def uncertainty_corners(p: NominalPlant, spread: float = 0.3, backlash: float = 2.0) -> list[NominalPlant]:
    """The four corners J2 x (1 -+ spread), C x (1 -+ spread), backlash scaled."""
    return [p.scaled(J2=a, C=b, backlash=backlash) for a in (1 - spread, 1 + spread) for b in (1 - spread, 1 + spread)]


def with_corners(p: NominalPlant, spread: float = 0.3, name: str = "nominal") -> dict[str, NominalPlant]:
    """``p`` under ``name`` and its :func:`uncertainty_corners` as ``corner0`` .. ``corner3``:
    the plants a set is designed, reported and validated on."""
    return {name: p} | {f"corner{i}": q for i, q in enumerate(uncertainty_corners(p, spread))}


@dataclass(frozen=True)
class DesignReport:
    """What a design achieves on each plant it was checked on (the nominal plant and the
    uncertainty set, named in ``plants`` with their parameters in ``plant_parameters``).

    Margins of the positive-feedback loop L = G_c H (T_ctrl is added to the driver's demand, the
    critical point is L = 1): ``modulus_margin`` min |1 - L|; ``gain_margin`` the smallest
    1/|L| where L crosses the positive real axis (the factor on G_c that would reach the
    critical point; inf if it never crosses); ``phase_margin_deg`` the smallest angle between L
    and 1 where |L| = 1 (180 if |L| never reaches 1). ``poles_1_40_hz``: the
    closed-loop poles with a mode from 1 to 40 Hz, as (frequency Hz, damping ratio) pairs.
    ``T_ctrl_noise_Nm``: the RMS of T_ctrl caused by white noise on the CAN wheel speed (the
    w2 quantisation, std Q/sqrt(12); :func:`control_noise_rms`)."""

    plants: tuple[str, ...]
    drive_train_damping: tuple[float, ...]
    drive_train_frequency_hz: tuple[float, ...]
    min_damping_1_40_hz: tuple[float, ...]
    modulus_margin: tuple[float, ...]
    max_abs_pole: tuple[float, ...]  # without the free-rolling mode at z = 1
    observer_spectral_radius: float
    Gc_at_1: float
    gain_margin: tuple[float, ...] = ()
    phase_margin_deg: tuple[float, ...] = ()
    poles_1_40_hz: tuple[tuple[tuple[float, float], ...], ...] = ()
    plant_parameters: tuple[dict, ...] = ()
    notes: tuple[str, ...] = field(default_factory=tuple)
    T_ctrl_noise_Nm: tuple[float, ...] = ()

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _band_poles(z: np.ndarray, ts: float, lo: float = 1.0, hi: float = 40.0) -> np.ndarray:
    z = z[(z.imag > 1e-12) & (np.abs(z) > 1e-9)]
    f = lin.mode_frequency_hz(z, ts)
    return z[(f >= lo) & (f <= hi)]


def loop_margins(L: np.ndarray) -> tuple[float, float, float]:
    """(modulus margin, gain margin, phase margin in degrees) of a positive-feedback loop
    response L on a frequency grid (see :class:`DesignReport`)."""
    mm = float(np.min(np.abs(1.0 - L)))
    ang = np.angle(L)
    # L crosses the positive real axis where its angle changes sign with Re L > 0
    cross = np.flatnonzero((np.sign(ang[:-1]) != np.sign(ang[1:])) & (L.real[:-1] > 0) & (L.real[1:] > 0))
    gm = math.inf
    for k in cross:
        t = abs(ang[k]) / (abs(ang[k]) + abs(ang[k + 1]))
        mag = abs(L[k]) * (1 - t) + abs(L[k + 1]) * t
        gm = min(gm, 1.0 / mag) if mag > 0 else gm
    mag = np.abs(L)
    pm = 180.0
    for k in np.flatnonzero(np.sign(mag[:-1] - 1.0) != np.sign(mag[1:] - 1.0)):
        pm = min(pm, float(np.degrees(abs(ang[k]))))
    return mm, gm, pm


#: points of the design's frequency grid from 0 to the Nyquist frequency (the noise RMS,
#: the margins and the out-of-band sensitivity of the search)
DESIGN_GRID = 600


def _grid_rms(X: np.ndarray) -> float:
    """RMS of a signal from its response to white noise of unit std on a uniform frequency
    grid up to the Nyquist frequency (Parseval)."""
    return math.sqrt(float(np.mean(np.abs(X) ** 2)))


def _noise_to_ctrl(Gc: np.ndarray, H: np.ndarray, Nv: np.ndarray) -> np.ndarray:
    """T_ctrl per unit of w2 noise in the closed loop: G_c Nv / (1 - G_c H)."""
    return Gc * Nv / (1.0 - Gc * H)


def control_noise_rms(ol: lin.OpenLoop, c: DampingController, w2_noise_rad_s: float) -> float:
    """RMS of T_ctrl in Nm caused by white noise of std ``w2_noise_rad_s`` on the CAN wheel
    speed, in the loop closed by ``c``, over the design's frequency grid (what
    ``DesignTargets.max_effort`` bounds, in other units)."""
    w = np.linspace(1e-3, math.pi / ol.ts, DESIGN_GRID)
    H, Nv = lin.frequency_responses(ol, w)
    return _grid_rms(_noise_to_ctrl(lin.gc_at(c, np.exp(-1j * w * ol.ts)), H, Nv)) * w2_noise_rad_s


@single_threaded
def design_report(ps: ParameterSet, plants: dict[str, NominalPlant], open_loops=None,
                  w2_noise_rad_s: float = 0.5 / math.sqrt(12.0)) -> DesignReport:
    """Closed-loop poles, drive-train damping, band damping, margins and T_ctrl noise (for
    w2 noise of std ``w2_noise_rad_s``) on each plant; ``open_loops``: the plants'
    :class:`cognitive.linear.OpenLoop` with ``ps``'s observer, if already built."""
    ts = ps.sample_time_s
    dd, df, bd, mm, mp, gm, pm, poles, noise = [], [], [], [], [], [], [], [], []
    for j, (name, p) in enumerate(plants.items()):
        pl = p.linear(ts)
        ol = lin.open_loop(pl, ps) if open_loops is None else open_loops[j]  # poles, locus, margins from it
        z = np.linalg.eigvals(lin.closed_loop_matrix(ol, ps.controller))
        zd = lin.drive_train_mode(pl, ps, ol=ol)
        band = _band_poles(z, ts)
        dd.append(float(lin.damping_ratio(zd, ts)))
        df.append(float(lin.mode_frequency_hz(zd, ts)))
        bd.append(float(np.min(lin.damping_ratio(band, ts))) if band.size else 1.0)
        m, g, ph = loop_margins(lin.open_loop_transfer(ol, ps))
        mm.append(m)
        gm.append(g)
        pm.append(ph)
        mp.append(lin.stability_radius(z))
        noise.append(control_noise_rms(ol, ps.controller, w2_noise_rad_s))
        poles.append(tuple((round(float(f), 4), round(float(zeta), 4)) for f, zeta in
                           sorted(zip(lin.mode_frequency_hz(band, ts), lin.damping_ratio(band, ts)))))  # fmt: skip
    b = np.convolve([1.0, -1.0], ps.controller.num)
    params = tuple({"J1_kgm2": p.J1_kgm2, "J2_kgm2": p.J2_kgm2, "stiffness_Nm_per_rad": p.stiffness_Nm_per_rad,
                    "backlash_half_width_rad": p.backlash_half_width_rad, "f0_hz": p.f0_hz} for p in plants.values())  # fmt: skip
    return DesignReport(tuple(plants), tuple(dd), tuple(df), tuple(bd), tuple(mm), tuple(mp),
                        lin.observer_spectral_radius(ps), float(np.sum(b) / np.sum(ps.controller.den)),
                        tuple(gm), tuple(pm), tuple(poles), params, T_ctrl_noise_Nm=tuple(noise))


def controller_from_vector(x) -> DampingController:
    """G_c(z) = (1 - z^-1) g (1 + b1 z^-1 + b2 z^-2) / ((1 - p1 z^-1)(1 + k1 (1 + k2) z^-1 + k2 z^-2))
    from x = (g, b1, b2, p1, k1, k2): the second-order factor of the denominator in reflection
    coefficients, so |k1|, |k2| < 1 covers every stable pair, real or complex."""
    g, b1, b2, p1, k1, k2 = (float(v) for v in x[:6])
    den = np.convolve([1.0, -p1], [1.0, k1 * (1.0 + k2), k2])
    return DampingController(num=(g, g * b1, g * b2), den=tuple(float(v) for v in den))


def controller_bounds(nominal: NominalPlant, ts: float) -> list[tuple[float, float]]:
    """Search box of :func:`controller_from_vector` scaled to the plant: a damper K (w1 - w2)
    with damping ratio zeta needs K = 2 zeta J1 w0, i.e. a gain of about
    2 zeta (1 + J1/J2) / (w0 ts) on the differenced T_gear_hat; g spans 4 times that."""
    w0 = 2.0 * math.pi * nominal.f0_hz
    g_ref = (1.0 + nominal.J1_kgm2 / nominal.J2_kgm2) / (w0 * ts)
    return [(-4.0 * g_ref, 4.0 * g_ref), (-2.5, 2.5), (-1.5, 1.5), (-0.9, 0.97), (-0.95, 0.95), (-0.95, 0.95)]


@dataclass(frozen=True)
class DesignTargets:
    """What :func:`design_controller` holds as constraints while it maximises the damping.

    ``max_out_of_band_sensitivity`` bounds |S| = |1/(1 - L)| on the nominal plant from 1 to
    40 Hz outside the band around the first mode (f0/sqrt 2 .. f0 sqrt 2): S is the ratio of the
    shaft-torque spectra with and without control, so 1.41 keeps the rise below 3 dB.
    ``effort_weight`` prices the T_ctrl noise caused by the w2 quantisation and
    ``comfort_weight`` the shaft-torque noise it causes (both on the nominal plant, as white
    noise of std Q/sqrt(12)), in units of J1 w0 Q/sqrt(12) (the torque that moves w1 by one
    quantisation noise std per 1/w0).

    ``max_settling_s`` bounds the settling time after a tip-in with a ramp of
    ``settling_ramp_s`` on the linear nominal loop, measured as :func:`ocm.kpi.settling_times`
    measures it (the peak envelope of T_gear less its quasi-static value, low-passed at 2 f0,
    until it stays below 5 % of its first peak), on the linear loop (:class:`_SettlingProbe`).

    ``max_effort`` bounds that T_ctrl noise (same units; None: priced only), applied to the
    search's optimum (a search warm-started from it if it breaks the bound). A damper of
    ratio zeta on w1 - w2 has 2 zeta units, so 2 leaves room for one. On the paper plant made
    15 Hz the weight alone let the design buy damping with 6.3 units (8.6 Nm RMS of T_ctrl
    at 50 - 100 Hz, a closed-loop pole at 98 Hz with zeta 0.08); bounded, it has 0.3 units
    (0.4 Nm) at damping 0.58. The designs of the 7 Hz paper plant sit near 1.

    ``observers`` restricts the observer to the seed's (no load estimate) or to one with a load
    estimate; ``observer_backlash = "model"`` puts the nominal backlash into the observer's model
    as the seed does, ``"none"`` leaves it out: on the nonlinear loop the switch of T_gear_hat
    at the edge of the gap, differenced by G_c, raised the shaft-torque spectrum out of band
    (see benchmarks/damping.py), and the linear design does not see the backlash either way."""

    min_modulus_margin: float = 0.5
    corner_modulus_margin: float = 0.45
    max_out_of_band_sensitivity: float | None = 1.41
    effort_weight: float = 0.01
    comfort_weight: float = 0.1
    damping_cap: float = 0.8
    max_drift_gain_s: float | None = None
    max_observer_load_bias: float | None = None
    observers: Literal["both", "seed", "load"] = "both"
    observer_backlash: Literal["none", "model"] = "none"
    max_settling_s: float | None = None
    settling_ramp_s: float = 0.04
    max_effort: float | None = 2.0


@dataclass(frozen=True)
class _Candidate:
    """One observer for the design: its gains and, per plant, the open loop and its responses."""

    L: np.ndarray
    loops: tuple
    H: tuple
    Nv: tuple


def _gear_torque_row(p: NominalPlant) -> np.ndarray:
    """T_gear = C dphi + d (w1 - w2) on the state of :func:`cognitive.linear.plant_linear`."""
    return np.array([p.damping_Nms_per_rad, -p.damping_Nms_per_rad, p.stiffness_Nm_per_rad, 0.0, 0.0])


def _plant_torque_response(p: NominalPlant, ts: float, w: np.ndarray) -> np.ndarray:
    pl = p.linear(ts)
    return lin._resolvent(pl.A, pl.B, _gear_torque_row(p), np.exp(1j * w * ts))


def grid_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, z: np.ndarray) -> np.ndarray:
    """C (zI - A)^-1 B on an FFT grid z (z[0] = 1) of a drive train whose free-rolling pole at
    z = 1 cancels in C: the solve at z = 1 itself is singular, so the DC bin is taken from just
    beside it (its real part)."""
    zz = np.array(z, dtype=complex)
    zz[0] = np.exp(1j * 1e-4 * 2.0 * np.pi / zz.size)
    out = lin._resolvent(A, B, C, zz)
    out[0] = out[0].real
    return out


def tip_in_grid(p: NominalPlant, ts: float, ramp_s: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """A tip-in on an FFT grid of n ticks: (z = e^{2 pi j k/n}, the spectrum of a driver torque
    pulse of 1 Nm, up at tick 100 and down at tick n/2 + 100 with ramps of ``ramp_s``, the power
    response |B|^2 of the band-pass f0/2 .. 2 f0 (2nd-order Butterworth applied forward and
    backward: zero phase; the residual oscillation of :mod:`cognitive.pareto`), the ramp in
    ticks)."""
    from scipy.signal import butter, sosfreqz

    z = np.exp(2j * np.pi * np.arange(n) / n)
    r = max(1, int(round(ramp_s / ts)))
    k = np.arange(n)
    u = np.clip((k - 100) / r, 0.0, 1.0) - np.clip((k - 100 - n // 2) / r, 0.0, 1.0)
    sos = butter(2, [0.5 * p.f0_hz, 2.0 * p.f0_hz], btype="band", fs=1.0 / ts, output="sos")
    _, Bf = sosfreqz(sos, worN=2.0 * np.pi * np.arange(n) / n, whole=True)
    return z, np.fft.fft(u), np.abs(Bf) ** 2, r


class _SettlingProbe:
    """The linear nominal loop's tip-in response, computed on an FFT grid: a pulse of the
    driver torque (ramp up at tick 100, down at tick n/2 + 100), the shaft torque less its
    quasi-static value (J2 T_mot + J1 T_load)/(J1 + J2), low-passed with zero phase by
    :func:`sim.analysis.mode_filter_sos`, and its :func:`sim.analysis.peak_envelope`, as
    :func:`ocm.kpi.settling_times` does on a record; the settling time is read off the up-ramp
    half."""

    def __init__(self, p: NominalPlant, ts: float, ramp_s: float, n: int = 2048):
        from scipy.signal import sosfreqz

        self.n, self.ts, self.f0_hz = n, ts, p.f0_hz
        self.z, U, _, r = tip_in_grid(p, ts, ramp_s, n)
        _, Lf = sosfreqz(mode_filter_sos(ts, p.f0_hz), worN=2.0 * np.pi * np.arange(n) / n, whole=True)
        pl = p.linear(ts)
        J1, J2 = p.J1_kgm2, p.J2_kgm2
        Tm = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
        Tl = np.array([0.0, p.viscous_load_Nms_per_rad, 0.0, 0.0, 0.0])  # the viscous load
        dev = grid_response(pl.A, pl.B, _gear_torque_row(p) - (J2 * Tm + J1 * Tl) / (J1 + J2), self.z)  # 0 at DC
        self.base = dev * U * np.abs(Lf) ** 2
        self.start, self.ramp = 100, r
        self.period = max(1, int(round(1.0 / (p.f0_hz * ts))))

    def settling_s(self, S: np.ndarray) -> float:
        x = np.real(np.fft.ifft(self.base * S))
        env = peak_envelope(x, self.ts, self.f0_hz)[self.start : self.start + self.n // 2 - self.period]
        return decay_time(env, self.ts, slice(0, self.ramp + 2 * self.period))


def _candidate(L, plants, ts, delay_samples, w) -> _Candidate:
    base = _dummy_set(plants[0], ts, delay_samples, L=L)
    loops, Hs, Ns = [], [], []
    for p in plants:
        ol = lin.open_loop(p.linear(ts), base)
        H, Nv = lin.frequency_responses(ol, w)
        loops.append(ol)
        Hs.append(H)
        Ns.append(Nv)
    return _Candidate(np.asarray(L, dtype=float), tuple(loops), tuple(Hs), tuple(Ns))


def kalman_observer_candidates(p: NominalPlant, ts: float, delay_samples: int,
                               w1_noise_rad_s: float = 0.05, w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
                               decades: tuple[float, ...] = (-0.5, 0.0, 0.5, 1.0, 1.5, 2.0),
                               load_ratio: tuple[float, ...] = (1.0, 10.0, 100.0),
                               w2_distrust: tuple[float, ...] = (1.0, 4.0, 16.0),
                               load_walk: tuple[float, ...] = (0.01, 0.1, 1.0),
                               max_load_bias: float | None = None) -> list[np.ndarray]:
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
                                               max(w2_noise_rad_s, 1e-6) * m, tn * r, scale * q)
                if rho >= 0.999:
                    continue
                if max_load_bias is not None:
                    if lin.observer_load_bias(_with(_dummy_set(p, ts, delay_samples), L=L)) > max_load_bias:
                        continue
                out.append(L)
    return out


@single_threaded
def design_controller(
    nominal: NominalPlant,
    ts: float,
    L,
    delay_samples: int,
    *,
    corners: list[NominalPlant] | None = None,
    targets: DesignTargets = DesignTargets(),
    w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
    seed: int = 0,
    maxiter: int = 60,
    popsize: int = 20,
    n_screen: int = 16,
    n_starts: int = 3,
) -> tuple[DampingController, float, int]:
    """Fixed-order G_c(z) of :func:`controller_from_vector` (the zero at z = 1 by structure) that
    maximises the smallest damping ratio of the closed-loop modes from 1 to 40 Hz (observer
    included) over the nominal plant and ``corners``, subject to ``targets``: the modulus
    margin on the nominal plant and on the corners, the out-of-band sensitivity on the nominal
    plant, and a price on the T_ctrl noise from the w2 quantisation.

    ``L`` is one 3x2 (or 4x2, with a load estimate) observer gain matrix or a list of them;
    with a list the observer is a design variable too: a short search of G_c for each of the
    ``n_screen`` observers whose own error modes are damped best, a full one for the
    ``n_starts`` best of those. The loop opened at
    T_ctrl does not depend on G_c, so it is built once per observer and plant, and each
    candidate costs one closed-loop eigenvalue problem per plant and frequency responses of
    G_c alone. Differential evolution (deterministic from ``seed``), then Nelder-Mead.
    Returns (G_c, objective, index of the observer chosen).
    """
    # one 3x2 or 4x2 gain matrix, or a list of them (of either shape)
    single = isinstance(L, np.ndarray) and L.ndim == 2 or (len(L) in (3, 4) and np.ndim(L[0]) == 1)
    Ls = [np.asarray(L, dtype=float)] if single else [np.asarray(x, dtype=float) for x in L]
    if not Ls:
        raise ValueError("no observer gains to design with")
    plants = [nominal] + list(corners or [])
    w = np.linspace(1e-3, math.pi / ts, DESIGN_GRID)
    P = _plant_torque_response(nominal, ts, w)  # T_ctrl -> T_gear on the nominal plant
    cands = [_candidate(x, plants, ts, delay_samples, w) for x in Ls]
    f_hz = w / (2 * math.pi)
    lo, hi = nominal.f0_hz / math.sqrt(2.0), nominal.f0_hz * math.sqrt(2.0)
    outside = (f_hz >= 1.0) & (f_hz <= 40.0) & ((f_hz < lo) | (f_hz > hi))
    q = np.exp(-1j * w * ts)
    sigma_ref = nominal.J1_kgm2 * 2.0 * math.pi * nominal.f0_hz * max(w2_noise_rad_s, 1e-9)
    t = targets

    probe = _SettlingProbe(nominal, ts, t.settling_ramp_s) if t.max_settling_s is not None else None
    h_cache: dict[int, np.ndarray] = {}

    def H_probe(cand: _Candidate) -> np.ndarray:
        """H of the nominal loop on the probe's FFT grid (computed once per observer)."""
        key = id(cand)
        if key not in h_cache:
            ol = cand.loops[0]
            h_cache[key] = lin._resolvent(ol.A, ol.B, ol.C, probe.z)
        return h_cache[key]

    def effort_of(Gc: np.ndarray, cand: _Candidate) -> tuple[float, np.ndarray]:
        """(T_ctrl noise in units of sigma_ref, T_ctrl per unit of w2 noise) on the nominal plant"""
        T = _noise_to_ctrl(Gc, cand.H[0], cand.Nv[0])
        return _grid_rms(T) * w2_noise_rad_s / sigma_ref, T

    def cost_of(c: DampingController, cand: _Candidate, n_plants: int | None = None, effort_bound: bool = False) -> float:
        Gc = lin.gc_at(c, q)
        worst = 1.0
        pen = 0.0
        if t.max_drift_gain_s is not None:
            # T_ctrl per (dT_gear_hat/dt) of a slow drift: G_c(z)/(1 - z^-1) at z = 1, times ts
            drift = abs(sum(c.num) / sum(c.den)) * ts
            pen += max(0.0, drift / t.max_drift_gain_s - 1.0)
        for j, (ol, H) in enumerate(zip(cand.loops[:n_plants], cand.H[:n_plants])):
            z = np.linalg.eigvals(lin.closed_loop_matrix(ol, c))
            r = lin.stability_radius(z)
            if r >= 1.0:
                return 5.0 + r
            band = _band_poles(z, ts)
            if band.size:
                worst = min(worst, float(np.min(lin.damping_ratio(band, ts))))
            rd = np.abs(1.0 - Gc * H)
            need = t.min_modulus_margin if j == 0 else t.corner_modulus_margin
            pen += max(0.0, need + 0.01 - float(np.min(rd)))
            if j == 0 and t.max_out_of_band_sensitivity is not None:
                pen += max(0.0, float(np.max(1.0 / rd[outside])) - t.max_out_of_band_sensitivity)
        if t.max_settling_s is not None:
            Hz = H_probe(cand)
            st = probe.settling_s(1.0 / (1.0 - lin.gc_at(c, 1.0 / probe.z) * Hz))
            pen += 0.2 * max(0.0, st / t.max_settling_s - 1.0)
        if t.effort_weight > 0.0 or t.comfort_weight > 0.0 or t.max_effort is not None:
            effort, T = effort_of(Gc, cand)
            if effort_bound and t.max_effort is not None:
                pen += max(0.0, effort / t.max_effort - 1.0)
        out = -min(worst, t.damping_cap) + 20.0 * pen
        if t.effort_weight > 0.0:
            out += t.effort_weight * effort
        if t.comfort_weight > 0.0:
            out += t.comfort_weight * _grid_rms(T * P) * w2_noise_rad_s / sigma_ref
        return out

    cbounds = controller_bounds(nominal, ts)

    def cost(x, i, n_plants=None, effort_bound=False):
        try:
            c = controller_from_vector(x)
        except ValueError:
            return 10.0
        return cost_of(c, cands[i], n_plants, effort_bound)

    def search(i, x0=None, maxiter=maxiter, n_plants=None, effort_bound=False):
        """DE over G_c for observer i (around x0 if given), then Nelder-Mead; on the first
        ``n_plants`` plants only if given (the nominal first); with ``effort_bound`` under
        ``targets.max_effort``."""
        init = "latinhypercube"
        if x0 is not None:
            lo, hi = np.array(cbounds).T
            rng = np.random.default_rng(seed)
            init = np.clip(x0 + rng.normal(0.0, 0.05, (popsize * 6, 6)) * (hi - lo), lo, hi)
            init[0] = x0
        res = differential_evolution(cost, cbounds, args=(i, n_plants, effort_bound), seed=seed, maxiter=maxiter,
                                     popsize=popsize, tol=1e-3, polish=False, init=init)
        if n_plants is not None:
            return res.x, float(res.fun)
        pol = minimize(cost, res.x, args=(i, None, effort_bound), method="Nelder-Mead",
                       options=dict(maxfev=600, xatol=1e-6, fatol=1e-6))
        return (pol.x, float(pol.fun)) if pol.fun < res.fun else (res.x, float(res.fun))

    def bounded(i, x, f):
        """The search's optimum (x, f) for observer i under the effort bound: itself if it
        keeps the bound, else a search warm-started from it. (A search under the bound from the
        start ended far from the best damping: on a 15 Hz plant with J1 > J2, 0.20 where the
        warm start finds more.)"""
        if t.max_effort is None or effort_of(lin.gc_at(controller_from_vector(x), q), cands[i])[0] <= t.max_effort:
            return x, f
        return search(i, x, effort_bound=True)

    if len(cands) == 1:
        x, f = bounded(0, *search(0))
        return controller_from_vector(x), f, 0
    # observer and G_c together. A search over G_c for one observer is reliable, a joint one
    # with the observer's index as an integer is not (the best G_c differs between observers).
    # The observer's own error modes are closed-loop modes G_c cannot move, so the smallest
    # damping among those from 1 to 40 Hz bounds what an observer can reach: the ``n_screen``
    # observers with the best bound get a short search each on the nominal plant, the
    # ``n_starts`` best of those a full one over every plant, warm-started.
    bound = []
    for x in Ls:
        z = np.linalg.eigvals(lin.observer_error_matrix(_with(_dummy_set(nominal, ts, delay_samples), L=x)))
        band = _band_poles(z, ts)
        bound.append(float(np.min(lin.damping_ratio(band, ts))) if band.size else 1.0)
    order = [int(j) for j in np.argsort(-np.minimum(bound, t.damping_cap), kind="stable")]
    short = {j: search(j, maxiter=max(6, maxiter // 4), n_plants=1) for j in order[:n_screen]}
    best = sorted(short, key=lambda j: short[j][1])[:n_starts]
    found = {j: bounded(j, *search(j, short[j][0])) for j in best}
    i, (x, f) = min(found.items(), key=lambda kv: kv[1][1])
    return controller_from_vector(x), f, i


def parameter_set_id(ps: ParameterSet) -> str:
    """``ps-`` and 12 hex digits of the SHA-256 of the set's content (id and provenance left out)."""
    import hashlib
    import json

    body = json.dumps(ps.model_dump(exclude={"id", "provenance"}), sort_keys=True)
    return "ps-" + hashlib.sha256(body.encode()).hexdigest()[:12]


@single_threaded
def design_parameter_set(
    nominal: NominalPlant,
    ts: float,
    delay_samples: int,
    *,
    envelope: Envelope | None = None,
    robust: bool = True,
    targets: DesignTargets = DesignTargets(),
    w1_noise_rad_s: float = 0.05,
    w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
    seed: int = 0,
    maxiter: int = 40,
) -> tuple[ParameterSet, DesignReport]:
    """A complete parameter set for ``nominal``: the observer chosen among the Kalman gains of
    :func:`kalman_observer_candidates` and G_c (:func:`design_controller`) in one search,
    over the uncertainty corners when ``robust``; envelope, an id derived from the content and a
    provenance string; with its design report."""
    Ls = kalman_observer_candidates(nominal, ts, delay_samples, w1_noise_rad_s, w2_noise_rad_s,
                                    max_load_bias=targets.max_observer_load_bias)
    if targets.observers != "both":
        Ls = [x for x in Ls if (x.shape[0] == 4) == (targets.observers == "load")]
    if not Ls:
        raise ValueError(f"no stable {targets.observers!r} observer for {nominal} with a delay of {delay_samples}"
                         f" ticks and a load bias of at most {targets.max_observer_load_bias}")
    corners = uncertainty_corners(nominal) if robust else None
    c, obj, i = design_controller(nominal, ts, Ls, delay_samples, corners=corners, targets=targets,
                                  w2_noise_rad_s=w2_noise_rad_s, seed=seed, maxiter=maxiter)
    ps = _with(_dummy_set(nominal, ts, delay_samples, L=Ls[i]), controller=c)
    if targets.observer_backlash == "none":
        ps = ps.model_copy(update={"observer": ps.observer.model_copy(update={"backlash_half_width_rad": 0.0})})
    if envelope is not None:
        ps = ps.model_copy(update={"envelope": envelope})
    pid = parameter_set_id(ps)
    prov = (f"cognitive.design.design_parameter_set: nominal {nominal}, ts {ts}, delay {delay_samples}, "
            f"robust={robust}, {targets}, seed={seed}, maxiter={maxiter}; Kalman observer {i} of {len(Ls)}, "
            f"radius {lin.observer_spectral_radius(ps):.4f}; objective {obj:.4f}")
    ps = ps.model_copy(update={"id": pid, "provenance": prov})
    plants = {"nominal": nominal}
    if robust:
        plants.update({f"corner{i}": p for i, p in enumerate(uncertainty_corners(nominal))})
    return ps, design_report(ps, plants, w2_noise_rad_s=w2_noise_rad_s)


def controller_matched(zeros_s, poles_s, gain: float, ts: float) -> DampingController:
    """G_c from s-plane zeros and poles by the matched pole-zero mapping z = exp(s ts). The
    zero at s = 0 is the structural one (z = 1 exactly); give the two others and three poles."""
    zs = np.exp(np.asarray(zeros_s, dtype=complex) * ts)
    ps_ = np.exp(np.asarray(poles_s, dtype=complex) * ts)
    from controller.params import controller_from_zpk

    return controller_from_zpk(zs, ps_, gain)


@single_threaded
def design_root_locus(
    nominal: NominalPlant,
    ts: float,
    L: np.ndarray,
    delay_samples: int,
    *,
    min_modulus_margin: float = 0.5,
    zeros_rel=(-0.2, -0.5),
    poles_rel=(-5.0, -6.0, -8.0),
    gains: np.ndarray | None = None,
) -> tuple[DampingController, list[tuple[float, float, float]]]:
    """The seed's literal root-locus structure: besides the zero at the origin (z = 1), two
    real zeros close to the origin and three real poles far left in the s-plane (``*_rel`` in
    units of the first mode's omega_0, poles kept below 0.6/ts), mapped to z by matched
    pole-zero; the gain is picked along the locus as the one with the best drive-train damping
    whose modulus margin is at least ``min_modulus_margin``.

    Returns the controller and the scan [(gain, damping, margin), ...] (the trade-off of the
    seed: high gain, good damping, less robustness).
    """
    w0 = 2.0 * math.pi * nominal.f0_hz
    zs = [r * w0 for r in zeros_rel]
    ps_ = [max(r * w0, -0.6 / ts * (1.0 + 0.1 * j)) for j, r in enumerate(poles_rel)]
    base = _dummy_set(nominal, ts, delay_samples, L=L)
    pl = nominal.linear(ts)
    unit = controller_matched(zs, ps_, 1.0, ts)
    # the loop seen by G_c does not depend on G_c: its frequency response once, on the grid of
    # lin.modulus_margin, so that the margins here are the same numbers
    w = np.linspace(1e-3, math.pi / ts, 2000)
    H = lin.open_loop_response(lin.loop_model(pl, base, gain=0.0), w)
    # gains relative to the one whose loop gain peaks at 1 (a lightly damped mode makes that
    # peak, and so the useful gains, span decades between plants)
    mag = float(np.max(np.abs(lin.controller_response(_with(base, controller=unit), w) * H)))
    gains = np.concatenate([-np.geomspace(1e-3, 10.0, 50), np.geomspace(1e-3, 10.0, 50)]) / mag if gains is None else gains
    ol = lin.open_loop(pl, base)
    z_open = lin.drive_train_mode(pl, base, steps=1)  # the open plant's mode (gain 0)
    scan = []
    best = None
    # the drive-train pole followed along the locus, for each sign from small gains up
    # (gains are visited in order of size, the pole taken nearest the previous one)
    order = sorted(range(len(gains)), key=lambda j: (np.sign(gains[j]), abs(gains[j])))
    tracked = {}
    for j in order:
        g = float(gains[j])
        c = controller_matched(zs, ps_, g, ts)
        z = np.linalg.eigvals(lin.closed_loop_matrix(ol, c))
        prev = tracked.get(np.sign(g), z_open)
        zu = z[(z.imag >= 0) & (np.abs(z) > 1e-12)]
        zd = zu[np.argmin(np.abs(np.log(zu + 0j) - np.log(prev + 0j)))]
        tracked[np.sign(g)] = zd
        if lin.stability_radius(z) >= 1.0:
            continue
        zeta = float(lin.damping_ratio(zd, ts))
        mm = float(np.min(np.abs(1.0 - lin.controller_response(_with(base, controller=c), w) * H)))
        scan.append((g, zeta, mm))
        if mm >= min_modulus_margin and (best is None or zeta > best[1]):
            best = (g, zeta, mm, c)
    scan.sort()
    if best is None:
        raise ValueError(f"no gain of the literal structure reaches a modulus margin of {min_modulus_margin}")
    return best[3], scan


def reference_weight(p: NominalPlant, ts: float, w: np.ndarray, zeta_ref: float = 1.0) -> np.ndarray:
    """The comfort weight of the convex design on plant ``p``: its open-loop shaft-torque
    response (T_ctrl or T_driver -> T_gear) relative to the value at low frequency, over that of
    a reference mode at the same frequency with damping ``zeta_ref``. ``weight * |S| <= 1`` then
    says the closed loop's shaft-torque response stays within the reference's."""
    G = np.abs(_plant_torque_response(p, ts, w))
    w0 = 2.0 * math.pi * p.f0_hz
    M = np.abs(w0 * w0 / (w0 * w0 - w * w + 2j * zeta_ref * w0 * w))
    return G / G[0] / M


@single_threaded
def design_convex(
    nominal: NominalPlant,
    ts: float,
    delay_samples: int,
    *,
    L=None,
    designer=None,
    targets=None,
    robust: bool = True,
    start: DampingController | None = None,
    zeta_ref: float | tuple[float, ...] = (0.7, 1.0, 1.4, 3.0),
    envelope: Envelope | None = None,
    w1_noise_rad_s: float = 0.05,
    w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
):
    """A parameter set by the convex fixed-order design (:mod:`cognitive.convex`): the observer
    ``L`` (default: the steady-state Kalman gains of :func:`default_kalman_gains`), G_c from
    the convex-concave iteration over the nominal plant and, if ``robust``, the uncertainty
    corners, started from ``start`` (e.g. the active set's controller; default: no control).
    ``designer`` is a built :class:`cognitive.convex.ConvexDesigner` for as many plants (None:
    the one of :func:`cognitive.convex.designer_for`, built once per process): re-designs with it only re-solve.

    The iteration is local, and where it ends depends on the reference mode's damping
    ``zeta_ref``: with several values each is run and the design with the best drive-train
    damping on the nominal plant (among those meeting the nominal modulus margin, if any) is
    kept. A re-design from the active controller needs one (that of the active design).
    Returns (ParameterSet, DesignReport, ConvexResult)."""
    from cognitive.convex import ConvexTargets, designer_for

    targets = targets or ConvexTargets()
    plants = [nominal] + (uncertainty_corners(nominal) if robust else [])
    # the iteration needs a stabilising start; an undamped model leaves the loop without control
    # marginally stable, so the design plants get at least a modal damping of 0.5 % (the
    # report is on the plants as given)
    report_plants = plants
    plants = [_with_min_damping(q, 0.005) for q in plants]
    if designer is None:
        designer = designer_for(ts, len(plants))
    if designer.n_plants != len(plants) or designer.ts != ts:
        raise ValueError(f"the designer was built for {designer.n_plants} plants at ts = {designer.ts}; "
                         f"this design has {len(plants)} at ts = {ts}")
    if L is None:
        L = default_kalman_gains(nominal, ts, delay_samples, w1_noise_rad_s, w2_noise_rad_s)
    base = _with(_dummy_set(nominal, ts, delay_samples), L=L)
    ols = [lin.open_loop(q.linear(ts), base) for q in plants]

    def response(f_hz):
        return np.array([lin.loop_response(ol, 2.0 * math.pi * f_hz) for ol in ols])

    def stable(c: DampingController) -> bool:
        return all(lin.stability_radius(np.linalg.eigvals(lin.closed_loop_matrix(ol, c))) < 1.0 for ol in ols)

    if start is not None and not stable(start):
        start = None  # the active controller does not stabilise the new plants: start from none
    w0 = 2.0 * math.pi * nominal.f0_hz
    names = {"nominal": nominal} | {f"corner{i}": q for i, q in enumerate(report_plants[1:])}
    best = None
    for zr in (zeta_ref,) if np.isscalar(zeta_ref) else tuple(zeta_ref):

        def weight(f_hz, zr=float(zr)):
            return np.array([reference_weight(q, ts, 2.0 * math.pi * f_hz, zr) for q in plants])

        res = designer.design(response, weight, nominal.f0_hz, targets, start=start, check=stable,
                              gain_scale=(1.0 + nominal.J1_kgm2 / nominal.J2_kgm2) / (w0 * ts),
                              bisection_steps=4 if start is not None else 5, max_iter=4 if start is not None else 15)  # fmt: skip
        ps = _with(base, controller=res.controller)
        ps = ps.model_copy(update={"observer": ps.observer.model_copy(update={"backlash_half_width_rad": 0.0})})
        if envelope is not None:
            ps = ps.model_copy(update={"envelope": envelope})
        # the report on the plants as given (the design plants may have had damping added)
        same = all(a is b for a, b in zip(report_plants, plants))
        rep = design_report(ps, names, ols if same else None)
        score = (rep.modulus_margin[0] >= targets.min_modulus_margin - 0.005, rep.drive_train_damping[0])
        if best is None or score > best[0]:
            best = (score, float(zr), ps, rep, res)
    _, zr, ps, rep, res = best
    prov = (f"cognitive.design.design_convex: nominal {nominal}, ts {ts}, delay {delay_samples}, robust={robust}, "
            f"{targets}, zeta_ref {zr} of {zeta_ref}; {res.iterations} iterations, {res.solves} solves, {res.status}")
    ps = ps.model_copy(update={"id": parameter_set_id(ps), "provenance": prov})
    return ps, rep, replace(res, zeta_ref=zr)


def _with_min_damping(p: NominalPlant, zeta: float) -> NominalPlant:
    """``p`` with its shaft damping raised, if needed, to a modal damping ratio of ``zeta``
    (d = 2 zeta sqrt(C J1 J2 / (J1 + J2)))."""
    d_min = 2.0 * zeta * math.sqrt(p.stiffness_Nm_per_rad * p.J1_kgm2 * p.J2_kgm2 / (p.J1_kgm2 + p.J2_kgm2))
    return p if p.damping_Nms_per_rad >= d_min else replace(p, damping_Nms_per_rad=d_min)


def default_kalman_gains(p: NominalPlant, ts: float, delay_samples: int, w1_noise_rad_s: float = 0.05,
                         w2_noise_rad_s: float = 0.5 / math.sqrt(12.0)) -> np.ndarray:
    """Steady-state Kalman gains with the delay line for a plant family: process-noise torque
    J1 w0 sigma_w1 sqrt(10) on each inertia (the middle of the grid of
    :func:`kalman_observer_candidates`; with the convex design it gave the best damping at a
    margin of 0.5 over the grid at a 20 Hz first mode with a 10-tick delay, and met the targets
    from 2 to 20 Hz)."""
    tn = p.J1_kgm2 * 2.0 * math.pi * p.f0_hz * max(w1_noise_rad_s, 1e-6) * math.sqrt(10.0)
    L, rho = kalman_observer_gains(p, ts, delay_samples, tn, w1_noise_rad_s, max(w2_noise_rad_s, 1e-6), tn)
    if rho >= 1.0:
        raise ValueError(f"the Kalman observer for {p} with a delay of {delay_samples} ticks is unstable as run")
    return L


@single_threaded
def design_best(nominal: NominalPlant, ts: float, delay_samples: int, *, envelope: Envelope | None = None,
                min_modulus_margin: float = 0.5, designer=None, maxiter: int = 40, seed: int = 0):
    """Both designs, :func:`design_parameter_set` (observer and G_c by differential evolution)
    and :func:`design_convex` (the convex iteration), and the one with the better drive-train
    damping on the nominal plant among those holding ``min_modulus_margin`` there (each method
    is local and misses on some plants the other meets). Returns (ParameterSet, DesignReport,
    method name)."""
    out = []
    ps, rep = design_parameter_set(nominal, ts, delay_samples, envelope=envelope, maxiter=maxiter, seed=seed)
    out.append((ps, rep, "differential_evolution"))
    ps, rep, _ = design_convex(nominal, ts, delay_samples, designer=designer, envelope=envelope)
    out.append((ps, rep, "convex"))
    return max(out, key=lambda r: (r[1].modulus_margin[0] >= min_modulus_margin - 0.005, r[1].drive_train_damping[0]))
