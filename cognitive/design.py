"""Design of the real-time layer's parameters: observer gains (steady-state Kalman with the CAN
delay line), the damping controller G_c(z) with its structural zero at z = 1 (numerical
fixed-order design on the linearised loop, over the nominal plant and an uncertainty set), and
the design report. Design functions return data (records), never runtime objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov
from scipy.optimize import differential_evolution, minimize

from cognitive import linear as lin
from controller.ekf import make_ekf
from controller.params import DampingController, Envelope, ObserverParams, ParameterSet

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
    "uncertainty_corners",
    "design_parameter_set",
    "controller_matched",
    "design_root_locus",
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


def kalman_observer_gains(
    p: NominalPlant,
    ts: float,
    delay_samples: int,
    torque_noise_Nm: float = 1.0,
    w1_noise_rad_s: float = 0.05,
    w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
) -> tuple[np.ndarray, float]:
    """Steady-state Kalman gains for the observer with the CAN delay line appended to the state.

    The process noise is a torque on each inertia (std ``torque_noise_Nm``, per tick), the
    measurement noise that of w1 and of w2 (default: the quantisation of 0.5 rad/s as uniform
    noise). The Riccati equation is solved by scipy; the gains of the delay-line rows are then
    dropped (the kernel keeps a ring of past *estimates*), so the error dynamics of the gains
    actually used are checked, and their spectral radius is returned beside the 3x2 gains.
    """
    F3, _ = observer_model(p, ts)
    N = delay_samples
    n = 3 + N
    F = np.zeros((n, n))
    F[:3, :3] = F3
    if N:
        F[3, 1] = 1.0
        for j in range(1, N):
            F[3 + j, 2 + j] = 1.0
    H = np.zeros((2, n))
    H[0, 0] = 1.0
    H[1, 2 + N if N else 1] = 1.0
    # the same noise model as the EKF variant of the observer
    noise = make_ekf(p.J1_kgm2, p.J2_kgm2, p.stiffness_Nm_per_rad, p.backlash_half_width_rad, ts, N,
                     torque_noise_Nm, w1_noise_rad_s, w2_noise_rad_s)  # fmt: skip
    Q, R = noise.Q, noise.R
    P = solve_discrete_are(F.T, H.T, Q, R)
    K = F @ P @ H.T @ np.linalg.inv(H @ P @ H.T + R)  # predictor form: x' = F x + G u + K (y - H x)
    L = K[:3]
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
    X = solve_discrete_lyapunov(A, np.outer(Bv, Bv))
    return math.sqrt(max(X[2, 2], 0.0)) * ps.observer.stiffness_Nm_per_rad * w2_noise_rad_s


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


def _dummy_set(p: NominalPlant, ts: float, N: int, L=((0, 0), (0, 0), (0, 0)), num=(0.0, 0.0, 0.0),
               den=(1.0, 0.0, 0.0, 0.0)) -> ParameterSet:
    return ParameterSet(
        id="design",
        sample_time_s=ts,
        observer=ObserverParams(J1_kgm2=p.J1_kgm2, J2_kgm2=p.J2_kgm2, stiffness_Nm_per_rad=p.stiffness_Nm_per_rad,
                                backlash_half_width_rad=p.backlash_half_width_rad, delay_samples=N,
                                L=tuple(tuple(float(v) for v in r) for r in np.asarray(L))),
        controller=DampingController(num=tuple(float(v) for v in num), den=tuple(float(v) for v in den)),
    )


def _with(ps: ParameterSet, L=None, controller: DampingController | None = None) -> ParameterSet:
    obs = ps.observer if L is None else ps.observer.model_copy(
        update={"L": tuple(tuple(float(v) for v in r) for r in np.asarray(L))})
    return ps.model_copy(update={"observer": obs, "controller": controller or ps.controller})


def uncertainty_corners(p: NominalPlant, spread: float = 0.3, backlash: float = 2.0) -> list[NominalPlant]:
    """The four corners J2 x (1 -+ spread), C x (1 -+ spread), backlash scaled."""
    return [p.scaled(J2=a, C=b, backlash=backlash) for a in (1 - spread, 1 + spread) for b in (1 - spread, 1 + spread)]


@dataclass(frozen=True)
class DesignReport:
    """What a design achieves on each plant it was checked on."""

    plants: tuple[str, ...]
    drive_train_damping: tuple[float, ...]
    drive_train_frequency_hz: tuple[float, ...]
    min_damping_1_40_hz: tuple[float, ...]
    modulus_margin: tuple[float, ...]
    max_abs_pole: tuple[float, ...]
    observer_spectral_radius: float
    Gc_at_1: float
    notes: tuple[str, ...] = field(default_factory=tuple)

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _band_poles(z: np.ndarray, ts: float, lo: float = 1.0, hi: float = 40.0) -> np.ndarray:
    z = z[(z.imag > 1e-12) & (np.abs(z) > 1e-9)]
    f = lin.mode_frequency_hz(z, ts)
    return z[(f >= lo) & (f <= hi)]


def design_report(ps: ParameterSet, plants: dict[str, NominalPlant]) -> DesignReport:
    """Closed-loop poles, drive-train damping, band damping and modulus margin on each plant."""
    ts = ps.sample_time_s
    dd, df, bd, mm, mp = [], [], [], [], []
    for name, p in plants.items():
        pl = p.linear(ts)
        model = lin.loop_model(pl, ps)
        z = lin.closed_loop_poles(model)
        zd = lin.drive_train_mode(pl, ps)
        band = _band_poles(z, ts)
        dd.append(float(lin.damping_ratio(zd, ts)))
        df.append(float(lin.mode_frequency_hz(zd, ts)))
        bd.append(float(np.min(lin.damping_ratio(band, ts))) if band.size else 1.0)
        mm.append(lin.modulus_margin(model))
        mp.append(float(np.max(np.abs(z))))
    b = np.convolve([1.0, -1.0], ps.controller.num)
    return DesignReport(tuple(plants), tuple(dd), tuple(df), tuple(bd), tuple(mm), tuple(mp),
                        lin.observer_spectral_radius(ps), float(np.sum(b) / np.sum(ps.controller.den)))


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
    shaft-torque spectra with and without control, so 1.35 keeps the rise below 3 dB with room.
    ``effort_weight`` prices the T_ctrl noise caused by the w2 quantisation and
    ``comfort_weight`` the shaft-torque noise it causes (both on the nominal plant, as white
    noise of std Q/sqrt(12)), in units of J1 w0 Q/sqrt(12) (the torque that moves w1 by one
    quantisation noise std per 1/w0)."""

    min_modulus_margin: float = 0.5
    corner_modulus_margin: float = 0.45
    max_out_of_band_sensitivity: float | None = 1.35
    effort_weight: float = 0.01
    comfort_weight: float = 0.1
    damping_cap: float = 0.8


@dataclass(frozen=True)
class _Candidate:
    """One observer for the design: its gains and, per plant, the open loop and its responses."""

    L: np.ndarray
    loops: tuple
    H: tuple
    Nv: tuple
    P: np.ndarray  # T_ctrl -> T_gear on the nominal plant


def _plant_torque_response(p: NominalPlant, ts: float, w: np.ndarray) -> np.ndarray:
    pl = p.linear(ts)
    c = np.array([p.damping_Nms_per_rad, -p.damping_Nms_per_rad, p.stiffness_Nm_per_rad, 0.0, 0.0])
    return lin._resolvent(pl.A, pl.B, c, np.exp(1j * w * ts))


def _candidate(L, plants, ts, delay_samples, w, P) -> _Candidate:
    base = _dummy_set(plants[0], ts, delay_samples, L=L)
    loops, Hs, Ns = [], [], []
    for p in plants:
        ol = lin.open_loop(p.linear(ts), base)
        H, Nv = lin.frequency_responses(ol, w)
        loops.append(ol)
        Hs.append(H)
        Ns.append(Nv)
    return _Candidate(np.asarray(L, dtype=float), tuple(loops), tuple(Hs), tuple(Ns), P)


def kalman_observer_candidates(p: NominalPlant, ts: float, delay_samples: int,
                               w1_noise_rad_s: float = 0.05, w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
                               decades: tuple[float, ...] = (-0.5, 0.0, 0.5, 1.0, 1.5, 2.0),
                               w2_distrust: tuple[float, ...] = (1.0, 4.0, 16.0)) -> list[np.ndarray]:
    """Steady-state Kalman gains over a grid of process-noise torques (scaled to the plant:
    J1 w0 times the w1 noise, times 10**decades) and of the w2 noise std (times
    ``w2_distrust``), those whose error dynamics as run (delay rows dropped) are stable.

    A slower observer passes less of the model's high-frequency mismatch (the T_mot sample is
    held over a tick the motor torque moves in) on to T_gear_hat; one that trusts w2 less passes
    less of its quantisation (not white when the speed moves slowly: every change of the
    quantised value is a step); a faster one tracks plant changes better. The controller
    design picks among them."""
    w0 = 2.0 * math.pi * p.f0_hz
    scale = p.J1_kgm2 * w0 * max(w1_noise_rad_s, 1e-6)
    out = []
    for m in w2_distrust:
        for d in decades:
            L, rho = kalman_observer_gains(p, ts, delay_samples, scale * 10.0**d, w1_noise_rad_s,
                                           max(w2_noise_rad_s, 1e-6) * m)
            if rho < 0.999:
                out.append(L)
    return out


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
) -> tuple[DampingController, float, int]:
    """Fixed-order G_c(z) of :func:`controller_from_vector` (the zero at z = 1 by structure) that
    maximises the smallest damping ratio of the closed-loop modes from 1 to 40 Hz (observer
    included) over the nominal plant and ``corners``, subject to ``targets``: the modulus
    margin on the nominal plant and on the corners, the out-of-band sensitivity on the nominal
    plant, and a price on the T_ctrl noise from the w2 quantisation.

    ``L`` is one 3x2 observer gain matrix or a list of them; with a list the observer is a
    design variable too (an integer of the same differential evolution). The loop opened at
    T_ctrl does not depend on G_c, so it is built once per observer and plant, and each
    candidate costs one closed-loop eigenvalue problem per plant and frequency responses of
    G_c alone. Differential evolution (deterministic from ``seed``), then Nelder-Mead.
    Returns (G_c, objective, index of the observer chosen).
    """
    Ls = [np.asarray(L, dtype=float)] if np.ndim(L) == 2 else [np.asarray(x, dtype=float) for x in L]
    if not Ls:
        raise ValueError("no observer gains to design with")
    plants = [nominal] + list(corners or [])
    w = np.linspace(1e-3, math.pi / ts, 600)
    P = _plant_torque_response(nominal, ts, w)
    cands = [_candidate(x, plants, ts, delay_samples, w, P) for x in Ls]
    f_hz = w / (2 * math.pi)
    lo, hi = nominal.f0_hz / math.sqrt(2.0), nominal.f0_hz * math.sqrt(2.0)
    outside = (f_hz >= 1.0) & (f_hz <= 40.0) & ((f_hz < lo) | (f_hz > hi))
    q = np.exp(-1j * w * ts)
    sigma_ref = nominal.J1_kgm2 * 2.0 * math.pi * nominal.f0_hz * max(w2_noise_rad_s, 1e-9)
    t = targets

    def cost_of(c: DampingController, cand: _Candidate) -> float:
        n0, n1, n2 = c.num
        Gc = (1.0 - q) * (n0 + n1 * q + n2 * q * q) / (1.0 + c.den[1] * q + c.den[2] * q**2 + c.den[3] * q**3)
        worst = 1.0
        pen = 0.0
        for j, (ol, H) in enumerate(zip(cand.loops, cand.H)):
            z = np.linalg.eigvals(lin.closed_loop_matrix(ol, c))
            r = float(np.max(np.abs(z)))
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
        out = -min(worst, t.damping_cap) + 20.0 * pen
        if t.effort_weight > 0.0 or t.comfort_weight > 0.0:
            T = Gc * cand.Nv[0] / (1.0 - Gc * cand.H[0])
            if t.effort_weight > 0.0:
                out += t.effort_weight * math.sqrt(float(np.mean(np.abs(T) ** 2))) * w2_noise_rad_s / sigma_ref
            if t.comfort_weight > 0.0:
                out += t.comfort_weight * math.sqrt(float(np.mean(np.abs(T * cand.P) ** 2))) * w2_noise_rad_s / sigma_ref
        return out

    multi = len(cands) > 1

    def cost(x):
        try:
            c = controller_from_vector(x)
        except ValueError:
            return 10.0
        return cost_of(c, cands[int(round(x[6])) if multi else 0])

    bounds = controller_bounds(nominal, ts) + ([(0, len(cands) - 1)] if multi else [])
    integrality = [False] * 6 + [True] if multi else None
    res = differential_evolution(cost, bounds, seed=seed, maxiter=maxiter, popsize=popsize, tol=1e-7,
                                 polish=False, integrality=integrality)
    i = int(round(res.x[6])) if multi else 0
    fixed = lambda y: cost(np.r_[y, i] if multi else y)  # noqa: E731
    pol = minimize(fixed, res.x[:6], method="Nelder-Mead", options=dict(maxfev=600, xatol=1e-6, fatol=1e-6))
    x = pol.x if pol.fun < res.fun else res.x[:6]
    return controller_from_vector(x), float(min(pol.fun, res.fun)), i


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
    maxiter: int = 60,
) -> tuple[ParameterSet, DesignReport]:
    """A complete parameter set for ``nominal``: the observer chosen among the Kalman gains of
    :func:`kalman_observer_candidates` and G_c (:func:`design_controller`) in one search,
    over the uncertainty corners when ``robust``; envelope, an id derived from the content and a
    provenance string; with its design report."""
    import hashlib
    import json

    Ls = kalman_observer_candidates(nominal, ts, delay_samples, w1_noise_rad_s, w2_noise_rad_s)
    if not Ls:
        raise ValueError(f"no stable observer for {nominal} with a delay of {delay_samples} ticks")
    corners = uncertainty_corners(nominal) if robust else None
    c, obj, i = design_controller(nominal, ts, Ls, delay_samples, corners=corners, targets=targets,
                                  w2_noise_rad_s=w2_noise_rad_s, seed=seed, maxiter=maxiter)
    ps = _with(_dummy_set(nominal, ts, delay_samples, L=Ls[i]), controller=c)
    if envelope is not None:
        ps = ps.model_copy(update={"envelope": envelope})
    body = json.dumps(ps.model_dump(exclude={"id", "provenance"}), sort_keys=True)
    pid = "ps-" + hashlib.sha256(body.encode()).hexdigest()[:12]
    prov = (f"cognitive.design.design_parameter_set: nominal {nominal}, ts {ts}, delay {delay_samples}, "
            f"robust={robust}, {targets}, seed={seed}, maxiter={maxiter}; Kalman observer {i} of {len(Ls)}, "
            f"radius {lin.observer_spectral_radius(ps):.4f}; objective {obj:.4f}")
    ps = ps.model_copy(update={"id": pid, "provenance": prov})
    plants = {"nominal": nominal}
    if robust:
        plants.update({f"corner{i}": p for i, p in enumerate(uncertainty_corners(nominal))})
    return ps, design_report(ps, plants)


def controller_matched(zeros_s, poles_s, gain: float, ts: float) -> DampingController:
    """G_c from s-plane zeros and poles by the matched pole-zero mapping z = exp(s ts). The
    zero at s = 0 is the structural one (z = 1 exactly); give the two others and three poles."""
    zs = np.exp(np.asarray(zeros_s, dtype=complex) * ts)
    ps_ = np.exp(np.asarray(poles_s, dtype=complex) * ts)
    from controller.params import controller_from_zpk

    return controller_from_zpk(zs, ps_, gain)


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
    # normalise so that |G_c| = 1 at the first mode for gain 1
    mag = abs(lin.controller_response(_with(base, controller=unit), np.array([w0]))[0])
    gains = np.concatenate([-np.geomspace(0.05, 50, 40), np.geomspace(0.05, 50, 40)]) / mag if gains is None else gains
    # the loop seen by G_c does not depend on G_c: its frequency response once, on the grid of
    # lin.modulus_margin, so that the margins here are the same numbers
    w = np.linspace(1e-3, math.pi / ts, 2000)
    H = lin.open_loop_response(lin.loop_model(pl, base, gain=0.0), w)
    scan = []
    best = None
    for g in gains:
        c = controller_matched(zs, ps_, float(g), ts)
        ps = _with(base, controller=c)
        model = lin.loop_model(pl, ps)
        if np.max(np.abs(lin.closed_loop_poles(model))) >= 1.0:
            continue
        zeta = float(lin.damping_ratio(lin.drive_train_mode(pl, ps, steps=20), ts))
        mm = float(np.min(np.abs(1.0 - lin.controller_response(ps, w) * H)))
        scan.append((float(g), zeta, mm))
        if mm >= min_modulus_margin and (best is None or zeta > best[1]):
            best = (float(g), zeta, mm, c)
    if best is None:
        raise ValueError(f"no gain of the literal structure reaches a modulus margin of {min_modulus_margin}")
    return best[3], scan
