"""The controller search: fixed-order G_c(z) with its zero at z = 1 by structure, maximising
the damping of the closed-loop modes over the nominal plant and its corners under the
targets, the observer chosen among candidates in the same search."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import differential_evolution, minimize

from cognitive import linear as lin
from cognitive.blas import single_threaded
from cognitive.design.frequency import (DESIGN_GRID, SettlingProbe, band_poles, grid_rms, noise_to_ctrl,
                                        plant_torque_response)  # fmt: skip
from cognitive.design.records import ControllerDesign, DesignTargets, NominalPlant, template_set, with_parts
from controller.params import DampingController

__all__ = ["controller_from_vector", "controller_bounds", "design_controller"]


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
class _Candidate:
    """One observer for the design: its gains and, per plant, the open loop and its responses."""

    L: np.ndarray
    loops: tuple
    H: tuple
    Nv: tuple


def _candidate(L, plants, ts, delay_samples, w) -> _Candidate:
    base = template_set(plants[0], ts, delay_samples, L=L)
    loops, Hs, Ns = [], [], []
    for p in plants:
        ol = lin.open_loop(p.linear(ts), base)
        H, Nv = lin.frequency_responses(ol, w)
        loops.append(ol)
        Hs.append(H)
        Ns.append(Nv)
    return _Candidate(np.asarray(L, dtype=float), tuple(loops), tuple(Hs), tuple(Ns))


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
) -> ControllerDesign:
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

    Returns
    -------
    ControllerDesign
        G_c, the search's objective and the index of the observer chosen in ``L``.
    """
    # one 3x2 or 4x2 gain matrix, or a list of them (of either shape)
    single = isinstance(L, np.ndarray) and L.ndim == 2 or (len(L) in (3, 4) and np.ndim(L[0]) == 1)
    Ls = [np.asarray(L, dtype=float)] if single else [np.asarray(x, dtype=float) for x in L]
    if not Ls:
        raise ValueError("no observer gains to design with")
    plants = [nominal] + list(corners or [])
    w = np.linspace(1e-3, math.pi / ts, DESIGN_GRID)
    P = plant_torque_response(nominal, ts, w)  # T_ctrl -> T_gear on the nominal plant
    cands = [_candidate(x, plants, ts, delay_samples, w) for x in Ls]
    f_hz = w / (2 * math.pi)
    lo, hi = nominal.f0_hz / math.sqrt(2.0), nominal.f0_hz * math.sqrt(2.0)
    outside = (f_hz >= 1.0) & (f_hz <= 40.0) & ((f_hz < lo) | (f_hz > hi))
    q = np.exp(-1j * w * ts)
    sigma_ref = nominal.J1_kgm2 * 2.0 * math.pi * nominal.f0_hz * max(w2_noise_rad_s, 1e-9)
    t = targets

    probe = SettlingProbe(nominal, ts, t.settling_ramp_s) if t.max_settling_s is not None else None
    h_cache: dict[int, np.ndarray] = {}

    def H_probe(cand: _Candidate) -> np.ndarray:
        """H of the nominal loop on the probe's FFT grid (computed once per observer)."""
        key = id(cand)
        if key not in h_cache:
            ol = cand.loops[0]
            h_cache[key] = lin.resolvent(ol.A, ol.B, ol.C, probe.z)
        return h_cache[key]

    def effort_of(Gc: np.ndarray, cand: _Candidate) -> tuple[float, np.ndarray]:
        """(T_ctrl noise in units of sigma_ref, T_ctrl per unit of w2 noise) on the nominal plant"""
        T = noise_to_ctrl(Gc, cand.H[0], cand.Nv[0])
        return grid_rms(T) * w2_noise_rad_s / sigma_ref, T

    def cost_of(c: DampingController, cand: _Candidate, n_plants: int | None = None, effort_bound: bool = False) -> float:
        Gc = lin.gc_at(c, q)
        worst = 1.0
        pen = 0.0
        if t.max_drift_gain_s is not None:
            # T_ctrl per (dT_gear_hat/dt) of a slow drift: G_c(z)/(1 - z^-1) at z = 1, times ts
            drift = abs(sum(c.num) / sum(c.den)) * ts
            pen += max(0.0, drift / t.max_drift_gain_s - 1.0)
        for j, (ol, H) in enumerate(zip(cand.loops[:n_plants], cand.H[:n_plants])):
            z = lin.loop_poles(ol, c)
            r = lin.stability_radius(z)
            if r >= 1.0:
                return 5.0 + r
            band = band_poles(z, ts)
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
            out += t.comfort_weight * grid_rms(T * P) * w2_noise_rad_s / sigma_ref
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
        return ControllerDesign(controller_from_vector(x), f, 0)
    # observer and G_c together. A search over G_c for one observer is reliable, a joint one
    # with the observer's index as an integer is not (the best G_c differs between observers).
    # The observer's own error modes are closed-loop modes G_c cannot move, so the smallest
    # damping among those from 1 to 40 Hz bounds what an observer can reach: the ``n_screen``
    # observers with the best bound get a short search each on the nominal plant, the
    # ``n_starts`` best of those a full one over every plant, warm-started.
    bound = []
    for x in Ls:
        z = np.linalg.eigvals(lin.observer_error_matrix(with_parts(template_set(nominal, ts, delay_samples), L=x)))
        band = band_poles(z, ts)
        bound.append(float(np.min(lin.damping_ratio(band, ts))) if band.size else 1.0)
    order = [int(j) for j in np.argsort(-np.minimum(bound, t.damping_cap), kind="stable")]
    short = {j: search(j, maxiter=max(6, maxiter // 4), n_plants=1) for j in order[:n_screen]}
    best = sorted(short, key=lambda j: short[j][1])[:n_starts]
    found = {j: bounded(j, *search(j, short[j][0])) for j in best}
    i, (x, f) = min(found.items(), key=lambda kv: kv[1][1])
    return ControllerDesign(controller_from_vector(x), f, i)
