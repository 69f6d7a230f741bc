"""The real-time issue's damping targets, measured: the default design of cognitive.design on
the paper scenario's plant, run on the nonlinear loop (backlash, CAN delay, w2 quantisation,
the envelope) over the seed's drive, without and with control.

Reports, as one JSON object per design variant (the default targets without and with the
seed's backlash model in the observer): the linear design report, the KPIs on the nominal
plant, on the four corners J2 x (0.7 | 1.3), C x (0.7 | 1.3) with the backlash doubled (the
design unchanged), on the extended validation model (tyre with relaxation, progressive
stiffness, contact damping, friction, ripple), and the growth of the oscillation at the
drive's zero crossings.

With ``--general``: the default design on other drive trains instead, the paper plant with
its stiffness scaled to a first mode from 2 to 40 Hz (10 ticks of CAN delay), and at 7 and
15 Hz with a 20-tick delay and with J1 x 3 and a 5-tick delay: the nominal KPIs, the
linear damping, margin and T_ctrl noise, and the settling on the four corners.

Usage: python benchmarks/damping.py [--quick] [--general]   (quick: fewer design iterations)
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

# the project first: this folder's cognitive.py and reflective.py would shadow the packages
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cognitive import design as ds  # noqa: E402
from controller.params import Envelope  # noqa: E402
from ocm.evaluate.paper import corner_plant, damping_report, extended_plant, paper_setup  # noqa: E402

KEYS = ("f0_hz", "uncontrolled_peak_hz", "peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db",
        "settling_time_s", "settling_time_uncontrolled_s", "stationary_torque_change", "max_abs_T_ctrl_Nm")  # fmt: skip
#: the uncertainty corners: J2 and C factors (the backlash doubled by ocm.evaluate.paper.corner_plant)
CORNERS = {"J2x0.7_Cx0.7": (0.7, 0.7), "J2x0.7_Cx1.3": (0.7, 1.3), "J2x1.3_Cx0.7": (1.3, 0.7), "J2x1.3_Cx1.3": (1.3, 1.3)}


def measure(quick: bool) -> list[dict]:
    plant, sensors, timing = paper_setup()
    N = sensors.w2_delay_samples
    p = ds.NominalPlant.from_plant(plant)
    out = []
    variants = {"none": ds.DesignTargets(observer_backlash="none"), "model": ds.DesignTargets(observer_backlash="model")}
    for variant, targets in variants.items():
        t0 = time.perf_counter()
        found = ds.design_parameter_set(p, timing.sample_time_s, N, maxiter=20 if quick else 40, targets=targets,
                                          envelope=Envelope(T_ctrl_max_Nm=100.0))
        ps, rep = found.parameter_set, found.report
        design_s = time.perf_counter() - t0
        res = {"variant": variant, "design_s": round(design_s, 2), "provenance": ps.provenance,
               "linear": {k: v for k, v in rep.as_dict().items() if k != "notes"}}
        k = damping_report(plant, sensors, timing, ps)
        res["nominal"] = {key: float(k[key]) for key in KEYS + ("crossing_growth_max",)}
        res["corners"] = {}
        for name, (a, b) in CORNERS.items():
            kc = damping_report(corner_plant(plant, a, b), sensors, timing, ps)
            res["corners"][name] = {key: float(kc[key]) for key in KEYS}
        ke = damping_report(extended_plant(plant), sensors, timing, ps)
        res["extended"] = {key: float(ke[key]) for key in KEYS}
        out.append(res)
    return out


def measure_general(quick: bool) -> list[dict]:
    from sim.plant import first_mode_hz

    plant0, sensors0, timing = paper_setup()
    cases = [(f0, 1.0, 10) for f0 in (2.0, 3.0, 7.0, 15.0, 30.0, 40.0)] + [(7.0, 1.0, 20), (15.0, 1.0, 20),
                                                                           (7.0, 3.0, 5), (15.0, 3.0, 5)]  # fmt: skip
    out = []
    for f0, j1, N in cases:
        pl = plant0.model_copy(update={"J1_kgm2": plant0.J1_kgm2 * j1})
        plant = pl.model_copy(update={"stiffness_Nm_per_rad": pl.stiffness_Nm_per_rad * (f0 / first_mode_hz(pl)) ** 2})
        sensors = sensors0.model_copy(update={"w2_delay_samples": N})
        t0 = time.perf_counter()
        found = ds.design_parameter_set(ds.NominalPlant.from_plant(plant), timing.sample_time_s, N,
                                          maxiter=20 if quick else 40, envelope=Envelope(T_ctrl_max_Nm=100.0))
        ps, rep = found.parameter_set, found.report
        k = damping_report(plant, sensors, timing, ps)
        res = {"f0_hz": f0, "J1_factor": j1, "delay_ticks": N, "design_s": round(time.perf_counter() - t0, 2),
               "damping": rep.drive_train_damping[0], "min_damping_1_40_hz": rep.min_damping_1_40_hz[0],
               "modulus_margin": rep.modulus_margin[0], "T_ctrl_noise_Nm": rep.T_ctrl_noise_Nm[0]}  # fmt: skip
        res.update({key: float(k[key]) for key in KEYS + ("crossing_growth_max",)})
        res["corner_settling_s"] = [float(damping_report(corner_plant(plant, a, b), sensors, timing, ps)["settling_time_s"])
                                    for a, b in CORNERS.values()]  # fmt: skip
        print(json.dumps(res), file=sys.stderr, flush=True)
        out.append(res)
    return out


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    print(json.dumps(measure_general(quick) if "--general" in sys.argv else measure(quick), indent=1))
