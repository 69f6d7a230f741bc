"""The cognitive issue's targets, measured.

- Identification from a 20 s PRBS record at 1 kHz (the paper plant, 10-tick CAN delay, w2
  quantised to 0.5 rad/s, noise on w1, w2 and T_load), from guesses a factor 2 off in each
  direction: errors of J2, C and the backlash, fit over the 0.2 s horizon, time; and without
  sensor noise or quantisation.
- On board: 60 s of normal driving without T_load, T_mot estimate as input: errors of C and the
  backlash (and J2), time.
- Designs for first modes 2..20 Hz and three inertia pairs, convex and by differential
  evolution (``design_best`` keeps the better): drive-train damping and modulus margin on the
  nominal plant, time; the convex re-design of a drifted plant with the problem already built,
  as the OCM's cognitive layer does it (started from the active set: its observer gains and its
  controller), and the same with the observer screened again: time.

Usage: python benchmarks/cognitive.py [--save]   (prints one JSON object; --save: benchmarks/results/cognitive-DATE.json)
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cognitive import design as ds  # noqa: E402
from cognitive.convex import ConvexDesigner  # noqa: E402
from cognitive.identify import Record, design_prbs, identify, identify_window  # noqa: E402
from ocm.jobs.identification import simulated_record  # noqa: E402
from ocm.evaluate.paper import paper_setup  # noqa: E402
from sim.config import CoefficientLoadConfig, DriveConfig, StepsProfile, TimingConfig, UnevenPedal  # noqa: E402
from sim.plant import effective_J2  # noqa: E402

TIMING = TimingConfig()


def record(plant, sensors, drive, input_kind="T_ref", with_load=True):
    cols = simulated_record(plant, sensors, TIMING, drive, input_kind=input_kind, with_load=with_load)
    return Record.from_columns(cols, TIMING.sample_time_s)


def guess(plant, f):
    return plant.model_copy(update=dict(J2_kgm2=effective_J2(plant) * f[0], stiffness_Nm_per_rad=plant.stiffness_Nm_per_rad * f[1],
                                        backlash_half_width_rad=plant.backlash_half_width_rad * f[2], load=CoefficientLoadConfig()))  # fmt: skip


def errors(res, plant):
    truth = {"J2_kgm2": effective_J2(plant), "stiffness_Nm_per_rad": plant.stiffness_Nm_per_rad,
             "backlash_half_width_rad": plant.backlash_half_width_rad}  # fmt: skip
    return {k: round(abs(v / truth[k] - 1.0) * 100, 4) for k, v in res.params.items()}


def identification() -> dict:
    plant, sensors, _ = paper_setup()
    out = {}
    factors = [(2, 2, 2), (0.5, 0.5, 0.5), (2, 0.5, 2), (0.5, 2, 0.5), (2, 2, 0.5), (0.5, 0.5, 2)]
    for name, sens in (("realistic", sensors.model_copy(update=dict(w1_noise_rad_s=0.01, w2_noise_rad_s=0.05, T_load_noise_Nm=1.0))),
                       ("noise_free", sensors.model_copy(update=dict(w2_quantisation_rad_s=0.0)))):  # fmt: skip
        rec = record(plant, sens, design_prbs(plant, TIMING.sample_time_s, 20.0))
        identify(rec, guess(plant, (1, 1, 1)), sens, TIMING)  # compile
        runs = []
        for f in factors:
            t0 = time.perf_counter()
            r = identify(rec, guess(plant, f), sens, TIMING)
            runs.append({"guess_factors": f, "error_percent": errors(r, plant), "fit_percent": r.fit_percent,
                         "free_run_fit_percent": r.free_run_fit_percent, "identifiable": r.identifiable,
                         "seconds": round(time.perf_counter() - t0, 3)})  # fmt: skip
        out[name] = {"max_error_percent": max(max(x["error_percent"].values()) for x in runs),
                     "min_fit_percent": min(min(x["fit_percent"].values()) for x in runs),
                     "max_seconds": max(x["seconds"] for x in runs), "runs": runs}  # fmt: skip
    # on board: 60 s of uneven tip-ins through zero, no T_load
    rng = np.random.default_rng(0)
    t, pts = 0.0, [(0.0, 0.0)]
    while t < 58.0:
        t += rng.uniform(1.2, 2.5)
        pts.append((t, float(rng.choice([-1, 1]) * rng.uniform(10, 40) + rng.uniform(0, 50))))
    drive = DriveConfig(duration_s=60.0, driver=StepsProfile(points=pts, ramp_s=0.04), uneven=UnevenPedal(std_Nm=1.0, band_hz=(0.2, 2.0)))
    sens = sensors.model_copy(update=dict(w1_noise_rad_s=0.01, w2_noise_rad_s=0.05))
    rec = record(plant, sens, drive, input_kind="T_mot", with_load=False)
    runs = []
    for f in ((1.3, 0.7, 1.6), (0.6, 1.5, 0.6), (2, 2, 2)):
        t0 = time.perf_counter()
        r = identify_window(rec, guess(plant, f), sens, TIMING)
        runs.append({"guess_factors": f, "error_percent": errors(r, plant), "identifiable": r.identifiable,
                     "confidence": round(r.confidence, 3), "seconds": round(time.perf_counter() - t0, 3), "reason": r.reason})  # fmt: skip
    out["on_board_60s"] = runs
    return out


def design() -> dict:
    ts, N = 0.001, 10
    des = ConvexDesigner(ts, 5)
    rows = []
    for f0 in (2.0, 4.0, 7.0, 12.0, 20.0):
        for J1, J2 in ((0.1, 1.717), (0.05, 0.2), (0.3, 0.6)):
            C = (2 * math.pi * f0) ** 2 * J1 * J2 / (J1 + J2)
            p = ds.NominalPlant(J1, J2, C, 0.05, 0.02, 40.0, 0.7)
            t0 = time.perf_counter()
            found = ds.design_convex(p, ts, N, designer=des)
            ps, rep, res = found.parameter_set, found.report, found.diagnostics["convex"]
            t1 = time.perf_counter()
            p2 = p.scaled(C=0.85, backlash=1.5)
            # the OCM's re-design from the active set (ocm.layers.cognitive.Reidentify): its
            # observer gains and its controller as the start, on the drifted model
            found = ds.design_convex(p2, ts, N, designer=des, L=ds.observer_gains(ps), start=ps.controller,
                                     zeta_ref=res.zeta_ref)  # fmt: skip
            ps2, rep2, res2 = found.parameter_set, found.report, found.diagnostics["convex"]
            t2 = time.perf_counter()
            # the same with the observer chosen again (the screening of the Kalman candidates)
            ds.design_convex(p2, ts, N, designer=des, start=ps.controller, zeta_ref=res.zeta_ref)
            screened_s = time.perf_counter() - t2
            t3 = time.perf_counter()
            found = ds.design_parameter_set(p, ts, N, maxiter=40)
            ps_de, rep_de = found.parameter_set, found.report
            de_s = time.perf_counter() - t3
            rows.append({"f0_hz": f0, "J1_kgm2": J1, "J2_kgm2": J2, "zeta": round(rep.drive_train_damping[0], 3),
                         "de_zeta": round(rep_de.drive_train_damping[0], 3), "de_margin": round(rep_de.modulus_margin[0], 3),
                         "de_corner_zeta_min": round(min(rep_de.drive_train_damping[1:]), 3), "de_s": round(de_s, 1),
                         "modulus_margin": round(rep.modulus_margin[0], 3), "corner_zeta_min": round(min(rep.drive_train_damping[1:]), 3),
                         "corner_margin_min": round(min(rep.modulus_margin[1:]), 3), "design_s": round(t1 - t0, 2),
                         "redesign_s": round(t2 - t1, 2), "redesign_zeta": round(rep2.drive_train_damping[0], 3),
                         "redesign_margin": round(rep2.modulus_margin[0], 3),
                         "redesign_dead_zone_met": bool(rep2.dead_zone["met"]),
                         "redesign_screened_s": round(screened_s, 2)})  # fmt: skip
    met = [r for r in rows if r["zeta"] >= 0.5 and r["modulus_margin"] >= 0.495]
    met_de = [r for r in rows if r["de_zeta"] >= 0.5 and r["de_margin"] >= 0.495]
    met_best = [r for r in rows if max(r["zeta"] if r["modulus_margin"] >= 0.495 else 0, r["de_zeta"] if r["de_margin"] >= 0.495 else 0) >= 0.5]
    return {"designs": rows, "met_zeta_0.5_margin_0.5": {"convex": f"{len(met)} of {len(rows)}",
                                                         "differential_evolution": f"{len(met_de)} of {len(rows)}",
                                                         "design_best": f"{len(met_best)} of {len(rows)}"},
            "max_redesign_s": max(r["redesign_s"] for r in rows),
            "max_redesign_screened_s": max(r["redesign_screened_s"] for r in rows)}  # fmt: skip


if __name__ == "__main__":
    out = {"identification": identification(), "design": design()}
    text = json.dumps(out, indent=1)
    print(text)
    if "--save" in sys.argv:
        import datetime

        path = Path(__file__).resolve().parent / "results" / f"cognitive-{datetime.date.today().isoformat()}.json"
        path.write_text(text + "\n")
