"""Tuning of G_c on the compiled nonlinear loop: every candidate of a differential-evolution
generation is one vehicle of a batch, run on the seed's drive and a clean tip-in, and scored by
the KPIs of :mod:`ocm.evaluate.kpi` against the targets (the linear design of cognitive.design does not
see backlash, quantisation or saturation). Lives in ``ocm`` because it needs the runner.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import differential_evolution

from cognitive import linear as lin
from cognitive.blas import single_threaded
from cognitive.design import NominalPlant, template_set, with_parts, controller_bounds, controller_from_vector
from controller.params import Envelope, ParameterSet
from ocm import loop as lp
from ocm.evaluate.kpi import damping_kpis
from ocm.evaluate.paper import paper_drive, tip_in_drive
from sim.config import PlantConfig, SensorConfig, TimingConfig
from sim.plant import first_mode_hz

__all__ = ["TARGETS", "score", "tune_controller"]

#: the nominal targets of the real-time issue
TARGETS = {
    "peak_reduction_db": 20.0,
    "peak_reduction_at_f0_db": 30.0,
    "out_of_band_excess_db": 3.0,
    "settling_time_s": 0.2,
    "stationary_torque_change": 0.001,
    "modulus_margin": 0.5,
}

_REC = ("T_gear_Nm", "T_ctrl_Nm", "T_driver_Nm")


def score(k: dict, margin: float) -> float:
    """Lower is better; 0 when every target is met (sum of relative shortfalls)."""
    t = TARGETS
    s = max(0.0, 1.0 - k["peak_reduction_db"] / t["peak_reduction_db"])
    s += max(0.0, 1.0 - k["peak_reduction_at_f0_db"] / t["peak_reduction_at_f0_db"])
    s += max(0.0, k["out_of_band_excess_db"] - t["out_of_band_excess_db"]) / 3.0
    st = k["settling_time_s"]
    s += max(0.0, (st if np.isfinite(st) else 10.0) - t["settling_time_s"]) / t["settling_time_s"] * 0.2
    sc = k["stationary_torque_change"]
    s += max(0.0, (sc if np.isfinite(sc) else 1.0) - t["stationary_torque_change"]) * 100.0
    s += max(0.0, t["modulus_margin"] - margin) * 10.0
    return s


def _signals(res, j):
    return {k: v[:, j] for k, v in res.signals.items()}


@single_threaded
def tune_controller(
    plant: PlantConfig,
    sensors: SensorConfig,
    timing: TimingConfig,
    nominal: NominalPlant,
    L: np.ndarray,
    delay_samples: int,
    *,
    envelope: Envelope | None = None,
    popsize: int = 24,
    generations: int = 20,
    seed: int = 0,
    x0: np.ndarray | None = None,
) -> tuple[ParameterSet, dict, float]:
    """G_c minimising :func:`score` on the nonlinear loop; returns (set, KPIs, score)."""
    ts = timing.sample_time_s
    env = envelope or Envelope(T_ctrl_max_Nm=100.0, rate_limit_Nm_per_s=1.0e5, fade_time_s=0.05)
    base = with_parts(template_set(nominal, ts, delay_samples, L=L)).model_copy(update={"envelope": env})
    f0 = first_mode_hz(plant)
    drives = {"paper": paper_drive(), "tip": tip_in_drive()}
    off = {name: _signals(lp.simulate(lp.make_closed_loop(plant, sensors, timing, d, None,
                                                          observer_delay_samples=delay_samples), record=_REC), 0)
           for name, d in drives.items()}  # fmt: skip
    pl = nominal.linear(ts)
    w = np.linspace(1e-3, math.pi / ts, 800)
    H = lin.open_loop_response(lin.loop_model(pl, base, gain=0.0), w)

    def candidates(X):
        sets, ok = [], []
        for x in X:
            try:
                c = controller_from_vector(x)
                ps = with_parts(base, controller=c)
                if lin.stability_radius(lin.closed_loop_poles(lin.loop_model(pl, ps))) >= 1.0:
                    raise ValueError("unstable")
                sets.append(ps)
                ok.append(True)
            except ValueError:
                sets.append(base)
                ok.append(False)
        return sets, ok

    def evaluate(Xt):
        X = np.atleast_2d(Xt.T)
        sets, ok = candidates(X)
        res = {name: lp.simulate(lp.make_closed_loop([plant] * len(sets), sensors, timing, d, sets), record=_REC)
               for name, d in drives.items()}  # fmt: skip
        out = np.empty(len(sets))
        for j, (ps, good) in enumerate(zip(sets, ok)):
            if not good:
                out[j] = 100.0
                continue
            k = damping_kpis(off["paper"], _signals(res["paper"], j), ts, f0)
            kt = damping_kpis(off["tip"], _signals(res["tip"], j), ts, f0)
            k["settling_time_s"] = kt["settling_time_s"]
            margin = float(np.min(np.abs(1.0 - lin.controller_response(ps, w) * H)))
            out[j] = score(k, margin)
        return out

    bounds = controller_bounds(nominal, ts)
    init = "latinhypercube"
    if x0 is not None:
        rng = np.random.default_rng(seed)
        lo = np.array([b[0] for b in bounds])
        hi = np.array([b[1] for b in bounds])
        init = np.clip(x0 + rng.normal(0, 0.1, (popsize * 6, 6)) * (hi - lo) * 0.2, lo, hi)
        init[0] = np.clip(x0, lo, hi)
    res = differential_evolution(lambda x: evaluate(x), bounds, popsize=popsize, maxiter=generations, seed=seed,
                                 vectorized=True, updating="deferred", polish=False, tol=0.0, init=init)  # fmt: skip
    best = with_parts(base, controller=controller_from_vector(res.x))
    k = damping_kpis(off["paper"], _signals(lp.simulate(lp.make_closed_loop(plant, sensors, timing, drives["paper"], best),
                                                        record=_REC), 0), ts, f0)  # fmt: skip
    kt = damping_kpis(off["tip"], _signals(lp.simulate(lp.make_closed_loop(plant, sensors, timing, drives["tip"], best),
                                                       record=_REC), 0), ts, f0)  # fmt: skip
    k["settling_time_s"] = kt["settling_time_s"]
    k["modulus_margin"] = float(np.min(np.abs(1.0 - lin.controller_response(best, w) * H)))
    return best, k, float(res.fun)
