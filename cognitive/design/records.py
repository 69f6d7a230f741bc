"""The records of a design: the model it believes, what it achieves (:class:`DesignReport`),
what a design method returns (:class:`DesignResult`) and what a controller search returns
(:class:`ControllerDesign`), the targets of the search; a parameter set's template and its
content id; the uncertainty corners a set is designed, reported and validated on."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from cognitive import linear as lin
from controller.params import DampingController, ObserverParams, ParameterSet
from sim.plant import effective_J2

__all__ = ["NominalPlant", "DesignReport", "DesignResult", "ControllerDesign", "DesignTargets", "parameter_set_id",
           "template_set", "with_parts", "uncertainty_corners", "with_corners", "with_min_damping"]  # fmt: skip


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
        return cls(plant.J1_kgm2, effective_J2(plant), plant.stiffness_Nm_per_rad, plant.damping_Nms_per_rad,
                   plant.backlash_half_width_rad, plant.motor.bandwidth_hz, plant.motor.damping_ratio)

    def scaled(self, J2: float = 1.0, C: float = 1.0, backlash: float = 1.0) -> "NominalPlant":
        return replace(self, J2_kgm2=self.J2_kgm2 * J2, stiffness_Nm_per_rad=self.stiffness_Nm_per_rad * C,
                       backlash_half_width_rad=self.backlash_half_width_rad * backlash)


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
    w2 quantisation, std Q/sqrt(12); :func:`control_noise_rms`). ``dead_zone``: the dead-zone
    condition on these plants (:mod:`cognitive.design.dead_zone`: stable and every mode in the
    band damped at least 0.05 with the stiffness scaled by any kappa in 0.02 .. 1), as
    :meth:`cognitive.design.dead_zone.DeadZoneResult.as_dict` (``met``, per plant the radius, the
    smallest damping and the worst kappa). ``shaft_noise``: the peak response of the shaft torque
    to noise on the CAN wheel speed, in units of C / w0 (:class:`cognitive.design.frequency.ShaftNoise`:
    the larger, the more of the quantised wheel speed's steps, aliased by its frames, reach the
    shaft; 4.3 on the 20 Hz drive with 10 ms frames, which then holds a forced oscillation of 5 %
    of a tip-in's first peak, 1.4 on the paper drive, which settles)."""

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
    dead_zone: dict = field(default_factory=dict)
    shaft_noise: tuple[float, ...] = ()

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class DesignResult:
    """What every design method returns: the parameter set, its design report, the method's
    name, what else the method found (``diagnostics``: e.g. the convex iteration's
    :class:`cognitive.convex.ConvexResult`, the observer chosen, the method ``best`` took) and,
    for the multi-objective design, its Pareto front (:class:`cognitive.pareto.ParetoSet`)."""

    parameter_set: ParameterSet
    report: DesignReport
    method: str
    diagnostics: dict = field(default_factory=dict)
    pareto: object = None


@dataclass(frozen=True)
class ControllerDesign:
    """What the controller search returns: G_c, the search's objective (lower is better) and the
    index of the observer chosen among the candidates given."""

    controller: DampingController
    objective: float
    observer_index: int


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
    ``settling_ramp_s`` on the linear nominal loop, measured as :func:`ocm.evaluate.kpi.settling_times`
    measures it (the peak envelope of T_gear less its quasi-static value, low-passed at 2 f0,
    until it stays below 5 % of its first peak), on the linear loop (:class:`SettlingProbe`).

    ``max_effort`` bounds that T_ctrl noise (same units; None: priced only), applied to the
    search's optimum (a search warm-started from it if it breaks the bound). A damper of
    ratio zeta on w1 - w2 has 2 zeta units, so 2 leaves room for one. (The price alone let
    designs of stiffer plants buy damping with a fast, lightly damped closed-loop pole that
    the quantisation noise excites; benchmarks/cognitive.py measures both.)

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


def _gains(L) -> dict:
    """ObserverParams fields from 3x2 gains (the seed's observer) or 4x2 (with a load estimate)."""
    L = np.asarray(L, dtype=float)
    if L.shape not in ((3, 2), (4, 2)):
        raise ValueError(f"observer gains must be 3x2 or 4x2, got shape {L.shape}")
    out = {"L": tuple(tuple(float(v) for v in r) for r in L[:3])}
    out["L_load"] = (float(L[3, 0]), float(L[3, 1])) if L.shape[0] == 4 else (0.0, 0.0)
    return out


def template_set(p: NominalPlant, ts: float, N: int, L=((0, 0), (0, 0), (0, 0)), num=(0.0, 0.0, 0.0),
                 den=(1.0, 0.0, 0.0, 0.0), frames: int = 1) -> ParameterSet:
    """A parameter set to design on: the observer of ``p`` with the CAN delay ``N``, the gains
    ``L`` and the w2 frame period ``frames`` (ticks), G_c = num/den (default none), id ``design``."""
    return ParameterSet(
        id="design",
        sample_time_s=ts,
        observer=ObserverParams(J1_kgm2=p.J1_kgm2, J2_kgm2=p.J2_kgm2, stiffness_Nm_per_rad=p.stiffness_Nm_per_rad,
                                backlash_half_width_rad=p.backlash_half_width_rad, delay_samples=N,
                                w2_frame_period_samples=int(frames), **_gains(L)),
        controller=DampingController(num=tuple(float(v) for v in num), den=tuple(float(v) for v in den)),
    )


def with_parts(ps: ParameterSet, L=None, controller: DampingController | None = None) -> ParameterSet:
    """``ps`` with other observer gains ``L`` and/or another ``controller`` (None: kept)."""
    obs = ps.observer if L is None else ps.observer.model_copy(update=_gains(L))
    return ps.model_copy(update={"observer": obs, "controller": controller or ps.controller})


def parameter_set_id(ps: ParameterSet) -> str:
    """``ps-`` and 12 hex digits of the SHA-256 of the set's content (id and provenance left out)."""
    doc = ps.model_dump(exclude={"id", "provenance"})
    # the defaults, which every set had before these fields existed: such a set keeps its id
    for key, default in (("w2_frame_period_samples", 1), ("w2_deadband_rad_s", 0.0), ("w2_deadband_depth", 0.0)):
        if doc["observer"][key] == default:
            del doc["observer"][key]
    body = json.dumps(doc, sort_keys=True)
    return "ps-" + hashlib.sha256(body.encode()).hexdigest()[:12]


def uncertainty_corners(p: NominalPlant, spread: float = 0.3, backlash: float = 2.0) -> list[NominalPlant]:
    """The four corners J2 x (1 -+ spread), C x (1 -+ spread), backlash scaled."""
    return [p.scaled(J2=a, C=b, backlash=backlash) for a in (1 - spread, 1 + spread) for b in (1 - spread, 1 + spread)]


def with_corners(p: NominalPlant, spread: float = 0.3, name: str = "nominal") -> dict[str, NominalPlant]:
    """``p`` under ``name`` and its :func:`uncertainty_corners` as ``corner0`` .. ``corner3``:
    the plants a set is designed, reported and validated on."""
    return {name: p} | {f"corner{i}": q for i, q in enumerate(uncertainty_corners(p, spread))}


def with_min_damping(p: NominalPlant, zeta: float) -> NominalPlant:
    """``p`` with its shaft damping raised, if needed, to a modal damping ratio of ``zeta``
    (d = 2 zeta sqrt(C J1 J2 / (J1 + J2)))."""
    d_min = 2.0 * zeta * math.sqrt(p.stiffness_Nm_per_rad * p.J1_kgm2 * p.J2_kgm2 / (p.J1_kgm2 + p.J2_kgm2))
    return p if p.damping_Nms_per_rad >= d_min else replace(p, damping_Nms_per_rad=d_min)
