"""The real-time issue's damping targets, measured: the default design of cognitive.design on
the paper scenario's plant, run on the nonlinear loop (backlash, CAN delay, w2 quantisation,
the envelope) over the seed's drive, without and with control.

Reports, as one JSON object per design: the default method (``convex``) with the w2 deadband
on the wheel speed's quantum as the OCM's sets get it (``[ocm] w2_deadband``, on by default
where there is a quantum), the same design with the linear w2 correction, and beside them the
differential-evolution design (``evolution``, deadband too) without and with the seed's
backlash model in the observer: the linear design report (with the dead-zone condition), the KPIs on the nominal
plant, on the four corners J2 x (0.7 | 1.3), C x (0.7 | 1.3) with the backlash doubled (the
design unchanged), on the extended validation model (tyre with relaxation, progressive
stiffness, contact damping, friction, ripple), and the growth of the oscillation at the
drive's zero crossings.

With ``--general``: the default design on other drive trains instead, the paper plant with
its stiffness scaled to a first mode from 2 to 40 Hz (10 ticks of CAN delay), and at 7 and
15 Hz with a 20-tick delay and with J1 x 3 and a 5-tick delay: the nominal KPIs, the
linear damping, margin and T_ctrl noise, and the settling on the four corners.

With ``--grid`` (the general-damping issue's benchmark): the default design (``convex``) on
a grid a user would recognise: first modes 2 - 50 Hz with the wheel speed in frames of 1, 10
and 20 ms, and around 7, 20 and 40 Hz one factor at a time (J1/J2 0.25 and 1, CAN delay 5 and
20 ms, a 100 Hz torque loop, backlash 0.005 and 0.05 rad, 10 ms frames with 2 ms jitter);
per case the design report's dead-zone condition and the nonlinear loop's KPIs of the design,
with the peak's headroom (``ocm.evaluate.kpi.peak_headroom_db``: the uncontrolled peak over the
driver-forced shaft torque in the band, about the most any damping could take off).
``--save`` writes benchmarks/results/damping-grid-DATE.json and docs/figures/damping_grid.png.

The grid's designs are the OCM's: ``convex`` with the w2 deadband the dead-zone condition
allows (``[ocm] w2_deadband``, the default where the wheel speed has a quantum); with
``--grid --linear`` the same grid with the linear w2 correction (``--save``:
damping-grid-linear-DATE.json); ``--compare BEFORE.json AFTER.json`` prints two grids as one
markdown table.

With ``--jitter``: CAN latency jitter (frames of 1, 10 and 20 ms arriving up to 2 - 4 ms late)
at 7, 15 and 20 Hz, each drive with the frames' age known (the real-time layer compares a
late frame with the estimate of its age, the default), not known (every frame taken as the
CAN delay old: the layer before 2026-12-25) and without jitter, in the same run; ``--save``:
damping-jitter-DATE.json.

Usage: python benchmarks/damping.py [--quick] [--general | --grid [--linear] [--save] | --jitter [--save] |
       --figure GRID.json | --table GRID.json | --compare BEFORE.json AFTER.json]   (quick: fewer design iterations)
"""

from __future__ import annotations

import datetime
import json
import sys
import time
from pathlib import Path

import numpy as np

# the project first: this folder's cognitive.py and reflective.py would shadow the packages
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cognitive import design as ds  # noqa: E402
from controller.params import Envelope  # noqa: E402
from ocm.evaluate.kpi import peak_headroom_db  # noqa: E402
from ocm.evaluate.paper import corner_plant, damping_report, extended_plant, paper_runs, paper_setup  # noqa: E402
from ocm.layers.methods import with_w2_deadband  # noqa: E402

KEYS = ("f0_hz", "uncontrolled_peak_hz", "peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db",
        "settling_time_s", "settling_time_uncontrolled_s", "stationary_torque_change", "max_abs_T_ctrl_Nm")  # fmt: skip
#: the uncertainty corners: J2 and C factors (the backlash doubled by ocm.evaluate.paper.corner_plant)
CORNERS = {"J2x0.7_Cx0.7": (0.7, 0.7), "J2x0.7_Cx1.3": (0.7, 1.3), "J2x1.3_Cx0.7": (1.3, 0.7), "J2x1.3_Cx1.3": (1.3, 1.3)}


def measure(quick: bool) -> list[dict]:
    plant, sensors, timing = paper_setup()
    N = sensors.w2_delay_samples
    p = ds.NominalPlant.from_plant(plant)
    out = []
    env = Envelope(T_ctrl_max_Nm=100.0)
    q = sensors.w2_quantisation_rad_s

    def timed(make):  # (the design, its time)
        t0 = time.perf_counter()
        return make(), time.perf_counter() - t0

    convex = timed(lambda: ds.design_convex(p, timing.sample_time_s, N, envelope=env))  # the default method, once for two rows
    variants = {  # ((design, its time), with the OCM's w2 deadband)
        "convex": (convex, True),
        "convex, linear w2 correction": (convex, False),
        "evolution": (timed(lambda: ds.design_parameter_set(p, timing.sample_time_s, N, maxiter=20 if quick else 40,
                                                            envelope=env)), True),
        "evolution, observer backlash": (timed(lambda: ds.design_parameter_set(
            p, timing.sample_time_s, N, maxiter=20 if quick else 40, targets=ds.DesignTargets(observer_backlash="model"),
            envelope=env)), True),
    }  # fmt: skip
    for variant, ((made, t_made), banded) in variants.items():
        t0 = time.perf_counter()
        found = with_w2_deadband(made, p, q) if banded else made
        ps, rep = found.parameter_set, found.report
        design_s = t_made + time.perf_counter() - t0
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


#: the grid of --grid: first modes, and the variations of one factor at a time around the base
#: case (the paper drive: J1/J2 0.058 with the vehicle lumped into J2, 10 ms CAN delay, wheel
#: speed every 1 ms, 40 Hz torque loop, backlash +-0.02 rad)
GRID_F0 = (2.0, 3.0, 5.0, 7.0, 10.0, 15.0, 20.0, 30.0, 40.0, 50.0)
GRID_FRAMES = (1, 10, 20)
GRID_VARIANTS = {"J1/J2 0.25": {"ratio": 0.25}, "J1/J2 1": {"ratio": 1.0}, "delay 5 ms": {"delay": 5},
                 "delay 20 ms": {"delay": 20}, "torque loop 100 Hz": {"motor_hz": 100.0},
                 "backlash 0.005": {"backlash": 0.005}, "backlash 0.05": {"backlash": 0.05},
                 "frames 10 ms, jitter 2 ms": {"frame": 10, "jitter": 2}}  # fmt: skip
GRID_VARIANT_F0 = (7.0, 20.0, 40.0)
#: J1/J2 of the paper drive (the base case of the grid)
BASE_J1_OVER_J2 = 0.0583


def _base_ratio(case: dict) -> bool:
    """The case has the paper drive's J1/J2 (not a J1/J2 variant)."""
    return abs(case["J1_over_J2"] - BASE_J1_OVER_J2) <= 0.01


GRID_KEYS = ("peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db", "out_of_band_excess_hz",
             "out_of_band_excess_level_db", "settling_time_s",
             "settling_time_uncontrolled_s", "max_abs_T_ctrl_Nm", "crossing_growth_max", "stationary_torque_change")  # fmt: skip


def grid_case(f0: float, frame: int = 1, ratio: float | None = None, delay: int = 10, motor_hz: float = 40.0,
              backlash: float = 0.02, jitter: int = 0, w2_deadband: bool = True, age_known: bool = True) -> dict:
    """One drive train of the grid: the paper's with its first mode at ``f0`` (stiffness
    scaled), J1 = ``ratio`` times the effective J2 if given, the CAN delay, frame period and
    jitter of the wheel speed, the torque loop's bandwidth and the backlash; the default design
    (``convex``, on the true model and the frame period, no identification: with frames of
    more than a tick its observer corrects at their arrivals) and the nonlinear loop's KPIs.
    ``w2_deadband``: the design's set with the w2 deadband the dead-zone condition allows, as the
    OCM designs it (``[ocm] w2_deadband``, :func:`ocm.layers.methods.with_w2_deadband`); false:
    the linear w2 correction. ``age_known``: the real-time layer knows the frames' age
    (``[sensors] w2_age_known``, the default) and compares a late frame with the estimate of
    its age; false: every frame taken as ``delay`` old."""
    import warnings

    from sim.plant import effective_J2, first_mode_hz

    plant0, sensors0, timing = paper_setup()
    upd = {"backlash_half_width_rad": backlash, "motor": plant0.motor.model_copy(update={"bandwidth_hz": motor_hz})}
    if ratio is not None:
        upd["J1_kgm2"] = ratio * effective_J2(plant0)
    pl = plant0.model_copy(update=upd)
    plant = pl.model_copy(update={"stiffness_Nm_per_rad": pl.stiffness_Nm_per_rad * (f0 / first_mode_hz(pl)) ** 2})
    sensors = sensors0.model_copy(update={"w2_delay_samples": delay, "w2_frame_period_samples": frame,
                                          "w2_jitter_samples": jitter, "w2_age_known": age_known})  # fmt: skip
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ds.DampingInfeasibleWarning)
        found = ds.design_convex(ds.NominalPlant.from_plant(plant), timing.sample_time_s, delay,
                                 envelope=Envelope(T_ctrl_max_Nm=100.0), frame_period_samples=frame)  # fmt: skip
        if w2_deadband:
            found = with_w2_deadband(found, ds.NominalPlant.from_plant(plant), sensors.w2_quantisation_rad_s)
    design_s = time.perf_counter() - t0
    rep = found.report
    res = {"f0_hz": f0, "frame_ms": frame, "jitter_ms": jitter, "J1_over_J2": plant.J1_kgm2 / effective_J2(plant),
           "delay_ms": delay, "torque_loop_hz": motor_hz, "backlash_rad": backlash, "design_s": round(design_s, 2),
           "dead_zone_met": bool(rep.dead_zone["met"]), "dead_zone_min_damping": min(rep.dead_zone["min_damping"]),
           "dead_zone_radius": max(rep.dead_zone["radius"]), "damping": rep.drive_train_damping[0],
           "modulus_margin": rep.modulus_margin[0], "T_ctrl_noise_Nm": rep.T_ctrl_noise_Nm[0],
           "observer": found.diagnostics["observer"],
           "w2_deadband_depth": found.parameter_set.observer.w2_deadband_depth}  # fmt: skip
    # what the OCM runs: the design if it holds the dead-zone condition, else damping off
    res["damped"] = res["dead_zone_met"]
    off, on, k = paper_runs(plant, sensors, timing, found.parameter_set)
    res["design_on_loop"] = {key: float(k[key]) for key in GRID_KEYS}
    # about the most any damping could take off the peak: the driver's demand in the band stays
    res["design_on_loop"]["peak_headroom_db"] = peak_headroom_db(off, on, timing.sample_time_s, k["f0_hz"],
                                                                 (plant.J1_kgm2, effective_J2(plant)))  # fmt: skip
    res["monitor"] = set_faults_seen(on, timing.sample_time_s, k["f0_hz"], 100.0)
    return res


def set_faults_seen(on: dict, ts: float, f0_hz: float, T_max: float, period: int = 10) -> dict:
    """The monitor (its default configuration for the first mode ``f0_hz``) over a run of a set
    without supervision, period by period, the envelope's saturated ticks counted from T_ctrl
    (the encoder's w1 and the T_mot estimate taken as the true ones): the faults that blame the
    set it raises (none for a set that damps), the largest smoothed saturated share
    (``set_unstable`` at 0.5) and the longest run of growing windows (``oscillation_growth`` at 2)."""
    from reflective.faults import SET_FAULTS
    from reflective.monitor import MonitorConfig, monitor_init, monitor_step

    cfg = MonitorConfig(ts=ts, f0_hz=f0_hz)
    sig = {"w1_meas_rad_s": on["w1_rad_s"], "w2_meas_rad_s": on["w2_meas_rad_s"], "w2_valid": on["w2_valid"],
           "T_mot_est_Nm": on["T_mot_Nm"], "T_driver_Nm": on["T_driver_Nm"], "T_gear_hat_Nm": on["T_gear_hat_Nm"]}
    sat = np.cumsum(np.abs(on["T_ctrl_Nm"]) >= T_max - 1e-9)
    st = monitor_init(cfg, float(sig["w1_meas_rad_s"][0]), float(sig["T_driver_Nm"][0]))
    seen, share, run = set(), 0.0, 0
    for k in range(0, sig["w1_meas_rad_s"].size - period + 1, period):
        st, obs = monitor_step(cfg, st, {n: v[k : k + period] for n, v in sig.items()}, {"n_saturated": float(sat[k + period - 1])})
        seen |= obs.faults & set(SET_FAULTS)
        share, run = max(share, st["saturated_share"]), max(run, int(st["growth_run"]))
    return {"set_faults": sorted(seen), "saturated_share_max": round(share, 3), "growth_run_max": run}


#: --jitter: CAN latency jitter on framed and every-tick wheel speeds, at 7, 15 and 20 Hz
JITTER_CASES = tuple((fr, j, f0) for fr, j in ((1, 2), (10, 2), (10, 4), (20, 4)) for f0 in (7.0, 15.0, 20.0))
JITTER_KEYS = ("peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db", "settling_time_s",
               "crossing_growth_max", "max_abs_T_ctrl_Nm")  # fmt: skip


def measure_jitter() -> dict:
    """Each jittered drive (the default design, which is the same for both) run with the
    frames' age known (the default) and not known (every frame taken as N ticks old), and
    the same drive without jitter: the KPIs of the three runs."""
    out = {"date": datetime.date.today().isoformat(), "method": "convex (the default), w2 deadband", "cases": []}
    t0 = time.perf_counter()
    for fr, j, f0 in JITTER_CASES:
        runs = {name: grid_case(f0, frame=fr, jitter=jj, age_known=known)
                for name, jj, known in (("age_known", j, True), ("age_not_known", j, False), ("no_jitter", 0, True))}
        row = {"f0_hz": f0, "frame_ms": fr, "jitter_ms": j, "dead_zone_met": runs["age_known"]["dead_zone_met"],
               "w2_deadband_depth": runs["age_known"]["w2_deadband_depth"]}
        row |= {name: {k: r["design_on_loop"][k] for k in JITTER_KEYS} for name, r in runs.items()}
        out["cases"].append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def jitter_table(res: dict) -> str:
    """The README's table of --jitter: age known / not known / without jitter."""
    lines = ["| drive | band (age known / not / no jitter) | out of band | settling | zero crossings |",
             "|---|---|---|---|---|"]
    for c in res["cases"]:
        a, b, n = c["age_known"], c["age_not_known"], c["no_jitter"]

        def three(k, fmt):
            return " / ".join(format(x[k], fmt) for x in (a, b, n))

        lines.append(f"| {c['f0_hz']:g} Hz, {c['frame_ms']} ms frames, jitter {c['jitter_ms']} ms | "
                     f"{three('peak_reduction_db', '.1f')} dB | {three('out_of_band_excess_db', '.1f')} dB | "
                     f"{three('settling_time_s', '.3f')} s | {three('crossing_growth_max', '.2f')} |")  # fmt: skip
    return "\n".join(lines)


def measure_grid(w2_deadband: bool = True) -> dict:
    cases = [dict(f0=f0, frame=fr) for fr in GRID_FRAMES for f0 in GRID_F0]
    cases += [dict(f0=f0, **v) for v in GRID_VARIANTS.values() for f0 in GRID_VARIANT_F0]
    out = {"date": datetime.date.today().isoformat(), "method": "convex (the default), " + ("w2 deadband" if w2_deadband else "linear w2 correction"),
           "w2_deadband": w2_deadband, "cases": []}  # fmt: skip
    t0 = time.perf_counter()
    for c in cases:
        r = grid_case(**c, w2_deadband=w2_deadband)
        out["cases"].append(r)
        print(json.dumps({k: r[k] for k in ("f0_hz", "frame_ms", "J1_over_J2", "delay_ms", "torque_loop_hz", "backlash_rad",
                                             "design_s", "dead_zone_met")} | r["design_on_loop"]), file=sys.stderr, flush=True)  # fmt: skip
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def compare_table(before: dict, after: dict) -> str:
    """Per case of two grids of the same cases (e.g. without and with the w2 deadband): the
    deadband's depth, band reduction, out-of-band rise, settling and zero crossings, before ->
    after, as a markdown table."""
    def label(c):
        parts = [f"{c['f0_hz']:g} Hz", f"{c['frame_ms']} ms frames"]
        if c["jitter_ms"]:
            parts.append(f"jitter {c['jitter_ms']} ms")
        if not _base_ratio(c):
            parts.append(f"J1/J2 {c['J1_over_J2']:.2g}")
        if c["delay_ms"] != 10:
            parts.append(f"delay {c['delay_ms']} ms")
        if c["torque_loop_hz"] != 40.0:
            parts.append(f"torque loop {c['torque_loop_hz']:g} Hz")
        if c["backlash_rad"] != 0.02:
            parts.append(f"backlash {c['backlash_rad']:g} rad")
        return ", ".join(parts)

    rows = ["| drive | condition | depth | band | out of band | settling | zero crossings |", "|---|---|---|---|---|---|---|"]
    for b, a in zip(before["cases"], after["cases"]):
        if label(a) != label(b):
            raise ValueError(f"the grids differ: {label(b)} against {label(a)}")
        kb, ka = b["design_on_loop"], a["design_on_loop"]
        rows.append(f"| {label(a)} | {'met' if a['dead_zone_met'] else 'not met: off'} | {a.get('w2_deadband_depth', 0.0):g} | "
                    f"{kb['peak_reduction_db']:.1f} -> {ka['peak_reduction_db']:.1f} dB | "
                    f"{kb['out_of_band_excess_db']:.1f} -> {ka['out_of_band_excess_db']:.1f} dB | "
                    f"{kb['settling_time_s']:.3f} -> {ka['settling_time_s']:.3f} s | "
                    f"{kb['crossing_growth_max']:.2f} -> {ka['crossing_growth_max']:.2f} |")  # fmt: skip
    return "\n".join(rows)


def _level(k: dict) -> str:
    """The out-of-band rise's level against the uncontrolled peak in the band, where the grid has it."""
    lvl = k.get("out_of_band_excess_level_db")
    return f" ({lvl:.0f} dB)" if lvl is not None else ""


def grid_tables(res: dict) -> str:
    """The README's two tables of a saved grid: first modes over frame periods, then the
    variants one factor at a time (every figure from the grid's JSON)."""
    variant_of = {tuple(sorted(v.items())): name for name, v in GRID_VARIANTS.items()}
    head = ("| {} | {} | dead-zone condition (OCM) | w2 deadband | band / at f0 | headroom | out of band (its level) | settling | "
            "zero crossings | max T_ctrl | design |")  # fmt: skip
    sep = "|---" * 11 + "|"
    main, var = [head.format("first mode", "wheel speed every"), sep], [head.format("variant", "first mode"), sep]

    def figures(c):
        k = c["design_on_loop"]
        cond = "met" if c["dead_zone_met"] else "**not met: off**"
        return (f"{cond} | {c.get('w2_deadband_depth', 0.0):g} | {k['peak_reduction_db']:.1f} / {k['peak_reduction_at_f0_db']:.1f} dB | "
                f"{k['peak_headroom_db']:.1f} dB | {k['out_of_band_excess_db']:.1f} dB{_level(k)} | {k['settling_time_s']:.3f} s | "
                f"{k['crossing_growth_max']:.2f} | {k['max_abs_T_ctrl_Nm']:.0f} Nm | {c['design_s']:.1f} s |")  # fmt: skip

    for c in res["cases"]:
        given = {"ratio": c["J1_over_J2"], "delay": c["delay_ms"], "motor_hz": c["torque_loop_hz"],
                 "backlash": c["backlash_rad"], "frame": c["frame_ms"], "jitter": c["jitter_ms"]}  # fmt: skip
        base = {"ratio": None, "delay": 10, "motor_hz": 40.0, "backlash": 0.02, "frame": c["frame_ms"], "jitter": 0}
        changed = {k: v for k, v in given.items() if k != "ratio" and v != base[k]}
        if not _base_ratio(c):
            changed["ratio"] = round(c["J1_over_J2"], 2)
        if c["jitter_ms"]:
            changed["frame"] = c["frame_ms"]
        if not changed:
            main.append(f"| {c['f0_hz']:g} Hz | {c['frame_ms']} ms | " + figures(c))
        else:
            name = variant_of.get(tuple(sorted(changed.items())), ", ".join(f"{k} {v:g}" for k, v in changed.items()))
            var.append(f"| {name} | {c['f0_hz']:g} Hz | " + figures(c))
    return "\n".join(main) + "\n\n" + "\n".join(var)


def grid_figure(res: dict, path: Path) -> None:
    """Band damping (dB) over the first mode, one line per frame period; open markers where the
    design does not hold the dead-zone condition (the OCM keeps damping off there)."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for fr in GRID_FRAMES:
        rows = [c for c in res["cases"] if c["frame_ms"] == fr and c["jitter_ms"] == 0 and _base_ratio(c)
                and c["delay_ms"] == 10 and c["torque_loop_hz"] == 40.0 and c["backlash_rad"] == 0.02]  # fmt: skip
        f = [c["f0_hz"] for c in rows]
        db = [c["design_on_loop"]["peak_reduction_db"] for c in rows]
        (line,) = ax.plot(f, db, "-", label=f"wheel speed every {fr} ms")
        for c, x, y in zip(rows, f, db):
            ax.plot(x, y, "o", color=line.get_color(), mfc=line.get_color() if c["dead_zone_met"] else "white")
    ax.axhline(20.0, color="0.5", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xticks(GRID_F0)
    ax.set_xticklabels([f"{x:g}" for x in GRID_F0])
    ax.set_xlabel("first mode of the drive train (Hz)")
    ax.set_ylabel("shaft-torque peak reduction in the band (dB)")
    ax.set_title("default design on the nonlinear loop; open marker: dead-zone condition not met (OCM keeps damping off)",
                 fontsize=8)  # fmt: skip
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    if "--figure" in sys.argv:  # the figure again from a saved grid: --figure RESULTS.json
        grid_figure(json.loads(Path(sys.argv[sys.argv.index("--figure") + 1]).read_text()),
                    Path(__file__).resolve().parent.parent / "docs" / "figures" / "damping_grid.png")  # fmt: skip
    elif "--table" in sys.argv:  # the README's tables of a saved grid: --table RESULTS.json
        print(grid_tables(json.loads(Path(sys.argv[sys.argv.index("--table") + 1]).read_text())))
    elif "--compare" in sys.argv:  # a markdown table of two saved grids: --compare BEFORE.json AFTER.json
        i = sys.argv.index("--compare")
        print(compare_table(*(json.loads(Path(a).read_text()) for a in sys.argv[i + 1 : i + 3])))
    elif "--jitter" in sys.argv:  # jittered frames, the age known and not: --jitter [--save]
        res = measure_jitter()
        text = json.dumps(res, indent=1)
        print(text)
        print(jitter_table(res))
        if "--save" in sys.argv:
            (Path(__file__).resolve().parent / "results" / f"damping-jitter-{res['date']}.json").write_text(text + "\n")
    elif "--grid" in sys.argv:
        db = "--linear" not in sys.argv
        res = measure_grid(w2_deadband=db)
        text = json.dumps(res, indent=1)
        print(text)
        if "--save" in sys.argv:
            root = Path(__file__).resolve().parent
            (root / "results" / f"damping-grid{'' if db else '-linear'}-{res['date']}.json").write_text(text + "\n")
            if db:  # the README's figure is the default's
                grid_figure(res, root.parent / "docs" / "figures" / "damping_grid.png")
    else:
        print(json.dumps(measure_general(quick) if "--general" in sys.argv else measure(quick), indent=1))
