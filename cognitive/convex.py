"""Convex fixed-order design of the damping controller with cvxpy.

G_c(z) = N(q) / D(q), q = z^-1, with the structural factor (1 - q) in N:
``N = (1 - q)(n0 + n1 q + n2 q^2)``, ``D = 1 + a1 q + a2 q^2 + a3 q^3``; the decision variables are
v = (n0, n1, n2, a1, a2, a3), so G_c(1) = 0 whatever they are. The loop seen by G_c is
H(e^{jw ts}) (T_ctrl -> T_gear_hat, loop opened at T_ctrl, observer included, see
:func:`cognitive.linear.frequency_responses`); with positive feedback the sensitivity is
S = 1/(1 - G_c H) = D / P with P = D - N H, affine in v.

Constraints |S| <= 1/beta are not convex in v, but with the current controller's P_c
    Re{P conj(P_c)} / |P_c| <= |P|,
so ``beta |D| <= Re{P conj(P_c)} / |P_c|`` is a convex (second-order cone) inner approximation,
exact at v = v_c (Karimi and Kammer's convex-concave approach to fixed-order H-infinity design).
Its right side positive on the whole unit circle also keeps P's winding number, so a
stabilising current controller gives a stabilising new one (and ``Re{D conj(D_c)} > 0`` keeps D
stable). Each iteration bisects on the bound gamma of the closed-loop shaft-torque response's peak,
|S| weighted by the open loop's (the comfort objective), holding the modulus margin on every plant of the uncertainty set,
the out-of-band bound on the nominal plant and, if given, a bound on |G_c S| (T_ctrl per Nm of
T_gear_hat noise) above twice the first mode; the new controller becomes the current one.

The problem is built once per grid and number of plants with cvxpy Parameters and is DPP, so a
re-design for new plants (a re-identification) only re-solves it.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable

import cvxpy as cp
import numpy as np

from cognitive import linear as lin
from controller.params import DampingController

__all__ = ["ConvexTargets", "ConvexDesigner", "ConvexResult", "WEIGHT_CAP", "designer_for"]

#: cap of the comfort weight (relative to its value at low frequency)
WEIGHT_CAP = 1.0e4


@dataclass(frozen=True)
class ConvexTargets:
    """Bounds the convex design holds. ``max_effort_gain``: |G_c S| above twice the first mode
    on the nominal plant (T_ctrl per Nm of high-frequency T_gear_hat noise), None: unbounded.
    ``max_effort``: the RMS of T_ctrl that white noise on the CAN wheel speed causes (its
    quantisation) on the nominal plant, in units of J1 w0 sigma_w2, as
    ``DesignTargets.max_effort`` (checked on each candidate by :func:`cognitive.design.design_convex`;
    None: unbounded). ``max_shaft_noise``: the peak of the shaft torque's response to noise on
    the CAN wheel speed (:class:`cognitive.design.frequency.ShaftNoise`, in units of C / w0) on
    the nominal plant, checked on each candidate and on the observer screen's starts (None, the
    default: unbounded; 0.5 keeps the 20 Hz drive with 10 ms frames quiet but costs the paper
    plant 2.4 dB and a 3.2 dB out-of-band rise, see the README)."""

    min_modulus_margin: float = 0.5
    corner_modulus_margin: float = 0.45
    max_out_of_band_sensitivity: float | None = 1.41
    max_effort_gain: float | None = None
    band_factor: float = math.sqrt(2.0)
    max_effort: float | None = 2.0
    max_shaft_noise: float | None = None

    def __post_init__(self):
        if not 0.0 < self.min_modulus_margin < 1.0 or not 0.0 < self.corner_modulus_margin < 1.0:
            raise ValueError(f"modulus margins must be in (0, 1), got {self.min_modulus_margin}, {self.corner_modulus_margin}")
        if self.max_out_of_band_sensitivity is not None and self.max_out_of_band_sensitivity <= 1.0:
            raise ValueError(f"max_out_of_band_sensitivity must be > 1, got {self.max_out_of_band_sensitivity}")
        if self.max_effort_gain is not None and self.max_effort_gain <= 0.0:
            raise ValueError(f"max_effort_gain must be > 0, got {self.max_effort_gain}")
        if self.max_effort is not None and self.max_effort <= 0.0:
            raise ValueError(f"max_effort must be > 0, got {self.max_effort}")
        if self.max_shaft_noise is not None and self.max_shaft_noise <= 0.0:
            raise ValueError(f"max_shaft_noise must be > 0, got {self.max_shaft_noise}")


@dataclass(frozen=True)
class ConvexResult:
    controller: DampingController
    peak: float  # the peak of weight * |S| over the plants, on the fine grid (the residual resonance)
    band_sensitivity: float  # the peak of |S| in the band around the first mode
    iterations: int
    solves: int
    elapsed_s: float
    history: tuple[float, ...] = field(default_factory=tuple)
    status: str = ""
    zeta_ref: float | None = None  # set by cognitive.design.design_convex


@contextmanager
def quiet_solver():
    """cvxpy's inaccurate-solution warnings silenced inside (an inaccurate solution is checked
    like any other), on the main thread only: ``warnings.catch_warnings`` changes the filters of
    the whole process, and entered from two threads at once it could leave one behind. Threads
    a design starts get it from the main thread around them
    (:func:`cognitive.design.methods.design_convex`)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        yield


def _v(c: DampingController) -> np.ndarray:
    return np.array([*c.num, *c.den[1:]], dtype=float)


def _controller(v: np.ndarray) -> DampingController:
    return DampingController(num=tuple(float(x) for x in v[:3]), den=(1.0, *(float(x) for x in v[3:])))


class ConvexDesigner:
    """The design problem for ``n_plants`` plants (the first is the nominal) on ``n_grid``
    frequencies, built once. Every number that depends on the plants, the grid or the current
    controller is a cvxpy Parameter, so one built problem serves any plant family: the grid is
    chosen per design (:meth:`grid`), dense around the first mode."""

    def __init__(self, ts: float, n_plants: int, n_grid: int = 160):
        if n_plants < 1:
            raise ValueError(f"n_plants must be >= 1, got {n_plants}")
        if n_grid < 20:
            raise ValueError(f"n_grid must be >= 20, got {n_grid}")
        self.ts, self.n_plants, self.n_grid = ts, n_plants, n_grid
        K = n_grid
        # the variable is v / s with s = (g, g, g, 1, 1, 1): the numerator in units of the
        # plant's damper gain g (see cognitive.design.controller_bounds)
        self.v = cp.Variable(6)
        self.s = np.ones(6)
        P = cp.Parameter
        # per plant i and frequency k: beta |D| <= Re{P conj(P_c)}/|P_c|, both sides affine in v
        self.W = [P((K, 6)) for _ in range(n_plants)]
        self.w0 = [P(K) for _ in range(n_plants)]
        self.Bre = [P((K, 6)) for _ in range(n_plants)]
        self.Bim = [P((K, 6)) for _ in range(n_plants)]
        self.b0 = [P(K) for _ in range(n_plants)]
        # effort on the nominal plant: eta |N| <= the same right side
        self.Ere, self.Eim = P((K, 6)), P((K, 6))
        # Re{D conj(D_c)}/|D_c| > 0 keeps D stable
        self.WD, self.wd0 = P((K, 6)), P(K)
        self.v_prev = P(6)
        v = self.v
        cons = []
        for i in range(n_plants):
            rhs = self.W[i] @ v + self.w0[i]
            cons.append(cp.SOC(rhs, cp.vstack([self.Bre[i] @ v + self.b0[i], self.Bim[i] @ v]), axis=0))
        cons.append(self.WD @ v + self.wd0 >= 1e-3)
        box = np.array([50.0, 50.0, 50.0, 3.0, 3.0, 1.0])
        cons += [v <= box, v >= -box]
        effort = cp.SOC(self.W[0] @ v + self.w0[0], cp.vstack([self.Ere @ v, self.Eim @ v]), axis=0)
        # among the controllers that meet the bounds, the one nearest the current (a trust region
        # for the convex-concave iteration)
        obj = cp.Minimize(cp.sum_squares(v - self.v_prev))
        # two problems, built once each: with the effort bound and without (its cones would
        # cost a sixth of every solve when no bound is asked for)
        self.problems = {False: cp.Problem(obj, cons), True: cp.Problem(obj, cons + [effort])}
        self.problem = self.problems[False]
        if not all(p.is_dpp() for p in self.problems.values()):  # pragma: no cover - a programming error
            raise RuntimeError("the convex design problem is not DPP")
        self._solves = 0
        self._lock = threading.Lock()
        self.set_grid(self.grid(1.0))

    def grid(self, f0_hz: float, n: int | None = None) -> np.ndarray:
        """Frequencies for a plant family around ``f0_hz``: half log-spaced from 0.2 Hz to the
        Nyquist frequency, half log-spaced over f0/2.5 .. 2.5 f0 (a lightly damped mode is a
        narrow peak, and the uncertainty set moves it)."""
        n = self.n_grid if n is None else n
        nyq = 0.5 / self.ts * 0.999
        n_wide = n // 2
        lo, hi = max(f0_hz / 2.5, 0.2), min(f0_hz * 2.5, nyq)
        f = np.concatenate([np.geomspace(0.2, nyq, n_wide), np.geomspace(lo, hi, n - n_wide)])
        return np.sort(f)

    def set_grid(self, f_hz: np.ndarray) -> None:
        f_hz = np.asarray(f_hz, float)
        if f_hz.shape != (self.n_grid,) or np.any(f_hz <= 0) or np.any(f_hz >= 0.5 / self.ts):
            raise ValueError(f"the grid must be {self.n_grid} frequencies in (0, {0.5 / self.ts:g}) Hz")
        self.f_hz = f_hz
        self.w = 2.0 * math.pi * f_hz
        q = np.exp(-1j * self.w * self.ts)
        self.q = q
        # D = 1 + Dm v, N = Nm v
        self.Dm = np.zeros((self.n_grid, 6), complex)
        self.Dm[:, 3], self.Dm[:, 4], self.Dm[:, 5] = q, q**2, q**3
        self.Nm = np.zeros((self.n_grid, 6), complex)
        self.Nm[:, 0], self.Nm[:, 1], self.Nm[:, 2] = 1 - q, (1 - q) * q, (1 - q) * q**2

    # ------------------------------------------------------------------------------------------
    def _linearise(self, H: np.ndarray, c: DampingController) -> None:
        vc = _v(c)
        D = 1.0 + self.Dm @ vc
        N = self.Nm @ vc
        for i in range(self.n_plants):
            Pc = D - N * H[i]
            u = np.conj(Pc) / np.abs(Pc)
            self.W[i].value = np.real((self.Dm - H[i][:, None] * self.Nm) * self.s * u[:, None])
            self.w0[i].value = np.real(u)
        ud = np.conj(D) / np.abs(D)
        self.WD.value = np.real(self.Dm * ud[:, None])
        self.wd0.value = np.real(ud)
        self.v_prev.value = vc / self.s

    def _bounds(self, beta: list[np.ndarray], eta: np.ndarray) -> None:
        for i in range(self.n_plants):
            self.Bre[i].value = beta[i][:, None] * self.Dm.real
            self.Bim[i].value = beta[i][:, None] * self.Dm.imag
            self.b0[i].value = beta[i]
        self.Ere.value = eta[:, None] * (self.Nm.real * self.s)
        self.Eim.value = eta[:, None] * (self.Nm.imag * self.s)

    def _solve(self) -> np.ndarray | None:
        self._solves += 1
        try:
            with quiet_solver():
                self.problem.solve(solver=cp.CLARABEL, warm_start=True)
        except cp.SolverError:
            return None
        if self.problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.v.value is None:
            return None
        return np.array(self.v.value, dtype=float) * self.s

    def design(self, *args, **kwargs) -> ConvexResult:
        """:meth:`_design`, one design at a time on this designer (its lock)."""
        with self._lock:
            return self._design(*args, **kwargs)

    def _design(
        self,
        response: Callable[[np.ndarray], np.ndarray],
        weight: Callable[[np.ndarray], np.ndarray],
        f0_hz: float,
        targets: ConvexTargets = ConvexTargets(),
        gain_scale: float = 1.0,
        start: DampingController | None = None,
        max_iter: int = 15,
        bisection_steps: int = 5,
        min_improvement: float = 0.01,
        check: Callable[[DampingController], bool] | None = None,
    ) -> ConvexResult:
        """Design G_c for the plant family whose loop responses ``response(f_hz)`` are
        (n_plants x len(f_hz)) complex (H, the nominal first), from the stabilising ``start``
        (default: no control).

        The comfort objective is the peak of ``weight(f_hz) * |S|`` (same shape) over the plants
        and the grid; with :func:`cognitive.design.reference_weight` that is the closed loop's
        shaft-torque response relative to a reference mode, i.e. the residual resonance. (A
        bound on |S| over a whole band is no use as the objective: from a small controller the
        convex approximation cannot lower |S| on both flanks of a lightly damped resonance at
        once, where the phase of H turns by half a turn.)

        The grid of the problem is :meth:`grid` of ``f0_hz``; every candidate is also checked
        on a fine grid (2000 linear frequencies, the report's, and 50 logarithmic ones below 2 Hz), and a frequency where a
        modulus margin (or the effort bound) fails there replaces one of the grid's last ``n_grid // 8`` slots (which start as
        spread over the first mode), so the next solve holds it too. ``gain_scale`` is the size of
        the numerator coefficients to expect (the box they stay in is 50 times that).
        ``check(c)``, if given, returns whether a candidate is acceptable (e.g. closed-loop
        eigenvalues inside the unit circle on every plant)."""
        # warm starts within this design only: Clarabel's persistent solver (cvxpy's solver
        # cache) starts afresh, so that a design does not depend on the designs before it
        for p in self.problems.values():
            getattr(p, "_solver_cache", {}).clear()
        t0 = time.perf_counter()
        if not gain_scale > 0.0 or not math.isfinite(gain_scale):
            raise ValueError(f"gain_scale must be finite and > 0, got {gain_scale}")
        if not f0_hz > 0.0 or f0_hz >= 0.5 / self.ts:
            raise ValueError(f"f0_hz must be in (0, {0.5 / self.ts:g}), got {f0_hz}")
        n_adapt = self.n_grid // 8
        # the adaptive slots start spread over f0/1.5 .. 1.5 f0 (more points on the mode; not on
        # f0 itself, where an undamped plant's response is infinite)
        extra = f0_hz * np.geomspace(1 / 1.5, 1.5, n_adapt + 1)[:-1] * (1.0 + 0.5 / n_adapt)
        f = np.sort(np.concatenate([self.grid(f0_hz, self.n_grid - n_adapt), extra]))
        nyq = 0.5 / self.ts
        f_fine = np.unique(np.concatenate([np.linspace(1e-3, nyq * 0.999, 2000), np.geomspace(0.2, 2.0, 50)]))
        slots = [int(np.flatnonzero(f == x)[0]) for x in extra]
        next_slot = 0

        def family(fr):
            Hf = np.asarray(response(fr), complex)
            # an undamped mode makes the weight unbounded at its frequency; the closed loop is
            # finite there, so a cap (10^4 times the low-frequency value) loses nothing
            Wf = np.minimum(np.asarray(weight(fr), float), WEIGHT_CAP)
            if Hf.shape != (self.n_plants, fr.size) or Wf.shape != Hf.shape:
                raise ValueError(f"response and weight must return shape {(self.n_plants, fr.size)}")
            if not np.all(np.isfinite(Hf)) or not np.all(np.isfinite(Wf)) or np.any(Wf < 0):
                raise ValueError("response and weight must be finite, weight >= 0")
            return Hf, Wf

        self.set_grid(f)
        H, W = family(f)
        H_fine, W_fine = family(f_fine)
        q_fine = np.exp(-1j * 2.0 * math.pi * f_fine * self.ts)
        self.s = np.array([gain_scale] * 3 + [1.0, 1.0, 1.0])
        self.problem = self.problems[targets.max_effort_gain is not None]

        def bounds_at(fr, out_of_band=True):
            """Per plant, the smallest allowed |1/S| at frequencies fr: the modulus margins and
            (``out_of_band``) the nominal plant's out-of-band bound."""
            lo_f, hi_f = f0_hz / targets.band_factor, f0_hz * targets.band_factor
            outside = (fr >= 1.0) & (fr <= 40.0) & ((fr < lo_f) | (fr > hi_f))
            out = [np.full(fr.size, targets.min_modulus_margin if i == 0 else targets.corner_modulus_margin)
                   for i in range(self.n_plants)]  # fmt: skip
            if out_of_band and targets.max_out_of_band_sensitivity is not None:
                out[0] = np.where(outside, np.maximum(out[0], 1.0 / targets.max_out_of_band_sensitivity), out[0])
            return out

        def eta_at(fr):
            e = np.zeros(fr.size)
            if targets.max_effort_gain is not None:
                e[fr >= 2.0 * f0_hz] = 1.0 / targets.max_effort_gain
            return e

        # the fine check holds the modulus margins (safety); the out-of-band bound, like the
        # comfort one, is held on the problem's grid
        base_fine = np.array(bounds_at(f_fine, out_of_band=False))
        eta_fine = eta_at(f_fine)

        def fine_violation(cand):
            """The fine-grid frequency where ``cand`` breaks a modulus margin or the effort bound
            most, or None."""
            Gc = lin.gc_at(cand, q_fine)
            R = np.abs(1.0 - Gc[None, :] * H_fine)  # |1/S|
            short = base_fine - R
            if targets.max_effort_gain is not None:  # |G_c S| <= 1/eta on the nominal plant
                short[0] = np.maximum(short[0], np.abs(Gc) * eta_fine - R[0])
            k = np.unravel_index(np.argmax(short), short.shape)
            return f_fine[k[1]] if short[k] > 2e-3 else None

        def add_frequency(fr):
            nonlocal H, W, next_slot
            if not slots:
                return
            j = slots[next_slot % len(slots)]
            next_slot += 1
            f[j] = fr
            order = np.argsort(f, kind="stable")
            self.set_grid(f[order])
            Hn, Wn = family(np.array([fr]))
            H[:, j], W[:, j] = Hn[:, 0], Wn[:, 0]
            # keep the slots' positions valid after sorting
            H, W = H[:, order], W[:, order]
            f[:] = f[order]
            inv = np.empty_like(order)
            inv[order] = np.arange(order.size)
            slots[:] = [int(inv[s_]) for s_ in slots]

        c = start or DampingController(num=(0.0, 0.0, 0.0), den=(1.0, 0.0, 0.0, 0.0))

        def peak(c_, fine=False):
            Hh, Ww, qq = (H_fine, W_fine, q_fine) if fine else (H, W, self.q)
            return float(np.max(Ww / np.abs(1.0 - lin.gc_at(c_, qq)[None, :] * Hh)))

        self._solves = 0
        gamma = peak(c)
        history = [gamma]
        status = f"{max_iter} iterations"
        it = 0
        for it in range(1, max_iter + 1):
            lo, hi = 0.5 * gamma, gamma
            best = None
            for _ in range(bisection_steps):
                mid = 0.5 * (lo + hi)
                for _retry in range(8):
                    self._linearise(H, c)
                    base = bounds_at(f)
                    self._bounds([np.maximum(base[i], W[i] / mid) for i in range(self.n_plants)], eta_at(f))
                    v = self._solve()
                    cand = None if v is None else _controller_or_none(v)
                    if cand is None:
                        break
                    bad = fine_violation(cand)
                    if bad is None:
                        break
                    add_frequency(bad)
                    cand = None
                if cand is None or (check is not None and not check(cand)):
                    lo = mid
                    continue
                hi, best = mid, cand
            if best is None:
                status = "no further improvement"
                break
            g_new = peak(best)
            history.append(g_new)
            if g_new > gamma * (1.0 - min_improvement):
                # (gamma was measured on the grid before this iteration added frequencies: the
                # two controllers are compared on the grid as it is now)
                if g_new < peak(c):
                    c = best
                gamma = min(gamma, g_new)
                status = f"converged (peak improved by < {min_improvement:.1%})"
                break
            c = best
            gamma = g_new
        lo_f, hi_f = f0_hz / targets.band_factor, f0_hz * targets.band_factor
        band = (f_fine >= lo_f) & (f_fine <= hi_f)
        S0 = 1.0 / np.abs(1.0 - lin.gc_at(c, q_fine) * H_fine[0])
        band_s = float(np.max(S0[band])) if band.any() else float("nan")
        return ConvexResult(c, peak(c, fine=True), band_s, it, self._solves, time.perf_counter() - t0, tuple(history),
                            status)



_DESIGNERS: dict[tuple[float, int, int, int], "ConvexDesigner"] = {}


def designer_for(ts: float, n_plants: int, n_grid: int = 160, replica: int = 0) -> "ConvexDesigner":
    """A :class:`ConvexDesigner` for these sizes, built once per process (per ``replica``: one
    per thread that designs at the same time) and then re-solved (its Parameters are set before
    every solve; its lock lets one design at a time use it)."""
    key = (float(ts), int(n_plants), int(n_grid), int(replica))
    if key not in _DESIGNERS:
        _DESIGNERS[key] = ConvexDesigner(ts, n_plants, n_grid)
    return _DESIGNERS[key]

def _controller_or_none(v: np.ndarray) -> DampingController | None:
    try:
        return _controller(v)
    except ValueError:  # a pole on or outside the unit circle (between grid points)
        return None
