"""The reflective issue's targets, measured on the compiled loop with the supervisor.

- Fault matrix: every injectable fault x 3 drives (the seed's drive, a cruise, tip-ins and
  tip-outs), each fault for 0.5 s from a moment the drive changes: FALLBACK latency (ticks from
  the injection; None: not detected), no FALLBACK before the fault, T_ctrl finite and inside
  the envelope, recovered at the end.
- No false FALLBACK in 10^6 ticks of nominal driving (random tip-ins through zero, braking).
- 100 switches at random phases of the oscillation (a tip-in, the switch 20..400 ms after it,
  cross-faded over 0.2 s): the largest T_ctrl step against the rate limit, the peak shaft torque
  against the same run without the switch.
- Sets that do not suit the drive train, as the first set of a fixed OCM (never gated: the
  engineer's): the default design's G_c scaled by 10, 3, -1 and -0.3 on the three drives, and
  the default design for a model whose motor inertia is ten times the truth's on a heavy-motor
  30 Hz drive (J1/J2 = 5, a 100 Hz torque loop, 5 ticks of delay): the fallback (tick, reason),
  from the first saturation, whether the set is rejected and T_ctrl is 0 after it, the shaft
  torque's RMS about its 0.2 s mean against the same drive without damping.

Usage: python benchmarks/reflective.py [--parts matrix,nominal,switches,unsuitable]
(prints one JSON object and writes benchmarks/results/reflective-<date>.json, with --parts
reflective-<date>-<parts>.json)
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cognitive import design as ds  # noqa: E402
from controller.params import Envelope  # noqa: E402
from ocm import loop as lp  # noqa: E402
from ocm.evaluate.paper import paper_drive, paper_setup  # noqa: E402
from ocm.layers import FAULTS, Injection, ModelAnalysis, run_layers  # noqa: E402
from reflective.gate import GateLimits  # noqa: E402
from reflective.monitor import MonitorConfig  # noqa: E402
from reflective.supervisor import Supervisor, SupervisorConfig  # noqa: E402
from sim.config import DriveConfig, StepsProfile, UnevenPedal  # noqa: E402

TS = 0.001
RATE = 2.0e4


def _ripple(Tg: np.ndarray, n: int = 200) -> float:
    """RMS of the shaft torque about its moving mean over ``n`` ticks (the oscillation, not the drive)."""
    m = np.convolve(Tg, np.ones(n) / n, mode="same")
    return float(np.sqrt(np.mean((Tg - m)[n:-n] ** 2)))


def _uncontrolled_ripple(plant, sensors, timing, drive) -> float:
    loop = lp.make_closed_loop(plant, sensors, timing, drive, None, observer_delay_samples=sensors.w2_delay_samples)
    return round(_ripple(lp.simulate(loop, record=("T_gear_Nm",)).signals["T_gear_Nm"][:, 0]), 2)


def _unsuitable_run(plant, sensors, timing, drive, first, sup, mon, off_ripple: float) -> dict:
    r = run_layers(plant, sensors, timing, drive, first, sup, mon)
    fb = [t for t in r.transitions if t.dst == "FALLBACK"]
    Tc = r.signals["T_ctrl_Nm"]
    sat = np.flatnonzero(np.abs(Tc) >= first.envelope.T_ctrl_max_Nm - 1e-9)
    k = fb[0].tick if fb else None
    return {"first_fallback_tick": k, "last_fallback_reason": fb[-1].reason if fb else None, "fallbacks": len(fb),
            "from_first_saturation_ms": (k - int(sat[0])) * timing.sample_time_s * 1e3 if fb and sat.size else None,
            "rejected": first.id in r.rejected, "final_set": r.active_ids[-1],
            "T_ctrl_zero_after": bool(fb) and bool(np.all(Tc[fb[-1].tick + 100 :] == 0.0)),
            "shaft_ripple_rms_Nm": round(_ripple(r.signals["T_gear_Nm"]), 2), "uncontrolled_ripple_rms_Nm": off_ripple}


def unsuitable(plant, sensors, timing, ps, sup, mon, drives) -> dict:
    out = {}
    c = ps.controller
    off = {dname: _uncontrolled_ripple(plant, sensors, timing, drive) for dname, (drive, _) in drives.items()}
    for k in (10.0, 3.0, -1.0, -0.3):
        bad = ps.model_copy(update={"id": f"gc-x{k:g}", "controller": c.model_copy(update={"num": tuple(k * x for x in c.num)})})
        for dname, (drive, _) in drives.items():
            out[f"G_c x {k:g}, {dname}"] = _unsuitable_run(plant, sensors, timing, drive, bad, sup, mon, off[dname])
    # a heavy motor on a light wheel side, designed for a motor ten times heavier than it is
    from sim.config import MotorConfig

    heavy = plant.model_copy(update={"J1_kgm2": 0.5, "J2_kgm2": 0.1, "stiffness_Nm_per_rad": 2961.0, "backlash_half_width_rad": 0.01,
                                     "motor": MotorConfig(bandwidth_hz=100.0, damping_ratio=0.7)})  # fmt: skip
    hs = sensors.model_copy(update={"w2_delay_samples": 5})
    believed = ds.NominalPlant.from_plant(heavy.model_copy(update={"J1_kgm2": 5.0, "J2_kgm2": 0.2, "stiffness_Nm_per_rad": 1000.0}))
    hp = ds.design_convex(believed, TS, 5, envelope=ps.envelope).parameter_set
    hsup = Supervisor(SupervisorConfig(limits=GateLimits(sample_time_s=TS, delay_samples=5, max_T_ctrl_Nm=100.0)),
                      ModelAnalysis(believed, heavy, hs, timing))  # fmt: skip
    hmon = MonitorConfig(ts=TS, f0_hz=believed.f0_hz, J1_kgm2=believed.J1_kgm2)
    tip = DriveConfig(duration_s=8.0, driver=StepsProfile(points=[(0.0, 0.0), (0.5, 60.0), (4.0, 20.0)], ramp_s=0.04))
    out["heavy motor, designed for J1 x 10"] = _unsuitable_run(heavy, hs, timing, tip, hp, hsup, hmon,
                                                               _uncontrolled_ripple(heavy, hs, timing, tip))
    return out


def main(parts=("matrix", "nominal", "switches", "unsuitable")) -> dict:
    plant, sensors, timing = paper_setup()
    N = sensors.w2_delay_samples
    p = ds.NominalPlant.from_plant(plant)
    env = Envelope(T_ctrl_max_Nm=100.0, rate_limit_Nm_per_s=RATE)
    ps = ds.design_convex(p, TS, N, zeta_ref=1.4, envelope=env).parameter_set
    alt = ds.design_convex(p, TS, N, zeta_ref=1.0, envelope=env).parameter_set
    sup = Supervisor(SupervisorConfig(limits=GateLimits(sample_time_s=TS, delay_samples=N, max_T_ctrl_Nm=100.0)),
                     ModelAnalysis(p, plant, sensors, timing))  # fmt: skip
    mon = MonitorConfig(ts=TS, f0_hz=p.f0_hz, J1_kgm2=p.J1_kgm2)
    drives = {
        "paper": (paper_drive(duration_s=10.0), 6.4),
        "cruise": (DriveConfig(duration_s=10.0, driver=StepsProfile(points=[(0.0, 0.0), (0.5, 60.0), (3.0, 25.0), (6.2, 45.0)],
                                                                      ramp_s=0.05), uneven=UnevenPedal(std_Nm=2.0)), 6.1),
        "tip_in_out": (DriveConfig(duration_s=10.0, driver=StepsProfile(points=[(0.0, 0.0), (1.0, 80.0), (3.0, -20.0), (5.0, 70.0),
                                                                               (6.5, 0.0)], ramp_s=0.04)), 6.4),
    }  # fmt: skip
    res: dict = {}
    if "unsuitable" in parts:
        t0 = time.perf_counter()
        res["unsuitable_sets"] = unsuitable(plant, sensors, timing, ps, sup, mon, drives)
        res["unsuitable_sets_seconds"] = round(time.perf_counter() - t0, 1)
    if "matrix" in parts:
        res.update(_matrix(plant, sensors, timing, ps, sup, mon, drives))
    rng = np.random.default_rng(0)
    if "nominal" in parts:
        res["nominal_1e6_ticks"] = _nominal(plant, sensors, timing, ps, sup, mon, rng)
    if "switches" in parts:
        res["switches"] = _switches(plant, sensors, timing, ps, alt, N, np.random.default_rng(0) if "nominal" not in parts else rng)
    return res


def _matrix(plant, sensors, timing, ps, sup, mon, drives) -> dict:
    matrix = []
    t0 = time.perf_counter()
    for dname, (drive, t_f) in drives.items():
        for f in FAULTS:
            r = run_layers(plant, sensors, timing, drive, ps, sup, mon, (Injection(t_f, fault=f, duration_s=0.5),))
            k_f = int(round(t_f / TS))
            fb = [t for t in r.transitions if t.dst == "FALLBACK"]
            Tc = r.signals["T_ctrl_Nm"]
            matrix.append({"drive": dname, "fault": f, "latency_ticks": (fb[0].tick - k_f) if fb and fb[0].tick >= k_f else None,
                           "false_fallback_before": any(t.tick < k_f for t in fb), "T_ctrl_finite": bool(np.all(np.isfinite(Tc))),
                           "max_abs_T_ctrl_Nm": round(float(np.max(np.abs(Tc))), 2), "final_mode": r.final_mode.value})  # fmt: skip
    return {"fault_matrix": matrix, "fault_matrix_seconds": round(time.perf_counter() - t0, 1)}


def _nominal(plant, sensors, timing, ps, sup, mon, rng) -> dict:
    """10^6 ticks of nominal driving."""
    t, pts = 0.0, [(0.0, 0.0)]
    while t < 995.0:
        t += rng.uniform(1.0, 3.0)
        pts.append((t, float(rng.choice([-1, 1]) * rng.uniform(10, 40) + rng.uniform(0, 50))))
    long = DriveConfig(duration_s=1000.0, driver=StepsProfile(points=pts, ramp_s=0.04), uneven=UnevenPedal(std_Nm=1.0))
    t0 = time.perf_counter()
    r = run_layers(plant, sensors, timing, long, ps, sup, mon)
    nominal = {"ticks": int(r.t_s.size), "fallbacks": sum(t.dst == "FALLBACK" for t in r.transitions),
               "transitions": [t.__dict__ for t in r.transitions][:10], "seconds": round(time.perf_counter() - t0, 1),
               "T_ctrl_finite": bool(np.all(np.isfinite(r.signals["T_ctrl_Nm"])))}  # fmt: skip
    return nominal


def _switches(plant, sensors, timing, ps, alt, N, rng) -> dict:
    """100 switches at random phases."""
    drive = DriveConfig(duration_s=2.5, driver=StepsProfile(points=[(0.0, 0.0), (0.5, 90.0)], ramp_s=0.04))
    loop = lp.make_closed_loop(plant, sensors, timing, drive, ps, observer_delay_samples=N)
    base = lp.simulate(loop, record=("T_gear_Nm", "T_ctrl_Nm"))
    peak0 = float(np.max(np.abs(base.signals["T_gear_Nm"][:, 0])))
    worst_ratio, worst_step = 0.0, 0.0
    for j in range(100):
        k_sw = 500 + int(rng.integers(20, 400))
        st = lp.initial_state(loop)
        st, rec1 = lp.advance(loop, st, k_sw, record=("T_gear_Nm", "T_ctrl_Nm"))
        l2, st = lp.swap_parameters(loop, st, alt, crossfade_s=0.2)
        st, rec2 = lp.advance(l2, st, loop.n_ticks - k_sw, record=("T_gear_Nm", "T_ctrl_Nm"))
        Tg = np.concatenate([rec1["T_gear_Nm"][:, 0], rec2["T_gear_Nm"][:, 0]])
        Tc = np.concatenate([rec1["T_ctrl_Nm"][:, 0], rec2["T_ctrl_Nm"][:, 0]])
        worst_ratio = max(worst_ratio, float(np.max(np.abs(Tg))) / peak0)
        worst_step = max(worst_step, float(np.max(np.abs(np.diff(Tc)))))
    switches = {"n": 100, "max_peak_gear_ratio": round(worst_ratio, 4), "max_T_ctrl_step_Nm": round(worst_step, 3),
                "rate_limit_step_Nm": RATE * TS}  # fmt: skip
    return switches


if __name__ == "__main__":
    import argparse
    import datetime

    ap = argparse.ArgumentParser()
    ap.add_argument("--parts", default="matrix,nominal,switches,unsuitable")
    a = ap.parse_args()
    res = {"date": datetime.date.today().isoformat(), **main(tuple(a.parts.split(",")))}
    text = json.dumps(res, indent=1)
    print(text)
    every = a.parts == ap.get_default("parts")
    out = Path(__file__).resolve().parent / "results" / f"reflective-{res['date']}{'' if every else '-' + a.parts.replace(',', '-')}.json"
    out.write_text(text + "\n")
