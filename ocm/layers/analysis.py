"""The validation gate's analysis of a set on the identified model (what the supervisor asks
before a candidate may act): the linearised loop of :mod:`cognitive.linear` on the model and its
uncertainty corners, and the standard manoeuvres on the nonlinear model with backlash."""

from __future__ import annotations

import math

import numpy as np

from cognitive import design as ds
from cognitive import linear as lin
from cognitive.blas import single_threaded
from controller.params import ParameterSet
from ocm import loop as lp
from reflective.gate import LoopAnalysis, ManoeuvreResult
from sim.config import DriveConfig, PlantConfig, SensorConfig, StepsProfile, TimingConfig

__all__ = ["ModelAnalysis"]


class ModelAnalysis:
    """The gate's numbers for a set on the identified model: ``nominal`` (two-mass, its
    backlash) and its uncertainty corners for the linear checks; the standard manoeuvres
    (tip-in, tip-out, a zero crossing) on ``plant`` (the nonlinear model with backlash, the
    identified one) with ``sensors`` and ``timing``, with and without the set."""

    def __init__(self, nominal: ds.NominalPlant, plant: PlantConfig, sensors: SensorConfig, timing: TimingConfig,
                 spread: float = 0.3):  # fmt: skip
        self.nominal, self.plant, self.sensors, self.timing = nominal, plant, sensors, timing
        self.plants = ds.with_corners(nominal, spread)
        # the peaks without control per manoeuvre: they depend on this analysis' plant, sensors
        # and timing alone (not on the set), so they are computed once
        self._uncontrolled: dict[str, float] = {}

    @single_threaded
    def loop(self, ps: ParameterSet) -> LoopAnalysis:
        """The linear checks of ``ps``.

        Returns
        -------
        LoopAnalysis
            The observer's spectral radius and, per plant (the model and its corners), the
            closed loop's stability radius and the modulus margin; the dead-zone condition over
            those plants.
        """
        out = {}
        dz = ds.DeadZoneCheck(ps, self.plants)
        for j, name in enumerate(self.plants):
            ol = dz.loops[j][-1]  # kappa = 1: the plant itself
            z = lin.loop_poles(ol, ps.controller)
            mm = float(np.min(np.abs(1.0 - lin.open_loop_transfer(ol, ps))))
            out[name] = (lin.stability_radius(z), mm)
        d = dz(ps.controller)
        return LoopAnalysis(lin.observer_spectral_radius(ps), out, (max(d.radius), min(d.min_damping)))

    @staticmethod
    def drives() -> dict[str, DriveConfig]:
        """The standard manoeuvres by name: a tip-in, a tip-out and a zero crossing."""
        return {
            "tip_in": DriveConfig(duration_s=1.5, driver=StepsProfile(points=[(0.0, 0.0), (0.2, 80.0)], ramp_s=0.04)),
            "tip_out": DriveConfig(duration_s=2.5, driver=StepsProfile(points=[(0.0, 80.0), (1.2, 0.0)], ramp_s=0.04)),
            "zero_crossing": DriveConfig(duration_s=2.5, driver=StepsProfile(points=[(0.0, 40.0), (1.2, -30.0)], ramp_s=0.04)),
        }

    @single_threaded
    def manoeuvres(self, ps: ParameterSet) -> dict[str, ManoeuvreResult]:
        """The manoeuvres of :meth:`drives` with ``ps`` on the nonlinear model.

        Returns
        -------
        dict of str to ManoeuvreResult
            Per manoeuvre: whether the run stayed finite, its peak shaft torque relative to the
            same manoeuvre without control, and the largest T_ctrl.
        """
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
