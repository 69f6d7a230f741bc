"""The real-time issue's damping targets, measured: the default design of cognitive.design on
the paper scenario's plant, run on the nonlinear loop (backlash, CAN delay, w2 quantisation,
the envelope) over the seed's drive, without and with control.

Reports, as one JSON object per design variant (the default targets without and with the
seed's backlash model in the observer, and the default with the linear settling bound
``max_settling_s = 0.18`` for this 7 Hz plant, a trade-off study, not a default): the linear
design report, the KPIs on the nominal plant, on the four
corners J2 x (0.7 | 1.3), C x (0.7 | 1.3) with the backlash doubled (the design unchanged), on
the extended validation model (tyre with relaxation, progressive stiffness, contact damping,
friction, ripple), and the growth of the oscillation at the drive's zero crossings.

Usage: python benchmarks/damping.py [--quick]   (quick: fewer design iterations)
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
from ocm.paper import corner_plant, damping_report, extended_plant, paper_setup  # noqa: E402

KEYS = ("f0_hz", "uncontrolled_peak_hz", "peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db",
        "settling_time_s", "settling_time_uncontrolled_s", "stationary_torque_change", "max_abs_T_ctrl_Nm")  # fmt: skip


def measure(quick: bool) -> list[dict]:
    plant, sensors, timing = paper_setup()
    N = sensors.w2_delay_samples
    p = ds.NominalPlant.from_plant(plant)
    out = []
    variants = {"none": ds.DesignTargets(observer_backlash="none"), "model": ds.DesignTargets(observer_backlash="model"),
                "none, settling <= 0.18 s": ds.DesignTargets(observer_backlash="none", max_settling_s=0.18)}  # fmt: skip
    for variant, targets in variants.items():
        t0 = time.perf_counter()
        ps, rep = ds.design_parameter_set(p, timing.sample_time_s, N, maxiter=20 if quick else 40, targets=targets,
                                          envelope=Envelope(T_ctrl_max_Nm=100.0))
        design_s = time.perf_counter() - t0
        res = {"variant": variant, "design_s": round(design_s, 2), "provenance": ps.provenance,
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
