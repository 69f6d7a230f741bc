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


def _controller_from_params(x: np.ndarray) -> DampingController:
    n0, n1, n2, p1, r, th = x
    den = np.convolve([1.0, -p1], [1.0, -2.0 * r * math.cos(th), r * r])
    return DampingController(num=(float(n0), float(n1), float(n2)), den=tuple(float(v) for v in den))


def design_controller(
    nominal: NominalPlant,
    ts: float,
    L: np.ndarray,
    delay_samples: int,
    *,
    corners: list[NominalPlant] | None = None,
    min_modulus_margin: float = 0.5,
    max_out_of_band_sensitivity: float | None = None,
    seed: int = 0,
    maxiter: int = 60,
) -> tuple[DampingController, float]:
    """Fixed-order G_c(z) = (1 - z^-1)(n0 + n1 z^-1 + n2 z^-2)/((1 - p1 z^-1)(1 - 2 r cos(th) z^-1 + r^2 z^-2))
    that maximises the smallest damping ratio of the closed-loop modes from 1 to 40 Hz over the
    nominal plant and ``corners``, with the modulus margin held above ``min_modulus_margin``.

    Differential evolution (deterministic from ``seed``) on the linearised loop. The loop
    transfer seen by G_c does not depend on G_c, so it is computed once per plant and the
    margin of a candidate costs one frequency response of G_c. With
    ``max_out_of_band_sensitivity`` the sensitivity |1/(1 - L)| is also held below that value
    from 1 to 40 Hz outside the band around the first mode (so that damping the mode does not
    raise the spectrum elsewhere). Returns (G_c, objective).
    """
    plants = [nominal] + list(corners or [])
    base = _dummy_set(nominal, ts, delay_samples, L=L)
    w = np.linspace(1e-3, math.pi / ts, 600)
    H = []
    models0 = []
    for p in plants:
        pl = p.linear(ts)
        H.append(lin.open_loop_response(lin.loop_model(pl, base, gain=0.0), w))
        models0.append(pl)

    f_hz = w / (2 * math.pi)
    lo, hi = nominal.f0_hz / math.sqrt(2.0), nominal.f0_hz * math.sqrt(2.0)
    outside = (f_hz >= 1.0) & (f_hz <= 40.0) & ((f_hz < lo) | (f_hz > hi))

    def cost(x):
        try:
            c = _controller_from_params(x)
        except ValueError:
            return 10.0
        ps = _with(base, controller=c)
        Gc = lin.controller_response(ps, w)
        worst = 1.0
        pen = 0.0
        for pl, h in zip(models0, H):
            rd = np.abs(1.0 - Gc * h)
            mmarg = float(np.min(rd))
            pen += max(0.0, min_modulus_margin + 0.01 - mmarg)
            if max_out_of_band_sensitivity is not None:
                pen += max(0.0, float(np.max(1.0 / rd[outside])) - max_out_of_band_sensitivity)
            z = np.linalg.eigvals(lin.loop_model(pl, ps).A)
            if np.max(np.abs(z)) >= 1.0:
                return 5.0 + np.max(np.abs(z))
            band = _band_poles(z, ts)
            if band.size:
                worst = min(worst, float(np.min(lin.damping_ratio(band, ts))))
        return -min(worst, 0.8) + 20.0 * pen

    f0 = nominal.f0_hz
    gmax = 40.0 * nominal.J1_kgm2 / 0.1 * max(1.0, 7.0 / f0)
    bounds = [(-gmax, gmax)] * 3 + [(-0.9, 0.95), (0.0, 0.95), (0.0, math.pi)]
    res = differential_evolution(cost, bounds, seed=seed, maxiter=maxiter, popsize=20, tol=1e-6, polish=False)
    return _controller_from_params(res.x), float(res.fun)


def design_parameter_set(
    nominal: NominalPlant,
    ts: float,
    delay_samples: int,
    *,
    envelope: Envelope | None = None,
    robust: bool = False,
    seed: int = 0,
    maxiter: int = 150,
) -> tuple[ParameterSet, DesignReport]:
    """A complete parameter set for ``nominal``: observer gains (:func:`design_observer_gains`),
    G_c (:func:`design_controller`, over the uncertainty corners when ``robust``), envelope,
    an id derived from the content and a provenance string; with its design report."""
    import hashlib
    import json

    L, rho = design_observer_gains(nominal, ts, delay_samples, seed=seed)
    corners = uncertainty_corners(nominal) if robust else None
    c, obj = design_controller(nominal, ts, L, delay_samples, corners=corners, seed=seed, maxiter=maxiter)
    ps = _with(_dummy_set(nominal, ts, delay_samples, L=L), controller=c)
    if envelope is not None:
        ps = ps.model_copy(update={"envelope": envelope})
    body = json.dumps(ps.model_dump(exclude={"id", "provenance"}), sort_keys=True)
    pid = "ps-" + hashlib.sha256(body.encode()).hexdigest()[:12]
    prov = (f"cognitive.design.design_parameter_set: nominal {nominal}, ts {ts}, delay {delay_samples}, "
            f"robust={robust}, seed={seed}, maxiter={maxiter}; observer radius {rho:.4f}; objective {obj:.4f}")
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
