"""The validation gate: what a candidate parameter set must pass before it may act on the car.

The cognitive layer (or a study's injection) hands over a :class:`Candidate`: raw numbers, the
damping controller as full polynomials b(z^-1)/a(z^-1), so that nothing is assumed about them.
Checks, in order (a failed one stops the gate; every result is kept):

- static, here: every number finite; G_c(1) = sum(b)/sum(a) = 0 (relative to sum|b|, to
  rounding); the controller's poles inside the unit circle; the envelope inside the vehicle's
  limits; the observer's delay and sample time those of the vehicle;
- static, from an :class:`Analysis` (the linearised loop, supplied by the composing layer):
  the observer's error dynamics with the delay stable; the closed loop stable with a modulus
  margin on every plant of the uncertainty set of the identified model; and stable, its band
  modes damped, for every stiffness the backlash leaves (the dead-zone condition);
- dynamic, from the Analysis: the candidate simulated on the identified model with backlash
  over standard manoeuvres (tip-in, tip-out, zero crossing): finite, peak shaft torque not
  above the limit relative to no control, T_ctrl inside the envelope;
- shadow (see :mod:`reflective.supervisor`): the candidate's observer run beside the active one
  on live signals, its innovation no larger than a factor of the active one's.

Only a candidate that passed every enabled check is converted to a
:class:`controller.params.ParameterSet` (the structural factor (1 - z^-1) divided out of b).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from controller.params import DampingController, Envelope, ObserverParams, ParameterSet

__all__ = [
    "Candidate",
    "GateLimits",
    "Check",
    "GateResult",
    "Analysis",
    "LoopAnalysis",
    "ManoeuvreResult",
    "validate_static",
    "validate_dynamic",
    "shadow_check",
]


@dataclass(frozen=True)
class Candidate:
    """A proposed set as raw numbers. ``b``, ``a``: G_c(z) = b(z^-1)/a(z^-1), four coefficients
    each; ``observer``: the fields of :class:`controller.params.ObserverParams` as a dict;
    ``envelope``: those of :class:`controller.params.Envelope`. ``num``: for a candidate made
    from a parameter set, that set's numerator with the zero at z = 1 factored out
    (b = (1 - z^-1) num). The gate gives the set back with these bits: dividing (1 - z^-1) out
    of b again by cumulative sums is not exact in floating point (n1 = (n1 - n0) + n0 can be
    one unit in the last place off), and a set that comes back with other bits under its own id
    runs differently from the set that was proposed. A ``num`` that does not give ``b`` (a
    candidate whose ``b`` was edited) is not used."""

    id: str
    sample_time_s: float
    observer: dict
    b: tuple[float, float, float, float]
    a: tuple[float, float, float, float]
    envelope: dict = field(default_factory=dict)
    provenance: str = ""
    num: tuple[float, float, float] | None = None

    @classmethod
    def from_parameter_set(cls, ps: ParameterSet) -> "Candidate":
        return cls(ps.id, ps.sample_time_s, ps.observer.model_dump(), _times_difference(ps.controller.num),
                   tuple(ps.controller.den), ps.envelope.model_dump(), ps.provenance,
                   tuple(float(x) for x in ps.controller.num))  # fmt: skip

    def numbers(self) -> dict[str, float]:
        out = {"sample_time_s": self.sample_time_s}
        out |= {f"b{i}": v for i, v in enumerate(self.b)} | {f"a{i}": v for i, v in enumerate(self.a)}
        for k, v in self.observer.items():
            for j, x in enumerate(np.ravel(np.asarray(v, dtype=float)) if not isinstance(v, str) else []):
                out[f"observer.{k}[{j}]"] = float(x)
        for k, v in self.envelope.items():
            for j, x in enumerate(np.ravel(np.asarray(v, dtype=float))):
                out[f"envelope.{k}[{j}]"] = float(x)
        return out


@dataclass(frozen=True)
class GateLimits:
    """Pass/fail limits of the gate. The vehicle's envelope bounds the candidate's."""

    sample_time_s: float
    delay_samples: int
    max_T_ctrl_Nm: float = 100.0
    max_rate_Nm_per_s: float = 1.0e5
    min_fade_time_s: float = 0.0
    gc1_rel_tol: float = 1e-9
    max_controller_radius: float = 0.9995
    max_observer_radius: float = 0.9995
    max_closed_loop_radius: float = 0.9995
    min_modulus_margin: float = 0.4
    min_dead_zone_damping: float | None = 0.05  # None: the dead-zone condition is not checked
    max_peak_gear_ratio: float = 1.05  # dynamic: peak |T_gear| with the candidate / without control
    shadow_ticks: int = 500
    max_innovation_ratio: float = 1.5  # shadow: candidate innovation RMS / active's


@dataclass(frozen=True)
class Check:
    name: str
    passed: bool
    message: str


@dataclass(frozen=True)
class GateResult:
    candidate_id: str
    passed: bool
    checks: tuple[Check, ...]
    parameter_set: ParameterSet | None = None

    @property
    def reason(self) -> str:
        bad = [c for c in self.checks if not c.passed]
        return bad[0].message if bad else "passed: " + ", ".join(c.name for c in self.checks)


@dataclass(frozen=True)
class LoopAnalysis:
    """What the linearised loop says about a set: the observer's error dynamics (spectral
    radius, the delay included) and, per plant of the uncertainty set, the closed loop's
    largest |pole| (without the free-rolling mode) and the modulus margin; ``dead_zone``: the
    loop with the shaft's stiffness scaled by every kappa in 0.02 .. 1 on those plants (what the
    backlash does to it, :mod:`cognitive.design.dead_zone`): its largest |pole| and the smallest
    damping of a mode in the band (None: not analysed)."""

    observer_radius: float
    plants: dict[str, tuple[float, float]]
    dead_zone: tuple[float, float] | None = None  # (largest radius, smallest band damping) over plants and kappa


@dataclass(frozen=True)
class ManoeuvreResult:
    finite: bool
    peak_gear_ratio: float  # peak |T_gear| with the set / without control
    max_abs_T_ctrl_Nm: float


class Analysis(Protocol):
    """Supplied by the composing layer (``ocm``): the numbers the gate needs about a set."""

    def loop(self, ps: ParameterSet) -> LoopAnalysis: ...

    def manoeuvres(self, ps: ParameterSet) -> dict[str, ManoeuvreResult]: ...


def _times_difference(num) -> tuple[float, ...]:
    """b = (1 - q) num(q), q = z^-1."""
    return tuple(float(x) for x in np.convolve([1.0, -1.0], num))


def _to_parameter_set(c: Candidate) -> ParameterSet:
    """Divide the structural factor (1 - q) out of b: b = (1 - q)(n0 + n1 q + n2 q^2); a
    candidate's own ``num`` if it gives b exactly (see :class:`Candidate`)."""
    num = getattr(c, "num", None)  # (a candidate unpickled from a checkpoint of an older version has none)
    if num is not None and len(num) == 3 and _times_difference(num) == tuple(c.b):
        n0, n1, n2 = num
    else:
        n0 = c.b[0]
        n1 = c.b[1] + n0
        n2 = c.b[2] + n1
    return ParameterSet(
        id=c.id, sample_time_s=c.sample_time_s, observer=ObserverParams(**c.observer),
        controller=DampingController(num=(n0, n1, n2), den=tuple(c.a)), envelope=Envelope(**c.envelope),
        provenance=c.provenance,
    )  # fmt: skip


def validate_static(c: Candidate, limits: GateLimits, analysis: Analysis | None = None) -> GateResult:
    """The static checks; with ``analysis`` also the loop's (observer and closed loop)."""
    checks: list[Check] = []

    def done(ps=None):
        return GateResult(c.id, all(k.passed for k in checks) and ps is not None, tuple(checks), ps)

    nums = c.numbers()
    bad = [k for k, v in nums.items() if not math.isfinite(v)]
    checks.append(Check("finite", not bad, f"non-finite values: {bad[:6]}" if bad else "all values finite"))
    if bad:
        return done()
    scale = sum(abs(x) for x in c.b)
    g1 = abs(sum(c.b)) / max(abs(sum(c.a)), 1e-300)
    ok = abs(sum(c.b)) <= limits.gc1_rel_tol * max(scale, 1e-300) and abs(sum(c.a)) > 1e-12
    checks.append(Check("gc_at_1", ok, f"G_c(1) = {g1:.3g}, must be 0 (the zero at z = 1)" if not ok else "G_c(1) = 0"))
    if not ok:
        return done()
    if c.a[0] != 1.0:
        checks.append(Check("monic", False, f"a[0] must be 1, got {c.a[0]}"))
        return done()
    r = float(np.max(np.abs(np.roots(c.a)))) if any(c.a[1:]) else 0.0
    ok = r < limits.max_controller_radius
    checks.append(Check("controller_poles", ok, f"controller pole radius {r:.6f} (limit {limits.max_controller_radius})"))
    if not ok:
        return done()
    if abs(c.sample_time_s - limits.sample_time_s) > 1e-12 * limits.sample_time_s:
        checks.append(Check("sample_time", False, f"set for {c.sample_time_s} s, the vehicle runs {limits.sample_time_s} s"))
        return done()
    if c.observer.get("delay_samples") != limits.delay_samples:
        checks.append(Check("delay", False, f"observer delay {c.observer.get('delay_samples')} ticks, "
                                            f"the vehicle's CAN delay is {limits.delay_samples}"))  # fmt: skip
        return done()
    try:
        ps = _to_parameter_set(c)
    except ValueError as e:
        msg = str(e).replace("\n", " ")[:300]
        checks.append(Check("record", False, f"not a valid parameter set: {msg}"))
        return done()
    env = ps.envelope
    env_bad = []
    if env.T_ctrl_max_Nm > limits.max_T_ctrl_Nm:
        env_bad.append(f"T_ctrl_max {env.T_ctrl_max_Nm} > {limits.max_T_ctrl_Nm} Nm")
    if env.rate_limit_Nm_per_s > limits.max_rate_Nm_per_s:
        env_bad.append(f"rate limit {env.rate_limit_Nm_per_s} > {limits.max_rate_Nm_per_s} Nm/s")
    if env.fade_time_s < limits.min_fade_time_s:
        env_bad.append(f"fade time {env.fade_time_s} < {limits.min_fade_time_s} s")
    checks.append(Check("envelope", not env_bad, "; ".join(env_bad) or "inside the vehicle's limits"))
    if env_bad:
        return done()
    if analysis is not None:
        la = analysis.loop(ps)
        ok = la.observer_radius < limits.max_observer_radius
        checks.append(Check("observer", ok, f"observer error radius {la.observer_radius:.6f} (limit {limits.max_observer_radius})"))
        if not ok:
            return done()
        worst = [(n, rad, mm) for n, (rad, mm) in la.plants.items()
                 if not (rad < limits.max_closed_loop_radius and mm >= limits.min_modulus_margin)]  # fmt: skip
        msg = ("closed loop on " + ", ".join(f"{n}: radius {rad:.6f}, margin {mm:.3f}" for n, rad, mm in worst[:3])
               + f" (limits {limits.max_closed_loop_radius}, {limits.min_modulus_margin})") if worst else \
            f"closed loop stable with margin >= {limits.min_modulus_margin} on {len(la.plants)} plants"  # fmt: skip
        checks.append(Check("closed_loop", not worst, msg))
        if worst:
            return done()
        if la.dead_zone is not None and limits.min_dead_zone_damping is not None:
            rad, zeta = la.dead_zone
            # stable (a slow mode of the nearly cut shaft sits close to z = 1) and damped in the band
            ok = rad < 1.0 and zeta >= limits.min_dead_zone_damping
            checks.append(Check("dead_zone", ok, f"with the shaft softened by the backlash (stiffness x 0.02 .. 1): radius "
                                                 f"{rad:.6f}, band damping {zeta:.3f} (limits 1, {limits.min_dead_zone_damping})"))  # fmt: skip
            if not ok:
                return done()
    return done(ps)


def validate_dynamic(ps: ParameterSet, limits: GateLimits, analysis: Analysis) -> tuple[Check, ...]:
    """The candidate on the standard manoeuvres of the identified model with backlash."""
    out = []
    for name, m in analysis.manoeuvres(ps).items():
        ok = m.finite and m.peak_gear_ratio <= limits.max_peak_gear_ratio and m.max_abs_T_ctrl_Nm <= ps.envelope.T_ctrl_max_Nm * (1 + 1e-9)
        out.append(Check(f"manoeuvre:{name}", ok, f"{name}: finite {m.finite}, peak shaft torque x{m.peak_gear_ratio:.3f} "
                                                  f"(limit {limits.max_peak_gear_ratio}), |T_ctrl| <= {m.max_abs_T_ctrl_Nm:.1f} Nm"))  # fmt: skip
    return tuple(out)


def shadow_check(innovation_candidate: float, innovation_active: float, limits: GateLimits) -> Check:
    """The shadow run's verdict: the candidate's innovation RMS against the active set's."""
    ok = math.isfinite(innovation_candidate) and innovation_candidate <= limits.max_innovation_ratio * max(innovation_active, 1e-12)
    return Check("shadow", ok, f"innovation RMS {innovation_candidate:.4g} against the active set's {innovation_active:.4g} "
                               f"(limit x{limits.max_innovation_ratio})")  # fmt: skip
