"""Multi-objective design: objectives of a parameter set, a Pareto set of designs, a target
vector that picks one of them, and rules that adapt the target vector to conditions.

Objectives (all to be minimised, each a plain number):

- ``comfort``: the residual oscillation, the RMS of the band-passed shaft torque after a tip-in
  on the nominal linear loop relative to the same without control (1: no damping);
- ``robustness``: ``1 - m`` with m the smallest modulus margin over the uncertainty set
  (0: the Nyquist curve stays a radius 1 from the critical point);
- ``effort``: the RMS of T_ctrl in Nm caused by the w2 quantisation (white noise of std
  Q/sqrt(12) on the CAN value) on the nominal plant;
- ``stress``: the fatigue damage of the shaft in the tip-in (rainflow count of T_gear, Miner's
  rule with an S-N exponent, relative to no control), worst over the uncertainty set; its peak
  torque is reported beside it (``peak_gear_torque``, relative to the step).

The tip-in responses are computed on the FFT grid of the linear loop (as the settling time
of the design is, :class:`cognitive.design._SettlingProbe`), so an evaluation costs a few
frequency responses, no simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cognitive import design as ds
from cognitive import linear as lin
from cognitive.blas import single_threaded
from cognitive.convex import ConvexTargets, designer_for
from controller.params import ParameterSet
from sim.analysis import miner_sum

__all__ = [
    "OBJECTIVES",
    "TargetVector",
    "Conditions",
    "adapt_target",
    "evaluate",
    "pareto_front",
    "choose",
    "ParetoSet",
    "design_pareto",
    "design_multiobjective",
]

OBJECTIVES = ("comfort", "robustness", "effort", "stress")


@dataclass(frozen=True)
class TargetVector:
    """Weights of the objectives (>= 0, normalised to sum 1) for picking one design of a Pareto
    set: the weighted sum of the objectives, each scaled to 0..1 over the set."""

    comfort: float = 0.4
    robustness: float = 0.3
    effort: float = 0.15
    stress: float = 0.15

    def __post_init__(self):
        w = self.as_array(normalise=False)
        if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError(f"target vector weights must be finite, >= 0 and not all 0, got {dict(zip(OBJECTIVES, w))}")

    def as_array(self, normalise: bool = True) -> np.ndarray:
        w = np.array([self.comfort, self.robustness, self.effort, self.stress], dtype=float)
        return w / w.sum() if normalise else w

    def as_dict(self) -> dict[str, float]:
        return dict(zip(OBJECTIVES, self.as_array().tolist()))


@dataclass(frozen=True)
class Conditions:
    """What the rules of :func:`adapt_target` look at."""

    identification_confidence: float = 1.0  # 0..1, from cognitive.identify
    damage_fraction: float = 0.0  # accumulated shaft damage over the design life, 0..1
    w2_quality: float = 1.0  # 0..1, share of valid, fresh CAN frames
    comfort_complaints: float = 0.0  # 0..1, e.g. oscillation energy above its target


def adapt_target(base: TargetVector, cond: Conditions) -> tuple[TargetVector, tuple[str, ...]]:
    """Rules that move weight between objectives; returns the new vector and the rules that fired.

    - identification confidence below 0.8: robustness weight x (1 + 2 (0.8 - c)/0.8) (the model
      may be wrong: prefer margin);
    - accumulated damage above half the budget: stress weight x (1 + 2 (d - 0.5)/0.5);
    - w2 quality below 0.9: effort weight x 2 and robustness x 1.5 (a noisy or stale w2 feeds
      the controller through the observer);
    - comfort complaints: comfort weight x (1 + 2 complaints).
    """
    w = base.as_dict()
    fired = []
    c = float(np.clip(cond.identification_confidence, 0.0, 1.0))
    if c < 0.8:
        w["robustness"] *= 1.0 + 2.0 * (0.8 - c) / 0.8
        fired.append(f"identification confidence {c:.2f} < 0.8: more weight on robustness")
    d = float(np.clip(cond.damage_fraction, 0.0, 1.0))
    if d > 0.5:
        w["stress"] *= 1.0 + 2.0 * (d - 0.5) / 0.5
        fired.append(f"damage {d:.2f} of the budget > 0.5: more weight on stress")
    q = float(np.clip(cond.w2_quality, 0.0, 1.0))
    if q < 0.9:
        w["effort"] *= 2.0
        w["robustness"] *= 1.5
        fired.append(f"w2 quality {q:.2f} < 0.9: more weight on effort and robustness")
    k = float(np.clip(cond.comfort_complaints, 0.0, 1.0))
    if k > 0.0:
        w["comfort"] *= 1.0 + 2.0 * k
        fired.append(f"comfort complaints {k:.2f}: more weight on comfort")
    return TargetVector(**w), tuple(fired)


class _TipIn:
    """Tip-in responses of the linear loop on an FFT grid (see the module docstring)."""

    def __init__(self, p: ds.NominalPlant, ts: float, ramp_s: float = 0.04, n: int = 4096):
        self.n, self.ts, self.p = n, ts, p
        self.z, self.U, self.Bp, _ = ds.tip_in_grid(p, ts, ramp_s, n)
        pl = p.linear(ts)
        self.Gg = ds.grid_response(pl.A, pl.B, ds.gear_torque_row(p), self.z)  # T_ref -> T_gear
        self.step = p.J2_kgm2 / (p.J1_kgm2 + p.J2_kgm2)  # quasi-static T_gear per Nm of T_ref

    def gear_torque(self, S: np.ndarray) -> np.ndarray:
        return np.real(np.fft.ifft(self.Gg * S * self.U))

    def oscillation_rms(self, S: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.real(np.fft.ifft(self.Gg * S * self.U * self.Bp)) ** 2)))



@single_threaded
def evaluate(ps: ParameterSet, plants: dict[str, ds.NominalPlant], w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
             sn_exponent: float = 5.0) -> dict[str, float]:
    """The objectives of ``ps`` over ``plants`` (the first is the nominal), plus the
    quantities behind them (``modulus_margin``, ``peak_gear_torque``, ``damping``)."""
    ts = ps.sample_time_s
    names = list(plants)
    out: dict[str, float] = {}
    comfort = effort = None
    stress, peak, margin, damping = 0.0, 0.0, math.inf, math.inf
    for j, name in enumerate(names):
        p = plants[name]
        ol = lin.open_loop(p.linear(ts), ps)
        z = lin.loop_poles(ol, ps.controller)
        if lin.stability_radius(z) >= 1.0:
            return {k: math.inf for k in OBJECTIVES} | {"modulus_margin": 0.0, "peak_gear_torque": math.inf, "damping": 0.0}
        probe = _TipIn(p, ts)
        Hz, Nvz = lin.frequency_responses(ol, np.angle(probe.z) / ts)
        Gc = lin.gc_at(ps.controller, 1.0 / probe.z)
        S = 1.0 / (1.0 - Gc * Hz)
        S[0] = 1.0  # G_c(1) = 0 (the bin at z = 1, where H has the free-rolling pole)
        T_on, T_off = probe.gear_torque(S), probe.gear_torque(np.ones_like(S))
        stress = max(stress, miner_sum(T_on, sn_exponent) / max(miner_sum(T_off, sn_exponent), 1e-300))
        peak = max(peak, float(np.max(np.abs(T_on))) / probe.step)
        margin = min(margin, float(np.min(np.abs(1.0 - lin.open_loop_transfer(ol, ps)))))
        damping = min(damping, float(lin.damping_ratio(lin.drive_train_mode(p.linear(ts), ps, ol=ol), ts)))
        if j == 0:
            off = probe.oscillation_rms(np.ones_like(S))
            comfort = probe.oscillation_rms(S) / off
            T_noise = Gc * Nvz * S * w2_noise_rad_s  # T_ctrl per white w2 noise, on the FFT grid
            effort = float(np.sqrt(np.mean(np.abs(T_noise) ** 2)))
    out.update(comfort=comfort, robustness=1.0 - margin, effort=effort, stress=stress,
               modulus_margin=margin, peak_gear_torque=peak, damping=damping)  # fmt: skip
    return out


def pareto_front(F: np.ndarray) -> np.ndarray:
    """Indices of the non-dominated rows of F (n x m, all minimised), in row order."""
    F = np.asarray(F, dtype=float)
    keep = []
    for i in range(F.shape[0]):
        if not np.all(np.isfinite(F[i])):
            continue
        dominated = np.any(np.all(F <= F[i], axis=1) & np.any(F < F[i], axis=1))
        if not dominated:
            keep.append(i)
    return np.array(keep, dtype=int)


def choose(F: np.ndarray, front: np.ndarray, target: TargetVector, extra_weights=()) -> int:
    """The row of ``front`` with the least weighted sum of objectives scaled to 0..1 over the
    front (an objective equal on the whole front counts 0). ``extra_weights``: of the columns
    after :data:`OBJECTIVES` (user objectives), weighed with the target's before normalising."""
    if front.size == 0:
        raise ValueError("the Pareto front is empty: no stable design")
    G = np.asarray(F, dtype=float)[front]
    lo, hi = G.min(axis=0), G.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    w = np.r_[target.as_array(normalise=False), np.asarray(extra_weights, dtype=float)]
    if w.size != G.shape[1]:
        raise ValueError(f"{G.shape[1]} objectives but {w.size} weights")
    score = ((G - lo) / span) @ (w / w.sum())
    return int(front[int(np.argmin(score))])


@dataclass(frozen=True)
class ParetoSet:
    """Designs, their objectives (rows in OBJECTIVES order), the non-dominated ones and the
    one the target vector picked."""

    sets: tuple[ParameterSet, ...]
    settings: tuple[dict, ...]
    F: np.ndarray
    details: tuple[dict, ...]
    front: np.ndarray
    chosen: int
    target: TargetVector
    rules: tuple[str, ...] = field(default_factory=tuple)
    names: tuple[str, ...] = OBJECTIVES  # the columns of F: OBJECTIVES, then the user objectives
    extra_weights: tuple[float, ...] = ()

    @property
    def best(self) -> ParameterSet:
        return self.sets[self.chosen]

    def as_dict(self) -> dict:
        return {
            "objectives": list(self.names),
            "user_objective_weights": dict(zip(self.names[len(OBJECTIVES):], self.extra_weights)),
            "designs": [{"id": s.id, "settings": st, **d} for s, st, d in zip(self.sets, self.settings, self.details)],
            "front": self.front.tolist(),
            "chosen": self.chosen,
            "target": self.target.as_dict(),
            "rules": list(self.rules),
        }


@single_threaded
def design_pareto(
    nominal: ds.NominalPlant,
    ts: float,
    delay_samples: int,
    *,
    target: TargetVector = TargetVector(),
    conditions: Conditions | None = None,
    margins: tuple[float, ...] = (0.45, 0.5, 0.6, 0.7),
    zeta_refs: tuple[float, ...] = (0.7, 1.0, 1.4),
    effort_gains: tuple[float | None, ...] = (None,),
    designer=None,
    envelope=None,
    objectives: dict | None = None,
) -> ParetoSet:
    """Convex designs (:func:`cognitive.design.design_convex`) over a grid of settings: the
    modulus margin held on the nominal plant (the corners' is 0.05 less), the damping of the
    reference mode and the bound on |G_c S| at high frequency; their objectives over the nominal
    plant and the uncertainty corners; the Pareto front; the design the target vector (adapted
    to ``conditions`` by :func:`adapt_target`, if given) picks. ``objectives``: user objectives,
    name -> (function, weight), ``function(ps, plants) -> float`` minimised (see
    :mod:`ocm.plugins`); a non-finite value leaves the design out of the front."""
    rules: tuple[str, ...] = ()
    if conditions is not None:
        target, rules = adapt_target(target, conditions)
    plants = ds.with_corners(nominal)
    designer = designer or designer_for(ts, len(plants))
    sets, settings, rows, details = [], [], [], []
    # the observer and the start the default design would choose (the dead-zone screen), once
    found, _ = ds.screened_observers(nominal, ts, delay_samples)
    L, start = (found[0][1], found[0][2]) if found else (ds.default_kalman_gains(nominal, ts, delay_samples), None)
    for m in margins:
        for zr in zeta_refs:
            for eg in effort_gains:
                t = ConvexTargets(min_modulus_margin=m, corner_modulus_margin=max(0.05, m - 0.05), max_effort_gain=eg)
                ps = ds.design_convex(nominal, ts, delay_samples, L=L, designer=designer, targets=t, zeta_ref=zr,
                                      start=start, max_iter=15, envelope=envelope).parameter_set  # fmt: skip
                ev = evaluate(ps, plants)
                for name, (fn, _) in (objectives or {}).items():
                    try:
                        ev[name] = float(fn(ps, plants))
                    except Exception as e:  # a user's function: say which one failed and how
                        raise ValueError(f"objective {name!r} failed on design {ps.id}: {type(e).__name__}: {e}") from e
                sets.append(ps)
                settings.append({"min_modulus_margin": m, "zeta_ref": zr, "max_effort_gain": eg})
                rows.append([ev[k] for k in OBJECTIVES] + [ev[k] for k in (objectives or {})])
                details.append(ev)
    F = np.array(rows)
    front = pareto_front(F)
    extra = tuple(float(w) for _, w in (objectives or {}).values())
    chosen = choose(F, front, target, extra)
    return ParetoSet(tuple(sets), tuple(settings), F, tuple(details), front, chosen, target, rules,
                     OBJECTIVES + tuple(objectives or {}), extra)  # fmt: skip



@single_threaded
def design_multiobjective(nominal: ds.NominalPlant, ts: float, delay_samples: int, *, target: TargetVector | None = None,
                          margins=(0.45, 0.6), zeta_refs=(0.7, 1.4), envelope=None,
                          objectives: dict | None = None) -> ds.DesignResult:  # fmt: skip
    """The design method ``pareto``: :func:`design_pareto` over ``margins`` and ``zeta_refs``, the
    set the ``target`` vector (default :class:`TargetVector`) picks, its design report on the
    model and its corners.

    Returns
    -------
    cognitive.design.DesignResult
        Method ``pareto``, with the Pareto set (front and all designs) in ``pareto``.
    """
    front = design_pareto(nominal, ts, delay_samples, target=target or TargetVector(), margins=margins,
                          zeta_refs=zeta_refs, envelope=envelope, objectives=objectives)  # fmt: skip
    ps = front.best
    return ds.DesignResult(ps, ds.design_report(ps, ds.with_corners(nominal)), "pareto", pareto=front)
