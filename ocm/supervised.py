"""The reflective layer in the loop: the supervisor and its monitor every M ticks of the
compiled closed loop, its actions applied as parameter swaps at tick boundaries, candidates
and faults injected at given times; and the analysis the validation gate asks for, from the
identified model (the linearised loop of :mod:`cognitive.linear`, manoeuvres on the nonlinear
model with backlash).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cognitive import design as ds
from cognitive import linear as lin
from cognitive.blas import single_threaded
from controller.params import ParameterSet
from ocm import loop as lp
from ocm.core import run_layers
from reflective.faults import INJECTABLE
from reflective.gate import Candidate, LoopAnalysis, ManoeuvreResult
from reflective.supervisor import Mode
from sim.config import DriveConfig, PlantConfig, SensorConfig, StepsProfile, TimingConfig

__all__ = ["ModelAnalysis", "Injection", "SupervisedRun", "run_supervised", "FAULTS", "FAULT_KINDS"]


class ModelAnalysis:
    """The gate's numbers for a set on the identified model: ``nominal`` (two-mass, its
    backlash) and its uncertainty corners for the linear checks; the standard manoeuvres
    (tip-in, tip-out, a zero crossing) on ``plant`` (the nonlinear model with backlash, the
    identified one) with ``sensors`` and ``timing``, with and without the set."""

    def __init__(self, nominal: ds.NominalPlant, plant: PlantConfig, sensors: SensorConfig, timing: TimingConfig,
                 spread: float = 0.3):  # fmt: skip
        self.nominal, self.plant, self.sensors, self.timing = nominal, plant, sensors, timing
        self.plants = ds.with_corners(nominal, spread)
        self._uncontrolled: dict[str, float] = {}

    @single_threaded
    def loop(self, ps: ParameterSet) -> LoopAnalysis:
        out = {}
        for name, p in self.plants.items():
            ol = lin.open_loop(p.linear(ps.sample_time_s), ps)
            z = np.linalg.eigvals(lin.closed_loop_matrix(ol, ps.controller))
            mm = float(np.min(np.abs(1.0 - lin.open_loop_transfer(ol, ps))))
            out[name] = (lin.stability_radius(z), mm)
        return LoopAnalysis(lin.observer_spectral_radius(ps), out)

    @staticmethod
    def drives() -> dict[str, DriveConfig]:
        return {
            "tip_in": DriveConfig(duration_s=1.5, driver=StepsProfile(points=[(0.0, 0.0), (0.2, 80.0)], ramp_s=0.04)),
            "tip_out": DriveConfig(duration_s=2.5, driver=StepsProfile(points=[(0.0, 80.0), (1.2, 0.0)], ramp_s=0.04)),
            "zero_crossing": DriveConfig(duration_s=2.5, driver=StepsProfile(points=[(0.0, 40.0), (1.2, -30.0)], ramp_s=0.04)),
        }

    @single_threaded
    def manoeuvres(self, ps: ParameterSet) -> dict[str, ManoeuvreResult]:
        out = {}
        for name, drive in self.drives().items():
            peaks = []
            for c in (None, ps):
                if c is None and name in self._uncontrolled:
                    peaks.append(self._uncontrolled[name])
                    continue
                loop = lp.make_closed_loop(self.plant, self.sensors, self.timing, drive, c, seed=0,
                                           observer_delay_samples=ps.observer.delay_samples)  # fmt: skip
                res = lp.simulate(loop, record=("T_gear_Nm", "T_ctrl_Nm"))
                Tg = res.signals["T_gear_Nm"][:, 0]
                peaks.append(float(np.max(np.abs(Tg))) if np.all(np.isfinite(Tg)) else math.inf)
                if c is None:
                    self._uncontrolled[name] = peaks[-1]
                else:
                    Tc = res.signals["T_ctrl_Nm"][:, 0]
                    finite = bool(np.all(np.isfinite(Tg)) and np.all(np.isfinite(Tc)))
                    tmax = float(np.max(np.abs(Tc))) if finite else math.inf
            out[name] = ManoeuvreResult(finite, peaks[1] / max(peaks[0], 1e-9), tmax)
        return out


#: faults that can be injected: name -> (sensor, kind of sim.sensors.FAULT_CODES), from the table
#: of fault kinds (reflective.faults.INJECTABLE)
FAULTS = {f.name: (f.sensor, f.kind) for f in INJECTABLE}
FAULT_KINDS = tuple(FAULTS)


@dataclass(frozen=True)
class Injection:
    """At ``time_s``: a candidate proposed to the supervisor, or a fault of :data:`FAULT_KINDS`
    for ``duration_s`` (``value``: the offset of ``w1_glitch``; a stuck sensor holds its last
    measured value)."""

    time_s: float
    candidate: Candidate | None = None
    fault: str | None = None
    duration_s: float = 0.5
    value: float = 500.0

    def __post_init__(self):
        if (self.candidate is None) == (self.fault is None):
            raise ValueError("an injection is a candidate or a fault, exactly one of them")
        if self.fault is not None and self.fault not in FAULTS:
            raise ValueError(f"fault must be one of {list(FAULTS)}, got {self.fault!r}")
        if not (self.time_s >= 0.0 and self.duration_s > 0.0):
            raise ValueError(f"need time_s >= 0 and duration_s > 0, got {self.time_s}, {self.duration_s}")


@dataclass(frozen=True)
class SupervisedRun:
    transitions: tuple
    signals: dict[str, np.ndarray]
    t_s: np.ndarray
    final_mode: Mode
    active_ids: tuple[str, ...]  # per period
    period_ticks: int
    counters: dict[str, float]
    rejected: frozenset[str]
    validated: frozenset[str]
    reidentification_requests: tuple[int, ...] = field(default_factory=tuple)
    faults: tuple[tuple[str, int, int], ...] = field(default_factory=tuple)  # (name, first tick, end tick)
    ignored: tuple[tuple[int, str, str], ...] = field(default_factory=tuple)  # proposals not taken: (tick, id, why)
    jobs: tuple = field(default_factory=tuple)  # the cognitive layer's jobs (ocm.core.Job)
    end: object = None  # ocm.core.LayersState: where the next drive of the vehicle starts


#: the supervised loop (with ``cognitive``, the whole OCM); see :func:`ocm.core.run_layers`
run_supervised = run_layers
