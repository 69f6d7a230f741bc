"""The dead-zone condition of the general-damping issue, measured on the default design.

``benchmarks/results/dead_zone-before-2026-12-21.json`` is this script's run on the default
before the condition was built in (commit a38acbc): it failed on every plant. ``--blind``
measures today's design without the condition (``design_convex(..., dead_zone=False)``).

The backlash's describing function makes the shaft's effective stiffness any fraction kappa of
C (near 0 while the gap is crossed). For first modes from 2 to 50 Hz (the paper plant with its
stiffness scaled, a 10-tick CAN delay), the default convex design is made on the nominal plant;
then the linear loop with the plant's stiffness scaled by kappa (the observer keeps C) is
checked on a grid kappa = 0.02 .. 1, on the nominal plant and the four corners: the largest
closed-loop |pole| without the free-rolling one (< 1: stable), the smallest damping ratio of the
closed-loop modes from 1 to 40 Hz, and the kappas that break "stable and every mode from 1 to
40 Hz damped at least 0.05".

Usage: python benchmarks/dead_zone.py [--blind] [--save]   (one JSON object; --save: benchmarks/results/)
"""

from __future__ import annotations

import datetime
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cognitive import design as ds  # noqa: E402
from cognitive import linear as lin  # noqa: E402
from cognitive.design.frequency import band_poles  # noqa: E402
from ocm.evaluate.paper import paper_setup  # noqa: E402

KAPPAS = np.geomspace(0.02, 1.0, 25)
F0S = (2.0, 3.0, 5.0, 7.0, 10.0, 15.0, 20.0, 30.0, 40.0, 50.0)


def scan(ps, p) -> dict:
    ts = ps.sample_time_s
    rows = []
    for k in KAPPAS:
        z = lin.loop_poles(lin.open_loop(p.scaled(C=float(k)).linear(ts), ps), ps.controller)
        b = band_poles(z, ts)
        rows.append((float(k), lin.stability_radius(z), float(np.min(lin.damping_ratio(b, ts))) if b.size else 1.0))
    bad = [k for k, r, zeta in rows if r >= 1.0 or zeta < 0.05]
    return {"worst_radius": max(r for _, r, _ in rows), "min_band_damping": min(z for _, _, z in rows),
            "failing_kappas": [round(k, 4) for k in bad]}  # fmt: skip


def main() -> None:
    plant, sensors, timing = paper_setup()
    base = ds.NominalPlant.from_plant(plant)
    out = {"date": datetime.date.today().isoformat(), "kappas": KAPPAS.round(4).tolist(), "cases": []}
    for f0 in F0S:
        p = base.scaled(C=(f0 / base.f0_hz) ** 2)
        t0 = time.perf_counter()
        r = ds.design_convex(p, timing.sample_time_s, 10, dead_zone="--blind" not in sys.argv)
        row = {"f0_hz": f0, "design_s": round(time.perf_counter() - t0, 1),
               "damping_nominal": r.report.drive_train_damping[0], "modulus_margin": r.report.modulus_margin[0]}  # fmt: skip
        row["plants"] = {name: scan(r.parameter_set, q) for name, q in ds.with_corners(p).items()}
        row["condition_met"] = all(not v["failing_kappas"] for v in row["plants"].values())
        print(json.dumps({"f0_hz": f0, "met": row["condition_met"],
                          "nominal": row["plants"]["nominal"]}), file=sys.stderr, flush=True)  # fmt: skip
        out["cases"].append(row)
    text = json.dumps(out, indent=1)
    print(text)
    if "--save" in sys.argv:
        tag = "-blind" if "--blind" in sys.argv else ""
        (Path(__file__).resolve().parent / "results" / f"dead_zone{tag}-{out['date']}.json").write_text(text + "\n")


if __name__ == "__main__":
    main()
