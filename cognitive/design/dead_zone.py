"""The dead-zone condition: the loop stays stable and damped whatever fraction of the shaft's
stiffness the backlash leaves.

While the gear backlash is crossed the shaft transmits nothing; in a small oscillation about
the edge of the gap its describing function makes the effective stiffness any fraction kappa of
C. A design that is unstable (or barely damped) for some kappa in (0, 1] has a limit cycle at
that kappa's frequency: the nonlinear loop rings where the linear design looked fine (a 30 Hz
drive oscillated at 15 Hz, the design unstable on the shaft softened to 0.25 and 0.1).

The condition, checked on a grid of kappa from 0.02 to 1 (:data:`KAPPAS`, log-spaced) on each
plant given (the nominal one and the uncertainty corners): the linear loop with the plant's
stiffness kappa C and the observer unchanged (it keeps C: it does not know where the gap is)
has every pole inside the unit circle (the free-rolling one aside) and every mode in the band
(:func:`band`: 1 to 40 Hz, up to 2 f0 for stiff drives, at most 0.4 of the sampling
frequency) damped at least :data:`MIN_DAMPING`.

The observer decides most of it: with the steady-state Kalman gains that served the design
best without this condition, a plain damper on the differenced T_gear_hat is unstable below
kappa = 0.1 on the paper plant (a 1 Hz mode where the softened shaft meets the observer's own
error mode), with slower gains it holds the condition. :func:`screen_observers` ranks
observers by what such a reference damper reaches, so the observer choice sees it, and the
design starts from that damper (see :func:`cognitive.design.design_convex`).

A set with a deadband on the quantised wheel speed (observer ``w2_deadband_rad_s`` and
``w2_deadband_depth``, :mod:`controller.rt`) has a second sector nonlinearity: within the
deadband its w2 correction runs at any fraction from 1 - depth to 1 of the linear one (the
describing function of the deadband). The condition then holds for every plant with the w2
gains (the second column of L and L_load) scaled by 1 - depth/2 and 1 - depth too
(:data:`W2_SECTOR`), reported as more plants named ``<plant> w2 x<gain>``: the loop with
little w2 correction is the one a design can lose on the softened shaft (measured: every
default design unstable there below a w2 gain of 0.25 - 0.5, see :func:`w2_deadband_set`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cognitive import linear as lin
from cognitive.design.frequency import DESIGN_GRID, NoiseFigure, ShaftNoise
from cognitive.design.records import NominalPlant, template_set, with_parts
from controller.params import DampingController, ParameterSet

__all__ = ["KAPPAS", "MIN_DAMPING", "W2_SECTOR", "band", "DeadZoneResult", "DeadZoneCheck", "reference_damper", "Start",
           "screen_observers", "w2_gain_scaled", "w2_deadband_set"]

#: the stiffness fractions checked (log-spaced, 0.02 .. 1)
KAPPAS = np.geomspace(0.02, 1.0, 25)
#: the smallest damping ratio a mode in the band may have for any kappa
MIN_DAMPING = 0.05
#: the w2 gains a set with a deadband of depth beta is checked at besides 1, as 1 - s * beta
W2_SECTOR = (0.5, 1.0)


def w2_gain_scaled(ps: ParameterSet, gain: float) -> ParameterSet:
    """``ps`` with its observer's w2 gains (the second column of L and of L_load) times
    ``gain``, the deadband left out: the linear loop the deadband makes at that gain."""
    o = ps.observer
    L = tuple((a, b * gain) for a, b in o.L)
    obs = o.model_copy(update={"L": L, "L_load": (o.L_load[0], o.L_load[1] * gain), "w2_deadband_rad_s": 0.0,
                               "w2_deadband_depth": 0.0})  # fmt: skip
    return ps.model_copy(update={"observer": obs})


def band(f0_hz: float, ts: float) -> tuple[float, float]:
    """The frequencies whose modes must be damped: 1 to 40 Hz, up to 2 f0 for a drive whose first
    mode is above 20 Hz, at most 0.4 of the sampling frequency."""
    return 1.0, min(max(40.0, 2.0 * f0_hz), 0.4 / ts)


@dataclass(frozen=True)
class DeadZoneResult:
    """Per plant checked: the largest closed-loop |pole| over kappa (the free-rolling one aside;
    < 1 is stable), the smallest damping ratio of a mode in the band over kappa, and the kappa
    where the condition is worst (its damping, or instability)."""

    plants: tuple[str, ...]
    radius: tuple[float, ...]
    min_damping: tuple[float, ...]
    worst_kappa: tuple[float, ...]

    @property
    def met(self) -> bool:
        return all(r < 1.0 for r in self.radius) and all(z >= MIN_DAMPING for z in self.min_damping)

    @property
    def score(self) -> float:
        """The condition as one number: the smallest band damping over plants and kappa, or
        (unstable) 1 minus the largest radius, which is negative; >= MIN_DAMPING when met."""
        r = max(self.radius)
        return min(self.min_damping) if r < 1.0 else 1.0 - r

    def as_dict(self) -> dict:
        return {"met": self.met, "plants": list(self.plants), "radius": list(self.radius),
                "min_damping": list(self.min_damping), "worst_kappa": list(self.worst_kappa),
                "kappas": [float(KAPPAS[0]), float(KAPPAS[-1]), int(KAPPAS.size)], "min_required": MIN_DAMPING}  # fmt: skip


def ring_reduction(A: list, B: list, C: np.ndarray, N: int, load: bool):
    """The open loops of :class:`DeadZoneCheck` (per plant, stacks over kappa: ``A`` tuples of
    tick maps, ``B`` inputs; ``C`` the output row T_gear_hat, as :class:`lin.OpenLoop`'s) in
    coordinates where the observer's ring of past w2 estimates drops out: (A, B, C) reduced,
    or None where it does not (no delay).

    The loop's state (:func:`cognitive.linear.delay_rings`) holds two rings of N: the plant-side
    delay line of the measured w2 (m) and the observer's ring of its past w2 estimates (r);
    the observer's innovation reads only their last entries' difference. With d = m - r in
    place of m (x' = T x, T = I - S, S[m_i, r_i] = 1, T^-1 = I + S) nothing else depends on r
    (the entries that cancel are equal and opposite, so the block is exactly 0, checked here:
    without it, None) and r is a shift register of its own, all poles exactly 0. So the loop's
    other poles are those of the loop without r, an order of 12 + N instead of 12 + 2N (2.5x
    less eigenvalue work at N = 10; the nonzero poles agree with the full loop's to 1e-13,
    whose defective zero block spreads its own poles to eps^(1/N) instead)."""
    if N == 0:
        return None
    m, r = lin.delay_rings(N, load)
    n = int(r[-1]) + 1
    keep = np.setdiff1d(np.arange(n), r)

    def tf(M):
        M = M.copy()
        M[..., :, r] += M[..., :, m]  # M (I + S): column r_i gets column m_i
        M[..., m, :] -= M[..., r, :]  # (I - S) M: row m_i less row r_i
        return M

    c = C.copy()
    c[r] += c[m]  # C (I + S)
    if c.shape[0] != n or np.any(c[r] != 0.0):  # T_gear_hat reads r other than against m
        return None
    out_A, out_B = [], []
    for maps, b in zip(A, B):
        new = tuple(tf(M) for M in maps)
        if any(M.shape[-1] != n or np.any(M[..., keep[:, None], r[None, :]] != 0.0) for M in new):
            return None
        out_A.append(tuple(M[..., keep[:, None], keep[None, :]] for M in new))
        bb = b.copy()
        bb[..., m] -= bb[..., r]
        out_B.append(bb[..., keep])
    return out_A, out_B, c[keep]


class DeadZoneCheck:
    """The condition for one observer (that of ``ps``) on ``plants``: their open loops with the
    stiffness scaled by every kappa, built once and stacked; :meth:`__call__` evaluates a
    controller (one batched closed-loop eigenvalue problem per plant, a matrix per kappa)."""

    def __init__(self, ps: ParameterSet, plants: dict[str, NominalPlant], kappas: np.ndarray = KAPPAS):
        self.ts = ps.sample_time_s
        self.names = tuple(plants)
        self.kappas = np.asarray(kappas, float)
        if self.kappas.ndim != 1 or self.kappas[-1] != 1.0 or np.any(self.kappas <= 0.0) or np.any(np.diff(self.kappas) <= 0.0):
            raise ValueError(f"kappas must rise in (0, 1] and end at 1 (the plant itself), got {kappas}")
        nominal = next(iter(plants.values()))
        self.lo, self.hi = band(nominal.f0_hz, self.ts)
        base = lin.open_loop(nominal.linear(self.ts), ps)
        self.C = base.C
        #: per plant, the open loops over kappa (kappa = 1 last: the plant itself)
        self.loops = [[lin.with_plant(base, p.scaled(C=float(k)).linear(self.ts)) for k in self.kappas]
                      for p in plants.values()]  # fmt: skip
        depth = ps.observer.w2_deadband_depth if ps.observer.w2_deadband_rad_s > 0.0 else 0.0
        if depth > 0.0:  # the deadband's sector: the same plants with the w2 gains scaled down
            for s in W2_SECTOR:
                g = 1.0 - s * depth
                bg = lin.open_loop(nominal.linear(self.ts), w2_gain_scaled(ps, g))
                self.names += tuple(f"{n} w2 x{g:g}" for n in plants)
                self.loops += [[lin.with_plant(bg, p.scaled(C=float(k)).linear(self.ts)) for k in self.kappas]
                               for p in plants.values()]  # fmt: skip
        self.frames = base.frames
        # per plant, the stacked open-loop tick maps over kappa: the one map, or (observer for
        # frames) the maps with and without an arrival
        if base.A_frames is None:
            self._A = [(np.array([ol.A for ol in row]),) for row in self.loops]
        else:
            self._A = [tuple(np.array([ol.A_frames[m] for ol in row]) for m in (0, 1)) for row in self.loops]
        self._B = [np.array([ol.B for ol in row]) for row in self.loops]
        # the eigenvalue problems without the observer's ring of past w2 estimates: it enters
        # the loop only against the plant-side delay line (see ring_reduction)
        red = ring_reduction(self._A, self._B, self.C, ps.observer.delay_samples, lin.has_load_estimate(ps))
        if red is not None:
            self._A, self._B, self.C = red
        self._seen: dict[tuple, tuple[float, float, float]] = {}

    def _poles(self, c: DampingController, j: int) -> np.ndarray:
        """The closed-loop poles of plant j for every kappa, (n_kappa, n): the batched
        :func:`cognitive.linear.loop_poles`."""
        Ac, Bc, Cc, Dc = lin.controller_state_space(c)
        B, C = self._B[j], self.C
        K, n = B.shape

        def closed(A):
            M = np.zeros((K, n + 4, n + 4))
            M[:, :n, :n] = A + Dc * B[:, :, None] * C[None, None, :]
            M[:, :n, n:] = B[:, :, None] * Cc[None, None, :]
            M[:, n:, :n] = np.outer(Bc, C)
            M[:, n:, n:] = Ac
            return M

        if len(self._A[j]) == 1:
            return np.linalg.eigvals(closed(self._A[j][0]))
        return lin.lifted_poles(closed(self._A[j][0]), closed(self._A[j][1]), self.frames)

    def _one(self, c: DampingController, j: int) -> tuple[float, float, float]:
        """(radius, band damping, worst kappa) of plant j; each kept (a design asks again for
        the candidates it checked: its start, its end, the report)."""
        key = (c, j)
        if key not in self._seen:
            self._seen[key] = self._evaluate(c, j)
        return self._seen[key]

    def _evaluate(self, c: DampingController, j: int) -> tuple[float, float, float]:
        z = self._poles(c, j)
        zz = np.where(np.abs(z - 1.0) > lin.RIGID_BODY_TOL, np.abs(z), 0.0)  # the free-rolling mode aside
        r = zz.max(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):  # poles at 0 (the delay line): no mode
            s = np.log(z.astype(complex)) / self.ts
            f = np.abs(s) / (2.0 * math.pi)
            zeta = -s.real / np.maximum(np.abs(s), 1e-300)
        inband = (z.imag > 1e-12) & (np.abs(z) > 1e-9) & (f >= self.lo) & (f <= self.hi)
        zmin = np.where(inband, zeta, 1.0).min(axis=1)
        badness = np.where(r >= 1.0, r - 1.0, -zmin)
        return float(r.max()), float(zmin.min()), float(self.kappas[int(np.argmax(badness))])

    def __call__(self, c: DampingController) -> DeadZoneResult:
        rows = [self._one(c, j) for j in range(len(self.loops))]
        return DeadZoneResult(self.names, *(tuple(float(r[i]) for r in rows) for i in range(3)))

    def holds(self, c: DampingController, floor: float = MIN_DAMPING) -> bool:
        """Stable for every kappa on every plant with band damping >= ``floor`` (stops at the
        first plant that breaks it: the design's check)."""
        for j in range(len(self.loops)):
            r, z, _ = self._one(c, j)
            if r >= 1.0 or z < floor:
                return False
        return True


def reference_damper(nominal: NominalPlant, ts: float, zeta: float) -> DampingController:
    """G_c = -g (1 - z^-1): the differenced T_gear_hat as a damper on the estimated shaft speed,
    g = 2 zeta (1 + J1/J2) / (w0 ts), the gain of a damper of ratio ``zeta`` on the nominal mode
    (as :func:`cognitive.design.controller_bounds` scales the search)."""
    w0 = 2.0 * math.pi * nominal.f0_hz
    g = 2.0 * zeta * (1.0 + nominal.J1_kgm2 / nominal.J2_kgm2) / (w0 * ts)
    return DampingController(num=(-g, 0.0, 0.0), den=(1.0, 0.0, 0.0, 0.0))


#: the reference dampers' ratios tried per observer
DAMPER_ZETAS = (0.1, 0.2, 0.3, 0.5, 1.0)
#: the coarse kappa grid of the screen's first stage (nominal plant only)
SCREEN_KAPPAS = np.array([0.02, 0.05, 0.12, 0.3, 1.0])


@dataclass(frozen=True)
class Start:
    """An observer and the reference damper to start the design from: the dead-zone result of
    the damper with that observer on every plant, and whether it holds the design's modulus
    margins and out-of-band bound (a start outside them leaves the convex iteration where it
    began)."""

    index: int
    controller: DampingController
    dead_zone: DeadZoneResult
    feasible: bool

    @property
    def rank(self) -> tuple:
        return (self.dead_zone.met and self.feasible, self.dead_zone.met, self.feasible, self.dead_zone.score)


def _feasible(c: DampingController, H: np.ndarray, outside: np.ndarray, margins, ts: float, max_oob: float | None) -> bool:
    """``c`` holds the margins on every plant (H: their loop responses on the margin grid) and
    the out-of-band bound on the first (the nominal one) at the frequencies ``outside``."""
    Gc = lin.gc_at(c, np.exp(-1j * lin.margin_grid(ts, H.shape[1]) * ts))
    R = np.abs(1.0 - Gc[None, :] * H)
    if np.any(R < np.asarray(margins)[:, None]):
        return False
    return max_oob is None or not np.any(R[0, outside] < 1.0 / max_oob)


def screen_observers(nominal: NominalPlant, ts: float, delay_samples: int, Ls, plants: dict[str, NominalPlant],
                     margins: tuple[float, ...], max_out_of_band: float | None = None, band_factor: float = math.sqrt(2.0),
                     max_noise_Nm: float | None = None, w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
                     keep: int = 4, frames: int = 1, max_shaft_noise: float | None = None) -> list[Start]:
    """Observers ranked by what a reference damper (:func:`reference_damper`, ratios
    :data:`DAMPER_ZETAS`) reaches with them: first, on the nominal plant and a coarse kappa
    grid, the best dead-zone score of each observer's dampers and of its quiet dampers (those
    within ``max_shaft_noise``); then, for the ``keep`` best by all dampers and the ``keep // 2``
    best by their quiet ones, the
    full check on every plant of ``plants`` and the design's bounds (``margins`` per plant, the
    out-of-band bound on the nominal one, the RMS of T_ctrl from white noise of std
    ``w2_noise_rad_s`` on the wheel speed at most ``max_noise_Nm``, the peak response of the
    shaft torque to it at most ``max_shaft_noise``, :class:`ShaftNoise`). Each observer's best damper (met and feasible,
    then met, then feasible, then the score), the observers best first."""
    base = template_set(nominal, ts, delay_samples, frames=frames)
    dampers = [reference_damper(nominal, ts, z) for z in DAMPER_ZETAS]
    first = []
    for i, L in enumerate(Ls):
        ps = with_parts(base, L=L)
        coarse = DeadZoneCheck(ps, {"nominal": nominal}, SCREEN_KAPPAS)
        scores = [coarse(c).score for c in dampers]
        if max_shaft_noise is None:
            quiet = max(scores)
        else:
            shaft = ShaftNoise(coarse.loops[0][-1], nominal)
            quiet = max((sc for sc, c in zip(scores, dampers) if shaft(c) <= max_shaft_noise), default=-math.inf)
        first.append((quiet, max(scores), i))
    by_quiet = [t[2] for t in sorted(first, key=lambda t: (-t[0], t[2]))]
    by_score = [t[2] for t in sorted(first, key=lambda t: (-t[1], t[2]))]
    chosen = by_score[:keep]
    if max_shaft_noise is not None:
        chosen += [i for i in by_quiet if i not in chosen][: keep // 2]
    w = lin.margin_grid(ts, DESIGN_GRID)  # a screen: the design holds the bounds on the fine grid
    f = w / (2.0 * math.pi)
    outside = (f >= 1.0) & (f <= 40.0) & ((f < nominal.f0_hz / band_factor) | (f > nominal.f0_hz * band_factor))
    out = []
    for i in chosen:
        ps = with_parts(base, L=Ls[i])
        check = DeadZoneCheck(ps, plants)
        # kappa = 1: the plants themselves
        H = np.array([lin.loop_response(row[-1], w) for row in check.loops])
        noise = NoiseFigure(check.loops[0][-1], w2_noise_rad_s)
        shaft = ShaftNoise(check.loops[0][-1], nominal, noise)
        cands = [Start(i, c, check(c), _feasible(c, H, outside, margins, ts, max_out_of_band) and
                       (max_noise_Nm is None or noise(c) <= max_noise_Nm) and
                       (max_shaft_noise is None or shaft(c) <= max_shaft_noise))
                 for c in dampers]  # fmt: skip
        out.append(max(cands, key=lambda s: s.rank))
    out.sort(key=lambda s: s.rank, reverse=True)
    return out


def w2_deadband_set(ps: ParameterSet, quantum_rad_s: float, plants: dict[str, NominalPlant],
                    depths: tuple[float, ...] = (0.5, 0.25)) -> tuple[ParameterSet, DeadZoneResult]:
    """``ps`` with a deadband of half the wheel speed's quantum ``quantum_rad_s`` on its w2
    correction, of the first of ``depths`` at which its loop holds the dead-zone condition on
    ``plants`` over the deadband's sector too (:class:`DeadZoneCheck`); ``ps`` unchanged (no
    deadband) if none does or ``ps`` itself does not hold it. Returns the set and the
    condition's result for it (id and provenance as ``ps``'s: the caller names the set).

    Why: while the car accelerates, the quantised wheel speed steps at a steady rate, a sawtooth
    of one quantum that frames of 10 - 20 ms alias onto the first mode; a linear correction
    feeds it into the shaft (a forced oscillation of 1 - 2 Nm on a 20 Hz drive that never lets
    a tip-in settle). Taking the errors within the quantum at (1 - depth) cuts that forcing; the
    condition bounds the depth, since the loop with little w2 correction goes unstable on the
    softened shaft (depth 1, a pure dead zone, breaks it on every default design measured)."""
    if not quantum_rad_s > 0.0:
        raise ValueError(f"the wheel speed's quantum must be > 0 rad/s, got {quantum_rad_s}")
    if any(not 0.0 < d <= 1.0 for d in depths):
        raise ValueError(f"deadband depths must lie in (0, 1], got {depths}")
    base = DeadZoneCheck(ps, plants)(ps.controller)
    if not base.met:
        return ps, base
    for d in depths:
        obs = ps.observer.model_copy(update={"w2_deadband_rad_s": 0.5 * quantum_rad_s, "w2_deadband_depth": float(d)})
        cand = ps.model_copy(update={"observer": obs})
        res = DeadZoneCheck(cand, plants)(cand.controller)
        if res.met:
            return cand, res
    return ps, base
