"""The real-time issue's damping targets, measured: the default design of cognitive.design on
the paper scenario's plant, run on the nonlinear loop (backlash, CAN delay, w2 quantisation,
the envelope) over the seed's drive, without and with control.

Reports, as one JSON object per observer variant (the observer's backlash model as the seed has
it, and without one): the linear design report, the KPIs on the nominal plant, on the four
corners J2 x (0.7 | 1.3), C x (0.7 | 1.3) with the backlash doubled (the design unchanged), on
the extended validation model (tyre with relaxation, progressive stiffness, contact damping,
friction, ripple), and the growth of the oscillation at the drive's zero crossings.

Usage: python benchmarks/damping.py [--quick]   (quick: fewer design iterations)
"""

from __future__ import annotations

import json
import sys
import time

from cognitive import design as ds
from controller.params import Envelope
from ocm.paper import corner_plant, damping_report, extended_plant, paper_setup

KEYS = ("f0_hz", "uncontrolled_peak_hz", "peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db",
        "settling_time_s", "settling_time_uncontrolled_s", "stationary_torque_change", "max_abs_T_ctrl_Nm")  # fmt: skip


def measure(quick: bool) -> list[dict]:
    plant, sensors, timing = paper_setup()
    N = sensors.w2_delay_samples
    p = ds.NominalPlant.from_plant(plant)
    out = []
    for variant in ("none", "model"):
        t0 = time.perf_counter()
        ps, rep = ds.design_parameter_set(p, timing.sample_time_s, N, maxiter=20 if quick else 40,
                                          targets=ds.DesignTargets(observer_backlash=variant),
                                          envelope=Envelope(T_ctrl_max_Nm=100.0))
        design_s = time.perf_counter() - t0
        res = {"observer_backlash": variant, "design_s": round(design_s, 2), "provenance": ps.provenance,
               "linear": {k: v for k, v in rep.as_dict().items() if k != "notes"}}
        k = damping_report(plant, sensors, timing, ps)
        res["nominal"] = {key: float(k[key]) for key in KEYS + ("crossing_growth_max",)}
        res["corners"] = {}
        for name, (a, b) in {"J2x0.7_Cx0.7": (0.7, 0.7), "J2x0.7_Cx1.3": (0.7, 1.3), "J2x1.3_Cx0.7": (1.3, 0.7),
                             "J2x1.3_Cx1.3": (1.3, 1.3)}.items():  # fmt: skip
            kc = damping_report(corner_plant(plant, a, b), sensors, timing, ps)
            res["corners"][name] = {key: float(kc[key]) for key in KEYS}
        ke = damping_report(extended_plant(plant), sensors, timing, ps)
        res["extended"] = {key: float(ke[key]) for key in KEYS}
        out.append(res)
    return out


if __name__ == "__main__":
    print(json.dumps(measure("--quick" in sys.argv), indent=1))
